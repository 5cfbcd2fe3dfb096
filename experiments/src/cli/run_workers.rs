//! `run --workers N` (and `run`'s default, one per core): the RU-LSTM arms trained by N child
//! processes (`run --arm-task k/N`), one libtorch thread each. The quick preset's matmuls are
//! small ([448, 64] x [64, 512] at most), so libtorch's threads split them poorly and processes
//! use the cores better (two one-thread workers train the main job's arms 1.35 times faster than
//! one two-thread process, docs/runs.md);
//! processes also keep each arm's random draws its own (libtorch's generator is per process).

use anyhow::{bail, Context, Result};
use std::path::Path;
use std::process::{Command, Stdio};

/// The flags a child must not inherit (the parent's, replaced by the child's own).
const OWN_FLAGS: [&str; 3] = ["--workers", "--out", "--arm-task"];

/// This process's arguments without [`OWN_FLAGS`] (either `--flag value` or `--flag=value`).
fn inherited_args(args: impl IntoIterator<Item = String>) -> Vec<String> {
    let mut out = Vec::new();
    let mut skip_value = false;
    for a in args {
        if std::mem::take(&mut skip_value) {
            continue;
        }
        match OWN_FLAGS
            .iter()
            .find(|f| a == **f || a.starts_with(&format!("{f}=")))
        {
            Some(f) => skip_value = a == *f,
            None => out.push(a),
        }
    }
    out
}

/// Runs `experiments <this run's arguments> --out OUT --arm-task k/N` for k in 0..N at once,
/// each with one libtorch thread and its log in `OUT/workers/task-k-of-N.log`, and waits for all;
/// fails naming the log of the first task that failed.
pub(super) fn train_in_children(n: usize, out: &Path) -> Result<()> {
    let t0 = std::time::Instant::now();
    let exe = std::env::current_exe().context("locating the experiments binary")?;
    let logs = out.join("workers");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let args = inherited_args(std::env::args().skip(1));
    let mut children = Vec::new();
    for k in 0..n {
        let log_path = logs.join(format!("task-{k}-of-{n}.log"));
        let log = std::fs::File::create(&log_path)
            .with_context(|| format!("creating {}", log_path.display()))?;
        let child = Command::new(&exe)
            .args(&args)
            .arg("--out")
            .arg(out)
            .arg("--arm-task")
            .arg(format!("{k}/{n}"))
            .env("OMP_NUM_THREADS", "1")
            .env("MKL_NUM_THREADS", "1")
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .with_context(|| format!("starting arm task {k}/{n}"))?;
        children.push((k, child, log_path));
    }
    eprintln!(
        "RU-LSTM arms: {n} worker processes, logs in {}",
        logs.display()
    );
    let mut failed = None;
    for (k, mut child, log) in children {
        let status = child
            .wait()
            .with_context(|| format!("waiting for arm task {k}/{n}"))?;
        if !status.success() && failed.is_none() {
            failed = Some((k, status, log));
        }
    }
    if let Some((k, status, log)) = failed {
        // the log's end names the cause; the whole log stays on disk
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        let tail = lines[lines.len().saturating_sub(12)..].join("\n");
        bail!(
            "arm task {k}/{n} failed ({status}); its log: {} (a rerun resumes the finished arms); its last lines:\n{tail}",
            log.display()
        );
    }
    eprintln!(
        "RU-LSTM arms trained by {n} workers in {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_child_keeps_every_flag_but_its_own() {
        let given = [
            "run",
            "anticipation",
            "--workers",
            "2",
            "--seeds",
            "3",
            "--out=runs/x",
            "--arm-task",
            "0/2",
            "--data",
            "d",
        ];
        let kept = inherited_args(given.iter().map(|s| s.to_string()));
        assert_eq!(kept, ["run", "anticipation", "--seeds", "3", "--data", "d"]);
    }
}
