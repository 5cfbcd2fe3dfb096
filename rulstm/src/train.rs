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
            stop_after: None,
        }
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

/// The score a task selects models on, from validation metrics.
pub fn selection_score(task: Task, m: &Metrics) -> f64 {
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
    let cfg = SamplerConfig::default();
    let scores = predict(model, sets, added, batch);
    let task = sets[0].task;
    let steps = task.step_labels(&cfg);
    let tta = (task == Task::Anticipation).then_some(steps.as_slice());
    evaluate(&scores, &sets[0].labels, table, many_shot, &steps, tta)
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
            opt.step(vs, &loss);
            total += loss.double_value(&[]) * idx.len() as f64;
            count += idx.len();
        }
        let m = evaluate_sets(model, val, added.1, table, None, 512);
        let rec = EpochRecord {
            epoch,
            train_loss: total / count as f64,
            selection_score: selection_score(task, &m),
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
