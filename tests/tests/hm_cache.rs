//! The HM-latent cache read back as an RU-LSTM branch's added features: the shape of the branch
//! input, and a cache of another width refused by name. (Causality, shard-size invariance and
//! resume are tested through the CLI in `experiments/tests/cache_cli.rs`.) A sharded build merged
//! is the unsharded build, shard for shard, whatever the number of parts.

use experiments::cache_job::{build, requested_meta, BuildOptions};
use experiments::data_root::DataRoot;
use experiments::synth::{generate, Preset, World, WorldConfig};
use feature_cache::hm_cache::HmCache;
use feature_cache::merge::{merge, MergeError, ShardSpec};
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
    build_part(root, m, dir, per_shard, fail, None)
}

fn build_part(
    root: &DataRoot,
    m: &UniHand,
    dir: &Path,
    per_shard: usize,
    fail: Option<usize>,
    shard: Option<ShardSpec>,
) -> Result<usize, experiments::cache_job::CacheJobError> {
    let mut meta = requested_meta(
        root,
        m,
        Path::new("/nonexistent"),
        0,
        Default::default(),
        experiments::cache_job::StepSet::All,
        common::precision::Precision::F32,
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
            shard,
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

#[test]
fn a_sharded_build_merged_is_the_unsharded_build() {
    let dir = tempfile::tempdir().unwrap();
    let src = tiny(dir.path());
    let root = DataRoot::open(&src).unwrap();
    let (_vs, m) = model(root.rgb.dim());
    let whole = dir.path().join("whole");
    let n = build_into(&root, &m, &whole, 4, None).unwrap();
    let whole = HmCache::open(&whole).unwrap();
    assert!(whole.shard_count() >= 3, "{} shards", whole.shard_count());
    for of in [2, 3] {
        let parted = dir.path().join(format!("in-{of}"));
        // the last part first: the merge must not depend on the order the tasks ran in
        let mut computed = 0;
        for shard in (0..of).rev() {
            let spec = ShardSpec { shard, of };
            if shard == 0 {
                // with part 0 missing, the merge names the task to rerun
                let e = merge(&parted, 4).unwrap_err();
                assert!(matches!(e, MergeError::Unfinished { shard: 0, .. }), "{e}");
            }
            computed += build_part(&root, &m, &parted, 4, None, Some(spec)).unwrap();
        }
        assert_eq!(computed, n, "every clip is in exactly one of {of} parts");
        let s = merge(&parted, 4).unwrap();
        assert_eq!((s.clips, s.written), (n, n));
        let merged = HmCache::open(&parted).unwrap();
        assert_eq!(merged.meta, whole.meta);
        assert_eq!(merged.shard_count(), whole.shard_count());
        for k in 0..whole.shard_count() {
            assert_eq!(
                merged.shard(k).unwrap(),
                whole.shard(k).unwrap(),
                "shard {k} of the merge of {of} parts"
            );
        }
        // a rerun of the merge writes nothing
        assert_eq!(merge(&parted, 4).unwrap().written, 0);
    }
}
