//! The observed-track arm's features: the past waypoints and egomotion of the very windows
//! Uni-Hand reads at each step, with no Uni-Hand at all, mapped to the branch width by a linear
//! encoder fitted on the fit part. Beside the enhanced arm it asks the paper's question: does
//! Uni-Hand's *forecast* add anything beyond the hand track it observed?
//!
//! The encoder is the top principal components of the fit part's standardised raw track
//! vectors (no labels, so the fit part's features do not know their own labels), scaled to the
//! total variance of the HM features the enhanced arm adds: the two arms then differ in what
//! they add, not in how loud it is.

use crate::cache_job::StepSet;
use crate::data_root::DataRoot;
use crate::fusion::{AddedFeatures, Control};
use hmf::windows::WindowConfig;
use rulstm::dataset::{SequenceSet, Task};
use std::collections::HashMap;
use tch::{Kind, Tensor};

#[derive(Debug, thiserror::Error)]
pub enum TrackError {
    #[error("building the observed-track windows: {0}")]
    Windows(#[from] hmf::windows::WindowError),
    #[error("{split}: no usable window of clip {id} at {step}, although its HM feature is valid (the HM cache and the data root disagree)")]
    Missing {
        split: String,
        id: String,
        step: String,
    },
}

/// Width of a step's raw observed-track vector: per hand (left, right) its N_p past waypoints
/// (x, y, valid) and a usable flag, then the window's N_p past egomotion rows (9 homography
/// entries each).
pub fn raw_width(w: &WindowConfig) -> usize {
    2 * (3 * w.n_past + 1) + 9 * w.n_past
}

/// The raw observed track of a set's sequences [N, T, `raw_width`] at the task's steps, from
/// the windows a Uni-Hand with window `window` reads (frames <= the step's frame only); zeros
/// where no hand's window is usable, as in the HM cache.
pub fn raw_track(
    root: &DataRoot,
    segments: &[rulstm::Segment],
    set: &SequenceSet,
    task: Task,
    window: &WindowConfig,
) -> Result<Tensor, TrackError> {
    let moments = match task {
        Task::Anticipation => StepSet::Anticipation,
        Task::EarlyRecognition => StepSet::EarlyRecognition,
    }
    .moments();
    let windows = hmf::dataset::build_windows(
        &root.tracks,
        root.homographies.as_ref(),
        &root.rgb,
        segments,
        &moments,
        window,
    )?;
    let (np, t, r) = (window.n_past, moments.len(), raw_width(window));
    let row = |i: usize, s: usize| (i * t + s) * r;
    let pos: HashMap<&str, usize> = set
        .ids
        .iter()
        .enumerate()
        .map(|(i, id)| (id.as_str(), i))
        .collect();
    let wps = Vec::<f32>::try_from(windows.batch.past_waypoints.flatten(0, -1)).expect("f32");
    let ego = Vec::<f32>::try_from(
        windows
            .batch
            .egomotion
            .narrow(1, 0, np as i64)
            .contiguous()
            .flatten(0, -1),
    )
    .expect("f32");
    let mut out = vec![0f32; set.len() * t * r];
    for (w, (id, m)) in windows.segment_ids.iter().zip(&windows.moments).enumerate() {
        let (Some(&i), true) = (pos.get(id.as_str()), windows.usable[w]) else {
            continue;
        };
        let s = moments.iter().position(|x| x == m).expect("a task moment");
        let hand = windows.keys[w].side as usize;
        let at = row(i, s) + hand * (3 * np + 1);
        out[at..at + 3 * np].copy_from_slice(&wps[w * 3 * np..(w + 1) * 3 * np]);
        out[at + 3 * np] = 1.0;
        let e = row(i, s) + 2 * (3 * np + 1);
        out[e..e + 9 * np].copy_from_slice(&ego[w * 9 * np..(w + 1) * 9 * np]);
    }
    Ok(Tensor::from_slice(&out).view([set.len() as i64, t as i64, r as i64]))
}

/// The linear encoder: the fit part's standardised raw vectors (valid steps only) projected on
/// their top principal components, channels beyond the raw width left at zero, times `scale`.
#[derive(Debug)]
pub struct TrackEncoder {
    mean: Tensor,
    sd: Tensor,
    /// [r, k], columns by decreasing variance.
    components: Tensor,
    width: usize,
    pub scale: f64,
    /// Fraction of the standardised raw variance the kept components hold.
    pub explained: f64,
    /// Variance of the kept components (before `scale`), summed.
    pub kept_variance: f64,
}

/// The rows of a [N, T, d] tensor that are not all zero (the valid steps), [M, d].
fn valid_rows(t: &Tensor) -> Tensor {
    let flat = t.reshape([-1, t.size()[2]]);
    let valid = flat.abs().sum_dim_intlist(-1, false, Kind::Float).gt(0.0);
    flat.index_select(0, &valid.nonzero().squeeze_dim(1))
}

impl TrackEncoder {
    /// Fits the encoder on the fit part's raw track [N, T, r] for `width` output channels.
    pub fn fit(raw_fit: &Tensor, width: usize) -> Self {
        let rows = valid_rows(raw_fit).to_kind(Kind::Double);
        let r = rows.size()[1];
        let mean = rows.mean_dim(0, false, Kind::Double);
        let sd = rows.std_dim(0, true, false).clamp_min(1e-6);
        let z = (&rows - &mean) / &sd;
        let m = (rows.size()[0] - 1).max(1) as f64;
        let cov = z.transpose(0, 1).matmul(&z) / m;
        let (values, vectors) = cov.linalg_eigh("L");
        let k = (width as i64).min(r);
        // eigh sorts ascending: the last k, largest first
        let order =
            Tensor::arange_start_step(r - 1, r - 1 - k, -1, (Kind::Int64, tch::Device::Cpu));
        let mut components = vectors.index_select(1, &order);
        // a deterministic sign: each component's largest loading is positive
        let idx = components.abs().argmax(0, true);
        let sign = components.gather(0, &idx, false).sign();
        components *= sign;
        let kept = values
            .index_select(0, &order)
            .sum(Kind::Double)
            .double_value(&[]);
        let total = values.sum(Kind::Double).double_value(&[]).max(1e-12);
        TrackEncoder {
            mean,
            sd,
            components,
            width,
            scale: 1.0,
            explained: kept / total,
            kept_variance: kept,
        }
    }

