//! `experiments bench` runs the same benchmark code as `cargo bench` and writes its lines to --out.

use std::process::Command;

#[test]
fn bench_unihand_quick_writes_its_results() {
    let out = tempfile::tempdir().unwrap();
    let st = Command::new(env!("CARGO_BIN_EXE_experiments"))
        .args([
            "bench", "unihand", "--preset", "quick", "--reps", "1", "--out",
        ])
        .arg(out.path())
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let text = std::fs::read_to_string(out.path().join("bench-unihand.txt")).unwrap();
    for needle in [
        "preset quick",
        "measured matmul peak",
        "training step:",
        "GFLOP/s",
        "full sampling run",
        "peak memory",
    ] {
        assert!(text.contains(needle), "missing {needle:?} in\n{text}");
    }
}

#[test]
fn bench_emf_names_an_unknown_world_before_building_anything() {
    let out = tempfile::tempdir().unwrap();
    let st = Command::new(env!("CARGO_BIN_EXE_experiments"))
        .args([
            "bench",
            "emf",
            "--emf-worlds",
            "head-leads,sideways",
            "--out",
        ])
        .arg(out.path())
        .current_dir(out.path())
        .output()
        .unwrap();
    assert!(!st.status.success());
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(err.contains("unknown world \"sideways\""), "{err}");
    assert!(
        !out.path().join(".cache").exists(),
        "a world was written before the check"
    );
}

#[test]
fn bench_visits_names_what_it_needs() {
    let out = tempfile::tempdir().unwrap();
    let run = |extra: &[&str]| {
        let st = Command::new(env!("CARGO_BIN_EXE_experiments"))
            .args(["bench", "visits", "--out"])
            .arg(out.path())
            .args(extra)
            .output()
            .unwrap();
        assert!(!st.status.success());
        String::from_utf8_lossy(&st.stderr).into_owned()
    };
    let err = run(&[]);
    assert!(
        err.contains("needs --data") && err.contains("--checkpoint"),
        "{err}"
    );
    let missing = out.path().join("no-such-data");
    let err = run(&[
        "--data",
        missing.to_str().unwrap(),
        "--checkpoint",
        "no-such-checkpoint",
    ]);
    assert!(err.contains("no-such-data"), "{err}");
}
