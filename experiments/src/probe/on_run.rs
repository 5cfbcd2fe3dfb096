//! Linear probes on a run's own tensors (the branch's sequences of the fit, selection and
//! validation parts and the HM features the enhanced arm adds), at each reported step. They give
//! the report's baseline row (the features alone) and say where the hand signal is lost: what
//! the HM features carry for a linear reader (concatenated, [x, a]), what is left once they are
//! added (x + a, as the enhanced arm's input) and, beside them, the RU-LSTM's gain.

use super::{fit_and_score, share, PROBE_L2_GRID, SUMMARY_SCALE_GRID};
use crate::arms::BranchData;
use crate::fusion::AddedFeatures;
use crate::stats::paired_t;
use tch::{Kind, Tensor};

/// A paired gain over validation clips, in points: mean and 95 % t interval of the per-clip
/// differences of top-5 hits.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct ClipGain {
    pub mean: f64,
    pub ci95: (f64, f64),
    pub p: f64,
}

impl ClipGain {
    fn of(base: &[bool], with: &[bool]) -> Self {
        let d: Vec<f64> = base
            .iter()
            .zip(with)
            .map(|(b, w)| 100.0 * (*w as u8 as f64 - *b as u8 as f64))
            .collect();
        let t = paired_t(&d);
        ClipGain {
            mean: t.mean,
            ci95: t.ci95,
            p: t.p,
        }
    }
}

/// The probes at one reported step.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ProbeStep {
    /// The step's label: anticipation time (s) or observed fraction.
    pub time_s: f64,
    /// Index of the step in the sequences.
    pub step: usize,
    /// Top-5 action accuracy of the features-only probe on validation (fraction).
    pub top5_accuracy: f64,
    /// ... and on the selection part, at the chosen L2 weight.
    pub selection_accuracy: f64,
    pub l2: f64,
    /// Features with the HM features concatenated (their columns scaled by `hm_scale`, chosen on
    /// the selection part; 0 drops them, so the probe nests the features-only one).
    pub concatenated_top5: f64,
    pub hm_scale: f64,
    /// Features plus the HM features, added as the enhanced arm's x + a.
    pub added_top5: f64,
    pub concatenated_gain: ClipGain,
    pub added_gain: ClipGain,
}

/// The probes at the sequences' steps `steps` (index into T, with its label): each fitted on the
/// fit part with its L2 weight (and, concatenated, the HM columns' scale) chosen on the selection
/// part, then scored on validation. Every design is standardised with the fit part's statistics.
pub fn probe_steps(
    data: &BranchData,
    added: &AddedFeatures,
    classes: usize,
    steps: &[(usize, f64)],
    seed: i64,
) -> Vec<ProbeStep> {
    let classes = classes as i64;
    let labels = |s: &rulstm::dataset::SequenceSet| {
        Tensor::from_slice(&s.labels.iter().map(|&l| l as i64).collect::<Vec<_>>())
    };
    let (yf, ys, yv) = (
        labels(&data.train),
        labels(&data.selection),
        labels(&data.val),
    );
    steps
        .iter()
        .map(|&(step, label)| {
            let at = |t: &Tensor| t.select(1, step as i64);
            let x = [
                at(&data.train.features),
                at(&data.selection.features),
                at(&data.val.features),
            ];
            let a = [at(&added.train), at(&added.selection), at(&added.val)];
            let [xf, xs, xv] = standardised(&x);
            let score = |f: &Tensor, e: &Tensor, ye: &Tensor, l2: f64| {
                fit_and_score(f, &yf, e, ye, classes, l2, seed)
            };
            let mut best = (f64::NEG_INFINITY, PROBE_L2_GRID[0]);
            for &l2 in PROBE_L2_GRID.iter() {
                let acc = share(&score(&xf, &xs, &ys, l2));
                if acc >= best.0 {
                    best = (acc, l2);
                }
            }
            let (selection_accuracy, l2) = best;
            let features = score(&xf, &xv, &yv, l2);
            // concatenated: [x, g a], g chosen on the selection part (ties to the smaller scale)
            let [af, as_, av] = standardised(&a);
            let cat = |x: &Tensor, a: &Tensor, g: f64| Tensor::cat(&[x.shallow_clone(), a * g], 1);
            let mut best_scale = (f64::NEG_INFINITY, 1.0);
            for &g in SUMMARY_SCALE_GRID.iter() {
                let acc = share(&score(&cat(&xf, &af, g), &cat(&xs, &as_, g), &ys, l2));
                if acc >= best_scale.0 {
                    best_scale = (acc, g);
                }
            }
            let g = best_scale.1;
            let concatenated = score(&cat(&xf, &af, g), &cat(&xv, &av, g), &yv, l2);
            // added: x + a exactly as the enhanced arm's input, then standardised
            let sum = [&x[0] + &a[0], &x[1] + &a[1], &x[2] + &a[2]];
            let [sf, _, sv] = standardised(&sum);
            let added_hits = score(&sf, &sv, &yv, l2);
            ProbeStep {
                time_s: label,
                step,
                top5_accuracy: share(&features),
                selection_accuracy,
                l2,
                concatenated_top5: share(&concatenated),
                hm_scale: g,
                added_top5: share(&added_hits),
                concatenated_gain: ClipGain::of(&features, &concatenated),
                added_gain: ClipGain::of(&features, &added_hits),
            }
        })
        .collect()
}

/// The three designs standardised per column with the first's (the fit part's) mean and sd.
fn standardised(x: &[Tensor; 3]) -> [Tensor; 3] {
    let mean = x[0].mean_dim(0, true, Kind::Float);
    let sd = x[0].std_dim(0, true, true).clamp_min(1e-6);
    std::array::from_fn(|i| (&x[i] - &mean) / &sd)
}
