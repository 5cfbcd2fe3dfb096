//! Linear probes of a data root: multinomial logistic regression at one anticipation time, on
//! visual features alone or on features plus causal hand-track / egomotion summaries. They show
//! what the data carry before any model is trained (the foundation's check of the world).

pub mod on_run;
pub mod sum_gains;
pub use on_run::{class_prior_top5, probe_steps, ClipGain, ProbeStep};

use crate::data_root::{DataRoot, DataRootError};
use feature_cache::hm_cache::HmCache;
use feature_cache::FeatureStore;
use hmf::homography::apply;
use hmf::Side;
use rulstm::{anticipation_frames, SamplerConfig, Segment};
use tch::{nn, nn::OptimizerConfig, Kind, Tensor};

/// Which inputs a probe sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProbeInputs {
    Features,
    FeaturesAndTracks,
    /// Features with the cached HM feature of the same step concatenated (what the HM features
    /// carry beyond the features, for a linear reader).
    FeaturesAndHm,
    /// Features plus the HM feature, added as RU-LSTM's enhanced arm sees them.
    FeaturesPlusHm,
}

/// Candidate L2 weights of the probe's weights (not its bias), weakest first.
pub const PROBE_L2_GRID: [f64; 4] = [3e-3, 1e-2, 3e-2, 1e-1];

/// Candidate scales of the standardised track summary columns, weakest penalty first.
pub const SUMMARY_SCALE_GRID: [f64; 4] = [1.0, 0.5, 0.25, 0.0];

/// Width of the track / egomotion summary (see [`track_summary`]).
pub const SUMMARY_DIM: usize = 14;

/// A probe's per-clip result on the validation split.
#[derive(Debug, Clone)]
pub struct ProbeResult {
    pub top5_hits: Vec<bool>,
    pub top5_accuracy: f64,
    pub segment_ids: Vec<String>,
    /// The L2 weight and summary scale chosen on held-out training clips.
    pub l2: f64,
    pub summary_scale: f64,
}

/// Step index of an anticipation time (e.g. 1.0 s -> step 10 of 14).
pub fn step_of(time_s: f64, cfg: &SamplerConfig) -> Option<usize> {
    cfg.time_stamps()
        .iter()
        .position(|t| (t - time_s).abs() < 1e-9)
}

/// Causal summary of hands and head at frame `f` (only rows at frames <= f and homographies whose
/// `ref_frame` is <= f): per side [present, x, y, dx, dy] of the latest detection within 0.5 s,
/// mapped onto frame f, with its displacement from the detection nearest 1 s earlier; then the
/// head's image shift over the last 1.5 s and 0.5 s (translation of H onto the earlier frame).
pub fn track_summary(root: &DataRoot, video: &str, f: u32, past: &[u32]) -> [f32; SUMMARY_DIM] {
    let mut out = [0f32; SUMMARY_DIM];
    let to_f = |from: u32| -> Option<nalgebra::Matrix3<f64>> {
        match &root.homographies {
            None => Some(nalgebra::Matrix3::identity()),
            Some(h) => h.to_canvas(video, from, f, Some(f)).ok(),
        }
    };
    for (k, side) in Side::BOTH.iter().enumerate() {
        let dets = root
            .tracks
            .detections(video, *side, 0, f.saturating_sub(45), f);
        let Some(&(lf, last)) = dets.iter().rev().find(|(fr, _)| *fr + 15 >= f) else {
            continue;
        };
        let Some(h) = to_f(lf) else { continue };
        let (x, y) = apply(&h, last.x as f64, last.y as f64);
        let target = f.saturating_sub(30);
        let earlier = dets
            .iter()
            .filter(|(fr, _)| *fr + 6 >= target && *fr <= target + 6)
            .min_by_key(|(fr, _)| fr.abs_diff(target));
        let (dx, dy) = match earlier
            .and_then(|(ef, e)| to_f(*ef).map(|h| apply(&h, e.x as f64, e.y as f64)))
        {
            Some((ex, ey)) => (x - ex, y - ey),
            None => (0.0, 0.0),
        };
        out[k * 5..k * 5 + 5].copy_from_slice(&[1.0, x as f32, y as f32, dx as f32, dy as f32]);
    }
    // past: the window's stored frames, oldest first, ending at f; 6 steps = 1.5 s, 2 steps = 0.5 s
    for (slot, back) in [(10usize, 6usize), (12, 2)] {
        if past.len() > back {
            let from = past[past.len() - 1 - back];
            if let Some(h) = to_f(from) {
                let (x0, y0) = apply(&h, 0.5, 0.5);
                out[slot] = (x0 - 0.5) as f32;
                out[slot + 1] = (y0 - 0.5) as f32;
            }
        }
    }
    out
}

