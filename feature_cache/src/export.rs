//! Export of an HM cache to an RU-LSTM-style LMDB modality: one vector per frame key
//! `{video}_frame_{frame:010d}.jpg`, so any LMDB-reading recogniser (the reference RU-LSTM
//! included) can use the HM features as one more modality.
//!
//! Every frame the reference's samplers read for a cached clip and step has a key: the cache
//! keeps the sampler's frame of every step, valid or not, and a step without a feature is
//! written as zeros (what the additive fusion adds there). A cached step's feature depends only
//! on the window ending at its frame, so a frame key is well defined up to one detail: two clips
//! whose steps end at the same frame may place their earlier window frames one frame apart (the
//! sampler's float rounding), giving slightly different values. The export keeps the value of
//! the first clip in sorted clip-id order that has a valid feature there, and reports how many
//! frames had differing candidates and by how much.
//!
//! Beside `data.mdb`, written with it: `export.json` (the summary and the cache's meta),
//! `validity.csv` (one row per key: valid, the reason for zeros, the clip the value comes from)
//! and, given the training clips, `training_mean.json` (the per-task mean that the quick
//! preset subtracts from valid steps before the addition).

use crate::hm_cache::{CacheError, CacheMeta, HmCache, StepStatus};
use crate::lmdb::{frame_key, FeatureStoreWriter, StoreError};
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Cache(#[from] CacheError),
    #[error(transparent)]
    Store(#[from] StoreError),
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
    /// Those zero frames by reason ([`StepStatus::name`]); a frame where one clip had a window
    /// without a usable hand and another none counts as "no usable hand".
    pub zero_frames_by_reason: BTreeMap<String, usize>,
    /// Frames that several cached steps ended at.
    pub shared_frames: usize,
    /// Of those, frames whose candidates differed.
    pub differing_frames: usize,
    /// The largest absolute difference between candidates of a frame.
    pub max_difference: f32,
    pub steps: Vec<String>,
    /// Per task ("anticipation", "early recognition"), the training clips' mean feature over
    /// their valid steps; `None` when no training clips were given.
    pub training_mean: Option<BTreeMap<String, TaskMean>>,
    pub meta: CacheMeta,
}

/// The mean of one task's valid training steps (float64 sums of the cached float32 values).
#[derive(Debug, Clone, Serialize)]
pub struct TaskMean {
    /// Valid (clip, step) rows averaged.
    pub rows: usize,
    pub mean: Vec<f32>,
}

/// The task a cache step belongs to: its name up to the time or percentage.
pub fn task_of(step: &str) -> &str {
    step.find(|c: char| c.is_ascii_digit())
        .map_or(step, |i| step[..i].trim_end())
}

struct Candidate {
    value: Vec<f32>,
    /// The clip whose valid value is kept; `None` while no candidate was valid.
    source: Option<String>,
    /// Why the frame is zeros when no candidate is valid.
    reason: StepStatus,
    count: usize,
    differs: bool,
}

/// Writes the features of `steps` (indexes into the cache's steps; all when empty) as an LMDB
/// store at `out` (which must not exist; written under a temporary name and renamed). With
/// `training` (the training split's clip ids), also the per-task training mean.
pub fn export_lmdb(
    cache: &HmCache,
    out: &Path,
    steps: &[usize],
    training: Option<&BTreeSet<String>>,
) -> Result<ExportSummary, ExportError> {
    let (s_count, d) = (cache.meta.steps.len(), cache.meta.dim);
    let steps: Vec<usize> = if steps.is_empty() {
        (0..s_count).collect()
    } else {
        steps.to_vec()
    };
    if let Some(&step) = steps.iter().find(|&&k| k >= s_count) {
        return Err(ExportError::Step {
            step,
            steps: s_count,
        });
    }
    // Shards hold clips in build order; the rule is on sorted clip ids, so collect first.
    type Row = (String, String, Vec<(usize, u32, StepStatus, Vec<f32>)>);
    let mut rows: Vec<Row> = Vec::with_capacity(cache.len());
    for k in 0..cache.shard_count() {
        let sh = cache.shard(k)?;
        for (i, id) in sh.ids.iter().enumerate() {
            let per = steps
                .iter()
                .map(|&s| {
                    (
                        s,
                        sh.frames[i * s_count + s],
                        sh.status[i * s_count + s],
                        sh.features[(i * s_count + s) * d..(i * s_count + s + 1) * d].to_vec(),
                    )
                })
                .collect();
            rows.push((id.clone(), sh.videos[i].clone(), per));
        }
    }
    rows.sort_by(|a, b| a.0.cmp(&b.0));
    let mut sums: BTreeMap<String, (usize, Vec<f64>)> = BTreeMap::new();
    let mut frames: BTreeMap<(String, u32), Candidate> = BTreeMap::new();
    let mut max_difference = 0f32;
    for (id, video, per) in rows {
        let in_training = training.is_some_and(|t| t.contains(&id));
        for (step, frame, status, value) in per {
            if in_training && status.is_valid() {
                let (n, sum) = sums
                    .entry(task_of(&cache.meta.steps[step]).to_string())
                    .or_insert_with(|| (0, vec![0.0; d]));
                *n += 1;
                sum.iter_mut()
                    .zip(&value)
                    .for_each(|(s, &v)| *s += v as f64);
            }
            let c = frames.entry((video.clone(), frame)).or_insert(Candidate {
                value: vec![0.0; d],
                source: None,
                reason: StepStatus::TooLittleHistory,
                count: 0,
                differs: false,
            });
            c.count += 1;
            if !status.is_valid() {
                if status == StepStatus::NoUsableHand {
                    c.reason = status;
                }
                continue;
            }
            if c.source.is_none() {
                c.value = value;
                c.source = Some(id.clone());
            } else if c.value != value {
                c.differs = true;
                let m = c
                    .value
                    .iter()
                    .zip(&value)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max);
                max_difference = max_difference.max(m);
            }
        }
    }
    let mut w = FeatureStoreWriter::create(out, d)?;
    let mut sidecar = String::from("key,video,frame,valid,reason,clips,source_clip\n");
    let mut zero_frames_by_reason: BTreeMap<String, usize> = BTreeMap::new();
    for ((video, frame), c) in &frames {
        w.put(video, *frame, &c.value)?;
        let status = if c.source.is_some() {
            StepStatus::Valid
        } else {
            c.reason
        };
        sidecar += &format!(
            "{},{video},{frame},{},{},{},{}\n",
            frame_key(video, *frame),
            status.is_valid() as u8,
            status.name(),
            c.count,
            c.source.as_deref().unwrap_or("")
        );
        if !status.is_valid() {
            *zero_frames_by_reason
                .entry(status.name().to_string())
                .or_default() += 1;
        }
    }
    let training_mean = training.map(|_| {
        sums.into_iter()
            .map(|(task, (rows, sum))| {
                (
                    task,
                    TaskMean {
                        rows,
                        mean: sum.iter().map(|s| (s / rows as f64) as f32).collect(),
                    },
                )
            })
            .collect::<BTreeMap<_, _>>()
    });
    let mut summary = ExportSummary {
        store: out.to_path_buf(),
        frames: frames.len(),
        zero_frames: zero_frames_by_reason.values().sum(),
        zero_frames_by_reason,
        shared_frames: frames.values().filter(|c| c.count > 1).count(),
        differing_frames: frames.values().filter(|c| c.differs).count(),
        max_difference,
        steps: steps.iter().map(|&k| cache.meta.steps[k].clone()).collect(),
        training_mean,
        meta: cache.meta.clone(),
    };
    w.write_sidecar("validity.csv", sidecar.as_bytes())?;
    if let Some(m) = &summary.training_mean {
        w.write_sidecar(
            "training_mean.json",
            serde_json::to_string_pretty(m)
                .expect("means serialise")
                .as_bytes(),
        )?;
    }
    w.write_sidecar(
        "export.json",
        serde_json::to_string_pretty(&summary)
            .expect("summary serialises")
            .as_bytes(),
    )?;
    summary.store = w.finish()?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hm_cache::{HmCacheWriter, ShardData, SCHEMA_VERSION};
    use crate::pooling::Pooling;
    use crate::FeatureStore;
    use StepStatus::*;

    #[test]
    fn frames_round_trip_with_the_first_clip_rule() {
        let d = tempfile::tempdir().unwrap();
        let meta = CacheMeta {
            schema_version: SCHEMA_VERSION,
            pooling: Pooling::default(),
            unihand_config: serde_json::json!({}),
            checkpoint_hash: "h".into(),
            data_fingerprint: "f".into(),
            seed: 0,
            dim: 2,
            steps: vec!["anticipation 2.00 s".into(), "anticipation 1.75 s".into()],
            precision: "f32".into(),
        };
        let mut w = HmCacheWriter::open(d.path().join("c"), meta, false).unwrap();
        // clip b (written first) and clip a share frame 20 with different values; a's step 0 has no
        // window (frame 5), c's step 0 has a window without a usable hand (frame 7)
        w.write_shard(&ShardData {
            ids: vec!["b".into()],
            videos: vec!["V".into()],
            features: vec![1., 1., 2., 2.],
            status: vec![Valid, Valid],
            frames: vec![10, 20],
            sequences: None,
        })
        .unwrap();
        w.write_shard(&ShardData {
            ids: vec!["a".into(), "c".into()],
            videos: vec!["V".into(), "V".into()],
            features: vec![0., 0., 2.5, 2., 0., 0., 4., 4.],
            status: vec![TooLittleHistory, Valid, NoUsableHand, Valid],
            frames: vec![5, 20, 7, 30],
            sequences: None,
        })
        .unwrap();
        let cache = HmCache::open(d.path().join("c")).unwrap();
        let training: BTreeSet<String> = ["a".to_string(), "b".to_string()].into();
        let s = export_lmdb(&cache, &d.path().join("hm"), &[], Some(&training)).unwrap();
        assert_eq!(
            (
                s.frames,
                s.zero_frames,
                s.shared_frames,
                s.differing_frames,
                s.max_difference
            ),
            (5, 2, 1, 1, 0.5)
        );
        assert_eq!(
            s.zero_frames_by_reason,
            [
                ("no usable hand".to_string(), 1),
                ("too little history".to_string(), 1)
            ]
            .into()
        );
        let st = FeatureStore::open(d.path().join("hm")).unwrap();
        assert_eq!(st.get("V", 5).unwrap(), vec![0.0, 0.0]);
        assert_eq!(st.get("V", 10).unwrap(), vec![1.0, 1.0]);
        assert_eq!(
            st.get("V", 20).unwrap(),
            vec![2.5, 2.0],
            "clip a comes first in id order"
        );
        // the training mean: b's two steps and a's valid one; c is not a training clip
        let m = &s.training_mean.as_ref().unwrap()["anticipation"];
        assert_eq!(
            (m.rows, m.mean.clone()),
            (3, vec![(1.0 + 2.0 + 2.5) / 3.0, (1.0 + 2.0 + 2.0) / 3.0])
        );
        let csv = std::fs::read_to_string(d.path().join("hm/validity.csv")).unwrap();
        assert!(
            csv.contains("V_frame_0000000005.jpg,V,5,0,too little history,1,\n"),
            "{csv}"
        );
        assert!(
            csv.contains("V_frame_0000000020.jpg,V,20,1,valid,2,a\n"),
            "{csv}"
        );
        assert!(
            d.path().join("hm/export.json").exists()
                && d.path().join("hm/training_mean.json").exists()
        );
        assert!(export_lmdb(&cache, &d.path().join("hm2"), &[2], None)
            .unwrap_err()
            .to_string()
            .contains("step 2 is out of range"));
        assert_eq!(
            (
                task_of("early recognition 12.5 %"),
                task_of("anticipation 1.00 s")
            ),
            ("early recognition", "anticipation")
        );
    }
}
