//! Training and evaluation as the reference's `main.py`: SGD (lr 0.01, momentum 0.9), batch 128,
//! cross-entropy over the scored outputs with the label repeated, model selection on validation
//! (top-5 action at 1 s for anticipation, top-1 action at 100 % for early recognition),
//! checkpoints every epoch and of the best, and `resume` that restores the optimiser state.
//!
//! Determinism: the model is initialised after `tch::manual_seed(seed)`; each epoch reseeds
//! libtorch's generator (dropout) with (seed, epoch) and shuffles with a generator of its own
//! seeded the same way, so a run resumed at an epoch boundary is bit-identical to one that was
//! never interrupted.

use crate::annotations::{ActionTable, ManyShot};
use crate::branch::SequenceModel;
use crate::dataset::{SequenceSet, Task};
use crate::metrics::{evaluate, Metrics, StepScores};
use crate::model::{anticipation_loss, Unroll};
use crate::sampler::SamplerConfig;
use common::optim::Sgd;
use common::rng::torch_rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::nn::VarStore;
use tch::{Kind, Tensor};

/// Training settings (the reference's defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainConfig {
    pub epochs: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub momentum: f64,
    pub seed: u64,
    /// `SequenceCompletion` for SCP pre-training, `Repeat` otherwise.
    pub unroll: Unroll,
    /// Early stopping: end training once this many epochs in a row did not improve the selection
    /// score (`None`: train all `epochs`, as the reference does). `epochs` stays the cap.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub patience: Option<usize>,
    /// The score early stopping and the kept epoch read (the reference's by default).
    #[serde(default, skip_serializing_if = "SelectionScore::is_reference")]
    pub selection: SelectionScore,
    /// Also record the selection part's top-5 action accuracy per step on this many folds of
    /// its videos (video i of the sorted distinct videos in fold i mod K), for studying
    /// stopping rules on one fold and judging them on another (`experiments tune-stopping`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selection_folds: Option<usize>,
    /// Stop after this many epochs in this call (simulates an interruption; `None` = run to the end).
    #[serde(skip)]
    pub stop_after: Option<usize>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            epochs: 100,
            batch_size: 128,
            lr: 0.01,
            momentum: 0.9,
            seed: 0,
            unroll: Unroll::Repeat,
            patience: None,
            selection: SelectionScore::Reference,
            selection_folds: None,
            stop_after: None,
        }
    }
}

/// What an epoch is selected on, from the selection part's metrics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SelectionScore {
    /// The reference's: top-5 action accuracy at 1 s (anticipation), top-1 action accuracy at
    /// the last observed fraction (early recognition).
    #[default]
    Reference,
    /// The mean over the scored steps of the accuracy the reference reads at one step: on 450
    /// clips one step's accuracy moves by a few points between epochs by chance alone.
    MeanOverSteps,
}

impl SelectionScore {
    pub fn is_reference(&self) -> bool {
        *self == SelectionScore::Reference
    }
}

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("{path}: {message}")]
    Checkpoint { path: PathBuf, message: String },
    #[error("inputs: {0}")]
    Inputs(String),
}

/// One epoch's record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    pub epoch: usize,
    pub train_loss: f64,
    pub selection_score: f64,
    /// Top-5 action accuracy on the selection part at each scored step.
    #[serde(default)]
    pub selection_top5: Vec<f64>,
    /// The same on each fold of the selection part's videos (`TrainConfig::selection_folds`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub selection_folds_top5: Vec<Vec<f64>>,
}

/// The state written next to the weights after every epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    pub config: TrainConfig,
    pub epochs_done: usize,
    pub best_epoch: usize,
    pub best_score: f64,
    pub history: Vec<EpochRecord>,
}

/// The reference's score a task selects models on, from validation metrics.
pub fn selection_score(task: Task, m: &Metrics) -> f64 {
    score_of(SelectionScore::Reference, task, m)
}

/// The score `which` reads from metrics of a task's scored steps.
pub fn score_of(which: SelectionScore, task: Task, m: &Metrics) -> f64 {
    let per_step = match task {
        Task::Anticipation => &m.top5.action,
        Task::EarlyRecognition => &m.top1.action,
    };
    if which == SelectionScore::MeanOverSteps {
        return per_step.iter().sum::<f64>() / per_step.len().max(1) as f64;
    }
    match task {
        // top-5 action accuracy at 1 s: the 5th of the 8 anticipation outputs (2.0 .. 0.25 s)
        Task::Anticipation => {
            m.top5.action[m
                .step_labels
                .iter()
                .position(|t| (t - 1.0).abs() < 1e-9)
                .unwrap_or(4)]
        }
        Task::EarlyRecognition => *m.top1.action.last().unwrap_or(&0.0),
    }
}

