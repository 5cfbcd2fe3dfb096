//! The HM-latent cache read back as an RU-LSTM branch's added features: the shape of the branch
//! input, and a cache of another width refused by name. (Causality, shard-size invariance and
//! resume are tested through the CLI in `experiments/tests/cache_cli.rs`.)

use experiments::cache_job::{build, requested_meta, BuildOptions};
use experiments::data_root::DataRoot;
use experiments::synth::{generate, Preset, World, WorldConfig};
use feature_cache::hm_cache::HmCache;
use hmf::model::{UniHand, UniHandConfig};
use std::path::{Path, PathBuf};
use tch::{nn, Device};

fn tiny(dir: &Path) -> PathBuf {
    let out = dir.join("tiny");
    generate(
        &World::synthetic(WorldConfig::preset(Preset::Tiny, 6, 1.0)).unwrap(),
        &out,
        &|_| {},
    )
    .unwrap();
    out
}

fn model(feat: usize) -> (nn::VarStore, UniHand) {
    tch::manual_seed(3);
    let vs = nn::VarStore::new(Device::Cpu);
    let cfg = UniHandConfig {
        latent: 16,
        decoder_hidden: vec![16, 8],
        ..UniHandConfig::quick(feat)
    };
    let m = UniHand::new(&vs.root(), &cfg);
    (vs, m)
}

fn build_into(
    root: &DataRoot,
    m: &UniHand,
    dir: &Path,
    per_shard: usize,
    fail: Option<usize>,
) -> Result<usize, experiments::cache_job::CacheJobError> {
    let mut meta = requested_meta(
        root,
        m,
        Path::new("/nonexistent"),
        0,
        Default::default(),
        experiments::cache_job::StepSet::All,
    )?;
    meta.data_fingerprint = "fixed".into(); // perturbed copies are compared on purpose
    build(
        root,
        m,
        meta,
        &root.annotations.validation,
        dir,
        &BuildOptions {
            clips_per_shard: per_shard,
            force: false,
            fail_at_shard: fail,
        },
        &mut |_, _| {},
    )
    .map(|s| s.computed)
}

#[test]
fn cache_features_fit_the_branch_or_are_refused_by_width() {
    let dir = tempfile::tempdir().unwrap();
    let src = tiny(dir.path());
    let root = DataRoot::open(&src).unwrap();
    let (_vs, m) = model(root.rgb.dim());
    let a = dir.path().join("cache_a");
    build_into(&root, &m, &a, 5, None).unwrap();
    let ca = HmCache::open(&a).unwrap();
    // a cache of another width than the branch is refused by name
    let obj = rulstm::dataset::SequenceSet::load(
        "validation",
        &root.annotations.validation,
        root.obj.as_ref().unwrap(),
        rulstm::dataset::Task::Anticipation,
        root.annotations.actions.num_actions(),
        &rulstm::SamplerConfig::default(),
    )
    .unwrap();
    let e = experiments::fusion::added_features(&ca, &obj, rulstm::dataset::Task::Anticipation)
        .unwrap_err()
        .to_string();
    assert!(e.contains("cache width 16") && e.contains("width 8"), "{e}");
    let rgb = rulstm::dataset::SequenceSet::load(
        "validation",
        &root.annotations.validation,
        &root.rgb,
        rulstm::dataset::Task::Anticipation,
        root.annotations.actions.num_actions(),
        &rulstm::SamplerConfig::default(),
    )
    .unwrap();
    let added = experiments::fusion::added_features(&ca, &rgb, rulstm::dataset::Task::Anticipation)
        .unwrap();
    assert_eq!(added.size(), rgb.features.size());
}
