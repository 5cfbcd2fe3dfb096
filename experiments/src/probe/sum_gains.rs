//! The per-step gains of `--injection add-probe-steps`, x + a + γ_t (s ⊙ a_t): each γ_t is
//! chosen before any RU-LSTM training, on the selection part, by a linear probe of the step's
//! branch input. A learned per-step gate (`add-gate-steps`) is fitted on the fit part, which
//! rewards amplifying the latents at the last steps where held-out clips do not
//! (docs/runs.md); here the held-out selection clips decide, and a step keeps γ_t = 0 (the
//! paper's x + a) unless a larger gain helps the probe there beyond chance. `add-probe` takes one
//! gain for every step, chosen the same way on the mean over the arms' scored steps.
//! `add-probe-running`'s probe at step t reads the running mean of the input over steps 0..t,
//! as the recogniser reads the sequence, and its gains are made non-increasing over the steps.

use super::{fit_and_score, share, PROBE_L2_GRID};
use crate::arms::BranchData;
use crate::fusion::subspace::SubspaceError;
use crate::fusion::{AddedFeatures, FixedSum};
use tch::{Device, Tensor};

/// How the candidates amplify a on top of x + a.
pub enum Amplification<'a> {
    /// γ (s ⊙ a) with the fixed per-channel scale s (part of a saved choice's digest).
    Channels(&'a [f32]),
    /// γ (a M) with the fixed map M [A, F] that `compute` forms, only when the choice is made:
    /// M is saved with the choice, and `tag` (the map's recipe) stands for it in the digest, so
    /// every later process reads the same M whatever its thread count does to M's floats.
    Map {
        tag: &'a str,
        compute: &'a dyn Fn() -> Result<Tensor, SubspaceError>,
    },
}

impl Amplification<'_> {
    fn digest(&self) -> String {
        match self {
            Amplification::Channels(scale) => format!("{scale:?}"),
            Amplification::Map { tag, .. } => format!("map {tag}"),
        }
    }
}

/// Why a choice could not be made or saved.
#[derive(Debug, thiserror::Error)]
pub enum SumGainsError {
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error(transparent)]
    Subspace(#[from] SubspaceError),
}

/// Candidate gains γ, ascending: 0 is the paper's sum, 1 adds a once more at the features' scale.
pub const SUM_GAIN_GRID: [f64; 5] = [0.0, 0.25, 0.5, 1.0, 2.0];

/// A gain above 0 is kept only if its selection hits beat γ = 0's with a paired p below this.
pub const SUM_GAIN_ALPHA: f64 = 0.05;

/// What the choice saw at one sequence step.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SumGainStep {
    pub step: usize,
    /// The features-only probe's L2 weight (chosen on the selection part), used for every gain.
    pub l2: f64,
    /// Top-5 action accuracy on the selection part of each candidate of [`SUM_GAIN_GRID`].
    pub selection_top5: Vec<f64>,
    /// The best candidate (ties to the smaller) and its paired p against γ = 0.
    pub best: f64,
    pub p_vs_sum: f64,
    /// The gain kept: `best` when it is 0 or beats γ = 0 at [`SUM_GAIN_ALPHA`], else 0.
    pub gain: f64,
}

/// The choice at each probed sequence step and the one shared gain.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SumGains {
    /// The branch's sequence length T.
    pub sequence_steps: usize,
    /// Every step (for `add-probe-steps`) or only the scored steps (for the shared gain, which
    /// reads no other), in order.
    pub steps: Vec<SumGainStep>,
    pub shared: SharedSumGain,
    /// The fixed map M [A, F], row-major, of a choice made with [`Amplification::Map`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map: Option<Vec<f32>>,
    /// A gain given for every step (`run --sum-gain`), not chosen: no step was probed, and
    /// `shared` holds the gain with no selection scores (its `p_vs_sum` 1: nothing tested).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub given: Option<f64>,
}

