//! Whether the tests' Slurm cluster answers (shared by the cache and run array tests).

use std::process::Command;

/// Whether a Slurm cluster answers (`sinfo` through `SLURM_CONF`). The test script starts a
/// single-node one (scripts/slurm/local_cluster.sh) and sets UNIHAND_REQUIRE_SLURM=1, so there a
/// missing cluster fails the test instead of skipping it.
pub fn slurm_answers() -> bool {
    let ok = Command::new("sinfo")
        .args(["-h", "-o", "%T"])
        .output()
        .map(|o| o.status.success() && !o.stdout.is_empty())
        .unwrap_or(false);
    if !ok {
        assert!(
            std::env::var("UNIHAND_REQUIRE_SLURM").is_err(),
            "UNIHAND_REQUIRE_SLURM is set but `sinfo` gets no answer (SLURM_CONF={:?})",
            std::env::var("SLURM_CONF").ok()
        );
        eprintln!("Slurm test skipped: `sinfo` gets no answer (start one with `bash scripts/slurm/local_cluster.sh start` and export SLURM_CONF)");
    }
    ok
}

/// Every file of a jobs' log folder, each headed by its path (for a failing test's message).
pub fn logs(dir: &std::path::Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .map(|d| {
            d.flatten()
                .map(|e| {
                    let text = std::fs::read_to_string(e.path()).unwrap_or_default();
                    format!("== {}\n{text}", e.path().display())
                })
                .collect()
        })
        .unwrap_or_default()
}
