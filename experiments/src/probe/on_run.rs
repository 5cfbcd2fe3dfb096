//! Linear probes on a run's own tensors (the branch's sequences of the fit, selection and
//! validation parts and the HM features the enhanced arm adds), at each reported step. They give
//! the report's baseline row (the features alone) and say where the hand signal is lost: what
//! the HM features carry for a linear reader (concatenated, [x, a]), what is left once they are
//! added (x + a, as the enhanced arm's input) and, beside them, the RU-LSTM's gain.

use super::{fit_and_score, fit_and_score_on, share, PROBE_L2_GRID, SUMMARY_SCALE_GRID};
use crate::arms::BranchData;
use crate::fusion::AddedFeatures;
use crate::stats::paired_t;
use tch::{Device, Kind, Tensor};

/// A paired gain over validation clips, in points: mean and 95 % t interval of the per-clip
/// differences of top-5 hits.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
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
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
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
/// part, then scored on validation. Every design is standardised with the fit part's statistics;
/// the probes are fitted on `device`.
pub fn probe_steps(
    data: &BranchData,
    added: &AddedFeatures,
    classes: usize,
    steps: &[(usize, f64)],
    seed: i64,
    device: Device,
) -> Vec<ProbeStep> {
    let classes = classes as i64;
    let labels = |s: &rulstm::dataset::SequenceSet| {
        Tensor::from_slice(&s.labels.iter().map(|&l| l as i64).collect::<Vec<_>>())
            .to_device(device)
    };
    let (yf, ys, yv) = (
        labels(&data.train),
        labels(&data.selection),
        labels(&data.val),
    );
    steps
        .iter()
        .map(|&(step, label)| {
            let at = |t: &Tensor| t.select(1, step as i64).to_device(device);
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
            // each candidate is fitted once and scored on the selection part (the choice) and
            // on validation (the report: the chosen candidate's hits)
            let both = |f: &Tensor, s: &Tensor, v: &Tensor, l2: f64| {
                let mut hits = fit_and_score_on(f, &yf, &[(s, &ys), (v, &yv)], classes, l2, seed);
                let on_val = hits.pop().expect("validation hits");
                (share(&hits[0]), on_val)
            };
            let mut best = (f64::NEG_INFINITY, PROBE_L2_GRID[0], Vec::new());
            for &l2 in PROBE_L2_GRID.iter() {
                let (acc, on_val) = both(&xf, &xs, &xv, l2);
                if acc >= best.0 {
                    best = (acc, l2, on_val);
                }
            }
            let (selection_accuracy, l2, features) = best;
            // concatenated: [x, g a], g chosen on the selection part (ties to the smaller scale)
            let [af, as_, av] = standardised(&a);
            let cat = |x: &Tensor, a: &Tensor, g: f64| Tensor::cat(&[x.shallow_clone(), a * g], 1);
            let mut best_scale = (f64::NEG_INFINITY, 1.0, Vec::new());
            for &g in SUMMARY_SCALE_GRID.iter() {
                let (acc, on_val) =
                    both(&cat(&xf, &af, g), &cat(&xs, &as_, g), &cat(&xv, &av, g), l2);
                if acc >= best_scale.0 {
                    best_scale = (acc, g, on_val);
                }
            }
            let (_, g, concatenated) = best_scale;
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

/// What [`probe_steps`] reads, as a digest: the three parts' sequences, the added features, the
/// steps, the classes and the seed (a saved result is reused only for the same digest).
pub fn probe_inputs_digest(
    data: &BranchData,
    added: &AddedFeatures,
    classes: usize,
    steps: &[(usize, f64)],
    seed: i64,
) -> String {
    parts_digest(data, added, true, &format!("{steps:?} {classes} {seed}"))
}

/// A digest of the fit and selection parts' sequences and added features (and validation's with
/// `with_val`), then `rest`: what a saved probe result was computed from.
pub(crate) fn parts_digest(
    data: &BranchData,
    added: &AddedFeatures,
    with_val: bool,
    rest: &str,
) -> String {
    use crate::arms::inputs::{sequences_digest, tensor_hex};
    let mut parts = vec![
        sequences_digest(&data.train),
        sequences_digest(&data.selection),
    ];
    if with_val {
        parts.push(sequences_digest(&data.val));
    }
    parts.extend([tensor_hex(&added.train), tensor_hex(&added.selection)]);
    if with_val {
        parts.push(tensor_hex(&added.val));
    }
    parts.push(rest.to_string());
    let bytes: Vec<&[u8]> = parts.iter().map(|p| p.as_bytes()).collect();
    crate::data_root::fingerprint(&bytes)
}

/// Probes saved with the digest of their inputs ([`probe_inputs_digest`]).
#[derive(serde::Serialize, serde::Deserialize)]
struct SavedProbes {
    inputs: String,
    probes: Vec<ProbeStep>,
}

/// The probes saved in `path` by [`save_probes`] for these inputs; `None` when the file is
/// missing, unreadable or was written for other inputs (they are then fitted again).
pub fn load_probes(path: &std::path::Path, inputs: &str) -> Option<Vec<ProbeStep>> {
    let text = std::fs::read_to_string(path).ok()?;
    let saved: SavedProbes = serde_json::from_str(&text).ok()?;
    (saved.inputs == inputs).then_some(saved.probes)
}

/// Writes the probes and their inputs' digest to `path` atomically.
pub fn save_probes(
    path: &std::path::Path,
    inputs: &str,
    probes: &[ProbeStep],
) -> std::io::Result<()> {
    let saved = SavedProbes {
        inputs: inputs.to_string(),
        probes: probes.to_vec(),
    };
    let text = serde_json::to_string_pretty(&saved).map_err(std::io::Error::other)?;
    common::fs::write_atomic(path, text.as_bytes())
}

/// The class prior's top-5 accuracy: the share of `val`'s clips whose label is one of the five
/// most frequent labels of `fit` (ties to the smaller label).
pub fn class_prior_top5(
    fit: &rulstm::dataset::SequenceSet,
    val: &rulstm::dataset::SequenceSet,
) -> f64 {
    let mut counts = std::collections::BTreeMap::<usize, usize>::new();
    for &l in &fit.labels {
        *counts.entry(l).or_default() += 1;
    }
    let mut ranked: Vec<(usize, usize)> = counts.into_iter().collect();
    ranked.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    let top: Vec<usize> = ranked.iter().take(5).map(|(l, _)| *l).collect();
    let hits = val.labels.iter().filter(|l| top.contains(l)).count();
    hits as f64 / val.labels.len().max(1) as f64
}

/// The three designs standardised per column with the first's (the fit part's) mean and sd.
fn standardised(x: &[Tensor; 3]) -> [Tensor; 3] {
    let mean = x[0].mean_dim(0, true, Kind::Float);
    let sd = x[0].std_dim(0, true, true).clamp_min(1e-6);
    std::array::from_fn(|i| (&x[i] - &mean) / &sd)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rulstm::dataset::SequenceSet;

    /// n sequences of 2 steps: x is loud noise, a carries the label (12 classes, one-hot) at a
    /// small scale.
    fn part(name: &str, n: usize, seed: i64, noise: f64) -> (SequenceSet, Tensor) {
        tch::manual_seed(seed);
        let labels: Vec<usize> = (0..n).map(|i| i % 12).collect();
        let code = Tensor::eye(12, (Kind::Float, Device::Cpu)) * 0.5;
        let idx = Tensor::from_slice(&labels.iter().map(|&l| l as i64).collect::<Vec<_>>());
        let signal = code.index_select(0, &idx).unsqueeze(1).repeat([1, 2, 1]);
        let a = &signal + Tensor::randn([n as i64, 2, 12], (Kind::Float, Device::Cpu)) * 0.05;
        let x = Tensor::randn([n as i64, 2, 12], (Kind::Float, Device::Cpu)) * noise;
        (crate::probe::two_step_set(name, labels, x), a)
    }

    #[test]
    fn the_concatenated_probe_reads_what_the_addition_buries_in_loud_features() {
        let (data, added) = crate::probe::parts_of([
            part("fit", 600, 1, 10.0),
            part("sel", 240, 2, 10.0),
            part("val", 600, 3, 10.0),
        ]);
        let p = &probe_steps(&data, &added, 12, &[(1, 0.25)], 0, Device::Cpu)[0];
        // 12 classes, top-5: the features alone (noise) sit near 5/12
        assert!(p.top5_accuracy < 0.55, "{p:?}");
        // the label is in a: concatenated, the probe reads it; added to noise 20 times louder,
        // it is lost
        assert!(p.concatenated_top5 > 0.97, "{p:?}");
        assert!(p.concatenated_gain.ci95.0 > 5.0, "{p:?}");
        assert!(p.added_gain.mean < p.concatenated_gain.mean / 2.0, "{p:?}");

        // saved with their inputs' digest, reused for the same inputs only
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("probes.json");
        let inputs = probe_inputs_digest(&data, &added, 12, &[(1, 0.25)], 0);
        save_probes(&path, &inputs, std::slice::from_ref(p)).unwrap();
        assert_eq!(
            load_probes(&path, &inputs).as_deref(),
            Some(std::slice::from_ref(p))
        );
        let other_step = probe_inputs_digest(&data, &added, 12, &[(0, 0.25)], 0);
        let other_added = AddedFeatures {
            val: &added.val * 2.0,
            ..added
        };
        let other_features = probe_inputs_digest(&data, &other_added, 12, &[(1, 0.25)], 0);
        for other in [other_step, other_features] {
            assert_ne!(other, inputs);
            assert!(load_probes(&path, &other).is_none());
        }
        std::fs::write(&path, "{").unwrap();
        assert!(
            load_probes(&path, &inputs).is_none(),
            "unreadable: fitted again"
        );
    }
}
