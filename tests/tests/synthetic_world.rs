//! The built-in synthetic world end to end: written by `experiments::synth`, read back through
//! the readers of rulstm, feature_cache and hmf; deterministic; and its hands carry the signal
//! `--hand-signal` says they carry (linear probes, paired statistics).

use experiments::data_root::DataRoot;
use experiments::probe::{run_probe, ProbeInputs};
use experiments::stats::{mcnemar_exact, paired_t};
use experiments::synth::{generate, sampler_frames, Preset, World, WorldConfig};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

fn world(dir: &Path, name: &str, preset: Preset, seed: u64, hand_signal: f64) -> PathBuf {
    let out = dir.join(name);
    let w = World::synthetic(WorldConfig::preset(preset, seed, hand_signal)).unwrap();
    generate(&w, &out, &|_| {}).unwrap();
    out
}

fn same_bytes(a: &Path, b: &Path, file: &str) -> bool {
    std::fs::read(a.join(file)).unwrap() == std::fs::read(b.join(file)).unwrap()
}

#[test]
fn tiny_world_round_trips_and_is_deterministic() {
    let d = tempfile::tempdir().unwrap();
    let a = world(d.path(), "a", Preset::Tiny, 7, 1.0);
    let b = world(d.path(), "b", Preset::Tiny, 7, 1.0);
    let c = world(d.path(), "c", Preset::Tiny, 8, 1.0);
    for f in [
        "training.csv",
        "validation.csv",
        "actions.csv",
        "hands.csv",
        "hands_coverage.csv",
        "homographies.csv",
    ] {
        assert!(
            same_bytes(&a, &b, f),
            "{f} differs between two runs with one seed"
        );
    }
    assert!(
        !same_bytes(&a, &c, "hands.csv"),
        "another seed gives the same hands"
    );
    let (ra, rb) = (DataRoot::open(&a).unwrap(), DataRoot::open(&b).unwrap());
    assert!(ra.check_sampler_frames().unwrap() > 0);
    assert_eq!(
        ra.annotations.training.len(),
        WorldConfig::preset(Preset::Tiny, 7, 1.0).train_videos * 8
    );
    let s = &ra.annotations.validation[3];
    assert_eq!(
        ra.rgb.get(&s.video, s.start_frame - 30).unwrap(),
        rb.rgb.get(&s.video, s.start_frame - 30).unwrap()
    );
    assert!(ra.homographies.is_some() && !ra.tracks.is_empty() && ra.tracks.has_coverage_file());
    assert_eq!(
        ra.rgb.dim(),
        WorldConfig::preset(Preset::Tiny, 7, 1.0).feat_dim
    );
    // regenerating into an existing folder reuses an identical world and refuses a different one
    let w = World::synthetic(WorldConfig::preset(Preset::Tiny, 7, 1.0)).unwrap();
    assert!(generate(&w, &a, &|_| {}).is_ok());
    let w = World::synthetic(WorldConfig::preset(Preset::Tiny, 9, 1.0)).unwrap();
    assert!(generate(&w, &a, &|_| {})
        .unwrap_err()
        .to_string()
        .contains("different world"));
}

/// Replaces the rgb store of data root `a` by a copy of its sampler frames in which `edit` may
/// drop a frame (None) or change its raw bytes.
fn rewrite_rgb(a: &Path, edit: &dyn Fn(&str, u32, Vec<f32>) -> Option<Vec<u8>>) {
    let root = DataRoot::open(a).unwrap();
    let tmp = a.with_file_name("rgb.rewritten");
    let mut w = feature_cache::FeatureStoreWriter::create(&tmp, root.rgb.dim()).unwrap();
    let mut seen = BTreeSet::new();
    for s in root
        .annotations
        .training
        .iter()
        .chain(&root.annotations.validation)
    {
        for f in sampler_frames(s.start_frame, s.end_frame, 0) {
            if seen.insert((s.video.clone(), f)) {
                if let Some(bytes) = edit(&s.video, f, root.rgb.get(&s.video, f).unwrap()) {
                    w.put_raw(&feature_cache::frame_key(&s.video, f), bytes)
                        .unwrap();
                }
            }
        }
    }
    w.finish().unwrap();
    drop(root);
    std::fs::remove_dir_all(a.join("rgb")).unwrap();
    std::fs::rename(&tmp, a.join("rgb")).unwrap();
}

fn le_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

#[test]
fn a_missing_frame_is_named() {
    let d = tempfile::tempdir().unwrap();
    let a = world(d.path(), "a", Preset::Tiny, 1, 1.0);
    // every frame of the first video gone from rgb
    let first = DataRoot::open(&a).unwrap().annotations.training[0]
        .video
        .clone();
    rewrite_rgb(&a, &|video, _, v| (video != first).then(|| le_bytes(&v)));
    let e = DataRoot::open(&a)
        .unwrap()
        .check_sampler_frames()
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&format!("{first}_frame_")) && e.contains("rgb"),
        "{e}"
    );
}

#[test]
fn data_check_reads_the_values_it_lists() {
    let d = tempfile::tempdir().unwrap();
    let a = world(d.path(), "a", Preset::Tiny, 1, 1.0);
    let s = DataRoot::open(&a).unwrap().annotations.validation[2].clone();
    let target = sampler_frames(s.start_frame, s.end_frame, 0)[5];
    let key = feature_cache::frame_key(&s.video, target);
    // one value a float short, then one NaN: `data check` names the key, as `run` would
    let broken = |name: &str, edit: &dyn Fn(&mut Vec<f32>)| -> String {
        let root = world(d.path(), name, Preset::Tiny, 1, 1.0);
        rewrite_rgb(&root, &|video, f, mut v| {
            if (video, f) == (s.video.as_str(), target) {
                edit(&mut v);
            }
            Some(le_bytes(&v))
        });
        DataRoot::open(&root)
            .unwrap()
            .check_sampler_frames()
            .unwrap_err()
            .to_string()
    };
    let e = broken("short", &|v| {
        v.pop();
    });
    assert!(
        e.contains(&key) && e.contains("floats where the store holds"),
        "{e}"
    );
    let e = broken("nan", &|v| v[3] = f32::NAN);
    assert!(
        e.contains(&key) && e.contains("non-finite value NaN at index 3"),
        "{e}"
    );
}

