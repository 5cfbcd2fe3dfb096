//! The RU-LSTM arms of a run split over processes: `run --arm-task K/N` shares, `run --workers N`,
//! `run` without `--workers` (one worker per core) and a Slurm job array
//! (scripts/slurm/submit_run.sh) all give the report of one run that trains in-process.
//! Every process here uses one libtorch thread, so the numbers must agree exactly.

use std::path::Path;
use std::process::{Command, Output};

#[path = "support/slurm.rs"]
mod slurm;
mod support;
use support::tiny;

/// `experiments run anticipation` on the tiny world with 2 seeds of 2 epochs, one thread.
fn run(cwd: &Path, data: &Path, out: &Path, extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_experiments"))
        .current_dir(cwd)
        .args(["run", "anticipation", "--data"])
        .arg(data)
        .args(["--seeds", "2", "--epochs", "2", "--out"])
        .arg(out)
        .args(extra)
        .env("RUST_BACKTRACE", "0")
        .env("OMP_NUM_THREADS", "1")
        .env("MKL_NUM_THREADS", "1")
        .output()
        .expect("the experiments binary runs")
}

fn ok(o: &Output) {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// The paired comparison and every arm's per-seed metrics of a finished run.
fn results(out: &Path) -> (serde_json::Value, serde_json::Value) {
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let metrics = j["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| (r["arm"].clone(), r["seed"].clone(), r["metrics"].clone()))
        .collect::<Vec<_>>();
    (
        j["comparison"].clone(),
        serde_json::to_value(metrics).unwrap(),
    )
}

fn trained(out: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(out.join("checkpoints"))
        .map(|d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn arm_tasks_and_workers_give_the_report_of_one_run() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny(dir.path());
    let whole = dir.path().join("whole");
    ok(&run(dir.path(), &data, &whole, &["--workers", "1"]));
    assert!(
        !whole.join("workers").exists(),
        "--workers 1 trains in-process"
    );
    // every arm trained: a run without --workers (a job array's report job) starts no worker
    ok(&run(dir.path(), &data, &whole, &[]));
    assert!(!whole.join("workers").exists());

    // three shares of the four (seed, arm) trainings: seed 0 vanilla, enhanced, seed 1 ...
    let shared = dir.path().join("shared");
    ok(&run(dir.path(), &data, &shared, &["--arm-task", "0/3"]));
    assert_eq!(trained(&shared), ["enhanced-seed1", "vanilla-seed0"]);
    assert!(
        !shared.join("report.md").exists(),
        "a share writes no report"
    );
    ok(&run(dir.path(), &data, &shared, &["--arm-task", "1/3"]));
    ok(&run(dir.path(), &data, &shared, &["--arm-task", "2/3"]));
    assert_eq!(trained(&shared).len(), 4);
    ok(&run(dir.path(), &data, &shared, &[]));
    assert_eq!(results(&shared), results(&whole));

    // two workers from an empty .cache/: the first trains the vanilla arms while this process
    // trains Uni-Hand, both build the cache in parts, and the merged cache is the one-process
    // build, byte for byte
    let fresh = dir.path().join("fresh");
    std::fs::create_dir_all(&fresh).unwrap();
    let workers = dir.path().join("workers");
    ok(&run(&fresh, &data, &workers, &["--workers", "2"]));
    // once prepared, this process trains the second worker's share itself
    assert!(workers.join("workers/worker-0.log").exists());
    assert!(!workers.join("workers/worker-1.log").exists());
    let first = std::fs::read_to_string(workers.join("workers/worker-0.log")).unwrap();
    assert!(
        first.contains("vanilla seed 0") && first.contains("waiting for Uni-Hand"),
        "{first}"
    );
    assert_eq!(results(&workers), results(&whole));
    let cache_of = |cwd: &Path| {
        let hm = std::fs::read_dir(cwd.join(".cache/hm")).unwrap();
        let dirs: Vec<_> = hm.flatten().map(|e| e.path()).collect();
        assert_eq!(dirs.len(), 1, "{dirs:?}");
        dirs[0].clone()
    };
    let (parts, one) = (cache_of(&fresh), cache_of(dir.path()));
    // in several parts a process (fewer where the world has fewer videos)
    let part_dirs: Vec<String> = std::fs::read_dir(&parts)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("part-"))
        .collect();
    assert!(part_dirs.len() > 2, "{part_dirs:?}");
    for d in &part_dirs {
        assert!(parts.join(d).join("part.json").exists(), "{d}");
    }
    for shard in ["shard-00000.h5", "shards.json", "cache.json"] {
        assert_eq!(
            std::fs::read(parts.join(shard)).unwrap(),
            std::fs::read(one.join(shard)).unwrap(),
            "{shard}"
        );
    }

    // without --workers: one worker per core, at most one per training (4 here)
    let auto = dir.path().join("auto");
    ok(&run(dir.path(), &data, &auto, &[]));
    let n = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(4);
    assert_eq!(
        auto.join("workers/worker-0.log").exists(),
        n > 1,
        "{n} workers expected"
    );
    assert_eq!(results(&auto), results(&whole));

    let bad = run(dir.path(), &data, &workers, &["--arm-task", "2/2"]);
    let e = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success() && e.contains("--arm-task") && e.contains("0 <= K < N"),
        "{e}"
    );
}

/// The cluster path: scripts/slurm/submit_run.sh submits the prepare job, a 2-task array of
/// `run --arm-task K/2` and the report job to a real Slurm; the report equals one plain run's.
#[test]
fn arms_as_a_slurm_array_give_the_report_of_one_run() {
    if !slurm::slurm_answers() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let data = tiny(dir.path());
    let out = dir.path().join("array");
    let script = testkit::workspace_root().join("scripts/slurm/submit_run.sh");
    let o = Command::new("timeout")
        .arg("900")
        .arg("bash")
        .arg(&script)
        .current_dir(dir.path())
        .env(
            "RUN_ARGS",
            format!(
                "anticipation --data {} --seeds 2 --epochs 2",
                data.display()
            ),
        )
        .env("OUT", &out)
        .env("TASKS", "2")
        .env("EXPERIMENTS", env!("CARGO_BIN_EXE_experiments"))
        .env("CPUS", "1")
        .env("PREP_CPUS", "1")
        .env("MEM", "2G")
        .env("WAIT", "1")
        .output()
        .expect("bash runs the submit script");
    let logs = slurm::logs(&out.join("logs"));
    assert!(
        o.status.success() && out.join("report.md").exists(),
        "submit_run.sh: {}\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
        logs.join("\n")
    );
    assert_eq!(trained(&out).len(), 4);
    // the same Uni-Hand and cache (.cache/ of the submit folder), the arms on one thread
    let whole = dir.path().join("whole");
    ok(&run(dir.path(), &data, &whole, &["--workers", "1"]));
    assert_eq!(results(&out), results(&whole));
}
