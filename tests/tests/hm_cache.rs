//! The HM-latent cache built by `experiments::cache_job::build` on the tiny world: causal (frames
//! after a step's frame do not change its feature; frames at or before it do), independent of
//! shard size, and bit-identical after an interruption and a resumed rebuild.

use experiments::cache_job::{build, requested_meta};
use experiments::data_root::DataRoot;
use experiments::synth::{generate, Preset, World, WorldConfig};
use feature_cache::hm_cache::HmCache;
use hmf::model::{UniHand, UniHandConfig};
use std::path::{Path, PathBuf};
use tch::{nn, Device};

fn tiny(dir: &Path) -> PathBuf {
    let out = dir.join("tiny");
    generate(&World::synthetic(WorldConfig::preset(Preset::Tiny, 6, 1.0)).unwrap(), &out, &|_| {}).unwrap();
    out
}

fn model(feat: usize) -> (nn::VarStore, UniHand) {
    tch::manual_seed(3);
    let vs = nn::VarStore::new(Device::Cpu);
    let cfg = UniHandConfig { latent: 16, decoder_hidden: vec![16, 8], ..UniHandConfig::quick(feat) };
    let m = UniHand::new(&vs.root(), &cfg);
    (vs, m)
}

fn build_into(root: &DataRoot, m: &UniHand, dir: &Path, per_shard: usize, fail: Option<usize>) -> Result<usize, experiments::cache_job::CacheJobError> {
    let mut meta = requested_meta(root, m, Path::new("/nonexistent"), 0);
    meta.data_fingerprint = "fixed".into(); // perturbed copies are compared on purpose
    build(root, m, meta, &root.annotations.validation, dir, per_shard, false, fail, &mut |_, _| {})
}

/// Copy of a data root with every input of `video` at frames > `cut` perturbed.
fn perturbed_copy(src: &Path, dst: &Path, video: &str, cut: u32) {
    std::fs::create_dir_all(dst).unwrap();
    for f in ["training.csv", "validation.csv", "actions.csv", "EPIC_many_shot_verbs.csv", "EPIC_many_shot_nouns.csv", "hands_coverage.csv", "world.json"] {
        std::fs::copy(src.join(f), dst.join(f)).unwrap();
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
    edit("hands.csv", 3, 0.05);
    edit("homographies.csv", 5, 0.01);
    for m in ["rgb", "flow", "obj"] {
        let s = feature_cache::FeatureStore::open(src.join(m)).unwrap();
        let ann = rulstm::Annotations::read(src).unwrap();
        let videos: std::collections::BTreeSet<&str> = ann.training.iter().chain(&ann.validation).map(|s| s.video.as_str()).collect();
        let mut w = feature_cache::FeatureStoreWriter::create(dst.join(m), s.dim()).unwrap();
        for v in videos {
            for f in s.frames_of(v).unwrap() {
                let mut x = s.get(v, f).unwrap();
                if v == video && f > cut {
                    x.iter_mut().for_each(|e| *e += 1.0);
                }
                w.put(v, f, &x).unwrap();
            }
        }
        w.finish().unwrap();
    }
}

#[test]
fn cache_is_causal_shard_size_free_and_resumable() {
    let dir = tempfile::tempdir().unwrap();
    let src = tiny(dir.path());
    let root = DataRoot::open(&src).unwrap();
    let (_vs, m) = model(root.rgb.dim());
    let a = dir.path().join("cache_a");
    build_into(&root, &m, &a, 5, None).unwrap();
    let ca = HmCache::open(&a).unwrap();
    // a cache of another width than the branch is refused by name
    let obj = rulstm::dataset::SequenceSet::load("validation", &root.annotations.validation, root.obj.as_ref().unwrap(), rulstm::dataset::Task::Anticipation, root.annotations.actions.num_actions(), &rulstm::SamplerConfig::default()).unwrap();
    let e = experiments::cache_job::added_features(&ca, &obj, rulstm::dataset::Task::Anticipation).unwrap_err().to_string();
    assert!(e.contains("cache width 16") && e.contains("width 8"), "{e}");
    let rgb = rulstm::dataset::SequenceSet::load("validation", &root.annotations.validation, &root.rgb, rulstm::dataset::Task::Anticipation, root.annotations.actions.num_actions(), &rulstm::SamplerConfig::default()).unwrap();
    let added = experiments::cache_job::added_features(&ca, &rgb, rulstm::dataset::Task::Anticipation).unwrap();
    assert_eq!(added.size(), rgb.features.size());
    // shard size and an interruption with resume change nothing
    let b = dir.path().join("cache_b");
    assert!(build_into(&root, &m, &b, 3, Some(2)).is_err());
    assert!(HmCache::open(&b).unwrap().len() == 6, "the two finished shards stay readable");
    build_into(&root, &m, &b, 3, None).unwrap();
    let cb = HmCache::open(&b).unwrap();
    assert_eq!(ca.len(), cb.len());
    for clip in ca.clips() {
        assert_eq!(ca.get(clip).unwrap(), cb.get(clip).unwrap(), "clip {clip}");
    }
    // causality: perturb everything of one video after a cut frame
    let val = root.annotations.validation.clone();
    let seg = &val[2];
    let cut = seg.start_frame - 20;
    let pdir = dir.path().join("perturbed");
    drop(root); // LMDB environments open once per process
    perturbed_copy(&src, &pdir, &seg.video, cut);
    let proot = DataRoot::open(&pdir).unwrap();
    let c = dir.path().join("cache_c");
    build_into(&proot, &m, &c, 5, None).unwrap();
    let cc = HmCache::open(&c).unwrap();
    let (mut same, mut changed) = (0, 0);
    for s in val.iter().filter(|s| s.video == seg.video) {
        let (x, y) = (ca.get(&s.id).unwrap(), cc.get(&s.id).unwrap());
        let d = x.features.len() / x.frames.len();
        for (k, &f) in x.frames.iter().enumerate() {
            let (fx, fy) = (&x.features[k * d..(k + 1) * d], &y.features[k * d..(k + 1) * d]);
            if f <= cut {
                assert_eq!(fx, fy, "clip {} step {k} at frame {f} <= cut {cut} changed", s.id);
                same += 1;
            } else if fx != fy {
                changed += 1;
            }
        }
    }
    assert!(same > 0 && changed > 0, "same {same}, changed {changed}");
}