fn scored_first_step(sets: &[&SequenceSet], cfg: &SamplerConfig) -> usize {
    let t = sets[0].features.size()[1] as usize;
    t - sets[0].task.scored_steps(cfg)
}

/// Rows `idx` of every branch's features (and of the added features), on `device`: sequences
/// stay on the CPU, each batch goes where the model is.
fn batch_on(
    device: tch::Device,
    sets: &[&SequenceSet],
    added: Option<&Tensor>,
    idx: &[i64],
) -> (Vec<Tensor>, Option<Tensor>) {
    let it = Tensor::from_slice(idx);
    let rows = |t: &Tensor| t.index_select(0, &it).to_device(device);
    (
        sets.iter().map(|s| rows(&s.features)).collect(),
        added.map(rows),
    )
}

/// Logits of the scored steps for every sequence, in order, in eval mode.
pub fn predict(
    model: &dyn SequenceModel,
    sets: &[&SequenceSet],
    added: Option<&Tensor>,
    batch: usize,
) -> StepScores {
    let cfg = SamplerConfig::default();
    let first = scored_first_step(sets, &cfg);
    let n = sets[0].len();
    let mut data = Vec::new();
    let mut dims = (0, 0);
    tch::no_grad(|| {
        for idx in sets[0].batches(batch, None) {
            let (inputs, a) = batch_on(model.device(), sets, added, &idx);
            let l = model.logits(&inputs, a.as_ref(), Unroll::Repeat, first, false);
            let (_, s, c) = l.size3().expect("logits [B, S, C]");
            dims = (s as usize, c as usize);
            data.extend(
                Vec::<f32>::try_from(l.to_kind(Kind::Float).flatten(0, -1)).expect("f32 logits"),
            );
        }
    });
    StepScores::new(n, dims.0, dims.1, data)
}

/// Evaluates a model on a labelled set.
pub fn evaluate_sets(
    model: &dyn SequenceModel,
    sets: &[&SequenceSet],
    added: Option<&Tensor>,
    table: &ActionTable,
    many_shot: Option<&ManyShot>,
    batch: usize,
) -> Metrics {
    metrics_of(
        &predict(model, sets, added, batch),
        sets[0],
        table,
        many_shot,
    )
}

fn metrics_of(
    scores: &StepScores,
    set: &SequenceSet,
    table: &ActionTable,
    many_shot: Option<&ManyShot>,
) -> Metrics {
    let steps = set.task.step_labels(&SamplerConfig::default());
    let tta = (set.task == Task::Anticipation).then_some(steps.as_slice());
    evaluate(scores, &set.labels, table, many_shot, &steps, tta)
}

/// Top-5 action accuracy per scored step on each of `k` folds of `set`'s videos: video i of
/// the sorted distinct videos is in fold i mod k (an empty fold scores 0).
pub fn fold_top5(scores: &StepScores, set: &SequenceSet, k: usize) -> Vec<Vec<f64>> {
    let mut videos: Vec<&String> = set.videos.iter().collect();
    videos.sort();
    videos.dedup();
    let fold_of = |v: &String| videos.binary_search(&v).unwrap_or(0) % k.max(1);
    let hits = scores.topk_hits(&set.labels, 5);
    let mut sums = vec![vec![0usize; scores.steps]; k.max(1)];
    let mut counts = vec![0usize; k.max(1)];
    for (clip, v) in hits.iter().zip(&set.videos) {
        let f = fold_of(v);
        counts[f] += 1;
        for (s, &h) in clip.iter().enumerate() {
            sums[f][s] += h as usize;
        }
    }
    sums.into_iter()
        .zip(counts)
        .map(|(row, n)| {
            row.into_iter()
                .map(|h| h as f64 / n.max(1) as f64)
                .collect()
        })
        .collect()
}

