//! Sequences for RU-LSTM: the frames its samplers pick for each segment, loaded from the LMDB
//! stores in parallel, batched with shuffling for training only.

use crate::annotations::Segment;
use crate::sampler::{anticipation_frames, early_recognition_frames, SamplerConfig};
use feature_cache::{FeatureStore, StoreError};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tch::Tensor;

/// Which frames a sequence reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Task {
    /// The 14 frames before the action start (S_enc + S_ant at alpha).
    Anticipation,
    /// 8 frames inside the action: `linspace(start, end, 9)[1:]`; output j is the prediction after
    /// (j+1)/8 of the action (the last one is recognition).
    EarlyRecognition,
}

impl Task {
    /// Number of output steps that are scored (8 in both tasks).
    pub fn scored_steps(&self, cfg: &SamplerConfig) -> usize {
        match self {
            Task::Anticipation => cfg.s_ant,
            Task::EarlyRecognition => 8,
        }
    }
    /// The label of each scored step: seconds before the start, or the observed fraction.
    pub fn step_labels(&self, cfg: &SamplerConfig) -> Vec<f64> {
        match self {
            Task::Anticipation => cfg.anticipation_times(),
            Task::EarlyRecognition => (1..=8).map(|k| k as f64 / 8.0).collect(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("{split}: every one of its {n} segments is discarded by the sampler (no frame >= 1); nothing to train or evaluate")]
    AllDiscarded { split: String, n: usize },
    #[error(
        "{split}: segment {id}: action label {label} outside the {classes} classes of actions.csv"
    )]
    LabelOutOfRange {
        split: String,
        id: String,
        label: usize,
        classes: usize,
    },
    #[error("{split}: segment {id} has no labels (a test split cannot be trained or scored)")]
    Unlabelled { split: String, id: String },
    #[error("added features: {0}")]
    Added(String),
}

/// The sequences of one split and one modality, in memory.
#[derive(Debug)]
pub struct SequenceSet {
    pub split: String,
    pub task: Task,
    /// Segments kept (the reference drops those whose anticipation window is invalid, in both tasks).
    pub ids: Vec<String>,
    pub videos: Vec<String>,
    /// frames[i]: the frames read for sequence i.
    pub frames: Vec<Vec<u32>>,
    pub labels: Vec<usize>,
    /// [N, T, F]
    pub features: Tensor,
}

/// The frames of one segment for a task; `None` when the reference drops it.
pub fn frames_for(task: Task, s: &Segment, cfg: &SamplerConfig) -> Option<Vec<u32>> {
    let past = anticipation_frames(s.start_frame, cfg);
    if !past.valid {
        return None;
    }
    Some(match task {
        Task::Anticipation => past.frames.iter().map(|&f| f as u32).collect(),
        Task::EarlyRecognition => early_recognition_frames(s.start_frame, s.end_frame, 8),
    })
}

impl SequenceSet {
    /// Loads the sequences of `segments` from a store (rayon over segments).
    pub fn load(
        split: &str,
        segments: &[Segment],
        store: &FeatureStore,
        task: Task,
        classes: usize,
        cfg: &SamplerConfig,
    ) -> Result<Self, DatasetError> {
        let mut kept = Vec::new();
        for s in segments {
            let Some(l) = s.labels else {
                return Err(DatasetError::Unlabelled {
                    split: split.into(),
                    id: s.id.clone(),
                });
            };
            if l.action >= classes {
                return Err(DatasetError::LabelOutOfRange {
                    split: split.into(),
                    id: s.id.clone(),
                    label: l.action,
                    classes,
                });
            }
            if let Some(f) = frames_for(task, s, cfg) {
                kept.push((s, f, l.action));
            }
        }
        if kept.is_empty() {
            return Err(DatasetError::AllDiscarded {
                split: split.into(),
                n: segments.len(),
            });
        }
        let d = store.dim();
        let t = kept[0].1.len();
        let rows: Vec<Vec<f32>> = kept
            .par_iter()
            .map(|(s, f, _)| {
                let keys: Vec<(&str, u32)> = f.iter().map(|&fr| (s.video.as_str(), fr)).collect();
                let mut out = vec![0f32; keys.len() * d];
                store.get_many(&keys, &mut out).map(|_| out)
            })
            .collect::<Result<_, _>>()?;
        let flat: Vec<f32> = rows.into_iter().flatten().collect();
        let features = Tensor::from_slice(&flat).view([kept.len() as i64, t as i64, d as i64]);
        Ok(SequenceSet {
            split: split.into(),
            task,
            ids: kept.iter().map(|k| k.0.id.clone()).collect(),
            videos: kept.iter().map(|k| k.0.video.clone()).collect(),
            frames: kept.iter().map(|k| k.1.clone()).collect(),
            labels: kept.iter().map(|k| k.2).collect(),
            features,
        })
    }

    pub fn len(&self) -> usize {
        self.labels.len()
    }
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }
    pub fn dim(&self) -> usize {
        self.features.size()[2] as usize
    }

    /// Adds per-step features (x'_t = x_t + a_t) before anything else sees them. `added` is
    /// [N, T, F] in this set's order; its width must equal the features' (use the model's
    /// learned adapter otherwise). Non-finite values are refused.
    pub fn add(&mut self, added: &Tensor) -> Result<(), DatasetError> {
        let (want, got) = (self.features.size(), added.size());
        if want != got {
            return Err(DatasetError::Added(format!(
                "shape {got:?} does not match the {} sequences' {want:?} (width {} vs {}); a different width needs the explicit learned adapter",
                self.split,
                got.last().unwrap_or(&0),
                want[2]
            )));
        }
        if added.isfinite().logical_not().any().int64_value(&[]) != 0 {
            return Err(DatasetError::Added(format!(
                "non-finite values in the features added to {}",
                self.split
            )));
        }
        self.features = &self.features + added;
        Ok(())
    }

    /// A copy of this set with per-step features added (see [`SequenceSet::add`]).
    pub fn with_added(&self, added: &Tensor) -> Result<SequenceSet, DatasetError> {
        let mut out = SequenceSet {
            split: self.split.clone(),
            task: self.task,
            ids: self.ids.clone(),
            videos: self.videos.clone(),
            frames: self.frames.clone(),
            labels: self.labels.clone(),
            features: self.features.shallow_clone(),
        };
        out.add(added)?;
        Ok(out)
    }

    /// Batches of indices: shuffled with a generator seeded by (seed, epoch) for training,
    /// in order otherwise.
    pub fn batches(&self, batch: usize, shuffle: Option<(u64, usize)>) -> Vec<Vec<i64>> {
        let mut idx: Vec<i64> = (0..self.len() as i64).collect();
        if let Some((seed, epoch)) = shuffle {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
                seed.wrapping_mul(1_000_003).wrapping_add(epoch as u64),
            );
            idx.shuffle(&mut rng);
        }
        idx.chunks(batch).map(|c| c.to_vec()).collect()
    }

    pub fn labels_tensor(&self, idx: &[i64]) -> Tensor {
        Tensor::from_slice(
            &idx.iter()
                .map(|&i| self.labels[i as usize] as i64)
                .collect::<Vec<_>>(),
        )
    }
}
