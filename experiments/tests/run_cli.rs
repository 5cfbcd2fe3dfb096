//! `experiments run` through the binary on the tiny world: the whole pipeline writes its report,
//! tables and plots; a malformed data root, a missing cache and a cache of the wrong width fail
//! before any RU-LSTM training, naming the file, line or widths.

use feature_cache::hm_cache::{CacheMeta, HmCacheWriter, ShardData, SCHEMA_VERSION};
use std::path::{Path, PathBuf};
use std::process::Output;

mod support;
use support::{exp, run_anticipation, tiny};

#[test]
fn run_writes_report_tables_and_plots() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny(dir.path());
    let out = dir.path().join("report");
    let o = run_anticipation(dir.path(), &data, &out, &["--seeds", "2", "--epochs", "2"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    for needle in [
        "Verdict:",
        "cluster bootstrap",
        "Hand trajectories",
        "stationary",
        "Deviations from the paper",
        "| 1 |",
        "Uni-Hand: 1 epoch on ",
        "libtorch thread",
    ] {
        assert!(
            report.contains(needle),
            "report.md lacks `{needle}`:\n{report}"
        );
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    assert_eq!(json["comparison"].as_array().unwrap().len(), 8);
    assert_eq!(json["results"].as_array().unwrap().len(), 4);
    assert!(json["provenance"]["experiments_version"].is_string());
    // the thread count of each Uni-Hand epoch, which its floats depend on
    let threads = json["unihand_training_threads"].as_array().unwrap();
    assert!(!threads.is_empty() && threads.iter().all(|t| t.as_i64().unwrap() >= 1));
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 4 * 8 * 6);
    for png in [
        "accuracy_vs_anticipation_time.png",
        "forecast_trajectories.png",
    ] {
        let bytes = std::fs::read(out.join(png)).unwrap();
        assert!(
            bytes.starts_with(b"\x89PNG") && bytes.len() > 10_000,
            "{png}: {} bytes",
            bytes.len()
        );
    }
    // the same run again reuses Uni-Hand and the cache, and gives the same numbers
    let again = dir.path().join("again");
    let o = run_anticipation(
        dir.path(),
        &data,
        &again,
        &["--seeds", "2", "--epochs", "2"],
    );
    assert!(o.status.success());
    let j2: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(again.join("results.json")).unwrap())
            .unwrap();
    assert_eq!(json["comparison"], j2["comparison"]);
    // ... and Uni-Hand's evaluation, saved beside its checkpoint, read back rather than redone
    let saved: Vec<PathBuf> = std::fs::read_dir(dir.path().join(".cache/unihand"))
        .unwrap()
        .map(|e| e.unwrap().path().join("trajectories.json"))
        .filter(|p| p.exists())
        .collect();
    assert_eq!(saved.len(), 1, "one saved evaluation");
    let trajectories = |r: &str| {
        let section = r.split("## Hand trajectories").nth(1).unwrap();
        section.split("\n## ").next().unwrap().to_string()
    };
    let report2 = std::fs::read_to_string(again.join("report.md")).unwrap();
    assert_eq!(trajectories(&report), trajectories(&report2));
    // a learned injection (x + s a) leaves the vanilla arm as it was (same seeds), is listed as a
    // deviation, and its learned gain (moved from its initial 1) is saved with the run
    let adapted = injected_run(dir.path(), &data, "gain", 2, "adapted");
    let j3: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(adapted.join("results.json")).unwrap())
            .unwrap();
    let col = |j: &serde_json::Value, k: &str| -> Vec<f64> {
        j["comparison"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r[k].as_f64().unwrap())
            .collect()
    };
    assert_eq!(col(&json, "vanilla_mean"), col(&j3, "vanilla_mean"));
    assert_eq!(j3["injection"], "gain");
    assert!(std::fs::read_to_string(adapted.join("report.md"))
        .unwrap()
        .contains("x + s a (learned scalar s"));
    for seed in 0..2 {
        let saved = adapted.join(format!(
            "checkpoints/enhanced-seed{seed}/injection.safetensors"
        ));
        let named = tch::Tensor::read_safetensors(&saved).unwrap();
        assert_eq!(named.len(), 1);
        assert_eq!(named[0].0, "adapter.gain");
        let gain = j3["results"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["arm"] == "enhanced" && r["seed"] == seed)
            .unwrap()["injection_gain"]
            .as_f64()
            .unwrap();
        assert!(gain.is_finite() && gain != 1.0, "seed {seed}: gain {gain}");
        assert!((named[0].1.double_value(&[0]) - gain).abs() < 1e-6);
    }
    // add-probe-steps: gains chosen on the selection part before training, saved once for the
    // run's processes, listed in the report, and what every seed's branch added with
    let chosen = injected_run(dir.path(), &data, "add-probe-steps", 2, "chosen");
    let gains = json_at(&chosen.join("injection/sum-gains-enhanced.json"));
    let per_step: Vec<f32> = numbers(&gains["steps"], "gain")
        .iter()
        .map(|g| *g as f32)
        .collect();
    assert_eq!(per_step.len(), 14);
    assert_eq!(gains["shared"]["scored_steps"].as_array().unwrap().len(), 8);
    let j4: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(chosen.join("results.json")).unwrap())
            .unwrap();
    assert_eq!(col(&json, "vanilla_mean"), col(&j4, "vanilla_mean"));
    assert!(std::fs::read_to_string(chosen.join("report.md"))
        .unwrap()
        .contains("gains chosen on the selection part"));
    for seed in 0..2 {
        let saved = chosen.join(format!(
            "checkpoints/enhanced-seed{seed}/injection.safetensors"
        ));
        let named = tch::Tensor::read_safetensors(&saved).unwrap();
        let gate = named.iter().find(|(n, _)| n == "adapter.sum_gate").unwrap();
        assert_eq!(Vec::<f32>::try_from(gate.1.view([-1])).unwrap(), per_step);
    }
    // add-probe-uniform: one gain, chosen by probes of the scored steps only, at every step,
    // on a scaled by one ratio for every channel
    let uniform = injected_run(dir.path(), &data, "add-probe-uniform", 1, "uniform");
    let gains = json_at(&uniform.join("injection/sum-gains-enhanced.json"));
    let probed = numbers(&gains["steps"], "step");
    assert_eq!(probed, (6..14).map(f64::from).collect::<Vec<f64>>());
    let shared = gains["shared"]["gain"].as_f64().unwrap() as f32;
    let inputs = json_at(&uniform.join("checkpoints/enhanced-seed0/inputs.json"));
    let scale: Vec<f64> = inputs["injection"]["add-fixed-steps"]["scale"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert!(
        scale.len() > 1 && scale.iter().all(|v| *v == scale[0] && *v > 0.0),
        "{scale:?}"
    );
    let named = tch::Tensor::read_safetensors(
        uniform.join("checkpoints/enhanced-seed0/injection.safetensors"),
    )
    .unwrap();
    let gate = named.iter().find(|(n, _)| n == "adapter.sum_gate").unwrap();
    assert_eq!(
        Vec::<f32>::try_from(gate.1.view([-1])).unwrap(),
        [shared; 14]
    );
    // HM dropout: x + a through the injecting branch (gain 0), a clip's term left out with
    // probability 0.5 in training; recorded for the adding arm only, so vanilla stays shared
    let dropped = dir.path().join("hm-dropout");
    let o = run_anticipation(
        dir.path(),
        &data,
        &dropped,
        &[
            "--seeds",
            "2",
            "--epochs",
            "2",
            "--injection",
            "add-probe-uniform",
            "--sum-gain",
            "0",
            "--hm-dropout",
            "0.5",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j5 = json_at(&dropped.join("results.json"));
    assert_eq!(j5["preset"]["hm_dropout"], 0.5);
    assert_eq!(col(&json, "vanilla_mean"), col(&j5, "vanilla_mean"));
    let recorded =
        |arm: &str| json_at(&dropped.join(format!("checkpoints/{arm}-seed0/inputs.json")));
    assert_eq!(recorded("enhanced")["preset"]["hm_dropout"], 0.5);
    assert!(recorded("vanilla")["preset"].get("hm_dropout").is_none());
    assert!(std::fs::read_to_string(dropped.join("report.md"))
        .unwrap()
        .contains("HM dropout 0.5"));
    // the probes say where the hand signal goes, at every reported step
    assert!(report.contains("Where the hand signal goes"), "{report}");
    // with the probe's own Holm adjustment and the verdict that pairs it with the RU-LSTM's
    assert!(report.contains("| its Holm p |"), "{report}");
    assert!(
        report.contains("The concatenated probe's gain is significant after Holm at"),
        "{report}"
    );
    let probes = json["probe"].as_array().unwrap();
    assert_eq!(probes.len(), 8);
    for p in probes {
        for k in ["top5_accuracy", "concatenated_top5", "added_top5"] {
            let v = p[k].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&v), "{k} = {v}");
        }
        assert!(p["concatenated_gain"]["ci95"].is_array());
    }
    // quick centres the HM features by default (a listed deviation); --hm-scaling raw adds them as
    // cached and changes only the enhanced arm
    assert_eq!(json["hm_scaling"], "centred");
    // and adds them as x + a (the learned forms are opt-in)
    assert_eq!(json["injection"], "add");
    assert!(report.contains("centred per channel"), "{report}");
    let raw = dir.path().join("raw");
    let o = run_anticipation(
        dir.path(),
        &data,
        &raw,
        &["--seeds", "2", "--epochs", "2", "--hm-scaling", "raw"],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j4: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(raw.join("results.json")).unwrap()).unwrap();
    assert_eq!(j4["hm_scaling"], "raw");
    assert_eq!(col(&json, "vanilla_mean"), col(&j4, "vanilla_mean"));
    assert_ne!(col(&json, "enhanced_mean"), col(&j4, "enhanced_mean"));
    assert!(!std::fs::read_to_string(raw.join("report.md"))
        .unwrap()
        .contains("centred per channel"));
    // the four arms: vanilla and enhanced as before (same seeds, same features), plus Uni-Hand's
    // past tokens and the observed track, each compared with vanilla and with the forecast
    let four = dir.path().join("four");
    let o = run_anticipation(
        dir.path(),
        &data,
        &four,
        &[
            "--seeds",
            "2",
            "--epochs",
            "2",
            "--arms",
            "vanilla,enhanced,past-tokens,observed-track",
        ],
    );
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{e}");
    assert!(e.contains("principal components"), "{e}");
    let j5: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(four.join("results.json")).unwrap()).unwrap();
    assert_eq!(col(&json, "vanilla_mean"), col(&j5, "vanilla_mean"));
    assert_eq!(col(&json, "enhanced_mean"), col(&j5, "enhanced_mean"));
    assert_eq!(j5["results"].as_array().unwrap().len(), 8);
    let pairs: Vec<String> = j5["arm_comparisons"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            format!(
                "{}-{}",
                c["arm"].as_str().unwrap(),
                c["minus"].as_str().unwrap()
            )
        })
        .collect();
    assert_eq!(
        pairs,
        [
            "enhanced-vanilla",
            "past-tokens-vanilla",
            "observed-track-vanilla",
            "enhanced-past-tokens",
            "enhanced-observed-track"
        ]
    );
    for c in j5["arm_comparisons"].as_array().unwrap() {
        assert_eq!(c["rows"].as_array().unwrap().len(), 8);
    }
    let report = std::fs::read_to_string(four.join("report.md")).unwrap();
    for needle in [
        "Does the forecast add anything beyond the observed track?",
        "enhanced − observed-track",
        "Forecast against observed track:",
        "RU-LSTM, `past-tokens` arm",
    ] {
        assert!(
            report.contains(needle),
            "report.md lacks `{needle}`:\n{report}"
        );
    }
    for arm in ["past-tokens", "observed-track"] {
        assert!(four.join(format!("checkpoints/{arm}-seed1/fine")).exists());
    }
    // cross-fitting: the fit clips' HM features from 2 fold Uni-Hands; the in-sample arm is the
    // enhanced arm of the plain run, bit for bit (same seeds, same features), vanilla unchanged
    let cross = dir.path().join("cross-fit");
    let j6 = cross_fit_run(
        dir.path(),
        &data,
        "cross-fit",
        &[
            "--cross-fit-eval",
            "full",
            "--arms",
            "vanilla,enhanced,in-sample",
        ],
    );
    assert_eq!(col(&json, "vanilla_mean"), col(&j6, "vanilla_mean"));
    assert_ne!(col(&json, "enhanced_mean"), col(&j6, "enhanced_mean"));
    let action = |j: &serde_json::Value, arm: &str| -> Vec<serde_json::Value> {
        j["results"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|r| r["arm"] == arm)
            .map(|r| r["metrics"]["top5"]["action"].clone())
            .collect()
    };
    assert_eq!(action(&json, "enhanced"), action(&j6, "in-sample"));
    assert_eq!(action(&j6, "in-sample").len(), 2);
    let folds = j6["cross_fit"]["folds"]["videos"].as_array().unwrap();
    assert_eq!(folds.len(), 2);
    let (a, b) = (folds[0].as_array().unwrap(), folds[1].as_array().unwrap());
    assert!(!a.is_empty() && !b.is_empty() && a.iter().all(|v| !b.contains(v)));
    let report = std::fs::read_to_string(cross.join("report.md")).unwrap();
    for needle in [
        "## Cross-fitting",
        "their fold's Uni-Hand (cross-fitted)",
        "enhanced − in-sample",
    ] {
        assert!(
            report.contains(needle),
            "report.md lacks `{needle}`:\n{report}"
        );
    }
    let agreement = j6["cross_fit"]["agreement"].as_array().unwrap();
    assert_eq!(agreement.len(), 2);
    for a in agreement {
        let r = a["correlation"].as_f64().unwrap();
        assert!(
            (-1.0..=1.0).contains(&r) && a["rows"].as_u64().unwrap() > 0,
            "{a}"
        );
    }
    assert_eq!(j6["cross_fit"]["eval"], "full");
    // --cross-fit-eval fold: selection and validation clips from the fold Uni-Hands too
    let j7 = cross_fit_run(
        dir.path(),
        &data,
        "cross-fit-fold",
        &["--cross-fit-eval", "fold"],
    );
    assert_eq!(col(&json, "vanilla_mean"), col(&j7, "vanilla_mean"));
    assert_eq!(j7["cross_fit"]["eval"], "fold");
    assert_ne!(col(&j6, "enhanced_mean"), col(&j7, "enhanced_mean"));
    // --cross-fit-eval aligned (the default): the fold features mapped into the full
    // Uni-Hand's coordinates
    let j8 = cross_fit_run(dir.path(), &data, "cross-fit-aligned", &[]);
    assert_eq!(j8["cross_fit"]["eval"], "aligned");
    assert_eq!(col(&json, "vanilla_mean"), col(&j8, "vanilla_mean"));
    for a in j8["cross_fit"]["agreement"].as_array().unwrap() {
        let (before, after) = (
            a["unexplained"].as_f64().unwrap(),
            a["aligned_unexplained"].as_f64().unwrap(),
        );
        // least squares on these rows can only fit them better than the identity map
        assert!(after <= before + 1e-9, "{a}");
    }
    let o = run_anticipation(
        dir.path(),
        &data,
        &dir.path().join("no-cross-fit"),
        &["--arms", "vanilla,enhanced,in-sample"],
    );
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("needs --cross-fit"),
        "{e}"
    );
    // the main comparison must be asked for too
    let o = run_anticipation(
        dir.path(),
        &data,
        &dir.path().join("no-vanilla"),
        &["--arms", "enhanced,observed-track"],
    );
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("vanilla and enhanced"),
        "{e}"
    );
    // a given gain needs a form that adds with one, and is a gain; HM dropout needs a form
    // whose branch injects, and is a probability below 1
    for (form, flag, says) in [
        ("add", "--sum-gain=1", "has none"),
        ("add-probe-uniform", "--sum-gain=-1", "at least 0"),
        ("add", "--hm-dropout=0.5", "already hold x + a"),
        ("add-probe-uniform", "--hm-dropout=1", "below 1"),
    ] {
        let o = run_anticipation(
            dir.path(),
            &data,
            &dir.path().join("given"),
            &["--injection", form, flag],
        );
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && e.contains(says),
            "{form} {flag}: {e}"
        );
    }
}