/// Which sequence steps the choice probes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Probed {
    /// Every step: each step's own gain is used (`add-probe-steps`).
    EveryStep,
    /// The scored steps only: the shared gain reads no other (`add-probe`, `add-probe-uniform`).
    ScoredSteps,
    /// The scored steps, the probe at step t reading the running mean of the input over steps
    /// 0..t; each step then adds the largest gain chosen at it or after (`add-probe-running`).
    Running,
}

impl Probed {
    /// How a probe-chosen form's gains are probed.
    pub fn of(form: crate::fusion::InjectionForm) -> Probed {
        use crate::fusion::InjectionForm;
        match form {
            InjectionForm::AddProbeSteps => Probed::EveryStep,
            InjectionForm::AddProbeRunning => Probed::Running,
            _ => Probed::ScoredSteps,
        }
    }
}

/// One gain for every step (`add-probe`), chosen as a step's is but on the mean of the top-5
/// hits over the `scored_steps` (the arms' selection score's steps), paired over clips.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SharedSumGain {
    pub scored_steps: Vec<usize>,
    /// Mean top-5 action accuracy over the scored steps on the selection part, per candidate.
    pub selection_score: Vec<f64>,
    pub best: f64,
    pub p_vs_sum: f64,
    pub gain: f64,
}

impl SumGains {
    /// The gains the branch adds with, per sequence step, for a choice probed as `probed`: each
    /// step's own (a step not probed keeps the plain sum, γ = 0), the shared one at every step,
    /// or for [`Probed::Running`] the largest gain chosen at the step or after (0 after the last
    /// probed step), so no step is amplified less than a later one.
    pub fn gains(&self, probed: Probed) -> Vec<f32> {
        if let Some(g) = self.given {
            return vec![g as f32; self.sequence_steps];
        }
        let own = |t: usize| self.steps.iter().find(|s| s.step == t).map(|s| s.gain);
        match probed {
            Probed::EveryStep => (0..self.sequence_steps)
                .map(|t| own(t).unwrap_or(0.0) as f32)
                .collect(),
            Probed::ScoredSteps => vec![self.shared.gain as f32; self.sequence_steps],
            Probed::Running => (0..self.sequence_steps)
                .map(|t| {
                    let later = self.steps.iter().filter(|s| s.step >= t).map(|s| s.gain);
                    later.fold(0.0, f64::max) as f32
                })
                .collect(),
        }
    }

    /// What the branch adds on top of x + a: [`SumGains::gains`] and the saved map.
    pub fn fixed(&self, probed: Probed) -> FixedSum {
        FixedSum {
            gains: self.gains(probed),
            map: self.map.clone(),
        }
    }
}

/// The best candidate of `scores` (ties to the smaller gain), its paired p against γ = 0 from
/// the per-clip differences `diffs(best)`, and the gain kept.
fn keep_best(scores: &[f64], diffs: impl Fn(usize) -> Vec<f64>) -> (usize, f64, f64) {
    let mut best = 0;
    for (k, acc) in scores.iter().enumerate() {
        if *acc > scores[best] {
            best = k;
        }
    }
    let p = match best {
        0 => 1.0,
        _ => crate::stats::paired_t(&diffs(best)).p,
    };
    let gain = match best > 0 && p < SUM_GAIN_ALPHA {
        true => SUM_GAIN_GRID[best],
        false => 0.0,
    };
    (best, p, gain)
}

