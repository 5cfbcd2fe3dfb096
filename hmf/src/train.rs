//! Training Uni-Hand: AdamW (`common::optim`, so its moments checkpoint), the loss-aware timestep
//! sampler, safetensors checkpoints with a JSON config and exact resume at epoch boundaries.

use crate::dataset::WindowSet;
use crate::diffusion::LossAwareSampler;
use crate::model::{UniHand, UniHandConfig, WindowBatch};
use common::optim::AdamW;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::nn::VarStore;
use tch::{Kind, Tensor};

#[derive(Debug, thiserror::Error)]
pub enum HmfTrainError {
    #[error("{path}: {message}")]
    Checkpoint { path: PathBuf, message: String },
    #[error("no training window has a usable past and every future target")]
    NoWindows,
    #[error("visual features of width {found} do not fit the model's channel adapter (feat_dim {expected})")]
    FeatureWidth { expected: usize, found: usize },
}

/// Written next to the weights after every epoch.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HmfState {
    pub config: UniHandConfig,
    pub seed: u64,
    pub epochs_done: usize,
    pub losses: Vec<f64>,
    pub adam_step: i64,
    pub sampler: Vec<Vec<f64>>,
    /// libtorch's thread count during each epoch: the weights' floats depend on it (older
    /// states: empty).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub threads: Vec<i32>,
}

impl HmfState {
    /// The thread counts the epochs ran on, described: "1 libtorch thread", "2 libtorch
    /// threads", "1 and 2 libtorch threads" (a resumed training), or "an unrecorded number of
    /// libtorch threads".
    pub fn threads_described(&self) -> String {
        let mut t = self.threads.clone();
        t.sort_unstable();
        t.dedup();
        let unit = if t == [1] { "thread" } else { "threads" };
        match t.as_slice() {
            [] => "an unrecorded number of libtorch threads".into(),
            [one] => format!("{one} libtorch {unit}"),
            many => {
                let names: Vec<String> = many.iter().map(|n| n.to_string()).collect();
                let (last, rest) = names.split_last().expect("two or more");
                format!("{} and {last} libtorch threads", rest.join(", "))
            }
        }
    }
}

