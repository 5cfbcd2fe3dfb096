//! What the CLI tests share: the binary run in a folder, and the tiny world written by it.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// `experiments ARGS` run in `cwd` (no backtraces in the stderr the tests read).
pub fn exp(cwd: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_experiments"))
        .current_dir(cwd)
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("the experiments binary runs")
}

/// `experiments run anticipation --data DATA ARGS --out OUT` run in `cwd`.
// not every test crate that includes this module runs one
#[allow(dead_code)]
pub fn run_anticipation(cwd: &Path, data: &Path, out: &Path, args: &[&str]) -> Output {
    let (data, out) = (data.to_str().unwrap(), out.to_str().unwrap());
    let mut all = vec!["run", "anticipation", "--data", data];
    all.extend_from_slice(args);
    all.extend_from_slice(&["--out", out]);
    exp(cwd, &all)
}

/// The tiny synthetic world (seed 6) written by `data synth` into `dir/tiny`.
pub fn tiny(dir: &Path) -> PathBuf {
    let data = dir.join("tiny");
    let o = exp(
        dir,
        &[
            "data",
            "synth",
            "--preset",
            "tiny",
            "--seed",
            "6",
            "--out",
            data.to_str().unwrap(),
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    data
}
