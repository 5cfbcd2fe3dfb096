//! Building the HM-latent cache of a split with a trained Uni-Hand, and reading it back as the
//! features added to an RU-LSTM branch.
//!
//! Causality: the feature of a step at frame f comes from the window ending at f, whose inputs are
//! frames <= f only (see `hmf::windows`); its noise is seeded by (video, frame, hand, seed) and its
//! compute batch is fixed, so a feature depends only on (video, frame) — not on batch size, order,
//! threads or resume.

use crate::data_root::DataRoot;
use feature_cache::hm_cache::{CacheMeta, HmCache, HmCacheWriter, SCHEMA_VERSION};
use hmf::dataset::{build_windows, Moment};
use hmf::forecast::forecast;
use hmf::model::UniHand;
use rulstm::dataset::{SequenceSet, Task};
use std::collections::HashMap;
use std::path::Path;
use tch::{Kind, Tensor};

/// Errors of building or reading the cache for a run.
#[derive(Debug, thiserror::Error)]
pub enum CacheJobError {
    #[error(transparent)]
    Cache(#[from] feature_cache::hm_cache::CacheError),
    #[error(transparent)]
    Windows(#[from] hmf::windows::WindowError),
    #[error("{0}")]
    Width(String),
}

/// The cached steps, in order: 14 anticipation steps, then 8 early-recognition steps.
pub fn cache_moments() -> Vec<Moment> {
    crate::unihand_job::cache_moments()
}

pub fn step_names() -> Vec<String> {
    let times = rulstm::SamplerConfig::default().time_stamps();
    let mut v: Vec<String> = times.iter().map(|t| format!("anticipation {t:.2} s")).collect();
    v.extend((1..=8).map(|k| format!("early recognition {:.1} %", 12.5 * k as f64)));
    v
}

/// A stable hash of byte strings, hex (the synthetic world's FNV-1a).
pub fn fingerprint(parts: &[&[u8]]) -> String {
    format!("{:016x}", crate::synth::story::stable_hash(parts))
}

/// A data root's fingerprint: the annotation CSVs, hands.csv size and world.json if present.
pub fn data_fingerprint(root: &DataRoot) -> String {
    let read = |n: &str| std::fs::read(root.path.join(n)).unwrap_or_default();
    let hands = std::fs::metadata(root.path.join("hands.csv")).map(|m| m.len()).unwrap_or(0).to_le_bytes();
    fingerprint(&[&read("training.csv"), &read("validation.csv"), &read("actions.csv"), &read("world.json"), &hands])
}

/// The meta a cache of this model and data must carry.
pub fn requested_meta(root: &DataRoot, model: &UniHand, checkpoint: &Path, seed: u64) -> CacheMeta {
    let ck = std::fs::read(checkpoint.join("model.safetensors")).unwrap_or_default();
    CacheMeta {
        schema_version: SCHEMA_VERSION,
        pooling: "per hand: mean of the denoised future HM latents; across hands: mean over usable hands; samples: 1".into(),
        unihand_config: serde_json::to_value(&model.cfg).expect("config serialises"),
        checkpoint_hash: fingerprint(&[&ck]),
        data_fingerprint: data_fingerprint(root),
        seed,
        dim: model.cfg.latent,
        steps: step_names(),
    }
}

/// Builds (or resumes) the cache of `segments` into `dir`, `clips_per_shard` clips a shard.
pub fn build(root: &DataRoot, model: &UniHand, meta: CacheMeta, segments: &[rulstm::Segment], dir: &Path, clips_per_shard: usize, force: bool, fail_at_shard: Option<usize>, progress: &mut dyn FnMut(usize, usize)) -> Result<usize, CacheJobError> {
    let mut w = HmCacheWriter::open(dir, meta.clone(), force)?;
    w.fail_at_shard = fail_at_shard;
    let done = w.done_clips()?;
    let sc = rulstm::SamplerConfig::default();
    let todo: Vec<rulstm::Segment> = segments.iter().filter(|s| rulstm::anticipation_frames(s.start_frame, &sc).valid && !done.contains(&s.id)).cloned().collect();
    let moments = cache_moments();
    let (np, nf, d) = (model.cfg.window.n_past as i64, model.cfg.window.n_future as i64, meta.dim);
    let s_count = moments.len();
    let mut written = 0;
    for chunk in todo.chunks(clips_per_shard.max(1)) {
        let set = build_windows(&root.tracks, root.homographies.as_ref(), &root.rgb, chunk, &moments, &model.cfg.window)?;
        hmf::forecast::check_width(model, &set).map_err(CacheJobError::Width)?;
        let idx: Vec<i64> = (0..set.len() as i64).collect();
        let (_, latents) = forecast(model, &set, &idx, meta.seed);
        let pooled = latents.narrow(1, np, nf).mean_dim(1, false, Kind::Float); // [n, d]
        let pooled = Vec::<f32>::try_from(pooled.flatten(0, -1)).expect("f32");
        let pos: HashMap<&str, usize> = chunk.iter().enumerate().map(|(i, s)| (s.id.as_str(), i)).collect();
        let mut feats = vec![0f32; chunk.len() * s_count * d];
        let mut count = vec![0u32; chunk.len() * s_count];
        let mut frames = vec![0u32; chunk.len() * s_count];
        for (w_i, (sid, m)) in set.segment_ids.iter().zip(&set.moments).enumerate() {
            let c = pos[sid.as_str()];
            let step = moments.iter().position(|x| x == m).expect("a cached moment");
            let slot = c * s_count + step;
            frames[slot] = set.keys[w_i].end_frame;
            if set.usable[w_i] {
                for k in 0..d {
                    feats[slot * d + k] += pooled[w_i * d + k];
                }
                count[slot] += 1;
            }
        }
        for (slot, &n) in count.iter().enumerate() {
            if n > 1 {
                for k in 0..d {
                    feats[slot * d + k] /= n as f32;
                }
            }
        }
        let valid: Vec<bool> = count.iter().map(|&n| n > 0).collect();
        let ids: Vec<String> = chunk.iter().map(|s| s.id.clone()).collect();
        w.write_shard(&ids, &feats, &valid, &frames)?;
        written += chunk.len();
        progress(written, todo.len());
    }
    Ok(written)
}

/// The cached features of a set's sequences as an added tensor [N, T, d] (zeros where a step is
/// invalid), for the task's steps. Fails fast on a missing clip or a width mismatch.
pub fn added_features(cache: &HmCache, set: &SequenceSet, task: Task) -> Result<Tensor, CacheJobError> {
    let d = cache.meta.dim;
    if d != set.dim() {
        return Err(CacheJobError::Width(format!("{}: cache width {d} does not match the {} branch features' width {} (opt in to the learned adapter for different widths)", cache.dir.display(), set.split, set.dim())));
    }
    let (from, t) = match task {
        Task::Anticipation => (0usize, 14usize),
        Task::EarlyRecognition => (14, 8),
    };
    let mut out = vec![0f32; set.len() * t * d];
    for (i, id) in set.ids.iter().enumerate() {
        let c = cache.get(id)?;
        for s in 0..t {
            if c.valid[from + s] {
                out[(i * t + s) * d..(i * t + s + 1) * d].copy_from_slice(&c.features[(from + s) * d..(from + s + 1) * d]);
            }
        }
    }
    Ok(Tensor::from_slice(&out).view([set.len() as i64, t as i64, d as i64]))
}