/// The gains γ_t for the `probed` sequence steps of the branch's sequences, each chosen as
/// [`SumGainStep`] says, and the shared gain over `scored_steps`: the probe at step t reads
/// x_t + a_t + γ (s ⊙ a_t), standardised with the fit part's statistics, fitted on the fit part
/// and scored on the selection part (the validation split is never read). `amplify` is the
/// injection's fixed s ⊙ a, or a M with the map given.
pub fn choose_sum_gains(
    data: &BranchData,
    added: &AddedFeatures,
    amplify: Amplified<'_>,
    classes: usize,
    scored_steps: &[usize],
    probed: Probed,
    seed: i64,
    device: Device,
) -> SumGains {
    let classes = classes as i64;
    let labels = |s: &rulstm::dataset::SequenceSet| {
        Tensor::from_slice(&s.labels.iter().map(|&l| l as i64).collect::<Vec<_>>())
            .to_device(device)
    };
    let (yf, ys) = (labels(&data.train), labels(&data.selection));
    let (scale, map) = match amplify {
        Amplified::Channels(s) => (Some(Tensor::from_slice(s).to_device(device)), None),
        Amplified::Map(m) => (None, Some(m.to_device(device))),
    };
    let amplified = |a: &Tensor| match (&scale, &map) {
        (Some(s), _) => a * s,
        (None, Some(m)) => a.matmul(m),
        (None, None) => unreachable!("one of the two is set"),
    };
    let t = data.train.features.size()[1] as usize;
    let probed_steps: Vec<usize> = match probed {
        Probed::EveryStep => (0..t).collect(),
        Probed::ScoredSteps | Probed::Running => scored_steps.to_vec(),
    };
    // what the probe at `step` reads of a [N, T, C] sequence: the step, or the mean over steps
    // 0..=step (a's amplification is linear, so it commutes with the mean)
    let read = |x: &Tensor, step: usize| match probed {
        Probed::Running => x
            .narrow(1, 0, step as i64 + 1)
            .mean_dim(1, false, tch::Kind::Float)
            .to_device(device),
        Probed::EveryStep | Probed::ScoredSteps => x.select(1, step as i64).to_device(device),
    };
    // step -> [candidate][clip]: the selection part's top-5 hits
    let mut hits_at = std::collections::BTreeMap::new();
    let steps: Vec<SumGainStep> = probed_steps
        .iter()
        .map(|&step| {
            let at = |x: &Tensor| read(x, step);
            let (xf, xs) = (at(&data.train.features), at(&data.selection.features));
            let (af, as_) = (at(&added.train), at(&added.selection));
            let (amp_f, amp_s) = (amplified(&af), amplified(&as_));
            let hits = |f: &Tensor, e: &Tensor, l2: f64| {
                let [f, e] = standardised(f, e);
                fit_and_score(&f, &yf, &e, &ys, classes, l2, seed)
            };
            // the features-only probe's L2 weight, ties to the stronger penalty (as the
            // report's probes choose it)
            let mut l2 = (f64::NEG_INFINITY, PROBE_L2_GRID[0]);
            for &c in PROBE_L2_GRID.iter() {
                let acc = share(&hits(&xf, &xs, c));
                if acc >= l2.0 {
                    l2 = (acc, c);
                }
            }
            let l2 = l2.1;
            let candidates: Vec<Vec<bool>> = SUM_GAIN_GRID
                .iter()
                .map(|&g| {
                    let input = |x: &Tensor, a: &Tensor, amp: &Tensor| x + a + amp * g;
                    hits(&input(&xf, &af, &amp_f), &input(&xs, &as_, &amp_s), l2)
                })
                .collect();
            let selection_top5: Vec<f64> = candidates.iter().map(|h| share(h)).collect();
            let (best, p_vs_sum, gain) = keep_best(&selection_top5, |k| {
                candidates[k]
                    .iter()
                    .zip(&candidates[0])
                    .map(|(w, b)| *w as u8 as f64 - *b as u8 as f64)
                    .collect()
            });
            hits_at.insert(step, candidates);
            SumGainStep {
                step,
                l2,
                selection_top5,
                best: SUM_GAIN_GRID[best],
                p_vs_sum,
                gain,
            }
        })
        .collect();
    // the shared gain: per clip, the mean of its hits over the scored steps
    let per_clip = |k: usize| -> Vec<f64> {
        let n = data.selection.labels.len();
        (0..n)
            .map(|i| {
                let sum: f64 = scored_steps
                    .iter()
                    .map(|st| hits_at[st][k][i] as u8 as f64)
                    .sum();
                sum / scored_steps.len().max(1) as f64
            })
            .collect()
    };
    let clip_means: Vec<Vec<f64>> = (0..SUM_GAIN_GRID.len()).map(per_clip).collect();
    let selection_score: Vec<f64> = clip_means
        .iter()
        .map(|m| m.iter().sum::<f64>() / m.len().max(1) as f64)
        .collect();
    let (best, p_vs_sum, gain) = keep_best(&selection_score, |k| {
        clip_means[k]
            .iter()
            .zip(&clip_means[0])
            .map(|(w, b)| w - b)
            .collect()
    });
    SumGains {
        sequence_steps: t,
        steps,
        shared: SharedSumGain {
            scored_steps: scored_steps.to_vec(),
            selection_score,
            best: SUM_GAIN_GRID[best],
            p_vs_sum,
            gain,
        },
        map: map.map(|m| flat(&m)),
        given: None,
    }
}

