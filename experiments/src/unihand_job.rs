//! Uni-Hand on a data root: window sets of both splits, training (training split only), and the
//! trajectory evaluation against CVH, the MLP baseline and the w/o-EMF ablation.

use crate::data_root::DataRoot;
use hmf::dataset::{build_windows, Moment, WindowSet};
use hmf::eval::{constant_velocity, errors, MlpBaseline, TrajectoryErrors};
use hmf::forecast::forecast;
use hmf::model::{UniHand, UniHandConfig};
use serde::{Deserialize, Serialize};
use std::path::Path;
use tch::{nn, Device, Tensor};

/// Every moment the cache uses: the 14 anticipation steps and the 8 early-recognition steps.
pub fn cache_moments() -> Vec<Moment> {
    (0..14).map(Moment::Anticipation).chain((0..8).map(Moment::EarlyRecognition)).collect()
}

pub fn windows(root: &DataRoot, split: &[rulstm::Segment], cfg: &UniHandConfig) -> Result<WindowSet, hmf::windows::WindowError> {
    build_windows(&root.tracks, root.homographies.as_ref(), &root.rgb, split, &cache_moments(), &cfg.window)
}

/// A trained model with its variables.
pub struct Trained {
    pub vs: nn::VarStore,
    pub model: UniHand,
    pub state: hmf::train::HmfState,
}

pub fn train(train_set: &WindowSet, cfg: &UniHandConfig, seed: u64, dir: &Path, resume: bool, progress: &mut dyn FnMut(usize, usize, f64)) -> Result<Trained, hmf::train::HmfTrainError> {
    let vs = nn::VarStore::new(Device::Cpu);
    let model = {
        let _rng = rulstm::train::torch_rng();
        tch::manual_seed(seed as i64);
        UniHand::new(&vs.root(), cfg)
    };
    let state = hmf::train::train(&model, &vs, train_set, seed, dir, resume, progress)?;
    Ok(Trained { vs, model, state })
}

/// ADE / FDE of each method on the supervised windows of a set.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrajectoryReport {
    pub windows: usize,
    pub unihand: TrajectoryErrors,
    pub cvh: TrajectoryErrors,
    pub mlp: Option<TrajectoryErrors>,
}

pub fn evaluate(model: &UniHand, set: &WindowSet, idx: &[i64], mlp: Option<&MlpBaseline>, seed: u64) -> Result<TrajectoryReport, String> {
    hmf::forecast::check_width(model, set)?;
    let gt = set.batch.future_waypoints.index_select(0, &Tensor::from_slice(idx));
    let (pred, _) = forecast(model, set, idx, seed);
    let nf = model.cfg.window.n_future;
    Ok(TrajectoryReport {
        windows: idx.len(),
        unihand: errors(&pred, &gt),
        cvh: errors(&constant_velocity(set, idx, nf), &gt),
        mlp: mlp.map(|m| errors(&m.predict(set, idx, model.cfg.window.n_past), &gt)),
    })
}
