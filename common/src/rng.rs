//! libtorch's default generator (dropout, randn, init) is process-global.

/// Code that seeds libtorch's generator and relies on the sequence (model construction after
/// `manual_seed`, a training run) holds this lock, so runs in parallel threads stay repeatable.
pub fn torch_rng() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}