fn ck(path: &Path, e: impl std::fmt::Display) -> HmfTrainError {
    HmfTrainError::Checkpoint {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

fn save(path: &Path, named: &[(String, Tensor)]) -> Result<(), HmfTrainError> {
    let tmp = path.with_extension("tmp");
    Tensor::write_safetensors(named, &tmp).map_err(|e| ck(path, e))?;
    std::fs::rename(&tmp, path).map_err(|e| ck(path, e))
}

fn sorted(map: impl IntoIterator<Item = (String, Tensor)>) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = map.into_iter().collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Loads weights into `vs`, refusing a checkpoint whose config does not match `cfg`.
pub fn load_checkpoint(
    vs: &VarStore,
    dir: &Path,
    cfg: &UniHandConfig,
) -> Result<(), HmfTrainError> {
    let cp = dir.join("config.json");
    let text = std::fs::read_to_string(&cp).map_err(|e| ck(&cp, e))?;
    let saved: UniHandConfig = serde_json::from_str(&text).map_err(|e| ck(&cp, e))?;
    if !saved.architecture_matches(cfg) {
        return Err(ck(&cp, format!("checkpoint config does not match the requested model (checkpoint preset {}, latent {}, feat_dim {}; requested preset {}, latent {}, feat_dim {})", saved.preset, saved.latent, saved.feat_dim, cfg.preset, cfg.latent, cfg.feat_dim)));
    }
    let wp = dir.join("model.safetensors");
    let named: HashMap<String, Tensor> = Tensor::read_safetensors(&wp)
        .map_err(|e| ck(&wp, e))?
        .into_iter()
        .collect();
    tch::no_grad(|| {
        for (name, mut v) in vs.variables() {
            let src = named
                .get(&name)
                .ok_or_else(|| ck(&wp, format!("no tensor `{name}`")))?;
            v.copy_(src);
        }
        Ok(())
    })
}

/// The state of a training in `dir` that has run all of `model.cfg`'s epochs, with its weights
/// loaded into `vs`; `None` when `dir` holds no state or an unfinished one ([`train`] resumes
/// that). What a finished [`train`] returns, without the windows it trained on.
pub fn load_finished(
    model: &UniHand,
    vs: &VarStore,
    dir: &Path,
) -> Result<Option<HmfState>, HmfTrainError> {
    let sp = dir.join("state.json");
    if !sp.exists() {
        return Ok(None);
    }
    let state: HmfState =
        serde_json::from_str(&std::fs::read_to_string(&sp).map_err(|e| ck(&sp, e))?)
            .map_err(|e| ck(&sp, e))?;
    if state.epochs_done < model.cfg.recipe.epochs {
        return Ok(None);
    }
    load_checkpoint(vs, dir, &model.cfg)?;
    Ok(Some(state))
}

/// Writes a model's weights and config as a checkpoint folder that [`open_checkpoint`] reads
/// (what `train` writes after every epoch, without the optimiser state).
pub fn save_checkpoint(
    vs: &VarStore,
    cfg: &UniHandConfig,
    dir: &Path,
) -> Result<(), HmfTrainError> {
    std::fs::create_dir_all(dir).map_err(|e| ck(dir, e))?;
    save(&dir.join("model.safetensors"), &sorted(vs.variables()))?;
    write_config(dir, cfg)
}

/// `dir/config.json`, atomically and not at all when unchanged: the workers of `run` open a
/// trained model at once, and none may read a half-written file.
fn write_config(dir: &Path, cfg: &UniHandConfig) -> Result<(), HmfTrainError> {
    let cp = dir.join("config.json");
    let text = serde_json::to_string_pretty(cfg).expect("config serialises");
    common::fs::write_atomic(&cp, text.as_bytes()).map_err(|e| ck(&cp, e))
}

/// Opens a trained model from a checkpoint folder (its `config.json` and `model.safetensors`).
/// `adjust` may change sampling settings (gaps, respaced sampling) but not the architecture.
/// The parameters are loaded onto `device`.
pub fn open_checkpoint(
    dir: &Path,
    device: tch::Device,
    adjust: impl FnOnce(&mut UniHandConfig),
) -> Result<(VarStore, UniHand), HmfTrainError> {
    let cp = dir.join("config.json");
    let text = std::fs::read_to_string(&cp).map_err(|e| ck(&cp, e))?;
    let mut cfg: UniHandConfig = serde_json::from_str(&text).map_err(|e| ck(&cp, e))?;
    adjust(&mut cfg);
    let vs = VarStore::new(device);
    let model = UniHand::new(&vs.root(), &cfg);
    load_checkpoint(&vs, dir, &cfg)?;
    Ok((vs, model))
}

/// One optimiser step on a batch: timesteps from the loss-aware sampler, the loss, AdamW, the
/// sampler's update. Returns the loss.
pub fn train_step(
    model: &UniHand,
    vs: &VarStore,
    opt: &mut AdamW,
    sampler: &mut LossAwareSampler,
    b: &WindowBatch,
    rng: &mut rand_chacha::ChaCha8Rng,
    decay: &dyn Fn(&str) -> f64,
) -> f64 {
    let n = b.past_waypoints.size()[0] as usize;
    let (mut t, mut w) = sampler.sample(n, rng);
    // forecast training: the first rows at the first sampling visit's timestep (or at a
    // uniformly drawn visit), weight 1
    let forced = (n as f64 * model.cfg.ablation.forecast_fraction).round() as usize;
    let visits = if model.cfg.ablation.visit_training {
        model.schedule.gap_indices(model.cfg.hmf_gap)
    } else {
        vec![model.cfg.diffusion_steps as i64 - 1]
    };
    for k in 0..forced.min(n) {
        (t[k], w[k]) = (visits[rand::Rng::gen_range(rng, 0..visits.len())], 1.0);
    }
    let dev = model.device();
    let (loss, per) = model.training_loss(
        &b.to_device(dev),
        &Tensor::from_slice(&t).to_device(dev),
        &Tensor::from_slice(&w).to_device(dev),
        true,
    );
    opt.step(vs, &loss, decay);
    sampler.update(
        &t,
        &Vec::<f64>::try_from(per.to_kind(Kind::Double)).expect("f64"),
    );
    loss.double_value(&[])
}

/// Trains in memory on every row of a batch (no checkpoints): the skill worlds (docs/universal.md) and
/// other small studies. Returns the mean loss of each epoch.
pub fn fit(model: &UniHand, vs: &VarStore, data: &WindowBatch, seed: u64) -> Vec<f64> {
    let cfg = &model.cfg;
    let _rng = common::rng::torch_rng();
    tch::manual_seed(seed as i64 & 0x7fff_ffff);
    let mut opt = AdamW::new(cfg.recipe.lr);
    let mut sampler = LossAwareSampler::new(cfg.diffusion_steps);
    let decay = |name: &str| {
        if UniHand::is_denoiser_param(name) {
            0.0
        } else {
            cfg.recipe.weight_decay
        }
    };
    let n = data.past_waypoints.size()[0];
    let mut losses = Vec::new();
    for epoch in 0..cfg.recipe.epochs {
        let mut rng =
            rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ (epoch as u64).wrapping_mul(0x9e37_79b9));
        let mut order: Vec<i64> = (0..n).collect();
        rand::seq::SliceRandom::shuffle(order.as_mut_slice(), &mut rng);
        let mut total = 0.0;
        for chunk in order.chunks(cfg.recipe.batch_size) {
            total += train_step(
                model,
                vs,
                &mut opt,
                &mut sampler,
                &data.select(&Tensor::from_slice(chunk)),
                &mut rng,
                &decay,
            );
        }
        losses.push(total / order.len().div_ceil(cfg.recipe.batch_size) as f64);
    }
    losses
}

/// Trains on the supervised windows of `train`; writes `model.safetensors`, `adam.safetensors`,
/// `config.json`, `state.json` into `dir` after every epoch; `resume` continues from them.
pub fn train(
    model: &UniHand,
    vs: &VarStore,
    train: &WindowSet,
    seed: u64,
    dir: &Path,
    resume: bool,
    progress: &mut dyn FnMut(usize, usize, f64),
) -> Result<HmfState, HmfTrainError> {
    let cfg = &model.cfg;
    let _rng = common::rng::torch_rng();
    std::fs::create_dir_all(dir).map_err(|e| ck(dir, e))?;
    let found = train.batch.visual.size()[2] as usize;
    if found != cfg.feat_dim {
        return Err(HmfTrainError::FeatureWidth {
            expected: cfg.feat_dim,
            found,
        });
    }
    let idx = train.supervised();
    if idx.is_empty() {
        return Err(HmfTrainError::NoWindows);
    }
    let mut opt = AdamW::new(cfg.recipe.lr);
    let mut sampler = LossAwareSampler::new(cfg.diffusion_steps);
    let mut state = HmfState {
        config: cfg.clone(),
        seed,
        epochs_done: 0,
        losses: Vec::new(),
        adam_step: 0,
        sampler: Vec::new(),
        threads: Vec::new(),
    };
    let sp = dir.join("state.json");
    if resume && sp.exists() {
        let prev: HmfState =
            serde_json::from_str(&std::fs::read_to_string(&sp).map_err(|e| ck(&sp, e))?)
                .map_err(|e| ck(&sp, e))?;
        load_checkpoint(vs, dir, cfg)?;
        let ap = dir.join("adam.safetensors");
        for (name, t) in Tensor::read_safetensors(&ap).map_err(|e| ck(&ap, e))? {
            let t = t.to_device(vs.device());
            if let Some(n) = name.strip_prefix("m/") {
                opt.m.insert(n.to_string(), t);
            } else if let Some(n) = name.strip_prefix("v/") {
                opt.v.insert(n.to_string(), t);
            }
        }
        opt.step = prev.adam_step;
        sampler.restore(prev.sampler.clone());
        state = prev;
    }
    write_config(dir, cfg)?;
    let decay = |name: &str| {
        if UniHand::is_denoiser_param(name) {
            0.0
        } else {
            cfg.recipe.weight_decay
        }
    };
    let batches = cfg
        .recipe
        .max_windows_per_epoch
        .unwrap_or(idx.len())
        .min(idx.len())
        .div_ceil(cfg.recipe.batch_size);
    for epoch in state.epochs_done..cfg.recipe.epochs {
        tch::manual_seed(
            (seed.wrapping_mul(104_729).wrapping_add(epoch as u64) & 0x7fff_ffff_ffff) as i64,
        );
        let mut rng =
            rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ (epoch as u64).wrapping_mul(0x9e37_79b9));
        let mut order = idx.clone();
        rand::seq::SliceRandom::shuffle(order.as_mut_slice(), &mut rng);
        if let Some(n) = cfg.recipe.max_windows_per_epoch {
            order.truncate(n);
        }
        let mut total = 0.0;
        for (bi, chunk) in order.chunks(cfg.recipe.batch_size).enumerate() {
            let l = train_step(
                model,
                vs,
                &mut opt,
                &mut sampler,
                &train.select(&Tensor::from_slice(chunk)),
                &mut rng,
                &decay,
            );
            total += l;
            progress(epoch, bi, l);
        }
        state.losses.push(total / batches as f64);
        state.epochs_done = epoch + 1;
        state.adam_step = opt.step;
        state.sampler = sampler.state().clone();
        state.threads.push(tch::get_num_threads());
        save(&dir.join("model.safetensors"), &sorted(vs.variables()))?;
        let mut adam: Vec<(String, Tensor)> = opt
            .m
            .iter()
            .map(|(k, v)| (format!("m/{k}"), v.shallow_clone()))
            .collect();
        adam.extend(
            opt.v
                .iter()
                .map(|(k, v)| (format!("v/{k}"), v.shallow_clone())),
        );
        save(&dir.join("adam.safetensors"), &sorted(adam))?;
        let tmp = sp.with_extension("tmp");
        std::fs::write(
            &tmp,
            serde_json::to_string(&state).expect("state serialises"),
        )
        .and_then(|_| std::fs::rename(&tmp, &sp))
        .map_err(|e| ck(&sp, e))?;
    }
    Ok(state)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(threads: Vec<i32>) -> HmfState {
        HmfState {
            config: UniHandConfig::quick(8),
            seed: 0,
            epochs_done: threads.len(),
            losses: vec![1.0; threads.len()],
            adam_step: 0,
            sampler: Vec::new(),
            threads,
        }
    }

    #[test]
    fn the_thread_counts_are_described_and_an_older_state_still_reads() {
        assert_eq!(state(vec![1]).threads_described(), "1 libtorch thread");
        assert_eq!(state(vec![2, 2]).threads_described(), "2 libtorch threads");
        assert_eq!(
            state(vec![2, 1, 4]).threads_described(),
            "1, 2 and 4 libtorch threads"
        );
        let mut old = serde_json::to_value(state(vec![])).unwrap();
        assert!(
            old.get("threads").is_none(),
            "an empty record is not written"
        );
        old.as_object_mut().unwrap().remove("threads");
        let back: HmfState = serde_json::from_value(old).unwrap();
        assert_eq!(
            back.threads_described(),
            "an unrecorded number of libtorch threads"
        );
    }
}
