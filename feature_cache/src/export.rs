//! Export of an HM cache to an RU-LSTM-style LMDB modality: one vector per frame key
//! `{video}_frame_{frame:010d}.jpg`, so any LMDB-reading recogniser (the reference RU-LSTM
//! included) can use the HM features as one more modality.
//!
//! A cached step's feature depends only on the window ending at its frame, so a frame key is
//! well defined up to one detail: two clips whose steps end at the same frame may place their
//! earlier window frames one frame apart (the sampler's float rounding), giving slightly
//! different values. The export keeps the value of the first clip in sorted clip-id order that
//! has a valid feature there, and reports how many frames had differing candidates and by how
//! much. Steps with no usable hand are written as zeros (what the additive fusion adds there)
//! and counted; `export.json` beside the data holds the counts and the cache's meta.

use crate::hm_cache::{CacheError, CacheMeta, HmCache};
use crate::lmdb::{FeatureStoreWriter, StoreError};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Cache(#[from] CacheError),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("{file}: {message}")]
    Io { file: PathBuf, message: String },
    #[error("step {step} is out of range: the cache has {steps} steps")]
    Step { step: usize, steps: usize },
}

/// What an export wrote.
#[derive(Debug, Clone, Serialize)]
pub struct ExportSummary {
    pub store: PathBuf,
    pub frames: usize,
    /// Frames written as zeros (no clip had a valid feature there).
    pub zero_frames: usize,
    /// Frames that several cached steps ended at.
    pub shared_frames: usize,
    /// Of those, frames whose candidates differed.
    pub differing_frames: usize,
    /// The largest absolute difference between candidates of a frame.
    pub max_difference: f32,
    pub steps: Vec<String>,
    pub meta: CacheMeta,
}

struct Candidate {
    value: Vec<f32>,
    valid: bool,
    count: usize,
    differs: bool,
}

/// Writes the features of `steps` (indexes into the cache's steps; all when empty) as an LMDB
/// store at `out` (which must not exist; written under a temporary name and renamed).
pub fn export_lmdb(cache: &HmCache, out: &Path, steps: &[usize]) -> Result<ExportSummary, ExportError> {
    let (s_count, d) = (cache.meta.steps.len(), cache.meta.dim);
    let steps: Vec<usize> = if steps.is_empty() { (0..s_count).collect() } else { steps.to_vec() };
    if let Some(&step) = steps.iter().find(|&&k| k >= s_count) {
        return Err(ExportError::Step { step, steps: s_count });
    }
    // Shards hold clips in build order; the rule is on sorted clip ids, so collect first.
    let mut rows: Vec<(String, String, Vec<(u32, bool, Vec<f32>)>)> = Vec::with_capacity(cache.len());
    for k in 0..cache.shard_count() {
        let sh = cache.shard(k)?;
        for (i, id) in sh.ids.iter().enumerate() {
            let per: Vec<(u32, bool, Vec<f32>)> = steps.iter().map(|&s| (sh.frames[i * s_count + s], sh.valid[i * s_count + s], sh.features[(i * s_count + s) * d..(i * s_count + s + 1) * d].to_vec())).collect();
            rows.push((id.clone(), sh.videos[i].clone(), per));
        }
    }
    rows.sort_by(|a, b| a.0.cmp(&b.0));
    let mut frames: BTreeMap<(String, u32), Candidate> = BTreeMap::new();
    let mut max_difference = 0f32;
    for (_, video, per) in rows {
        for (frame, valid, value) in per {
            let c = frames.entry((video.clone(), frame)).or_insert(Candidate { value: vec![0.0; d], valid: false, count: 0, differs: false });
            c.count += 1;
            if !valid {
                continue;
            }
            if !c.valid {
                *c = Candidate { value, valid: true, count: c.count, differs: c.differs };
            } else if c.value != value {
                c.differs = true;
                let m = c.value.iter().zip(&value).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
                max_difference = max_difference.max(m);
            }
        }
    }
    let mut w = FeatureStoreWriter::create(out, d)?;
    for ((video, frame), c) in &frames {
        w.put(video, *frame, &c.value)?;
    }
    let store = w.finish()?;
    let summary = ExportSummary {
        store: store.clone(),
        frames: frames.len(),
        zero_frames: frames.values().filter(|c| !c.valid).count(),
        shared_frames: frames.values().filter(|c| c.count > 1).count(),
        differing_frames: frames.values().filter(|c| c.differs).count(),
        max_difference,
        steps: steps.iter().map(|&k| cache.meta.steps[k].clone()).collect(),
        meta: cache.meta.clone(),
    };
    let p = store.join("export.json");
    std::fs::write(&p, serde_json::to_string_pretty(&summary).expect("summary serialises")).map_err(|e| ExportError::Io { file: p.clone(), message: e.to_string() })?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hm_cache::{HmCacheWriter, ShardData, SCHEMA_VERSION};
    use crate::pooling::Pooling;
    use crate::FeatureStore;

    #[test]
    fn frames_round_trip_with_the_first_clip_rule() {
        let d = tempfile::tempdir().unwrap();
        let meta = CacheMeta { schema_version: SCHEMA_VERSION, pooling: Pooling::default(), unihand_config: serde_json::json!({}), checkpoint_hash: "h".into(), data_fingerprint: "f".into(), seed: 0, dim: 2, steps: vec!["s0".into(), "s1".into()] };
        let mut w = HmCacheWriter::open(d.path().join("c"), meta, false).unwrap();
        // clip b (written first) and clip a share frame 20 with different values; a's step 0 is invalid
        w.write_shard(&ShardData { ids: vec!["b".into()], videos: vec!["V".into()], features: vec![1., 1., 2., 2.], valid: vec![true, true], frames: vec![10, 20], sequences: None }).unwrap();
        w.write_shard(&ShardData { ids: vec!["a".into()], videos: vec!["V".into()], features: vec![9., 9., 2.5, 2.], valid: vec![false, true], frames: vec![5, 20], sequences: None }).unwrap();
        let cache = HmCache::open(d.path().join("c")).unwrap();
        let s = export_lmdb(&cache, &d.path().join("hm"), &[]).unwrap();
        assert_eq!((s.frames, s.zero_frames, s.shared_frames, s.differing_frames, s.max_difference), (3, 1, 1, 1, 0.5));
        let st = FeatureStore::open(d.path().join("hm")).unwrap();
        assert_eq!(st.get("V", 5).unwrap(), vec![0.0, 0.0]);
        assert_eq!(st.get("V", 10).unwrap(), vec![1.0, 1.0]);
        assert_eq!(st.get("V", 20).unwrap(), vec![2.5, 2.0], "clip a comes first in id order");
        assert!(d.path().join("hm/export.json").exists());
        assert!(export_lmdb(&cache, &d.path().join("hm2"), &[2]).unwrap_err().to_string().contains("step 2 is out of range"));
    }
}
