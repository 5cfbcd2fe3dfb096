//! `run --workers N` (and `run`'s default, one per core): the RU-LSTM arms trained by N child
//! processes of one libtorch thread each, which take the trainings as they free up (claim files,
//! `experiments::arms::Share::Claimed`). The vanilla arms need no Uni-Hand, so up to N - 1
//! workers start with the run and train them while the parent trains Uni-Hand and builds the
//! caches; the others start when those are ready. The quick preset's matmuls are small
//! ([448, 64] x [64, 512] at most), so libtorch's threads split them poorly and processes use the
//! cores better (two one-thread workers train the main job's arms 1.35 times faster than one
//! two-thread process, docs/runs.md); processes also keep each arm's random draws its own
//! (libtorch's generator is per process).

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

/// The flags a child must not inherit (the parent's, replaced by the child's own).
const OWN_FLAGS: [&str; 4] = ["--workers", "--out", "--arm-task", "--arm-claims"];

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

/// The file by which the parent tells its workers that Uni-Hand and the caches are ready.
const PREPARED: &str = "prepared";
/// ... that Uni-Hand is trained and its cache is to be built in the parts the file names.
const UNIHAND: &str = "unihand";

/// A run's worker processes `experiments <this run's arguments> --out OUT --arm-claims DIR`,
/// each with one libtorch thread and its log in `OUT/workers/worker-k.log`. They share the
/// trainings through claim files in DIR (`OUT/workers/claims-<pid>-<time>`, new for each run,
/// so an interrupted run's claims bind nobody).
pub(super) struct Workers {
    exe: PathBuf,
    args: Vec<String>,
    out: PathBuf,
    claims: PathBuf,
    children: Vec<(usize, Child, PathBuf)>,
    t0: std::time::Instant,
}

impl Workers {
    pub(super) fn new(out: &Path) -> Result<Self> {
        let exe = std::env::current_exe().context("locating the experiments binary")?;
        let stamp = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        let claims = out
            .join("workers")
            .join(format!("claims-{}-{stamp}", std::process::id()));
        std::fs::create_dir_all(&claims)
            .with_context(|| format!("creating {}", claims.display()))?;
        Ok(Workers {
            exe,
            args: inherited_args(std::env::args().skip(1)),
            out: out.to_path_buf(),
            claims,
            children: Vec::new(),
            t0: std::time::Instant::now(),
        })
    }

    /// Starts `n` more workers.
    pub(super) fn start(&mut self, n: usize) -> Result<()> {
        for _ in 0..n {
            let k = self.children.len();
            let log_path = self.out.join("workers").join(format!("worker-{k}.log"));
            let log = std::fs::File::create(&log_path)
                .with_context(|| format!("creating {}", log_path.display()))?;
            let child = Command::new(&self.exe)
                .args(&self.args)
                .arg("--out")
                .arg(&self.out)
                .arg("--arm-claims")
                .arg(&self.claims)
                .env("OMP_NUM_THREADS", "1")
                .env("MKL_NUM_THREADS", "1")
                .stdout(Stdio::null())
                .stderr(log)
                .spawn()
                .with_context(|| format!("starting worker {k}"))?;
            self.children.push((k, child, log_path));
        }
        if n > 0 {
            eprintln!(
                "RU-LSTM arms: {} worker process(es), logs in {}",
                self.children.len(),
                self.out.join("workers").display()
            );
        }
        Ok(())
    }

    /// The folder of the claims.
    pub(super) fn claims(&self) -> &Path {
        &self.claims
    }

    /// Tells the workers that Uni-Hand is trained and its cache is built in `parts` parts (0:
    /// built already), which they may claim.
    pub(super) fn unihand_trained(&self, parts: usize) -> Result<()> {
        let path = self.claims.join(UNIHAND);
        common::fs::write_atomic(&path, parts.to_string().as_bytes())
            .with_context(|| format!("writing {}", path.display()))
    }