/// A map's entries, row-major.
fn flat(m: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(m.to_device(Device::Cpu).reshape([-1])).expect("f32")
}

/// The gain `gain` given at every one of `sequence_steps` steps (`run --sum-gain`), with the
/// form's map formed when it has one, written to `path` for the run's record and returned.
pub fn write_given_sum_gain(
    path: &std::path::Path,
    gain: f64,
    sequence_steps: usize,
    scored_steps: &[usize],
    amplify: Amplification<'_>,
) -> Result<SumGains, SumGainsError> {
    let map = match amplify {
        Amplification::Map { compute, .. } => Some(flat(&compute()?)),
        Amplification::Channels(_) => None,
    };
    let gains = SumGains {
        sequence_steps,
        steps: Vec::new(),
        shared: SharedSumGain {
            scored_steps: scored_steps.to_vec(),
            selection_score: Vec::new(),
            best: gain,
            p_vs_sum: 1.0,
            gain,
        },
        map,
        given: Some(gain),
    };
    let text = serde_json::to_string_pretty(&gains).map_err(std::io::Error::other)?;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    common::fs::write_atomic(path, text.as_bytes())?;
    Ok(gains)
}

/// The amplification [`choose_sum_gains`] probes with, its map formed.
#[derive(Clone, Copy)]
pub enum Amplified<'a> {
    Channels(&'a [f32]),
    Map(&'a Tensor),
}

/// Both designs standardised per column with the first's (the fit part's) mean and sd.
fn standardised(fit: &Tensor, other: &Tensor) -> [Tensor; 2] {
    let mean = fit.mean_dim(0, true, tch::Kind::Float);
    let sd = fit.std_dim(0, true, true).clamp_min(1e-6);
    [(fit - &mean) / &sd, (other - &mean) / &sd]
}

/// What [`choose_sum_gains`] reads, as a digest (a saved choice is reused only for it): the fit
/// and selection parts' sequences and added features, the amplification, the classes, the seed
/// and the grid.
pub fn sum_gains_digest(
    data: &BranchData,
    added: &AddedFeatures,
    amplify: &Amplification<'_>,
    classes: usize,
    scored_steps: &[usize],
    probed: Probed,
    seed: i64,
) -> String {
    let rest = format!(
        "{} {classes} {scored_steps:?} {probed:?} {seed} {SUM_GAIN_GRID:?} {SUM_GAIN_ALPHA}",
        amplify.digest()
    );
    super::on_run::parts_digest(data, added, false, &rest)
}

/// A choice saved with the digest of its inputs.
#[derive(serde::Serialize, serde::Deserialize)]
struct SavedSumGains {
    inputs: String,
    #[serde(flatten)]
    gains: SumGains,
}

/// The choice saved in `path` for these inputs, or it is made and written there atomically:
/// every process of a run (its workers, its Slurm tasks) then trains with the same gains,
/// whatever its thread count does to the probes' floats.
pub fn load_or_choose_sum_gains(
    path: &std::path::Path,
    data: &BranchData,
    added: &AddedFeatures,
    amplify: Amplification<'_>,
    classes: usize,
    scored_steps: &[usize],
    probed: Probed,
    device: Device,
) -> Result<SumGains, SumGainsError> {
    const SEED: i64 = 0;
    let inputs = sum_gains_digest(data, added, &amplify, classes, scored_steps, probed, SEED);
    let saved = std::fs::read_to_string(path)
        .ok()
        .and_then(|t| serde_json::from_str::<SavedSumGains>(&t).ok())
        .filter(|s| s.inputs == inputs);
    if let Some(saved) = saved {
        return Ok(saved.gains);
    }
    let map = match &amplify {
        Amplification::Map { compute, .. } => Some(compute()?),
        Amplification::Channels(_) => None,
    };
    let amplified = match (&amplify, &map) {
        (Amplification::Channels(s), _) => Amplified::Channels(s),
        (Amplification::Map { .. }, Some(m)) => Amplified::Map(m),
        (Amplification::Map { .. }, None) => unreachable!("formed above"),
    };
    let gains = choose_sum_gains(
        data,
        added,
        amplified,
        classes,
        scored_steps,
        probed,
        SEED,
        device,
    );
    let text = serde_json::to_string_pretty(&SavedSumGains {
        inputs,
        gains: gains.clone(),
    })
    .map_err(std::io::Error::other)?;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    common::fs::write_atomic(path, text.as_bytes())?;
    Ok(gains)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rulstm::dataset::SequenceSet;
    use tch::Kind;
    use Probed::{EveryStep, Running, ScoredSteps};

    /// n sequences of 2 steps, 12 classes: x is loud noise; a carries the label (one-hot, small)
    /// at step 1 only, and noise of the same size at step 0.
    fn part(name: &str, n: usize, seed: i64) -> (SequenceSet, Tensor) {
        tch::manual_seed(seed);
        let labels: Vec<usize> = (0..n).map(|i| i % 12).collect();
        let idx = Tensor::from_slice(&labels.iter().map(|&l| l as i64).collect::<Vec<_>>());
        let code = Tensor::eye(12, (Kind::Float, Device::Cpu)).index_select(0, &idx) * 0.5;
        let quiet = Tensor::randn([n as i64, 12], (Kind::Float, Device::Cpu)) * 0.5;
        let a = Tensor::stack(&[quiet, code], 1);
        let x = Tensor::randn([n as i64, 2, 12], (Kind::Float, Device::Cpu)) * 10.0;
        (crate::probe::two_step_set(name, labels, x), a)
    }

    #[test]
    fn a_step_gets_a_gain_only_where_the_selection_part_says_it_helps() {
        // the generator's lock for the draws only: the probes' fits take it themselves
        let (data, added) = {
            let _rng = common::rng::torch_rng();
            crate::probe::parts_of([part("fit", 600, 1), part("sel", 300, 2), part("val", 10, 3)])
        };
        // s = 20: the latents at the features' scale once γ s is near 1
        let scale = vec![20.0f32; 12];
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("gains.json");
        let load = |scored: &[usize], probed: Probed| {
            load_or_choose_sum_gains(
                &path,
                &data,
                &added,
                Amplification::Channels(&scale),
                12,
                scored,
                probed,
                Device::Cpu,
            )
        };
        let chosen = load(&[1], EveryStep).expect("chosen");
        let steps = &chosen.steps;
        assert_eq!(steps.len(), 2);
        // step 0: a is noise, nothing beats the plain sum; step 1: a carries the label
        assert_eq!(steps[0].gain, 0.0, "{:?}", steps[0]);
        assert!(steps[1].gain > 0.0, "{:?}", steps[1]);
        assert!(steps[1].selection_top5[0] < 0.6, "{:?}", steps[1]);
        // the shared gain, scored at step 1 only, is step 1's; scored at step 0 only, none
        assert_eq!(chosen.shared.gain, steps[1].gain);
        assert_eq!(chosen.gains(EveryStep), [0.0, steps[1].gain as f32]);
        assert_eq!(chosen.gains(ScoredSteps), [steps[1].gain as f32; 2]);
        let at_0 = choose_sum_gains(
            &data,
            &added,
            Amplified::Channels(&scale),
            12,
            &[0],
            EveryStep,
            0,
            Device::Cpu,
        );
        assert_eq!(at_0.shared.gain, 0.0);
        // the shared gain probes only the scored steps, with the same hits there
        let scored = choose_sum_gains(
            &data,
            &added,
            Amplified::Channels(&scale),
            12,
            &[1],
            ScoredSteps,
            0,
            Device::Cpu,
        );
        assert_eq!(scored.shared, chosen.shared);
        assert_eq!(scored.steps, [steps[1].clone()]);
        assert_eq!(scored.gains(ScoredSteps), chosen.gains(ScoredSteps));
        assert_eq!(scored.gains(EveryStep), [0.0, steps[1].gain as f32]);
        // saved: the same inputs read the file (its gains, even edited), other inputs choose again
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, text.replace("\"gain\": 0.0", "\"gain\": 0.25")).unwrap();
        let again = load(&[1], EveryStep).expect("loaded");
        assert_eq!(again.steps[0].gain, 0.25);
        let other = load(&[0, 1], EveryStep).expect("chosen again");
        assert_eq!(other.steps[0].gain, 0.0);
        // the steps probed are part of what a saved choice is for: an edited choice is read
        // for the same steps and made again for others
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, text.replace("\"gain\": 0.0", "\"gain\": 0.25")).unwrap();
        assert_eq!(load(&[0, 1], EveryStep).unwrap().steps[0].gain, 0.25);
        let shared_only = load(&[0, 1], ScoredSteps).expect("chosen again");
        assert_eq!(shared_only.steps[0].gain, 0.0);
        assert_eq!(shared_only.shared, other.shared);
    }

    /// n sequences of `T_RUN` steps, 12 classes: x codes the label (one-hot, 2) under fresh noise
    /// of sd 4 at every step, so its running mean is far clearer than any one step; a codes it
    /// (0.5) under noise of sd 0.5 that is the same at every step, which averaging cannot remove.
    fn running_part(name: &str, n: usize, seed: i64) -> (SequenceSet, Tensor) {
        tch::manual_seed(seed);
        let opts = (Kind::Float, Device::Cpu);
        let labels: Vec<usize> = (0..n).map(|i| i % 12).collect();
        let idx = Tensor::from_slice(&labels.iter().map(|&l| l as i64).collect::<Vec<_>>());
        let code = Tensor::eye(12, opts).index_select(0, &idx).unsqueeze(1);
        let x = &code * 2.0 + Tensor::randn([n as i64, T_RUN, 12], opts) * 4.0;
        let a_noise = Tensor::randn([n as i64, 1, 12], opts) * 0.5;
        let a = (&code * 0.5 + a_noise)
            .expand([n as i64, T_RUN, 12], false)
            .contiguous();
        let mut set = crate::probe::two_step_set(name, labels, x);
        set.frames = vec![(0..T_RUN as u32).collect(); n];
        (set, a)
    }
    const T_RUN: i64 = 8;

    #[test]
    fn the_running_probe_reads_the_sequence_and_its_gains_never_rise_later() {
        let (data, added) = {
            let _rng = common::rng::torch_rng();
            crate::probe::parts_of([
                running_part("fit", 600, 4),
                running_part("sel", 300, 5),
                running_part("val", 10, 6),
            ])
        };
        let scale = vec![20.0f32; 12];
        let last = T_RUN as usize - 1;
        let choose = |steps: &[usize], probed: Probed| {
            choose_sum_gains(
                &data,
                &added,
                Amplified::Channels(&scale),
                12,
                steps,
                probed,
                0,
                Device::Cpu,
            )
        };
        // one step of x is mostly noise: amplifying a helps a probe of that step alone
        let step = choose(&[0, last], ScoredSteps);
        assert!(step.steps[1].gain > 0.0, "{:?}", step.steps[1]);
        // the mean of x over the sequence carries the label better than a does: adding a louder
        // a only buries it, so the running probe keeps the plain sum at the last step
        let running = choose(&[0, last], Running);
        assert_eq!(running.steps[1].gain, 0.0, "{:?}", running.steps[1]);
        assert!(
            running.steps[1].selection_top5[0] > step.steps[1].selection_top5[0] + 0.2,
            "{:?} against {:?}",
            running.steps[1],
            step.steps[1]
        );
        // at step 0 the running mean is the step itself
        assert_eq!(running.steps[0], step.steps[0]);
        assert!(running.steps[0].gain > 0.0, "{:?}", running.steps[0]);
        // each step adds the largest gain chosen at it or at a probed step after it: step 0 its
        // own, the steps up to the last the last's 0
        let mut expected = vec![0.0; T_RUN as usize];
        expected[0] = running.steps[0].gain as f32;
        assert_eq!(running.gains(Running), expected);
        let mut later = running.clone();
        later.steps[0].gain = 0.0;
        later.steps[1].gain = 0.5;
        assert_eq!(later.gains(Running), vec![0.5; T_RUN as usize]);
        // and the running probe is part of what a saved choice is for
        let digest = |probed| {
            sum_gains_digest(
                &data,
                &added,
                &Amplification::Channels(&scale),
                12,
                &[0, last],
                probed,
                0,
            )
        };
        assert_ne!(digest(Running), digest(ScoredSteps));
    }

    #[test]
    fn a_given_gain_is_added_at_every_step_and_written_down() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("injection/gains.json");
        let scale = vec![1.0f32; 3];
        let given = write_given_sum_gain(&path, 0.5, 4, &[2, 3], Amplification::Channels(&scale))
            .expect("written");
        for probed in [EveryStep, ScoredSteps, Running] {
            assert_eq!(given.gains(probed), [0.5; 4]);
        }
        assert!(given.steps.is_empty());
        let saved: SumGains =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(saved, given);
        // a map form's map is formed and kept with it
        let map = Tensor::eye(3, (Kind::Float, Device::Cpu));
        let compute = || Ok(map.shallow_clone());
        let with_map = write_given_sum_gain(
            &path,
            2.0,
            4,
            &[3],
            Amplification::Map {
                tag: "eye",
                compute: &compute,
            },
        )
        .expect("written");
        assert_eq!(with_map.fixed(Running).map, Some(flat(&map)));
    }

    #[test]
    fn a_map_amplifies_as_its_channels_would_and_is_saved_with_the_choice() {
        let (data, added) = {
            let _rng = common::rng::torch_rng();
            crate::probe::parts_of([part("fit", 600, 1), part("sel", 300, 2), part("val", 10, 3)])
        };
        let scale = vec![20.0f32; 12];
        let diag = Tensor::from_slice(&scale).diag(0);
        let by_channels = choose_sum_gains(
            &data,
            &added,
            Amplified::Channels(&scale),
            12,
            &[1],
            ScoredSteps,
            0,
            Device::Cpu,
        );
        let by_map = choose_sum_gains(
            &data,
            &added,
            Amplified::Map(&diag),
            12,
            &[1],
            ScoredSteps,
            0,
            Device::Cpu,
        );
        assert_eq!(by_map.steps, by_channels.steps);
        assert_eq!(by_map.shared, by_channels.shared);
        assert_eq!(by_channels.map, None);
        let map = by_map.map.clone().expect("the map is kept");
        assert_eq!(map, Vec::<f32>::try_from(diag.reshape([-1])).unwrap());
        assert_eq!(by_map.fixed(ScoredSteps).map, Some(map.clone()));
        // formed once: a later load with the same recipe reads the saved map
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("gains.json");
        let formed = std::cell::Cell::new(0);
        let compute = || {
            formed.set(formed.get() + 1);
            Ok(diag.shallow_clone())
        };
        let load = |tag: &str| {
            load_or_choose_sum_gains(
                &path,
                &data,
                &added,
                Amplification::Map {
                    tag,
                    compute: &compute,
                },
                12,
                &[1],
                ScoredSteps,
                Device::Cpu,
            )
            .expect("chosen")
        };
        assert_eq!(load("diag").map, Some(map.clone()));
        assert_eq!(load("diag").map, Some(map));
        assert_eq!(formed.get(), 1);
        load("another recipe");
        assert_eq!(formed.get(), 2);
        // a map that cannot be formed is an error, not a choice
        let failing = || Err(SubspaceError::TooFewRows(0));
        let err = load_or_choose_sum_gains(
            &path,
            &data,
            &added,
            Amplification::Map {
                tag: "fails",
                compute: &failing,
            },
            12,
            &[1],
            ScoredSteps,
            Device::Cpu,
        )
        .unwrap_err();
        assert!(err.to_string().contains("fit rows"), "{err}");
    }
}