    /// Sets `scale` so the fit part's encoded features have the total variance `target`.
    pub fn scaled_to(mut self, target: f64) -> Self {
        self.scale = (target / self.kept_variance.max(1e-12)).sqrt();
        self
    }

    /// Encodes a raw track [N, T, r] into [N, T, width], zeros at invalid steps.
    pub fn encode(&self, raw: &Tensor) -> Tensor {
        let (n, t) = (raw.size()[0], raw.size()[1]);
        let keep = raw
            .abs()
            .sum_dim_intlist(-1, true, Kind::Float)
            .gt(0.0)
            .to_kind(Kind::Float);
        let z = (raw.to_kind(Kind::Double) - &self.mean) / &self.sd;
        let scores = z.matmul(&self.components) * self.scale;
        let k = scores.size()[2];
        let pad = Tensor::zeros(
            [n, t, self.width as i64 - k],
            (Kind::Double, tch::Device::Cpu),
        );
        Tensor::cat(&[scores, pad], 2).to_kind(Kind::Float) * keep
    }

    /// Kept components (at most the raw width).
    pub fn components(&self) -> usize {
        self.components.size()[1] as usize
    }
}

/// Summed per-channel variance of a [N, T, d] tensor's valid rows.
pub fn total_variance(t: &Tensor) -> f64 {
    let rows = valid_rows(t);
    if rows.size()[0] < 2 {
        return 0.0;
    }
    rows.to_kind(Kind::Double)
        .var_dim(0, true, false)
        .sum(Kind::Double)
        .double_value(&[])
}

/// What the observed-track arm adds and how it was made (for the report).
pub struct ObservedTrack {
    pub features: AddedFeatures,
    pub raw_width: usize,
    pub components: usize,
    pub explained: f64,
}

impl ObservedTrack {
    pub fn describe(&self) -> String {
        format!(
            "the N_p past waypoints of both hands and the window's past egomotion ({} raw values per step), standardised and projected on their top {} principal components over the fit part ({:.1} % of the variance), at the total variance of the HM features",
            self.raw_width,
            self.components,
            100.0 * self.explained
        )
    }
}

/// The observed-track arm's added features for the three splits (`segments` and `sets` in the
/// order fit, selection, validation), at the total variance of the enhanced arm's `hm` fit
/// features; the shuffled-cache control permutes them as it permutes the HM features.
pub fn observed_track_features(
    root: &DataRoot,
    segments: [&[rulstm::Segment]; 3],
    sets: [&SequenceSet; 3],
    task: Task,
    window: &WindowConfig,
    hm: &AddedFeatures,
    control: Control,
) -> Result<ObservedTrack, TrackError> {
    let mut raw = Vec::new();
    for (seg, set) in segments.iter().zip(sets) {
        let r = raw_track(root, seg, set, task, window)?;
        if control != Control::ShuffledCache {
            check_same_steps(&r, hm_of(hm, &set.split), set)?;
        }
        raw.push(r);
    }
    let width = hm.train.size()[2] as usize;
    let enc = TrackEncoder::fit(&raw[0], width).scaled_to(total_variance(&hm.train));
    let mut f: Vec<Tensor> = raw.iter().map(|r| enc.encode(r)).collect();
    if control == Control::ShuffledCache {
        f = vec![
            crate::fusion::shuffled(&f[0], 11),
            crate::fusion::shuffled(&f[1], 13),
            crate::fusion::shuffled(&f[2], 12),
        ];
    }
    let [train, selection, val]: [Tensor; 3] = f.try_into().expect("three splits");
    Ok(ObservedTrack {
        features: AddedFeatures {
            train,
            selection,
            val,
            scaling: hm.scaling,
        },
        raw_width: raw_width(window),
        components: enc.components(),
        explained: enc.explained,
    })
}

fn hm_of<'a>(hm: &'a AddedFeatures, split: &str) -> &'a Tensor {
    match split {
        "fit" => &hm.train,
        "selection" => &hm.selection,
        _ => &hm.val,
    }
}