#[test]
fn bad_inputs_fail_before_training() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny(dir.path());
    // a malformed data root: a training row with a non-numeric start frame
    let bad = dir.path().join("bad");
    std::fs::create_dir_all(&bad).unwrap();
    for e in std::fs::read_dir(&data).unwrap().flatten() {
        let to = bad.join(e.file_name());
        if e.path().is_dir() {
            std::fs::create_dir_all(&to).unwrap();
            for f in std::fs::read_dir(e.path()).unwrap().flatten() {
                std::fs::copy(f.path(), to.join(f.file_name())).unwrap();
            }
        } else {
            std::fs::copy(e.path(), &to).unwrap();
        }
    }
    let text = std::fs::read_to_string(bad.join("training.csv")).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let mut cells: Vec<String> = lines[2].split(',').map(String::from).collect();
    cells[2] = "soon".into();
    lines[2] = cells.join(",");
    std::fs::write(bad.join("training.csv"), lines.join("\n") + "\n").unwrap();
    let out = dir.path().join("r1");
    let o = run_anticipation(dir.path(), &bad, &out, &[]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("training.csv:3") && e.contains("start_frame"),
        "{e}"
    );
    assert!(!out.join("checkpoints").exists());

    // a missing cache
    let out = dir.path().join("r2");
    let o = run_anticipation(dir.path(), &data, &out, &["--cache", "no-such-cache"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("no-such-cache") && e.contains("no cache here"),
        "{e}"
    );
    assert!(!out.join("checkpoints").exists());

    // a cache of another width than the rgb features (16 in the tiny world), built from this root
    let fingerprint = experiments::data_root::content_fingerprint(&data).unwrap();
    let c = write_constant_cache(&dir.path().join("narrow"), &data, 5, &fingerprint);
    let (o, out) = run_with_cache(dir.path(), &data, &c, "r3");
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("cache width 5") && e.contains("width 16"),
        "{e}"
    );
    assert!(!out.join("checkpoints").exists());

    // a cache of the right width from another data root: refused, the field named
    let c = write_constant_cache(
        &dir.path().join("other-root"),
        &data,
        16,
        "0123456789abcdef",
    );
    let (o, out) = run_with_cache(dir.path(), &data, &c, "r4");
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && e.contains("another data root")
            && e.contains("data_fingerprint is 0123456789abcdef")
            && e.contains(&fingerprint),
        "{e}"
    );
    assert!(!out.join("checkpoints").exists());
}

