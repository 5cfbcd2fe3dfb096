//! Uni-Hand on a data root: window sets of both splits, training (training split only), and the
//! trajectory evaluation against CVH, the MLP baseline and the w/o-EMF ablation.

use crate::data_root::DataRoot;
use common::precision::{scoped, Precision};
use hmf::dataset::{build_windows, Moment, WindowSet};
use hmf::eval::{constant_velocity, errors, stationary, MlpBaseline, TrajectoryErrors};
use hmf::forecast::forecast;
use hmf::model::{UniHand, UniHandConfig};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tch::{nn, Device, Tensor};

/// Errors of a run's Uni-Hand stage.
#[derive(Debug, thiserror::Error)]
pub enum UniHandJobError {
    #[error("building the Uni-Hand {split} windows: {source}")]
    Windows {
        split: &'static str,
        source: hmf::windows::WindowError,
    },
    #[error(transparent)]
    Train(#[from] hmf::train::HmfTrainError),
    #[error("evaluating Uni-Hand's trajectories: {0}")]
    Evaluation(String),
    #[error("{path}: {source}")]
    Saved {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    DataRoot(#[from] crate::data_root::DataRootError),
}

/// Every moment the cache uses: the 14 anticipation steps and the 8 early-recognition steps.
pub fn cache_moments() -> Vec<Moment> {
    (0..14)
        .map(Moment::Anticipation)
        .chain((0..8).map(Moment::EarlyRecognition))
        .collect()
}

pub fn windows(
    root: &DataRoot,
    split: &[rulstm::Segment],
    cfg: &UniHandConfig,
) -> Result<WindowSet, hmf::windows::WindowError> {
    build_windows(
        &root.tracks,
        root.homographies.as_ref(),
        &root.rgb,
        split,
        &cache_moments(),
        &cfg.window,
    )
}

/// A trained model with its variables.
pub struct Trained {
    pub vs: nn::VarStore,
    pub model: UniHand,
    pub state: hmf::train::HmfState,
}

/// Trains (or resumes) a Uni-Hand with its parameters on `device`.
pub fn train(
    train_set: &WindowSet,
    cfg: &UniHandConfig,
    seed: u64,
    dir: &Path,
    resume: bool,
    device: Device,
    progress: &mut dyn FnMut(usize, usize, f64),
) -> Result<Trained, hmf::train::HmfTrainError> {
    let vs = nn::VarStore::new(device);
    let model = {
        let _rng = common::rng::torch_rng();
        tch::manual_seed(seed as i64);
        UniHand::new(&vs.root(), cfg)
    };
    let state = hmf::train::train(&model, &vs, train_set, seed, dir, resume, progress)?;
    Ok(Trained { vs, model, state })
}

/// A Uni-Hand whose training in `dir` has finished, loaded as [`train`] would return it (the same
/// seeded initialisation first, so libtorch's generator ends where it would), without the
/// training windows; `None` when the training has not finished.
pub fn load_finished(
    cfg: &UniHandConfig,
    seed: u64,
    dir: &Path,
    device: Device,
) -> Result<Option<Trained>, hmf::train::HmfTrainError> {
    let vs = nn::VarStore::new(device);
    let model = {
        let _rng = common::rng::torch_rng();
        tch::manual_seed(seed as i64);
        UniHand::new(&vs.root(), cfg)
    };
    Ok(hmf::train::load_finished(&model, &vs, dir)?.map(|state| Trained { vs, model, state }))
}

/// ADE / FDE of each method on the supervised windows of a set.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrajectoryReport {
    pub windows: usize,
    pub unihand: TrajectoryErrors,
    pub cvh: TrajectoryErrors,
    /// The last observed position held (the floor any forecaster must beat).
    pub stationary: TrajectoryErrors,
    pub mlp: Option<TrajectoryErrors>,
}

pub fn evaluate(
    model: &UniHand,
    set: &WindowSet,
    idx: &[i64],
    mlp: Option<&MlpBaseline>,
    seed: u64,
) -> Result<TrajectoryReport, String> {
    hmf::forecast::check_width(model, set)?;
    let gt = set
        .batch
        .future_waypoints
        .index_select(0, &Tensor::from_slice(idx));
    let (pred, _) = forecast(model, set, idx, seed);
    let nf = model.cfg.window.n_future;
    Ok(TrajectoryReport {
        windows: idx.len(),
        unihand: errors(&pred, &gt),
        cvh: errors(&constant_velocity(set, idx, nf), &gt),
        stationary: errors(&stationary(set, idx, nf), &gt),
        mlp: mlp.map(|m| errors(&m.predict(set, idx, model.cfg.window.n_past), &gt)),
    })
}

/// Panels of a few validation windows for the trajectory plot: past, ground truth, Uni-Hand and
/// constant velocity, on the canvas. Among the windows of `set` at the 1 s anticipation step of
/// its first 60 segments, picks the supervised ones whose hand moves most over the future (the
/// informative ones), at most `n`. Drawn from the windows the run already built.
pub fn trajectory_panels(
    model: &UniHand,
    set: &WindowSet,
    n: usize,
    seed: u64,
) -> Result<Vec<crate::plots::TrajectoryPanel>, String> {
    let moment = Moment::Anticipation(10); // 1.00 s before the action
    let mut first: Vec<&str> = Vec::new();
    for id in &set.segment_ids {
        if first.len() == 60 {
            break;
        }
        if first.last() != Some(&id.as_str()) && !first.contains(&id.as_str()) {
            first.push(id);
        }
    }
    hmf::forecast::check_width(model, set)?;
    let sup: Vec<i64> = set
        .supervised()
        .into_iter()
        .filter(|&w| {
            set.moments[w as usize] == moment
                && first.contains(&set.segment_ids[w as usize].as_str())
        })
        .collect();
    if sup.is_empty() {
        return Ok(Vec::new());
    }
    let idx_t = Tensor::from_slice(&sup);
    let gt = set.batch.future_waypoints.index_select(0, &idx_t);
    let past = set.batch.past_waypoints.index_select(0, &idx_t);
    let np = model.cfg.window.n_past as i64;
    let motion = Vec::<f64>::try_from(
        (gt.select(1, -1) - past.select(1, np - 1).narrow(-1, 0, 2))
            .square()
            .sum_dim_intlist(-1, false, tch::Kind::Double)
            .sqrt(),
    )
    .map_err(|e| e.to_string())?;
    let mut order: Vec<usize> = (0..sup.len()).collect();
    order.sort_by(|&a, &b| {
        motion[b]
            .partial_cmp(&motion[a])
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    order.truncate(n);
    let pick: Vec<i64> = order.iter().map(|&k| sup[k]).collect();
    let (pred, _) = forecast(model, set, &pick, seed);
    let cv = constant_velocity(set, &pick, model.cfg.window.n_future);
    let pts = |t: &Tensor| -> Vec<(f64, f64)> {
        Vec::<f32>::try_from(t.flatten(0, -1))
            .unwrap_or_default()
            .chunks(2)
            .map(|c| (c[0] as f64, c[1] as f64))
            .collect()
    };
    Ok(pick
        .iter()
        .enumerate()
        .map(|(k, &w)| {
            let key = &set.keys[w as usize];
            let p = set.batch.past_waypoints.get(w);
            let valid = Vec::<f32>::try_from(p.select(1, 2)).unwrap_or_default();
            let past: Vec<(f64, f64)> = pts(&p.narrow(1, 0, 2))
                .into_iter()
                .zip(valid)
                .filter(|(_, v)| *v > 0.5)
                .map(|(x, _)| x)
                .collect();
            crate::plots::TrajectoryPanel {
                title: format!("{} frame {} {:?} hand", key.video, key.end_frame, key.side),
                past,
                future: pts(&set.batch.future_waypoints.get(w)),
                forecasts: vec![
                    ("Uni-Hand".into(), pts(&pred.get(k as i64))),
                    ("constant velocity".into(), pts(&cv.get(k as i64))),
                ],
            }
        })
        .collect())
}

/// The trajectory table of a run: validation windows, the same number of training windows (the
/// train-vs-validation gap: HM features of clips Uni-Hand was trained on may be unrealistically
/// good), and an MLP baseline trained on the training windows.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrajectoryTable {
    pub validation: TrajectoryReport,
    pub training: TrajectoryReport,
    pub mlp_training_windows: usize,
}

impl TrajectoryTable {
    pub fn markdown(&self) -> String {
        let f = |e: &hmf::eval::MeanCi| format!("{:.4} [{:.4}, {:.4}]", e.mean, e.lo, e.hi);
        let mut out = String::from("| method | validation ADE | validation FDE | training ADE | training FDE |\n|---|---|---|---|---|\n");
        let (v, t) = (&self.validation, &self.training);
        let mut row = |name: &str, a: &TrajectoryErrors, b: &TrajectoryErrors| {
            out.push_str(&format!(
                "| {name} | {} | {} | {} | {} |\n",
                f(&a.ade),
                f(&a.fde),
                f(&b.ade),
                f(&b.fde)
            ))
        };
        row("Uni-Hand", &v.unihand, &t.unihand);
        row("constant velocity (CVH)", &v.cvh, &t.cvh);
        row(
            "stationary (last position held)",
            &v.stationary,
            &t.stationary,
        );
        if let (Some(a), Some(b)) = (&v.mlp, &t.mlp) {
            row(
                &format!("MLP ({} training windows)", self.mlp_training_windows),
                a,
                b,
            );
        }
        out.push_str(&format!("\n{} validation and {} training (fit part) windows. Uni-Hand's train-minus-validation ADE gap: {:+.4}.\n", v.windows, t.windows, t.unihand.ade.mean - v.unihand.ade.mean));
        out
    }
}

pub fn trajectory_table(
    model: &UniHand,
    train: &WindowSet,
    val: &WindowSet,
    n: usize,
    seed: u64,
) -> Result<TrajectoryTable, String> {
    let spread = |set: &WindowSet, n: usize| -> Vec<i64> {
        let sup = set.supervised();
        let step = (sup.len() / n.max(1)).max(1);
        sup.into_iter().step_by(step).take(n).collect()
    };
    // every training window, at most 5 epochs (the held-out videos pick one): measured on
    // `small`, 20,000 windows or a single epoch leave the MLP no better than holding still
    let mlp_idx = train.supervised();
    let np = model.cfg.window.n_past;
    let mlp = MlpBaseline::train(
        train,
        &mlp_idx,
        np,
        model.cfg.window.n_future,
        256,
        5,
        seed as i64,
    );
    Ok(TrajectoryTable {
        validation: evaluate(model, val, &spread(val, n), Some(&mlp), seed)?,
        training: evaluate(model, train, &spread(train, n), Some(&mlp), seed)?,
        mlp_training_windows: mlp_idx.len(),
    })
}

/// The folder of a run's Uni-Hand under `.cache/unihand/`: one trained model per (preset, data,
/// fit part, training config). Sampling settings do not retrain; respaced sampling stays in the key (with
/// sampled motion and rollout training it shapes training). A model trained on a GPU (other
/// kernels, another generator) or with bf16 products gets a folder of its own.
pub fn unihand_dir(
    root: &DataRoot,
    splits: &crate::splits::Splits,
    cfg: &UniHandConfig,
    device: Device,
    precision: Precision,
) -> Result<PathBuf, crate::data_root::DataRootError> {
    let arch = UniHandConfig {
        hmf_gap: 0,
        emf_gap: 0,
        ..cfg.clone()
    };
    let arch = serde_json::to_string(&arch).expect("config serialises");
    let cfg_hash =
        crate::data_root::fingerprint(&[arch.as_bytes(), splits.fit_digest().as_bytes()]);
    let fp = root.fingerprint()?;
    let on = match device {
        Device::Cuda(_) => "-cuda",
        _ => "",
    };
    let at = match precision {
        Precision::F32 => "",
        Precision::Bf16 => "-bf16",
    };
    Ok(PathBuf::from(".cache/unihand").join(format!(
        "{}-{fp}-{}{on}{at}",
        cfg.preset,
        &cfg_hash[..8]
    )))
}

/// A run's trajectory table and plot panels, saved beside the checkpoint they evaluate
/// (`trajectories.json`) and keyed by the digest of its `model.safetensors`: the arm workers
/// and later runs that reuse the model read them instead of evaluating again (and training the
/// MLP baseline again); a retrained model has another digest, so its table is recomputed.
#[derive(Serialize, Deserialize)]
struct SavedEvaluation {
    model_digest: String,
    table: TrajectoryTable,
    panels: Vec<crate::plots::TrajectoryPanel>,
}

impl SavedEvaluation {
    const FILE: &'static str = "trajectories.json";

    fn model_digest(dir: &Path) -> Result<String, UniHandJobError> {
        let model = dir.join("model.safetensors");
        let io = |source| UniHandJobError::Saved {
            path: model.clone(),
            source,
        };
        let (_, digest) = common::digest::file_digest(&model)
            .map_err(io)?
            .ok_or_else(|| io(std::io::ErrorKind::NotFound.into()))?;
        Ok(common::digest::hex(digest))
    }

    /// The saved evaluation of the model now in `dir`, if there is one (a file that does not
    /// parse or belongs to another model is ignored and rewritten).
    fn read(dir: &Path) -> Result<Option<Self>, UniHandJobError> {
        let Ok(text) = std::fs::read_to_string(dir.join(Self::FILE)) else {
            return Ok(None);
        };
        let digest = Self::model_digest(dir)?;
        Ok(serde_json::from_str::<Self>(&text)
            .ok()
            .filter(|saved| saved.model_digest == digest))
    }

    fn write(
        dir: &Path,
        table: &TrajectoryTable,
        panels: &[crate::plots::TrajectoryPanel],
    ) -> Result<(), UniHandJobError> {
        let saved = SavedEvaluation {
            model_digest: Self::model_digest(dir)?,
            table: table.clone(),
            panels: panels.to_vec(),
        };
        let path = dir.join(Self::FILE);
        let text = serde_json::to_string_pretty(&saved).expect("the evaluation serialises");
        common::fs::write_atomic(&path, text.as_bytes())
            .map_err(|source| UniHandJobError::Saved { path, source })
    }
}

/// What a run's Uni-Hand stage leaves: the model, its trajectory table and the plot's panels.
pub struct RunUniHand {
    pub cfg: UniHandConfig,
    /// The precision of its products in training and evaluation (its caches are built at it).
    pub precision: Precision,
    pub dir: PathBuf,
    pub trained: Trained,
    pub trajectories: TrajectoryTable,
    pub panels: Vec<crate::plots::TrajectoryPanel>,
}

/// Optimiser steps a training run of `cfg` takes on `set`.
pub fn training_steps(cfg: &UniHandConfig, set: &WindowSet) -> usize {
    let per_epoch = cfg
        .recipe
        .max_windows_per_epoch
        .unwrap_or(usize::MAX)
        .min(set.supervised().len());
    cfg.recipe.epochs * per_epoch.div_ceil(cfg.recipe.batch_size)
}

/// The Uni-Hand stage of a run: trains on the fit part of the training split (or reuses the
/// model in `dir`), evaluates its trajectories against the baselines on the fit part and the
/// validation split (1,500 windows each) and
/// draws the plot's panels from the validation windows, every product at `precision`.
/// `progress(step, steps, loss)` after each optimiser step this call takes (a resumed run takes
/// fewer than `steps`).
pub fn train_for_run(
    root: &DataRoot,
    splits: &crate::splits::Splits,
    cfg: &UniHandConfig,
    dir: &Path,
    device: Device,
    precision: Precision,
    progress: &mut dyn FnMut(usize, usize, f64),
) -> Result<RunUniHand, UniHandJobError> {
    let _precision = scoped(precision);
    // a worker or a rerun loads a finished, evaluated Uni-Hand without building its windows
    if let Some(saved) = SavedEvaluation::read(dir)? {
        if let Some(trained) = load_finished(cfg, 0, dir, device)? {
            return Ok(RunUniHand {
                cfg: cfg.clone(),
                precision,
                dir: dir.to_path_buf(),
                trained,
                trajectories: saved.table,
                panels: saved.panels,
            });
        }
    }
    let built = |split: &'static str, segments| {
        windows(root, segments, cfg).map_err(|source| UniHandJobError::Windows { split, source })
    };
    let train_windows = built("fit", &splits.fit)?;
    let steps = training_steps(cfg, &train_windows);
    let mut done = 0;
    let trained = train(&train_windows, cfg, 0, dir, true, device, &mut |_, _, l| {
        done += 1;
        progress(done, steps, l)
    })?;
    let val_windows = built("validation", &splits.validation)?;
    let (trajectories, panels) = match SavedEvaluation::read(dir)? {
        Some(saved) => (saved.table, saved.panels),
        None => {
            let table = trajectory_table(&trained.model, &train_windows, &val_windows, 1500, 0)
                .map_err(UniHandJobError::Evaluation)?;
            let panels = trajectory_panels(&trained.model, &val_windows, 6, 0)
                .map_err(UniHandJobError::Evaluation)?;
            SavedEvaluation::write(dir, &table, &panels)?;
            (table, panels)
        }
    };
    Ok(RunUniHand {
        cfg: cfg.clone(),
        precision,
        dir: dir.to_path_buf(),
        trained,
        trajectories,
        panels,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table() -> TrajectoryTable {
        let e = serde_json::json!({
            "ade": {"mean": 0.1, "lo": 0.09, "hi": 0.11, "n": 3},
            "fde": {"mean": 0.2, "lo": 0.19, "hi": 0.21, "n": 3},
        });
        let r =
            serde_json::json!({"windows": 3, "unihand": e, "cvh": e, "stationary": e, "mlp": null});
        serde_json::from_value(serde_json::json!({
            "validation": r, "training": r, "mlp_training_windows": 0,
        }))
        .unwrap()
    }

    #[test]
    fn a_saved_evaluation_is_read_back_only_for_the_model_it_evaluated() {
        let dir = tempfile::tempdir().unwrap();
        let model = dir.path().join("model.safetensors");
        std::fs::write(&model, b"weights one").unwrap();
        assert!(SavedEvaluation::read(dir.path()).unwrap().is_none());
        SavedEvaluation::write(dir.path(), &table(), &[]).unwrap();
        let back = SavedEvaluation::read(dir.path()).unwrap().expect("saved");
        assert_eq!(back.table.validation.unihand.ade.mean, 0.1);
        // a retrained model: the table is not read back
        std::fs::write(&model, b"weights two").unwrap();
        assert!(SavedEvaluation::read(dir.path()).unwrap().is_none());
        // nor is a file that does not parse
        std::fs::write(dir.path().join(SavedEvaluation::FILE), b"{").unwrap();
        assert!(SavedEvaluation::read(dir.path()).unwrap().is_none());
    }
}
