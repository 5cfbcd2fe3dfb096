//! `experiments cache build|inspect|export`, driven through the binary itself on the tiny world:
//! causality per input (hand tracks, homographies, visual features), shard-size invariance,
//! interruption and resume, refusal of a mismatched cache, missing shards, the LMDB export
//! round trip, h5py compatibility, and a full disk.

use feature_cache::hm_cache::HmCache;
use feature_cache::{FeatureStore, FeatureStoreWriter};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

#[path = "support/slurm.rs"]
mod slurm;

fn exp(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_experiments"))
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("the experiments binary runs")
}

fn ok(args: &[&str]) -> String {
    let o = exp(args);
    assert!(
        o.status.success(),
        "experiments {} failed:\n{}",
        args.join(" "),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn err(args: &[&str]) -> String {
    let o = exp(args);
    assert!(
        !o.status.success(),
        "experiments {} should have failed",
        args.join(" ")
    );
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 temp path")
}

/// A tiny world and a Uni-Hand checkpoint trained on it for one epoch, through the CLI.
fn world_and_checkpoint(dir: &Path) -> (PathBuf, PathBuf) {
    world_and_checkpoint_with(dir, &[])
}

/// [`world_and_checkpoint`] with more `data synth` flags.
fn world_and_checkpoint_with(dir: &Path, synth: &[&str]) -> (PathBuf, PathBuf) {
    let data = dir.join("tiny");
    let mut a = vec![
        "data",
        "synth",
        "--preset",
        "tiny",
        "--seed",
        "6",
        "--out",
        s(&data),
    ];
    a.extend_from_slice(synth);
    ok(&a);
    let hm = dir.join("hm");
    ok(&[
        "train-hmf",
        "--data",
        s(&data),
        "--out",
        s(&hm),
        "--epochs",
        "1",
        "--eval-windows",
        "32",
    ]);
    (data, hm.join("unihand"))
}

fn build(data: &Path, ck: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut a = vec![
        "cache",
        "build",
        "--data",
        s(data),
        "--checkpoint",
        s(ck),
        "--out",
        s(out),
        "--split",
        "validation",
    ];
    a.extend_from_slice(extra);
    exp(&a)
}

fn assert_same(a: &HmCache, b: &HmCache) {
    assert_eq!(a.clips(), b.clips());
    for clip in a.clips() {
        assert_eq!(a.get(clip).unwrap(), b.get(clip).unwrap(), "clip {clip}");
    }
}

#[derive(Clone, Copy, Debug)]
enum Input {
    Hands,
    Homographies,
    Visual,
}

/// A copy of a data root where one input of `video` is perturbed at every frame > `cut`.
fn perturbed_copy(src: &Path, dst: &Path, video: &str, cut: u32, input: Input) {
    std::fs::create_dir_all(dst).unwrap();
    for f in std::fs::read_dir(src).unwrap().flatten() {
        if f.path().is_file() {
            std::fs::copy(f.path(), dst.join(f.file_name())).unwrap();
        }
    }
    let edit = |name: &str, col: usize, delta: f64| {
        let text = std::fs::read_to_string(src.join(name)).unwrap();
        let mut out = String::new();
        for (k, line) in text.lines().enumerate() {
            let mut cells: Vec<String> = line.split(',').map(|s| s.to_string()).collect();
            if k > 0 && cells[0] == video && cells[1].parse::<u32>().unwrap() > cut {
                cells[col] = format!("{}", cells[col].parse::<f64>().unwrap() + delta);
            }
            out.push_str(&cells.join(","));
            out.push('\n');
        }
        std::fs::write(dst.join(name), out).unwrap();
    };
    match input {
        Input::Hands => edit("hands.csv", 3, 0.05),
        Input::Homographies => edit("homographies.csv", 5, 0.01),
        Input::Visual => {}
    }
    for m in ["rgb", "flow", "obj"] {
        let st = FeatureStore::open(src.join(m)).unwrap();
        let ann = rulstm::Annotations::read(src).unwrap();
        let videos: std::collections::BTreeSet<&str> = ann
            .training
            .iter()
            .chain(&ann.validation)
            .map(|s| s.video.as_str())
            .collect();
        let mut w = FeatureStoreWriter::create(dst.join(m), st.dim()).unwrap();
        for v in videos {
            for f in st.frames_of(v).unwrap() {
                let mut x = st.get(v, f).unwrap();
                if matches!(input, Input::Visual) && v == video && f > cut {
                    x.iter_mut().for_each(|e| *e += 1.0);
                }
                w.put(v, f, &x).unwrap();
            }
        }
        w.finish().unwrap();
    }
}

#[test]
fn cache_build_is_causal_batch_free_resumable_and_refuses_mismatch() {
    let dir = tempfile::tempdir().unwrap();
    let (data, ck) = world_and_checkpoint(dir.path());
    let a = dir.path().join("a");
    assert!(build(&data, &ck, &a, &["--clips-per-shard", "5"])
        .status
        .success());
    let ca = HmCache::open(&a).unwrap();
    assert!(ca.len() > 10, "{} clips", ca.len());
    assert!(a.join("build.json").exists() && a.join("cache.json").exists());

    // another batch size, with an interruption in the middle, then a resumed rerun
    let b = dir.path().join("b");
    let o = build(
        &data,
        &ck,
        &b,
        &["--clips-per-shard", "3", "--fail-at-shard", "2"],
    );
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("shard-00002.h5.partial") && e.contains("rerun to resume"),
        "{e}"
    );
    assert_eq!(
        HmCache::open(&b).unwrap().len(),
        6,
        "the two finished shards stay readable"
    );
    assert!(build(&data, &ck, &b, &["--clips-per-shard", "3"])
        .status
        .success());
    assert_same(&ca, &HmCache::open(&b).unwrap());

    // a cache made with another pooling is refused by name
    let o = build(&data, &ck, &b, &["--tokens", "last-past"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("another pooling") && e.contains("--force"),
        "{e}"
    );

    // a deleted shard is named by every reader, and the next build recomputes exactly its clips
    std::fs::remove_file(b.join("shard-00001.h5")).unwrap();
    let e = err(&["cache", "inspect", "--cache", s(&b)]);
    assert!(e.contains("shard-00001.h5") && e.contains("missing"), "{e}");
    let o = build(&data, &ck, &b, &["--clips-per-shard", "3"]);
    assert!(
        o.status.success()
            && String::from_utf8_lossy(&o.stderr)
                .contains("recomputed the clips of missing or damaged shards shard-00001.h5")
    );
    assert_same(&ca, &HmCache::open(&b).unwrap());
    assert!(ok(&["cache", "inspect", "--cache", s(&b), "--verify"]).contains("verified:"));

    // causality, one input at a time: frames after a cut of one video change nothing at or
    // before the cut, and change something after it
    let ann = rulstm::Annotations::read(&data).unwrap();
    let seg = &ann.validation[2];
    let cut = seg.start_frame - 20;
    for input in [Input::Hands, Input::Homographies, Input::Visual] {
        let pdata = dir.path().join(format!("perturbed-{input:?}"));
        perturbed_copy(&data, &pdata, &seg.video, cut, input);
        let c = dir.path().join(format!("c-{input:?}"));
        assert!(build(&pdata, &ck, &c, &[]).status.success());
        let cc = HmCache::open(&c).unwrap();
        let (mut same, mut changed) = (0, 0);
        for sg in ann
            .validation
            .iter()
            .filter(|x| x.video == seg.video && ca.contains(&x.id))
        {
            let (x, y) = (ca.get(&sg.id).unwrap(), cc.get(&sg.id).unwrap());
            let d = ca.meta.dim;
            for (k, &f) in x.frames.iter().enumerate() {
                let (fx, fy) = (
                    &x.features[k * d..(k + 1) * d],
                    &y.features[k * d..(k + 1) * d],
                );
                if f <= cut {
                    assert_eq!(
                        fx, fy,
                        "{input:?}: clip {} step {k} at frame {f} <= cut {cut} changed",
                        sg.id
                    );
                    same += 1;
                } else if fx != fy {
                    changed += 1;
                }
            }
        }
        assert!(
            same > 0 && changed > 0,
            "{input:?}: {same} steps unchanged, {changed} changed"
        );
        // other videos are untouched
        for sg in ann
            .validation
            .iter()
            .filter(|x| x.video != seg.video && ca.contains(&x.id))
        {
            assert_eq!(ca.get(&sg.id).unwrap(), cc.get(&sg.id).unwrap());
        }
    }
}

#[test]
fn export_round_trips_and_h5py_reads_the_shards() {
    let dir = tempfile::tempdir().unwrap();
    let (data, ck) = world_and_checkpoint(dir.path());
    let c = dir.path().join("c");
    assert!(
        build(&data, &ck, &c, &["--clips-per-shard", "7", "--sequences"])
            .status
            .success()
    );
    let cache = HmCache::open(&c).unwrap();
    // the probe reads a cache's step features: concatenated to and added to the visual features
    let both = dir.path().join("both");
    ok(&[
        "cache",
        "build",
        "--data",
        s(&data),
        "--checkpoint",
        s(&ck),
        "--out",
        s(&both),
        "--split",
        "both",
        "--steps",
        "anticipation",
    ]);
    let probe = ok(&[
        "probe",
        "--data",
        s(&data),
        "--time",
        "1.0",
        "--hm-cache",
        s(&both),
    ]);
    assert!(
        probe.contains("features (+) HM concatenated")
            && probe.contains("features + HM added")
            && probe.contains("paired gain"),
        "{probe}"
    );
    let lm = dir.path().join("hm_lmdb");
    let msg = ok(&["cache", "export", "--cache", s(&c), "--out", s(&lm)]);
    assert!(msg.contains("frames of width"), "{msg}");
    let store = FeatureStore::open(&lm).unwrap();
    assert_eq!(store.dim(), cache.meta.dim);
    let d = cache.meta.dim;
    // every frame key holds one of the valid cached values of the steps ending there (zeros
    // where none is valid); a frame only one step ends at holds exactly that step's value
    let mut candidates: std::collections::HashMap<(String, u32), Vec<Vec<f32>>> =
        Default::default();
    for clip in cache.clips() {
        let f = cache.get(clip).unwrap();
        for (k, &fr) in f.frames.iter().enumerate() {
            let e = candidates.entry((f.video.clone(), fr)).or_default();
            if f.valid(k) {
                e.push(f.features[k * d..(k + 1) * d].to_vec());
            }
        }
    }
    assert_eq!(store.len(), candidates.len());
    for ((video, frame), cands) in &candidates {
        let got = store.get(video, *frame).unwrap();
        if cands.is_empty() {
            assert!(got.iter().all(|&v| v == 0.0));
        } else {
            assert!(cands.contains(&got), "{video} frame {frame}");
        }
    }
    let e = err(&["cache", "export", "--cache", s(&c), "--out", s(&lm)]);
    assert!(e.contains("already exists"), "{e}");

    if !python_has(&["h5py"]) {
        return;
    }
    let script = r#"
import glob, json, sys, h5py
out = {}
for f in sorted(glob.glob(sys.argv[1] + "/shard-*.h5")):
    with h5py.File(f, "r") as h:
        feats = h["features"]
        assert feats.compression == "gzip" and feats.shuffle, (feats.compression, feats.shuffle)
        meta = json.loads(h.attrs["meta"])
        for i, clip in enumerate(h["clip_ids"].asstr()[:]):
            out[clip] = {"video": h["videos"].asstr()[i], "features": feats[i].tolist(), "valid": h["valid"][i].tolist(),
                         "frames": h["frames"][i].tolist(), "seq_shape": list(h["sequences"].shape[1:]), "dim": meta["dim"]}
print(json.dumps(out))
"#;
    let o = Command::new("python3")
        .args(["-c", script, s(&c)])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let py: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(py.as_object().unwrap().len(), cache.len());
    for clip in cache.clips() {
        let r = cache.get(clip).unwrap();
        let p = &py[clip];
        assert_eq!(p["video"], r.video.as_str());
        let feats: Vec<f32> = p["features"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|row| {
                row.as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap() as f32)
            })
            .collect();
        assert_eq!(feats, r.features, "clip {clip}");
        let frames: Vec<u32> = p["frames"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as u32)
            .collect();
        assert_eq!(frames, r.frames);
        assert_eq!(p["seq_shape"], serde_json::json!([22, 2, 14, d]));
    }
}

/// Whether python3 imports `modules`. The test script sets UNIHAND_REQUIRE_PYTHON=1 after set-up
/// installed them, so there a missing module fails the test instead of skipping it.
fn python_has(modules: &[&str]) -> bool {
    let ok = Command::new("python3")
        .args(["-c", &format!("import {}", modules.join(", "))])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !ok {
        assert!(std::env::var("UNIHAND_REQUIRE_PYTHON").is_err(), "UNIHAND_REQUIRE_PYTHON is set but python3 cannot import {modules:?} (scripts/setup.sh installs them)");
        eprintln!("Python check skipped: python3 cannot import {modules:?}");
    }
    ok
}

/// Clips that start early in their video (the first action within 1.5-9 s, so some steps'
/// windows reach before frame 1): the export holds a key for every frame the reference's
/// samplers read, and the reference's own reader (Python lmdb, np.frombuffer, its sampler
/// formulas, in scripts/check_export.py) finds each, equal to the cache under the shared-frame
/// rule and zeros where a step has no feature.
#[test]
fn the_reference_reader_finds_every_key_of_the_export() {
    let dir = tempfile::tempdir().unwrap();
    let (data, ck) = world_and_checkpoint_with(dir.path(), &["--first-start-s", "1.5,9"]);
    let c = dir.path().join("c");
    ok(&[
        "cache",
        "build",
        "--data",
        s(&data),
        "--checkpoint",
        s(&ck),
        "--out",
        s(&c),
        "--split",
        "both",
    ]);
    let cache = HmCache::open(&c).unwrap();
    let early: usize = cache
        .clips()
        .iter()
        .filter(|id| {
            cache
                .get(id)
                .unwrap()
                .status
                .contains(&feature_cache::hm_cache::StepStatus::TooLittleHistory)
        })
        .count();
    assert!(
        early > 0,
        "no clip of the world starts early enough to lack a window"
    );
    let lm = dir.path().join("export");
    let msg = ok(&[
        "cache",
        "export",
        "--cache",
        s(&c),
        "--out",
        s(&lm),
        "--training",
        s(&data.join("training.csv")),
    ]);
    assert!(
        msg.contains("too little history") && msg.contains("training mean per task"),
        "{msg}"
    );
    if !python_has(&["numpy", "h5py", "lmdb"]) {
        return;
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/check_export.py");
    let (train, val) = (data.join("training.csv"), data.join("validation.csv"));
    let o = Command::new("python3")
        .args([
            s(&script),
            s(&lm),
            s(&c),
            s(&train),
            s(&val),
            "--training",
            s(&train),
        ])
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    eprintln!("{out}");
    assert!(
        o.status.success(),
        "{out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let r: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(
        r["clips"].as_u64(),
        Some(cache.len() as u64),
        "every cached clip checked"
    );
    assert!(
        r["early_clips"].as_u64().unwrap() > 0 && r["zero_keys"].as_u64().unwrap() > 0,
        "{r}"
    );
    assert_eq!(r["training_mean_ok"], serde_json::json!(true));

    // a test split (4 columns, no labels): its own cache, export and reference read
    let test_csv = dir.path().join("test_split.csv");
    let rows: String = std::fs::read_to_string(&val)
        .unwrap()
        .lines()
        .map(|l| l.split(", ").take(4).collect::<Vec<_>>().join(", ") + "\n")
        .collect();
    std::fs::write(&test_csv, rows).unwrap();
    let (ct, lt) = (dir.path().join("c_test"), dir.path().join("export_test"));
    ok(&[
        "cache",
        "build",
        "--data",
        s(&data),
        "--checkpoint",
        s(&ck),
        "--out",
        s(&ct),
        "--segments",
        s(&test_csv),
    ]);
    ok(&["cache", "export", "--cache", s(&ct), "--out", s(&lt)]);
    let o = Command::new("python3")
        .args([s(&script), s(&lt), s(&ct), s(&test_csv)])
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let r: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(
        r["clips"].as_u64(),
        Some(HmCache::open(&ct).unwrap().len() as u64),
        "{r}"
    );
}

/// A real full disk: a small tmpfs (needs root; skipped with a notice elsewhere unless
/// UNIHAND_REQUIRE_MOUNT is set). The shards written before the disk filled stay readable, and
/// the build resumes elsewhere to the same values.
#[test]
fn full_disk_keeps_finished_shards() {
    let dir = tempfile::tempdir().unwrap();
    let (data, ck) = world_and_checkpoint(dir.path());
    let full = dir.path().join("full");
    std::fs::create_dir_all(&full).unwrap();
    let mounted = Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=48k", "tmpfs", s(&full)])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !mounted {
        assert!(
            std::env::var("UNIHAND_REQUIRE_MOUNT").is_err(),
            "UNIHAND_REQUIRE_MOUNT is set but a tmpfs cannot be mounted"
        );
        eprintln!("full-disk check skipped: cannot mount a tmpfs here (not root?)");
        return;
    }
    struct Unmount<'a>(&'a Path);
    impl Drop for Unmount<'_> {
        fn drop(&mut self) {
            let _ = Command::new("umount").arg(self.0).status();
        }
    }
    let _guard = Unmount(&full);
    let c = full.join("cache");
    let o = build(&data, &ck, &c, &["--clips-per-shard", "2"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "the build should run out of space");
    assert!(e.contains("shard-") && e.contains("rerun to resume"), "{e}");
    let partial = HmCache::open(&c).unwrap();
    assert!(partial.len() >= 2, "{} clips survived", partial.len());
    partial.verify().unwrap();
    // finish on a roomy disk: identical to a build that never failed
    let roomy = dir.path().join("roomy");
    std::fs::create_dir_all(&roomy).unwrap();
    for f in std::fs::read_dir(&c).unwrap().flatten() {
        std::fs::copy(f.path(), roomy.join(f.file_name())).unwrap();
    }
    assert!(build(&data, &ck, &roomy, &["--clips-per-shard", "2"])
        .status
        .success());
    let fresh = dir.path().join("fresh");
    assert!(build(&data, &ck, &fresh, &["--clips-per-shard", "5"])
        .status
        .success());
    assert_same(
        &HmCache::open(&fresh).unwrap(),
        &HmCache::open(&roomy).unwrap(),
    );
}