    /// Tells the workers that Uni-Hand and the caches are built: they may load them now.
    pub(super) fn prepared(&self) -> Result<()> {
        let path = self.claims.join(PREPARED);
        std::fs::write(&path, b"").with_context(|| format!("writing {}", path.display()))
    }

    /// Waits until `done()`, while every worker that ended succeeded (else fails naming its log).
    pub(super) fn wait_for_parts(&mut self, mut done: impl FnMut() -> Result<bool>) -> Result<()> {
        while !done()? {
            for (k, child, log) in &mut self.children {
                if let Some(status) = child.try_wait()? {
                    if !status.success() {
                        return Err(failure(*k, status, log));
                    }
                }
            }
            std::thread::sleep(std::time::Duration::from_millis(500));
        }
        Ok(())
    }

    /// Stops every worker (this process failed before they could finish).
    pub(super) fn stop(&mut self) {
        for (_, child, _) in &mut self.children {
            let _ = child.kill();
            let _ = child.wait();
        }
    }

    /// Waits for every worker; fails naming the log of the first that failed.
    pub(super) fn wait(mut self) -> Result<()> {
        let mut failed = None;
        for (k, mut child, log) in std::mem::take(&mut self.children) {
            let status = child
                .wait()
                .with_context(|| format!("waiting for worker {k}"))?;
            if !status.success() && failed.is_none() {
                failed = Some((k, status, log));
            }
        }
        if let Some((k, status, log)) = failed {
            return Err(failure(k, status, &log));
        }
        // the claims only bind this run's workers
        let _ = std::fs::remove_dir_all(&self.claims);
        eprintln!(
            "RU-LSTM arms trained by this process and its workers in {:.1} s",
            self.t0.elapsed().as_secs_f64()
        );
        Ok(())
    }
}

/// Worker `k`'s failure, with its log's last lines (they name the cause; the log stays on disk).
fn failure(k: usize, status: std::process::ExitStatus, log: &Path) -> anyhow::Error {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    let tail = lines[lines.len().saturating_sub(12)..].join("\n");
    anyhow::anyhow!(
        "worker {k} failed ({status}); its log: {} (a rerun resumes the finished arms); its last lines:\n{tail}",
        log.display()
    )
}

/// A worker's wait for [`Workers::unihand_trained`] or [`Workers::prepared`]: the number of
/// cache parts to claim, or `None` when the caches are built already.
pub(super) fn wait_for_unihand(claims: &Path) -> Result<Option<usize>> {
    wait_for(claims, &[UNIHAND, PREPARED])?;
    if claims.join(PREPARED).exists() {
        return Ok(None);
    }
    let path = claims.join(UNIHAND);
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let parts: usize = text.trim().parse().with_context(|| {
        format!(
            "{}: `{text}` is not a number of cache parts",
            path.display()
        )
    })?;
    Ok((parts > 0).then_some(parts))
}

/// A worker's wait for [`Workers::prepared`]; fails if the parent is gone (a worker is then
/// adopted by another process).
pub(super) fn wait_until_prepared(claims: &Path) -> Result<()> {
    wait_for(claims, &[PREPARED])
}

/// Waits until one of `files` is in `claims`; fails if the parent is gone (a worker is then
/// adopted by another process).
fn wait_for(claims: &Path, files: &[&str]) -> Result<()> {
    let parent = std::os::unix::process::parent_id();
    while !files.iter().any(|f| claims.join(f).exists()) {
        if std::os::unix::process::parent_id() != parent {
            bail!(
                "the run that started this worker ended before it wrote {files:?} into {}",
                claims.display()
            );
        }
        std::thread::sleep(std::time::Duration::from_millis(500));
    }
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
            "--arm-claims=w/c",
            "--data",
            "d",
        ];
        let kept = inherited_args(given.iter().map(|s| s.to_string()));
        assert_eq!(kept, ["run", "anticipation", "--seeds", "3", "--data", "d"]);
    }
}