#[test]
fn ek55_preset_writes_only_sampler_frames_and_drops_reference_rows() {
    let csvs = suite_tests::fixture_data("ek55");
    let full = World::ek55(WorldConfig::preset(Preset::Ek55, 0, 1.0), &csvs).unwrap();
    let dropped = |rows: &[experiments::synth::SegmentRow]| {
        rows.iter()
            .filter(|s| sampler_frames(s.start_frame, s.end_frame, 0).is_empty())
            .count()
    };
    assert_eq!(
        (full.training.len(), full.validation.len()),
        (23_493, 4_979)
    );
    assert_eq!(
        (dropped(&full.training), dropped(&full.validation)),
        (21, 7)
    );
    // a two-video slice, written: the stores hold exactly the frames the samplers need
    let mut cfg = WorldConfig::preset(Preset::Ek55, 0, 1.0);
    cfg.max_videos = Some(2);
    let w = World::ek55(cfg.clone(), &csvs).unwrap();
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("ek55");
    generate(&w, &out, &|_| {}).unwrap();
    let root = DataRoot::open(&out).unwrap();
    assert_eq!(
        (
            root.rgb.dim(),
            root.flow.dim(),
            root.obj.as_ref().unwrap().dim()
        ),
        (1024, 1024, 352)
    );
    let need: BTreeSet<(String, u32)> = w
        .training
        .iter()
        .chain(&w.validation)
        .flat_map(|s| {
            sampler_frames(s.start_frame, s.end_frame, cfg.extra_past_steps)
                .into_iter()
                .map(move |f| (s.video.clone(), f))
        })
        .collect();
    assert_eq!(root.rgb.len(), need.len());
    root.check_sampler_frames().unwrap();
}

struct Pair {
    features: experiments::probe::ProbeResult,
    with_tracks: experiments::probe::ProbeResult,
}

fn probes(root: &DataRoot, time: f64) -> Pair {
    Pair {
        features: run_probe(root, time, ProbeInputs::Features, 0).unwrap(),
        with_tracks: run_probe(root, time, ProbeInputs::FeaturesAndTracks, 0).unwrap(),
    }
}

fn diffs(p: &Pair) -> Vec<f64> {
    p.features
        .top5_hits
        .iter()
        .zip(&p.with_tracks.top5_hits)
        .map(|(a, b)| *b as u8 as f64 - *a as u8 as f64)
        .collect()
}

#[test]
fn tracks_add_value_only_when_the_world_says_so() {
    let d = tempfile::tempdir().unwrap();
    let on = DataRoot::open(world(d.path(), "on", Preset::Small, 0, 1.0)).unwrap();
    let off = DataRoot::open(world(d.path(), "off", Preset::Small, 0, 0.0)).unwrap();

    let p_on = probes(&on, 1.0);
    let t_on = paired_t(&diffs(&p_on));
    let (_, _, mc_on) = mcnemar_exact(&p_on.features.top5_hits, &p_on.with_tracks.top5_hits);
    println!(
        "hand signal 1, 1 s: features {:.2} %, +tracks {:.2} %, gain {:+.2} points (95 % CI {:+.2} .. {:+.2}), paired t p = {:.2e}, McNemar p = {:.2e}",
        100.0 * p_on.features.top5_accuracy, 100.0 * p_on.with_tracks.top5_accuracy, 100.0 * t_on.mean, 100.0 * t_on.ci95.0, 100.0 * t_on.ci95.1, t_on.p, mc_on
    );
    assert!(
        t_on.mean > 0.0 && t_on.p < 0.01 && mc_on < 0.01,
        "{t_on:?} {mc_on}"
    );

    let p_off = probes(&off, 1.0);
    let t_off = paired_t(&diffs(&p_off));
    println!(
        "hand signal 0, 1 s: features {:.2} %, +tracks {:.2} %, gain {:+.2} points (95 % CI {:+.2} .. {:+.2})",
        100.0 * p_off.features.top5_accuracy, 100.0 * p_off.with_tracks.top5_accuracy, 100.0 * t_off.mean, 100.0 * t_off.ci95.0, 100.0 * t_off.ci95.1
    );
    assert!(t_off.ci95.0 <= 0.0 && 0.0 <= t_off.ci95.1, "{t_off:?}");

    // features alone: accuracy rises as the anticipation time shrinks (2 s -> 1 s -> 0.25 s)
    let acc: Vec<(f64, experiments::probe::ProbeResult)> = [2.0, 1.0, 0.25]
        .iter()
        .map(|&t| (t, run_probe(&on, t, ProbeInputs::Features, 0).unwrap()))
        .collect();
    for (t, r) in &acc {
        println!(
            "features alone at {t:.2} s: top-5 {:.2} %",
            100.0 * r.top5_accuracy
        );
    }
    for w in acc.windows(2) {
        let d: Vec<f64> = w[0]
            .1
            .top5_hits
            .iter()
            .zip(&w[1].1.top5_hits)
            .map(|(a, b)| *b as u8 as f64 - *a as u8 as f64)
            .collect();
        let t = paired_t(&d);
        assert!(
            t.ci95.0 > 0.0,
            "accuracy at {} s not above {} s: {t:?}",
            w[1].0,
            w[0].0
        );
    }
}