/// Builds a probe's design matrix for the kept segments of a split at anticipation `step`.
/// Which frame of a segment a data-root probe reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProbeAt {
    /// The anticipation step (index into the sampler's 14 time stamps).
    Anticipation(usize),
    /// The early-recognition frame at (j + 1) / 8 of the action observed (j = 0..8).
    Observed(usize),
}

impl ProbeAt {
    /// "1.00 s" or "50.0 % observed".
    pub fn describe(self) -> String {
        match self {
            ProbeAt::Anticipation(step) => {
                format!("{:.2} s", SamplerConfig::default().time_stamps()[step])
            }
            ProbeAt::Observed(j) => format!("{:.1} % observed", 12.5 * (j + 1) as f64),
        }
    }
}

/// The observed fraction `f` as an early-recognition index (one of 0.125, 0.25, ..., 1).
pub fn observed_index(f: f64) -> Option<usize> {
    (0..8).find(|j| (f - 0.125 * (j + 1) as f64).abs() < 1e-9)
}

fn design(
    root: &DataRoot,
    store: &FeatureStore,
    segs: &[Segment],
    at: ProbeAt,
    inputs: ProbeInputs,
    hm: Option<&HmCache>,
) -> Result<(Vec<f32>, Vec<i64>, Vec<String>, usize), DataRootError> {
    let cfg = SamplerConfig::default();
    let d = store.dim()
        + match inputs {
            ProbeInputs::FeaturesAndTracks => SUMMARY_DIM,
            ProbeInputs::FeaturesAndHm => store.dim(),
            _ => 0,
        };
    let (mut x, mut y, mut ids) = (Vec::new(), Vec::new(), Vec::new());
    for s in segs {
        let past = anticipation_frames(s.start_frame, &cfg);
        let Some(labels) = s.labels else { continue };
        if !past.valid {
            continue;
        }
        let (frames, step): (Vec<u32>, usize) = match at {
            ProbeAt::Anticipation(step) => (past.frames.iter().map(|&f| f as u32).collect(), step),
            ProbeAt::Observed(j) => (
                rulstm::early_recognition_frames(s.start_frame, s.end_frame, 8),
                j,
            ),
        };
        let f = frames[step];
        let mut v = store.get(&s.video, f)?;
        let hm_row =
            |s: &Segment| -> Result<Vec<f32>, DataRootError> {
                let cache = hm.expect("an HM probe has a cache");
                let c = cache.get(&s.id)?;
                let dh = c.features.len() / c.frames.len().max(1);
                let k = c.frames.iter().position(|&cf| cf == f).ok_or_else(|| {
                    DataRootError::HmStep {
                        clip: s.id.clone(),
                        frame: f,
                    }
                })?;
                Ok(c.features[k * dh..(k + 1) * dh].to_vec())
            };
        match inputs {
            ProbeInputs::FeaturesAndTracks => {
                v.extend(track_summary(root, &s.video, f, &frames[..=step]))
            }
            ProbeInputs::FeaturesAndHm => v.extend(hm_row(s)?),
            ProbeInputs::FeaturesPlusHm => v.iter_mut().zip(hm_row(s)?).for_each(|(a, b)| *a += b),
            ProbeInputs::Features => {}
        }
        x.extend(v);
        y.push(labels.action as i64);
        ids.push(s.id.clone());
    }
    Ok((x, y, ids, d))
}