/// Every step where the HM features are valid has a usable window, hence a track: the two come
/// from the same windows (not checked under the shuffled control, whose HM features are permuted).
fn check_same_steps(raw: &Tensor, hm: &Tensor, set: &SequenceSet) -> Result<(), TrackError> {
    let valid = |t: &Tensor| t.abs().sum_dim_intlist(-1, false, Kind::Float).gt(0.0);
    let (a, b) = (valid(raw), valid(hm));
    let missing = b.logical_and(&a.logical_not()).nonzero();
    if missing.size()[0] == 0 {
        return Ok(());
    }
    let (i, s) = (
        missing.int64_value(&[0, 0]) as usize,
        missing.int64_value(&[0, 1]) as usize,
    );
    Err(TrackError::Missing {
        split: set.split.clone(),
        id: set.ids[i].clone(),
        step: format!("step {s}"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_encoder_keeps_the_fit_parts_main_directions_at_the_asked_variance() {
        let _g = common::rng::torch_rng();
        tch::manual_seed(3);
        // raw [40, 3, 5]: channel 0 loud, channel 1 = channel 0 (collinear), the rest quiet;
        // the last step of every clip invalid (zeros)
        let base = Tensor::randn([40, 3, 1], (Kind::Float, tch::Device::Cpu));
        let quiet = Tensor::randn([40, 3, 3], (Kind::Float, tch::Device::Cpu)) * 0.01;
        let mut raw = Tensor::cat(&[base.shallow_clone(), base * 2.0 + 5.0, quiet], 2);
        raw *= Tensor::from_slice(&[1f32, 1., 0.]).view([1, 3, 1]);
        let enc = TrackEncoder::fit(&raw, 8).scaled_to(4.0);
        assert_eq!(enc.components(), 5);
        let e = enc.encode(&raw);
        assert_eq!(e.size(), [40, 3, 8]);
        // invalid steps stay zero, the padded channels too
        assert_eq!(e.select(1, 2).abs().max().double_value(&[]), 0.0);
        assert_eq!(e.narrow(2, 5, 3).abs().max().double_value(&[]), 0.0);
        // the asked total variance on the fit part, and the first component holds the shared
        // direction of channels 0 and 1 (2 of the 5 standardised variance units)
        assert!(
            (total_variance(&e) - 4.0).abs() < 1e-3,
            "{}",
            total_variance(&e)
        );
        let first = e.narrow(2, 0, 1);
        let share = total_variance(&first) / total_variance(&e);
        assert!(share > 0.38 && share < 0.46, "{share}");
        // deterministic: fitting again gives the same features
        assert!(TrackEncoder::fit(&raw, 8)
            .scaled_to(4.0)
            .encode(&raw)
            .equal(&e));
    }
}
