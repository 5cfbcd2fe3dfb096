//! The one helper every crate's tests use to find shared fixtures: `../shared/` next to the
//! workspace root (override with `UNIHAND_SHARED`). Sizes are always read from a fixture's
//! manifest, never written into a test, so any golden set placed there runs.

use std::path::{Path, PathBuf};

/// The workspace root (the folder of the top-level `Cargo.toml`).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ has a parent").to_path_buf()
}

/// `../shared` relative to the workspace root, or `$UNIHAND_SHARED`.
pub fn shared_dir() -> PathBuf {
    match std::env::var_os("UNIHAND_SHARED") {
        Some(p) => PathBuf::from(p),
        None => workspace_root().join("..").join("shared"),
    }
}

/// `shared/golden/<set>` (e.g. `rulstm`, `unihand`); panics with a clear message when absent.
pub fn golden_dir(set: &str) -> PathBuf {
    let d = shared_dir().join("golden").join(set);
    assert!(d.is_dir(), "golden set {} not found (set UNIHAND_SHARED to the folder holding golden/)", d.display());
    d
}

/// A golden set's `manifest.json`.
pub fn golden_manifest(set: &str) -> serde_json::Value {
    let p = golden_dir(set).join("manifest.json");
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// `shared/data/<name>` (e.g. `ek55`, the real RU-LSTM split CSVs).
pub fn shared_data(name: &str) -> PathBuf {
    let d = shared_dir().join("data").join(name);
    assert!(d.is_dir(), "shared data {} not found", d.display());
    d
}
