//! Writes that several processes may make at once (the workers of `run`, which open the same
//! trained Uni-Hand and cache together) without a reader ever seeing a half-written file.

use std::path::Path;

/// Writes `bytes` to `path` through a temporary sibling of this process's own and a rename, and
/// not at all where the file already holds them: processes that only open a finished model or
/// cache then never write, and two writers never share a temporary file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::sync::atomic::{AtomicUsize, Ordering};
    static WRITES: AtomicUsize = AtomicUsize::new(0);
    if std::fs::read(path).is_ok_and(|old| old == bytes) {
        return Ok(());
    }
    let n = WRITES.fetch_add(1, Ordering::Relaxed);
    let mut name = path.file_name().unwrap_or_default().to_owned();
    name.push(format!(".{}-{n}.tmp", std::process::id()));
    let tmp = path.with_file_name(name);
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, path).inspect_err(|_| {
        let _ = std::fs::remove_file(&tmp);
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unchanged_file_is_not_rewritten_and_no_temporary_file_is_left() {
        let dir = std::env::temp_dir().join(format!("common-fs-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("config.json");
        write_atomic(&p, b"{\"a\": 1}").unwrap();
        let before = std::fs::metadata(&p).unwrap().modified().unwrap();
        std::thread::sleep(std::time::Duration::from_millis(20));
        write_atomic(&p, b"{\"a\": 1}").unwrap();
        assert_eq!(std::fs::metadata(&p).unwrap().modified().unwrap(), before);
        write_atomic(&p, b"{\"a\": 2}").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"{\"a\": 2}");
        let names: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().collect();
        assert_eq!(names.len(), 1, "only config.json remains");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