/// `run anticipation --cross-fit 2` on the tiny world (2 seeds, 2 epochs) into `dir/name`, with
/// `extra` flags; its results.json.
fn cross_fit_run(dir: &Path, data: &Path, name: &str, extra: &[&str]) -> serde_json::Value {
    let out = dir.join(name);
    let mut args = vec!["--seeds", "2", "--epochs", "2", "--cross-fit", "2"];
    args.extend_from_slice(extra);
    let o = run_anticipation(dir, data, &out, &args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap()
}

/// `run --cache` on `data` into `dir/<name>`: the output and the run folder.
fn run_with_cache(dir: &Path, data: &Path, cache: &Path, name: &str) -> (Output, PathBuf) {
    let out = dir.join(name);
    let o = run_anticipation(dir, data, &out, &["--cache", cache.to_str().unwrap()]);
    (o, out)
}

/// A cache of every clip of `data` whose features are all 0.5, `dim` wide, with the given data
/// fingerprint in its meta.
fn write_constant_cache(c: &Path, data: &Path, dim: usize, fingerprint: &str) -> PathBuf {
    let ann = rulstm::Annotations::read(data).unwrap();
    let meta = CacheMeta {
        schema_version: SCHEMA_VERSION,
        pooling: Default::default(),
        unihand_config: serde_json::json!({}),
        checkpoint_hash: "x".into(),
        data_fingerprint: fingerprint.into(),
        seed: 0,
        dim,
        steps: experiments::cache_job::StepSet::Anticipation.names(),
        precision: "f32".into(),
    };
    let mut w = HmCacheWriter::open(c, meta, false).unwrap();
    let segs: Vec<&rulstm::Segment> = ann.training.iter().chain(&ann.validation).collect();
    let n = segs.len();
    w.write_shard(&ShardData {
        ids: segs.iter().map(|s| s.id.clone()).collect(),
        videos: segs.iter().map(|s| s.video.clone()).collect(),
        features: vec![0.5; n * 14 * dim],
        status: vec![feature_cache::hm_cache::StepStatus::Valid; n * 14],
        frames: vec![1; n * 14],
        sequences: None,
    })
    .unwrap();
    c.to_path_buf()
}

/// Flags out of their range fail at once with the flag named (no panic, no empty report).
#[test]
fn out_of_range_flags_are_named() {
    let dir = tempfile::tempdir().unwrap();
    for (args, flag, why) in [
        (
            vec!["run", "anticipation", "--seeds", "0"],
            "--seeds",
            "must be at least 1",
        ),
        (
            vec!["run", "anticipation", "--batch-size", "0"],
            "--batch-size",
            "must be at least 1",
        ),
        (
            vec!["run", "anticipation", "--epochs", "0"],
            "--epochs",
            "must be at least 1",
        ),
        (
            vec!["reproduce", "--seeds", "0"],
            "--seeds",
            "must be at least 1",
        ),
        (
            vec!["train-hmf", "--data", "x", "--out", "y", "--epochs", "0"],
            "--epochs",
            "must be at least 1",
        ),
        (
            vec!["probe", "--data", "x", "--time", "0.3"],
            "--time",
            "not an anticipation time",
        ),
        (
            vec!["run", "anticipation", "--device", "gpu"],
            "--device",
            "expected cpu, cuda or cuda:N",
        ),
    ] {
        let o = exp(dir.path(), &args);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && e.contains(flag) && e.contains(why) && !e.contains("panicked"),
            "{args:?}: {e}"
        );
    }
}

