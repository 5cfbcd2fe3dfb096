//! Nothing stale is reused: the data fingerprint sees a same-size edit of any input file or LMDB
//! value, and a rerun with another control neither shares the default run folder nor resumes the
//! earlier run's checkpoints. (`run --cache` from another data root: `run_cli.rs`.)

use std::path::{Path, PathBuf};
use std::process::Output;

mod support;
use support::{exp, tiny};

/// Replaces the first occurrence of `from` in the file by `to` (same length), returning the
/// original bytes.
fn edit_in_place(path: &Path, from: &[u8], to: &[u8]) -> Vec<u8> {
    assert_eq!(from.len(), to.len());
    let original = std::fs::read(path).unwrap();
    let at = original
        .windows(from.len())
        .position(|w| w == from)
        .unwrap_or_else(|| panic!("{}: pattern not found", path.display()));
    let mut edited = original.clone();
    edited[at..at + to.len()].copy_from_slice(to);
    std::fs::write(path, &edited).unwrap();
    original
}

#[test]
fn the_same_world_generated_twice_has_one_fingerprint() {
    use experiments::data_root::content_fingerprint;
    // (world.json once held the generation's wall time, so every regeneration looked like new
    // data and retrained Uni-Hand and rebuilt the cache)
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (da, db) = (tiny(a.path()), tiny(b.path()));
    assert_eq!(
        content_fingerprint(&da).unwrap(),
        content_fingerprint(&db).unwrap()
    );
}

#[test]
fn the_data_fingerprint_sees_a_same_size_edit_of_every_input() {
    use experiments::data_root::content_fingerprint;
    let dir = tempfile::tempdir().unwrap();
    let data = tiny(dir.path());
    let base = content_fingerprint(&data).unwrap();
    // one digit of a CSV row: the file keeps its size
    for name in ["homographies.csv", "hands_coverage.csv", "hands.csv"] {
        let path = data.join(name);
        let text = std::fs::read_to_string(&path).unwrap();
        let row = text.lines().nth(1).unwrap().as_bytes().to_vec();
        let mut edited_row = row.clone();
        let last = edited_row.len() - 1;
        edited_row[last] = if row[last] == b'1' { b'2' } else { b'1' };
        let original = edit_in_place(&path, &row, &edited_row);
        assert_eq!(
            std::fs::metadata(&path).unwrap().len() as usize,
            original.len()
        );
        assert_ne!(content_fingerprint(&data).unwrap(), base, "{name} edited");
        std::fs::write(&path, original).unwrap();
        assert_eq!(content_fingerprint(&data).unwrap(), base, "{name} restored");
    }
    // one float of one stored feature, edited inside the LMDB data file
    let store = feature_cache::FeatureStore::open(data.join("rgb")).unwrap();
    let video = &rulstm::Annotations::read(&data).unwrap().training[0].video;
    let frame = store.frames_of(video).unwrap()[0];
    let value = store.get(video, frame).unwrap();
    drop(store);
    let bytes: Vec<u8> = value.iter().flat_map(|v| v.to_le_bytes()).collect();
    let mut edited = bytes.clone();
    edited[..4].copy_from_slice(&(value[0] + 1.0).to_le_bytes());
    edit_in_place(&data.join("rgb/data.mdb"), &bytes, &edited);
    let store = feature_cache::FeatureStore::open(data.join("rgb")).unwrap();
    assert_eq!(store.get(video, frame).unwrap()[0], value[0] + 1.0);
    assert_ne!(
        content_fingerprint(&data).unwrap(),
        base,
        "an LMDB value edited"
    );
}

fn run(dir: &Path, data: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "run",
        "anticipation",
        "--data",
        data.to_str().unwrap(),
        "--seeds",
        "1",
        "--epochs",
        "1",
    ];
    args.extend_from_slice(extra);
    exp(dir, &args)
}

fn run_folder(o: &Output) -> PathBuf {
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{e}");
    let line = e
        .lines()
        .find_map(|l| l.strip_prefix("run folder: "))
        .unwrap_or_else(|| panic!("no run folder line:\n{e}"));
    PathBuf::from(line)
}

#[test]
fn a_rerun_with_another_control_never_reuses_the_earlier_checkpoints() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny(dir.path());
    let first = run_folder(&run(dir.path(), &data, &[]));
    let shuffled = run_folder(&run(dir.path(), &data, &["--control", "shuffled-cache"]));
    assert_ne!(first, shuffled, "the default folder names the control");
    assert!(dir.path().join(&first).join("report.md").exists());
    // the first run's folder given explicitly: its enhanced checkpoints saw other features
    let o = run(
        dir.path(),
        &data,
        &[
            "--control",
            "shuffled-cache",
            "--out",
            first.to_str().unwrap(),
        ],
    );
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && e.contains("enhanced-seed0")
            && e.contains("trained on other inputs")
            && e.contains("_sequences` was"),
        "{e}"
    );
}

#[test]
fn a_bf16_run_has_its_own_folders_and_compare_runs_pairs_it_with_f32() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny(dir.path());
    let f32_run = run_folder(&run(dir.path(), &data, &[]));
    let bf16 = run(dir.path(), &data, &["--precision", "bf16"]);
    let bf16_run = run_folder(&bf16);
    assert_ne!(f32_run, bf16_run, "the default folder names the precision");
    let e = String::from_utf8_lossy(&bf16.stderr);
    assert!(e.contains("-bf16"), "a Uni-Hand and cache of its own:\n{e}");
    let report = std::fs::read_to_string(dir.path().join(&bf16_run).join("report.md")).unwrap();
    assert!(report.contains("Products: bf16"), "{report}");
    let inputs = std::fs::read_to_string(
        dir.path()
            .join(&bf16_run)
            .join("checkpoints/vanilla-seed0/inputs.json"),
    )
    .unwrap();
    assert!(inputs.contains("\"precision\": \"bf16\""), "{inputs}");
    let o = exp(
        dir.path(),
        &[
            "compare-runs",
            f32_run.to_str().unwrap(),
            bf16_run.to_str().unwrap(),
        ],
    );
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        out.contains("(precision f32, device cpu)") && out.contains("(precision bf16, device cpu)"),
        "{out}"
    );
    assert!(
        out.contains("## vanilla (seeds [0])") && out.contains("## enhanced"),
        "{out}"
    );
    let name = f32_run.file_name().unwrap().to_string_lossy().into_owned();
    assert!(dir
        .path()
        .join(&bf16_run)
        .join(format!("compare-with-{name}.md"))
        .exists());
}