/// Fits a multinomial logistic regression (full-batch Adam, L2 on the weights only: the bias
/// must be free to learn the long-tailed class prior) and returns top-5 hits on `(xe, ye)`.
/// Runs on the device of `xt` (every input must be on it).
pub(crate) fn fit_and_score(
    xt: &Tensor,
    yt: &Tensor,
    xe: &Tensor,
    ye: &Tensor,
    classes: i64,
    l2: f64,
    seed: i64,
) -> Vec<bool> {
    let mut hits = fit_and_score_on(xt, yt, &[(xe, ye)], classes, l2, seed);
    hits.pop().expect("one evaluation set")
}

/// [`fit_and_score`] scored on several evaluation sets by the one fit (the same hits as a fit
/// per set: the fit is deterministic and reads none of them).
pub(crate) fn fit_and_score_on(
    xt: &Tensor,
    yt: &Tensor,
    evals: &[(&Tensor, &Tensor)],
    classes: i64,
    l2: f64,
    seed: i64,
) -> Vec<Vec<bool>> {
    let _rng = common::rng::torch_rng();
    tch::manual_seed(seed);
    let d = xt.size()[1];
    let vs = nn::VarStore::new(xt.device());
    let lin = nn::linear(vs.root(), d, classes, Default::default());
    let mut opt = nn::Adam::default().build(&vs, 0.02).expect("adam");
    for _ in 0..300 {
        let loss = xt.apply(&lin).cross_entropy_for_logits(yt)
            + l2 * lin.ws.pow_tensor_scalar(2).sum(Kind::Float);
        opt.backward_step(&loss);
    }
    evals
        .iter()
        .map(|(xe, ye)| {
            let logits = tch::no_grad(|| xe.apply(&lin));
            let top = logits.topk(5.min(classes), 1, true, true).1;
            Vec::<bool>::try_from(&top.eq_tensor(&ye.unsqueeze(1)).any_dim(1, false))
                .expect("bool tensor")
        })
        .collect()
}

pub(crate) fn share(hits: &[bool]) -> f64 {
    hits.iter().filter(|h| **h).count() as f64 / hits.len().max(1) as f64
}

/// Trains the probe on the training split and scores top-5 action accuracy on validation.
///
/// Model selection uses a held-out fifth of the training clips (every fifth clip): the L2
/// weight is chosen from [`PROBE_L2_GRID`] on the visual features alone, so both probes share
/// it; with tracks, the standardised summary columns are then scaled by a factor from
/// [`SUMMARY_SCALE_GRID`] (scaling an input down penalises its weights more; 0 drops it, so the
/// second probe nests the first). Ties go to the stronger penalty. Then the probe is refitted
/// on all training clips.
pub fn run_probe(
    root: &DataRoot,
    time_s: f64,
    inputs: ProbeInputs,
    seed: i64,
) -> Result<ProbeResult, DataRootError> {
    run_probe_with(root, time_s, inputs, None, seed)
}

/// [`run_probe`] with an HM cache for the HM inputs (its extra columns are scaled like the track
/// summary; the additive form has none).
pub fn run_probe_with(
    root: &DataRoot,
    time_s: f64,
    inputs: ProbeInputs,
    hm: Option<&HmCache>,
    seed: i64,
) -> Result<ProbeResult, DataRootError> {
    let step = step_of(time_s, &SamplerConfig::default())
        .expect("time is one of the sampler's time stamps");
    run_probe_at(root, ProbeAt::Anticipation(step), inputs, hm, seed)
}