/// `--device cuda` on a libtorch without CUDA: refused before anything runs, with the reason
/// and the way out (where a GPU is visible, the run is not attempted here: the suite's
/// `device` test covers it).
#[test]
fn cuda_without_a_gpu_is_refused_with_the_reason() {
    if tch::Cuda::device_count() > 0 {
        eprintln!("SKIPPED: a CUDA device is visible, so --device cuda is accepted here");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    for args in [
        vec!["run", "anticipation", "--device", "cuda"],
        vec![
            "cache",
            "build",
            "--data",
            "x",
            "--checkpoint",
            "y",
            "--out",
            "z",
            "--device",
            "cuda:1",
        ],
        vec!["reproduce", "--device", "cuda"],
        vec!["bench", "unihand", "--device", "cuda"],
    ] {
        let o = exp(dir.path(), &args);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success()
                && e.contains("--device")
                && e.contains("no CUDA device is visible")
                && e.contains("LIBTORCH")
                && !e.contains("panicked"),
            "{args:?}: {e}"
        );
    }
}

/// A 2-epoch anticipation run on `data` with `--injection form` into `dir/name`, which it returns.
fn injected_run(dir: &Path, data: &Path, form: &str, seeds: usize, name: &str) -> PathBuf {
    let out = dir.join(name);
    let seeds = seeds.to_string();
    let o = run_anticipation(
        dir,
        data,
        &out,
        &["--seeds", &seeds, "--epochs", "2", "--injection", form],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    out
}

fn json_at(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// The number under `key` of every object of a JSON array.
fn numbers(array: &serde_json::Value, key: &str) -> Vec<f64> {
    let items = array.as_array().unwrap();
    items.iter().map(|s| s[key].as_f64().unwrap()).collect()
}