fn atomic_write(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes)
        .and_then(|_| std::fs::rename(&tmp, path))
        .map_err(|e| TrainError::Checkpoint {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
}

fn save_tensors(path: &Path, named: &[(String, Tensor)]) -> Result<(), TrainError> {
    let tmp = path.with_extension("tmp");
    Tensor::write_safetensors(named, &tmp).map_err(|e| TrainError::Checkpoint {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    std::fs::rename(&tmp, path).map_err(|e| TrainError::Checkpoint {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

fn vars_named(vs: &VarStore) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

fn load_vars(vs: &VarStore, path: &Path) -> Result<(), TrainError> {
    let named = Tensor::read_safetensors(path).map_err(|e| TrainError::Checkpoint {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let by: HashMap<String, Tensor> = named.into_iter().collect();
    tch::no_grad(|| {
        for (name, mut v) in vs.variables() {
            let src = by.get(&name).ok_or_else(|| TrainError::Checkpoint {
                path: path.to_path_buf(),
                message: format!("no tensor `{name}` (checkpoint of another model?)"),
            })?;
            if src.size() != v.size() {
                return Err(TrainError::Checkpoint {
                    path: path.to_path_buf(),
                    message: format!(
                        "`{name}` has shape {:?}, the model needs {:?}",
                        src.size(),
                        v.size()
                    ),
                });
            }
            v.copy_(src);
        }
        Ok(())
    })
}

/// Whether `state` has run `cfg.patience` epochs past its best without improving (a resumed run
/// that stopped early stays stopped).
pub fn stopped_early(state: &RunState, cfg: &TrainConfig) -> bool {
    cfg.patience
        .is_some_and(|p| state.epochs_done > 0 && state.epochs_done - 1 - state.best_epoch >= p)
}

/// Trains `model` (whose variables live in `vs`) and keeps the best epoch's weights in `vs` at
/// the end. With `ckpt_dir`, writes `last.safetensors`, `last.momentum.safetensors`,
/// `state.json` every epoch and `best.safetensors` when the selection score improves; with
/// `resume`, continues from them.
#[allow(clippy::too_many_arguments)]
pub fn fit(
    model: &dyn SequenceModel,
    vs: &VarStore,
    train: &[&SequenceSet],
    val: &[&SequenceSet],
    added: (Option<&Tensor>, Option<&Tensor>),
    table: &ActionTable,
    cfg: &TrainConfig,
    ckpt_dir: Option<&Path>,
    resume: bool,
    progress: &mut dyn FnMut(&EpochRecord, usize),
) -> Result<RunState, TrainError> {
    if train.is_empty() || train.iter().any(|s| s.len() != train[0].len()) {
        return Err(TrainError::Inputs(
            "one training set per branch, all of the same sequences".into(),
        ));
    }
    let _rng = torch_rng();
    let sc = SamplerConfig::default();
    let task = train[0].task;
    let first = scored_first_step(train, &sc);
    let mut opt = Sgd::new(vs, cfg.lr, cfg.momentum);
    let mut state = RunState {
        config: cfg.clone(),
        epochs_done: 0,
        best_epoch: 0,
        best_score: f64::NEG_INFINITY,
        history: Vec::new(),
    };
    if let Some(dir) = ckpt_dir {
        std::fs::create_dir_all(dir).map_err(|e| TrainError::Checkpoint {
            path: dir.to_path_buf(),
            message: e.to_string(),
        })?;
        let sp = dir.join("state.json");
        if resume && sp.exists() {
            let text = std::fs::read_to_string(&sp).map_err(|e| TrainError::Checkpoint {
                path: sp.clone(),
                message: e.to_string(),
            })?;
            let prev: RunState =
                serde_json::from_str(&text).map_err(|e| TrainError::Checkpoint {
                    path: sp.clone(),
                    message: e.to_string(),
                })?;
            let mut want = cfg.clone();
            want.epochs = prev.config.epochs;
            if prev.config != want {
                return Err(TrainError::Checkpoint { path: sp, message: format!("written by another training configuration ({:?}); start afresh without --resume", prev.config) });
            }
            load_vars(vs, &dir.join("last.safetensors"))?;
            let mom = dir.join("last.momentum.safetensors");
            if mom.exists() {
                let named = Tensor::read_safetensors(&mom).map_err(|e| TrainError::Checkpoint {
                    path: mom.clone(),
                    message: e.to_string(),
                })?;
                opt.buffers = named
                    .into_iter()
                    .map(|(k, t)| (k, t.to_device(vs.device())))
                    .collect();
            }
            state = RunState {
                config: cfg.clone(),
                ..prev
            };
        }
    }
    let mut best_in_memory: Option<Vec<(String, Tensor)>> = None;
    for (ran, epoch) in (state.epochs_done..cfg.epochs).enumerate() {
        if cfg.stop_after.is_some_and(|n| ran >= n) || stopped_early(&state, cfg) {
            break;
        }
        tch::manual_seed(
            (cfg.seed.wrapping_mul(7919).wrapping_add(epoch as u64) & 0x7fff_ffff_ffff) as i64,
        );
        let (mut total, mut count) = (0.0, 0usize);
        for idx in train[0].batches(cfg.batch_size, Some((cfg.seed, epoch))) {
            let (inputs, a) = batch_on(model.device(), train, added.0, &idx);
            let logits = model.logits(&inputs, a.as_ref(), cfg.unroll, first, true);
            let labels = train[0].labels_tensor(&idx).to_device(model.device());
            let loss = anticipation_loss(&logits, &labels);
            // the recorded loss stays the data term, comparable with or without a prior
            let objective = match model.penalty() {
                Some(p) => &loss + p,
                None => loss.shallow_clone(),
            };
            opt.step(vs, &objective);
            total += loss.double_value(&[]) * idx.len() as f64;
            count += idx.len();
        }
        let scores = predict(model, val, added.1, 512);
        let m = metrics_of(&scores, val[0], table, None);
        let rec = EpochRecord {
            epoch,
            train_loss: total / count as f64,
            selection_score: score_of(cfg.selection, task, &m),
            selection_top5: m.top5.action.clone(),
            selection_folds_top5: cfg
                .selection_folds
                .map(|k| fold_top5(&scores, val[0], k))
                .unwrap_or_default(),
        };
        let improved = rec.selection_score > state.best_score;
        if improved {
            state.best_score = rec.selection_score;
            state.best_epoch = epoch;
        }
        state.history.push(rec.clone());
        state.epochs_done = epoch + 1;
        if let Some(dir) = ckpt_dir {
            let vars = vars_named(vs);
            save_tensors(&dir.join("last.safetensors"), &vars)?;
            let mut mom: Vec<(String, Tensor)> = opt
                .buffers
                .iter()
                .map(|(k, v)| (k.clone(), v.shallow_clone()))
                .collect();
            mom.sort_by(|a, b| a.0.cmp(&b.0));
            save_tensors(&dir.join("last.momentum.safetensors"), &mom)?;
            if improved {
                save_tensors(&dir.join("best.safetensors"), &vars)?;
            }
            atomic_write(
                &dir.join("state.json"),
                serde_json::to_string_pretty(&state)
                    .expect("state serialises")
                    .as_bytes(),
            )?;
        } else if improved {
            // keep the best weights in memory
            best_in_memory = Some(
                vars_named(vs)
                    .into_iter()
                    .map(|(k, v)| (k, v.detach().copy()))
                    .collect(),
            );
        }
        progress(&rec, cfg.epochs);
    }
    // Leave the best epoch's weights in the model.
    if state.epochs_done == cfg.epochs || stopped_early(&state, cfg) {
        match ckpt_dir {
            Some(dir) if dir.join("best.safetensors").exists() => {
                load_vars(vs, &dir.join("best.safetensors"))?
            }
            _ => {
                if let Some(best) = best_in_memory {
                    let by: HashMap<String, Tensor> = best.into_iter().collect();
                    tch::no_grad(|| {
                        for (name, mut v) in vs.variables() {
                            v.copy_(&by[&name]);
                        }
                    });
                }
            }
        }
    }
    Ok(state)
}

#[cfg(test)]
mod tests {
    use super::*;

    const CLASSES: usize = 7;

    /// Two steps, seven classes, four clips of videos b, a, b, c: at each step the label ranks
    /// first where `hit` says so and last otherwise.
    fn scored(hit: [[bool; 2]; 4]) -> (StepScores, SequenceSet) {
        let labels = vec![0usize, 1, 2, 0];
        let mut data = Vec::new();
        for (clip, h) in hit.iter().enumerate() {
            for &step_hit in h {
                for class in 0..CLASSES {
                    data.push(match (class == labels[clip], step_hit) {
                        (true, true) => 1.0,
                        (true, false) => -1.0,
                        _ => 0.0,
                    });
                }
            }
        }
        let set = SequenceSet {
            split: "selection".into(),
            task: Task::Anticipation,
            ids: (0..4).map(|i| i.to_string()).collect(),
            videos: ["b", "a", "b", "c"].map(String::from).to_vec(),
            frames: vec![Vec::new(); 4],
            labels,
            features: Tensor::zeros([4, 1, 1], (Kind::Float, tch::Device::Cpu)),
        };
        (StepScores::new(4, 2, CLASSES, data), set)
    }

    #[test]
    fn fold_accuracies_split_the_selection_part_by_video() {
        let (scores, set) = scored([[true, false], [true, true], [false, false], [true, false]]);
        // sorted videos a, b, c: a -> fold 0, b -> fold 1, c -> fold 0
        // fold 0 = clips 1 (a) and 3 (c); fold 1 = clips 0 and 2 (b)
        let folds = fold_top5(&scores, &set, 2);
        assert_eq!(folds, vec![vec![1.0, 0.5], vec![0.5, 0.0]]);
        assert_eq!(fold_top5(&scores, &set, 1), vec![vec![0.75, 0.25]]);
    }
}