/// [`run_probe_with`] at any probe frame: an anticipation step or an observed fraction.
pub fn run_probe_at(
    root: &DataRoot,
    at: ProbeAt,
    inputs: ProbeInputs,
    hm: Option<&HmCache>,
    seed: i64,
) -> Result<ProbeResult, DataRootError> {
    let classes = root.annotations.actions.num_actions() as i64;
    let (xt, yt, _, d) = design(root, &root.rgb, &root.annotations.training, at, inputs, hm)?;
    let (xv, yv, ids, _) = design(
        root,
        &root.rgb,
        &root.annotations.validation,
        at,
        inputs,
        hm,
    )?;
    let to_t = |x: &[f32]| Tensor::from_slice(x).view([-1, d as i64]);
    let (xt, xv) = (to_t(&xt), to_t(&xv));
    let mean = xt.mean_dim(0, true, Kind::Float);
    let std = xt.std_dim(0, true, true).clamp_min(1e-6);
    let (xt, xv) = ((&xt - &mean) / &std, (&xv - &mean) / &std);
    let (yt, yv) = (Tensor::from_slice(&yt), Tensor::from_slice(&yv));
    let n = xt.size()[0];
    let (hi, fi) = (
        Tensor::from_slice(&(0..n).filter(|k| k % 5 == 4).collect::<Vec<i64>>()),
        Tensor::from_slice(&(0..n).filter(|k| k % 5 != 4).collect::<Vec<i64>>()),
    );
    let held_out = |x: &Tensor, l2: f64| {
        share(&fit_and_score(
            &x.index_select(0, &fi),
            &yt.index_select(0, &fi),
            &x.index_select(0, &hi),
            &yt.index_select(0, &hi),
            classes,
            l2,
            seed,
        ))
    };
    let visual = root.rgb.dim() as i64;
    let xt_visual = xt.narrow(1, 0, visual);
    let mut best = (f64::NEG_INFINITY, PROBE_L2_GRID[0]);
    for &l2 in PROBE_L2_GRID.iter() {
        let acc = held_out(&xt_visual, l2);
        if acc >= best.0 {
            best = (acc, l2);
        }
    }
    let l2 = best.1;
    let mut scale = 1.0;
    if matches!(
        inputs,
        ProbeInputs::FeaturesAndTracks | ProbeInputs::FeaturesAndHm
    ) {
        let mut best_scale = (f64::NEG_INFINITY, 1.0);
        for &g in SUMMARY_SCALE_GRID.iter() {
            let acc = held_out(&scale_summary(&xt, visual, g), l2);
            if acc >= best_scale.0 {
                best_scale = (acc, g);
            }
        }
        scale = best_scale.1;
    }
    let (xt, xv) = (
        scale_summary(&xt, visual, scale),
        scale_summary(&xv, visual, scale),
    );
    let top5_hits = fit_and_score(&xt, &yt, &xv, &yv, classes, l2, seed);
    Ok(ProbeResult {
        top5_accuracy: share(&top5_hits),
        top5_hits,
        segment_ids: ids,
        l2,
        summary_scale: scale,
    })
}

/// Scales the columns after the first `visual` ones.
fn scale_summary(x: &Tensor, visual: i64, g: f64) -> Tensor {
    let d = x.size()[1];
    if d == visual {
        return x.shallow_clone();
    }
    Tensor::cat(
        &[x.narrow(1, 0, visual), x.narrow(1, visual, d - visual) * g],
        1,
    )
}

/// A video's worth of two-step anticipation sequences for the probes' tests: ids `<name><i>`.
#[cfg(test)]
pub(crate) fn two_step_set(
    name: &str,
    labels: Vec<usize>,
    features: Tensor,
) -> rulstm::dataset::SequenceSet {
    let n = labels.len();
    rulstm::dataset::SequenceSet {
        split: name.into(),
        task: rulstm::dataset::Task::Anticipation,
        ids: (0..n).map(|i| format!("{name}{i}")).collect(),
        videos: vec!["v".into(); n],
        frames: vec![vec![0, 1]; n],
        labels,
        features,
    }
}

/// The fit, selection and validation parts with their added features (as cached, unscaled).
#[cfg(test)]
pub(crate) fn parts_of(
    parts: [(rulstm::dataset::SequenceSet, Tensor); 3],
) -> (crate::arms::BranchData, crate::fusion::AddedFeatures) {
    let [(train, at), (selection, as_), (val, av)] = parts;
    let data = crate::arms::BranchData {
        train,
        selection,
        val,
    };
    let added = crate::fusion::AddedFeatures {
        train: at,
        selection: as_,
        val: av,
        scaling: crate::fusion::HmScaling::Raw,
    };
    (data, added)
}