/// The cluster path end to end: scripts/slurm/submit_cache.sh submits a 3-task array of
/// `cache build --shard K/3` and a merge job that depends on it, to a real Slurm; the merged cache
/// equals the unsharded build shard for shard, features byte for byte.
#[test]
fn a_sharded_build_on_slurm_merges_into_the_unsharded_cache() {
    if !slurm::slurm_answers() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (data, ck) = world_and_checkpoint(dir.path());
    let whole = dir.path().join("whole");
    let o = build(&data, &ck, &whole, &["--clips-per-shard", "4"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let sharded = dir.path().join("sharded");
    let script = testkit::workspace_root().join("scripts/slurm/submit_cache.sh");
    let o = Command::new("timeout")
        .arg("900")
        .arg("bash")
        .arg(&script)
        .env("DATA", &data)
        .env("CHECKPOINT", &ck)
        .env("CACHE", &sharded)
        .env("SHARDS", "3")
        .env("EXPERIMENTS", env!("CARGO_BIN_EXE_experiments"))
        .env("CLIPS_PER_SHARD", "4")
        .env("CACHE_ARGS", "--split validation") // as `build` gives the unsharded one
        .env("CPUS", "1")
        .env("MEM", "2G")
        .env("WAIT", "1")
        .output()
        .expect("bash runs the submit script");
    let logs = slurm::logs(&sharded.join("logs"));
    assert!(
        o.status.success(),
        "submit_cache.sh: {}\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
        logs.join("\n")
    );
    for k in 0..3 {
        assert!(
            sharded.join(format!("part-{k}-of-3/part.json")).exists(),
            "part {k} finished"
        );
    }
    let (a, b) = (
        HmCache::open(&whole).unwrap(),
        HmCache::open(&sharded).unwrap(),
    );
    assert_eq!(a.meta, b.meta);
    assert_eq!(a.shard_count(), b.shard_count());
    for k in 0..a.shard_count() {
        let (x, y) = (a.shard(k).unwrap(), b.shard(k).unwrap());
        assert_eq!(x.ids, y.ids, "shard {k}: clips in the unsharded order");
        let bytes = |v: &[f32]| v.iter().flat_map(|f| f.to_le_bytes()).collect::<Vec<u8>>();
        assert!(
            bytes(&x.features) == bytes(&y.features),
            "shard {k}: features byte for byte"
        );
        assert_eq!(x, y, "shard {k}: every dataset");
    }
    assert!(
        logs.iter().any(|l| l.contains("verified:")),
        "the merge job verified the cache:\n{}",
        logs.join("\n")
    );
}
