//! The additive fusion's input: the cached HM features of a split's sequences, how they are
//! scaled before the addition x + a, and the controls that permute them.

pub mod subspace;

use feature_cache::hm_cache::HmCache;
use rulstm::dataset::{SequenceSet, Task};
use tch::{Kind, Tensor};

/// Errors of reading a cache's features for a split's sequences.
#[derive(Debug, thiserror::Error)]
pub enum FusionError {
    #[error(transparent)]
    Cache(#[from] feature_cache::hm_cache::CacheError),
    /// The cache's width or steps do not fit the sequences.
    #[error("{0}")]
    Mismatch(String),
}

/// How the HM features enter the addition x + a.
#[derive(Clone, Copy, PartialEq, Eq, Debug, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum HmScaling {
    /// As cached (the paper's fusion).
    Raw,
    /// Minus the training split's per-channel mean, scale kept. The latents' mean is a constant
    /// offset that the branch's input dropout turns into training-only noise (variance
    /// mean^2 p / (1 - p) per channel); measured on `small`: raw features made the enhanced arm
    /// significantly worse where the hands carry nothing, centred ones do not (docs/runs.md).
    Centred,
    /// Centred and divided by the training split's per-channel standard deviation.
    Standardised,
}

/// How the enhanced branch adds the HM features a to its input x: every form is additive in the
/// branch input (the paper's fusion is `add`).
#[derive(Clone, Copy, PartialEq, Eq, Debug, Default, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum InjectionForm {
    /// x + a, a scaled by `HmScaling` (the paper's fusion).
    #[default]
    Add,
    /// x + s a with a learned scalar gain s (initialised to 1), trained with the branch.
    Gain,
    /// x + W a + b, a learned linear map (default initialisation), trained with the branch.
    Affine,
    /// x + W a, W initialised to diag(sd(x_c) / sd(a_c)) over the fit part, so each channel of
    /// W a starts with the variance of the feature channel it joins; W is trained with the branch.
    Matched,
    /// x + W (s ⊙ a), s = sd(x_c) / sd(a_c) over the fit part (fixed), W initialised to 0: the
    /// branch starts as vanilla and learns W, whose gradient sees a at the features' scale.
    Gated,
    /// `gated` with a ridge prior on W: (λ / 2) ||W||² joins the training loss (weight decay λ
    /// on W alone, `--ridge-decay`), so latents that carry nothing leave W near 0.
    Ridge,
    /// x + g (s ⊙ a), s = sd(x) / sd(a) over the fit part (fixed), one learned scalar g from 0:
    /// a single parameter, whose gradient averages over every channel.
    Gate,
    /// `gate` with one g per sequence step (T scalars, each from 0).
    GateSteps,
    /// `gate` with one g per feature channel (F scalars, each from 0): a diagonal map.
    GateChannels,
    /// `gate` plus one deviation per channel, x + (g + d) ⊙ (s a), all from 0: the shared part
    /// learns as fast as `gate`'s scalar, the deviations let channels differ.
    GateShared,
    /// x + a + g (s ⊙ a): the paper's sum plus `gate`'s scalar from 0 on a at the features'
    /// scale; the branch starts as x + a.
    AddGate,
    /// `add-gate` with one g per sequence step: x + a + g_t (s ⊙ a_t), each from 0.
    AddGateSteps,
    /// x + a + γ_t (s ⊙ a_t) with fixed gains γ_t, each chosen before training on the selection
    /// part by a linear probe of the step's input (`probe::sum_gains`; 0 unless a gain helps it).
    AddProbeSteps,
    /// x + a + γ (s ⊙ a) with one fixed gain γ at every step, chosen as `add-probe-steps`' are
    /// but on the mean over the arms' scored steps.
    AddProbe,
    /// `add-probe` with one scalar scale s̄ = sqrt(Σ var(x_c) / Σ var(a_c)) in place of the
    /// per-channel s: a is amplified as it is, its quiet channels no more than its loud ones.
    AddProbeUniform,
    /// x + a + γ (a M), γ chosen as `add-probe`'s; M (fixed, [`subspace::subspace_map`]) writes
    /// the latents' k most discriminative directions into the k directions where the features
    /// vary least, so the amplified latents do not overlay the features' own signal.
    AddProbeSubspace,
    /// `add-probe-subspace` with each routed direction as loud as the features' average
    /// direction at γ = 1 (`subspace::Loudness::PerDirection`), F / k times quieter.
    AddProbeSubspaceMatched,
    /// `add-probe-subspace-matched` with every direction routed (k = min(A, F)): γ s̄ a R with R
    /// a rotation taking the latents' directions, most discriminative first, onto the features'
    /// directions, quietest first. a R has a's own spectrum at `add-probe-uniform`'s scale s̄.
    AddProbeRotated,
    /// x + a + γ_t (s̄ a_t), s̄ as `add-probe-uniform`'s: γ_t chosen at each scored step by a
    /// probe of the running mean of the input over steps 0..t (the recogniser reads the
    /// sequence, not one step), then made non-increasing over the steps.
    AddProbeRunning,
}

/// What a probe-chosen form adds on top of x + a, fixed before training: γ_t (s ⊙ a_t), or
/// γ_t (a_t M) with `map` M [A, F] (row-major) for `add-probe-subspace`.
#[derive(Debug, Clone, PartialEq)]
pub struct FixedSum {
    pub gains: Vec<f32>,
    pub map: Option<Vec<f32>>,
}

/// The ridge form's weight λ on ||W||² / 2 unless `--ridge-decay` says otherwise.
pub const RIDGE_DECAY: f64 = 1e-2;

impl InjectionForm {
    /// Whether the branch adds with gains chosen on the selection part before training.
    pub fn probe_chosen(self) -> bool {
        matches!(
            self,
            InjectionForm::AddProbeSteps
                | InjectionForm::AddProbe
                | InjectionForm::AddProbeUniform
                | InjectionForm::AddProbeSubspace
                | InjectionForm::AddProbeSubspaceMatched
                | InjectionForm::AddProbeRotated
                | InjectionForm::AddProbeRunning
        )
    }

    /// How loud the routed latents are, for the forms with a fixed map.
    pub fn routed_loudness(self) -> Option<subspace::Loudness> {
        match self {
            InjectionForm::AddProbeSubspace => Some(subspace::Loudness::Total),
            InjectionForm::AddProbeSubspaceMatched | InjectionForm::AddProbeRotated => {
                Some(subspace::Loudness::PerDirection)
            }
            _ => None,
        }
    }

    /// How many directions the forms with a fixed map route: every one for `add-probe-rotated`.
    pub fn routed_directions(self, features: &Tensor, added: &Tensor) -> usize {
        match self {
            InjectionForm::AddProbeRotated => features.size()[2].min(added.size()[2]) as usize,
            _ => subspace::ROUTED_DIRECTIONS,
        }
    }

    /// The fixed scale s the forms with a fixed gain or gate multiply a by, per channel:
    /// sd(x_c) / sd(a_c) ([`matched_scale`]), or for `add-probe-uniform` one ratio for every
    /// channel ([`uniform_scale`]).
    pub fn fixed_scale(self, features: &Tensor, added: &Tensor) -> Vec<f32> {
        match self {
            InjectionForm::AddProbeUniform | InjectionForm::AddProbeRunning => {
                uniform_scale(features, added)
            }
            _ => matched_scale(features, added),
        }
    }

    pub fn describe(self) -> &'static str {
        match self {
            InjectionForm::Add => "x + a",
            InjectionForm::Gain => "x + s a (learned scalar s, initialised to 1)",
            InjectionForm::Affine => "x + W a + b (learned, default initialisation)",
            InjectionForm::Matched => {
                "x + W a (learned, W initialised to diag(sd(x) / sd(a)) per channel on the fit part)"
            }
            InjectionForm::Gated => {
                "x + W (s a) (s = sd(x) / sd(a) per channel on the fit part, fixed; W learned from 0)"
            }
            InjectionForm::Ridge => {
                "x + W (s a) (as gated, with a ridge penalty (λ / 2) ||W||² in the training loss)"
            }
            InjectionForm::Gate => {
                "x + g (s a) (s = sd(x) / sd(a) per channel on the fit part, fixed; a scalar g learned from 0)"
            }
            InjectionForm::GateSteps => {
                "x + g_t (s a) (s fixed as in gate; one g per sequence step t, learned from 0)"
            }
            InjectionForm::GateChannels => {
                "x + g ⊙ (s a) (s fixed as in gate; one g per feature channel, learned from 0)"
            }
            InjectionForm::GateShared => {
                "x + (g + d) ⊙ (s a) (s fixed as in gate; a shared scalar g and per-channel deviations d, learned from 0)"
            }
            InjectionForm::AddGate => {
                "x + a + g (s a) (the paper's sum, plus a scalar g learned from 0 on a rescaled by s = sd(x) / sd(a) per channel, fixed)"
            }
            InjectionForm::AddGateSteps => {
                "x + a + g_t (s a) (the paper's sum, plus one g per sequence step t learned from 0; s fixed as in add-gate)"
            }
            InjectionForm::AddProbeSteps => {
                "x + a + γ_t (s a) (the paper's sum, plus one fixed gain per sequence step t, chosen on the selection part by a linear probe of the step's input; s fixed as in add-gate)"
            }
            InjectionForm::AddProbe => {
                "x + a + γ (s a) (the paper's sum, plus one fixed gain at every step, chosen on the selection part by linear probes of the steps' inputs; s fixed as in add-gate)"
            }
            InjectionForm::AddProbeUniform => {
                "x + a + γ (s a) (as add-probe, with one scalar s = sqrt(Σ var(x_c) / Σ var(a_c)) over the fit part for every channel)"
            }
            InjectionForm::AddProbeSubspace => {
                "x + a + γ (a M) (as add-probe, with a fixed map M writing the latents' 8 most discriminative directions into the features' 8 quietest, on the fit part)"
            }
            InjectionForm::AddProbeSubspaceMatched => {
                "x + a + γ (a M) (as add-probe-subspace, each routed direction as loud as the features' average direction at γ = 1)"
            }
            InjectionForm::AddProbeRotated => {
                "x + a + γ (a M) (as add-probe-subspace-matched with every direction routed: a rotated so that its most discriminative directions meet the features' quietest, at add-probe-uniform's scale)"
            }
            InjectionForm::AddProbeRunning => {
                "x + a + γ_t (s a) (s as add-probe-uniform's; γ_t chosen on the selection part by a linear probe of the running mean of the input over steps 0..t, then made non-increasing over the steps)"
            }
        }
    }

    /// The branch's learned injection for this form (none for `add`: the sum is formed before
    /// training). `features` and `added` are the fit part's [N, T, F] and [N, T, A];
    /// `ridge_decay` is the ridge form's λ; `sum_gains` what the probe-chosen forms add, chosen
    /// before training (`None` for those forms: the caller has not chosen it).
    pub fn branch_injection(
        self,
        features: &Tensor,
        added: &Tensor,
        ridge_decay: f64,
        sum_gains: Option<&FixedSum>,
    ) -> Option<rulstm::branch::Injection> {
        use rulstm::branch::Injection;
        match self {
            InjectionForm::Add => None,
            InjectionForm::Gain => Some(Injection::Gain),
            InjectionForm::Affine => Some(Injection::Affine {
                from: added.size()[2] as usize,
            }),
            InjectionForm::Matched => Some(Injection::Matched {
                scale: matched_scale(features, added),
            }),
            InjectionForm::Gated => Some(Injection::Gated {
                scale: matched_scale(features, added),
            }),
            InjectionForm::Gate => Some(Injection::Gate {
                scale: matched_scale(features, added),
            }),
            InjectionForm::GateSteps => Some(Injection::GateSteps {
                scale: matched_scale(features, added),
                steps: added.size()[1] as usize,
            }),
            InjectionForm::GateChannels => Some(Injection::GateChannels {
                scale: matched_scale(features, added),
            }),
            InjectionForm::GateShared => Some(Injection::GateShared {
                scale: matched_scale(features, added),
            }),
            InjectionForm::AddGate => Some(Injection::AddGate {
                scale: matched_scale(features, added),
            }),
            InjectionForm::AddGateSteps => Some(Injection::AddGateSteps {
                scale: matched_scale(features, added),
                steps: added.size()[1] as usize,
            }),
            InjectionForm::AddProbeSteps
            | InjectionForm::AddProbe
            | InjectionForm::AddProbeUniform
            | InjectionForm::AddProbeRunning => sum_gains.map(|g| Injection::AddFixedSteps {
                scale: self.fixed_scale(features, added),
                gains: g.gains.clone(),
            }),
            InjectionForm::AddProbeSubspace
            | InjectionForm::AddProbeSubspaceMatched
            | InjectionForm::AddProbeRotated => sum_gains.and_then(|g| {
                g.map.as_ref().map(|map| Injection::AddFixedMap {
                    from: added.size()[2] as usize,
                    map: map.clone(),
                    gains: g.gains.clone(),
                })
            }),
            InjectionForm::Ridge => Some(Injection::Ridge {
                scale: matched_scale(features, added),
                decay: ridge_decay,
            }),
        }
    }
}

/// Per channel, sd(x_c) / sd(a_c): x over every step of the fit part, a over its valid steps
/// (steps without a usable hand are zeros and stay out of the statistics).
pub fn matched_scale(features: &Tensor, added: &Tensor) -> Vec<f32> {
    let (_, _, sd_x) = valid_rows_stats(features, false);
    let (_, _, sd_a) = valid_rows_stats(added, true);
    sd_x.iter().zip(&sd_a).map(|(x, a)| x / a).collect()
}

/// One ratio for every channel, sqrt(Σ_c var(x_c) / Σ_c var(a_c)), the statistics as
/// [`matched_scale`]'s: the ratio of the features' and the latents' total spread.
pub fn uniform_scale(features: &Tensor, added: &Tensor) -> Vec<f32> {
    let (_, _, sd_x) = valid_rows_stats(features, false);
    let (_, _, sd_a) = valid_rows_stats(added, true);
    let var = |sd: &[f32]| sd.iter().map(|s| (*s as f64).powi(2)).sum::<f64>();
    let ratio = (var(&sd_x) / var(&sd_a)).sqrt() as f32;
    vec![ratio; sd_a.len()]
}

/// (rows, mean, sd) per channel of a [N, T, d] tensor's rows (only rows not all zero with
/// `valid_only`); sd is clamped away from 0.
fn valid_rows_stats(t: &Tensor, valid_only: bool) -> (i64, Vec<f32>, Vec<f32>) {
    let d = t.size()[2];
    let flat = t.reshape([-1, d]);
    let rows = if valid_only {
        let valid = flat.abs().sum_dim_intlist(-1, false, Kind::Float).gt(0.0);
        flat.index_select(0, &valid.nonzero().squeeze_dim(1))
    } else {
        flat
    };
    let n = rows.size()[0];
    if n < 2 {
        return (n, vec![0.0; d as usize], vec![1.0; d as usize]);
    }
    let mean = Vec::<f32>::try_from(rows.mean_dim(0, false, Kind::Float)).expect("f32");
    let sd = Vec::<f32>::try_from(rows.std_dim(0, true, false).clamp_min(1e-6)).expect("f32");
    (n, mean, sd)
}

/// Controls: runs where a real gain must vanish or survive (the negative control world is
/// `--hand-signal 0`).
#[derive(Clone, Copy, PartialEq, Eq, Debug, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Control {
    /// The plain comparison.
    None,
    /// HM features permuted across clips (within each split): a gain must vanish.
    ShuffledCache,
    /// Uni-Hand sees no visual features: a gain from hands and head must survive.
    HandsOnly,
}

impl Control {
    /// The report's words for the control.
    pub fn describe(self) -> &'static str {
        match self {
            Control::None => "none",
            Control::ShuffledCache => {
                "shuffled cache (HM features permuted across clips; a real gain must vanish)"
            }
            Control::HandsOnly => {
                "hands-only Uni-Hand (no visual input; a gain from hands and head must survive)"
            }
        }
    }
}

/// The HM features added to each split's sequences, [N, T, d] (zeros at invalid steps), after
/// scaling and the control.
pub struct AddedFeatures {
    /// The fit part of the training split.
    pub train: Tensor,
    /// The selection part of the training split.
    pub selection: Tensor,
    pub val: Tensor,
    pub scaling: HmScaling,
}

impl AddedFeatures {
    /// Reads the cache for the three splits, scales with the fit part's statistics and applies
    /// the shuffled-cache control.
    pub fn prepare(
        cache: &HmCache,
        sets: [&SequenceSet; 3],
        task: Task,
        scaling: HmScaling,
        control: Control,
    ) -> Result<Self, FusionError> {
        let [t, s, v] = sets;
        let raw = [
            added_features(cache, t, task)?,
            added_features(cache, s, task)?,
            added_features(cache, v, task)?,
        ];
        Ok(Self::from_raw(raw, scaling, control))
    }

    /// [`AddedFeatures::prepare`] with the fit part cross-fitted (the `cross_fit` module): a
    /// fit clip's features come from its fold's cache (`caches[f]` for fold f), mapped by
    /// `align(f, rows)` when given; selection and validation clips' from `full`, or with
    /// `eval_from_folds` from their fold's as well. `fold_of` gives every video's fold. Scaled
    /// with the cross-fitted fit part's statistics.
    #[allow(clippy::too_many_arguments)]
    pub fn prepare_cross_fitted(
        full: &HmCache,
        caches: &[HmCache],
        fold_of: &dyn Fn(&str) -> Option<usize>,
        (eval_from_folds, align): (bool, Option<&dyn Fn(usize, &Tensor) -> Tensor>),
        sets: [&SequenceSet; 3],
        task: Task,
        scaling: HmScaling,
        control: Control,
    ) -> Result<Self, FusionError> {
        let by_fold = |video: &str| {
            fold_of(video).and_then(|f| caches.get(f)).ok_or_else(|| {
                FusionError::Mismatch(format!("cross-fitting: video `{video}` is in no fold"))
            })
        };
        let eval = |set: &SequenceSet| match eval_from_folds {
            true => added_features_by(full, set, task, &by_fold),
            false => added_features(full, set, task),
        };
        let [t, s, v] = sets;
        let mut fit = added_features_by(full, t, task, &by_fold)?;
        if let Some(align) = align {
            for f in 0..caches.len() {
                let rows: Vec<i64> = (0..t.len() as i64)
                    .filter(|&i| fold_of(&t.videos[i as usize]) == Some(f))
                    .collect();
                if !rows.is_empty() {
                    let rows = Tensor::from_slice(&rows);
                    fit = fit.index_copy(0, &rows, &align(f, &fit.index_select(0, &rows)));
                }
            }
        }
        let raw = [fit, eval(s)?, eval(v)?];
        Ok(Self::from_raw(raw, scaling, control))
    }

    fn from_raw(raw: [Tensor; 3], scaling: HmScaling, control: Control) -> Self {
        let [mut t, mut s, mut v] = match scaling {
            HmScaling::Raw => raw,
            HmScaling::Centred | HmScaling::Standardised => {
                let standardise = scaling == HmScaling::Standardised;
                let (rescaled, mean, std) = rescaled(&raw[0], &raw, standardise);
                if standardise {
                    eprintln!(
                        "HM features standardised per channel (fit part): mean channel std before {:.4}",
                        std.iter().sum::<f32>() / std.len().max(1) as f32
                    );
                } else {
                    eprintln!(
                        "HM features centred per channel (fit part): norm of the removed mean {:.4}",
                        mean.iter().map(|m| m * m).sum::<f32>().sqrt()
                    );
                }
                rescaled
            }
        };
        if control == Control::ShuffledCache {
            (t, s, v) = (shuffled(&t, 11), shuffled(&s, 13), shuffled(&v, 12));
        }
        AddedFeatures {
            train: t,
            selection: s,
            val: v,
            scaling,
        }
    }
}

/// Standardises added features per channel with the **training** split's statistics (mean and
/// standard deviation over its valid steps), so the HM features enter the additive fusion at
/// the scale of the branch's own features whatever the latents' scale; steps without a usable
/// hand stay zero. Returns the two sets and the (mean, std) per channel.
pub fn standardised(train: &Tensor, val: &Tensor) -> (Tensor, Tensor, Vec<f32>, Vec<f32>) {
    let ([t, v], mean, std) = rescaled(train, &[train.shallow_clone(), val.shallow_clone()], true);
    (t, v, mean, std)
}

/// Removes the **training** split's per-channel mean (over its valid steps) from the added
/// features and keeps their scale. Why: the latents' mean is a constant offset, and the branch's
/// input dropout multiplies it by a Bernoulli mask, so during training it becomes noise of
/// variance mean^2 p / (1 - p) per channel that the evaluation never sees. Steps without a usable
/// hand stay zero. Returns the two sets and the (mean, std) per channel.
pub fn centred(train: &Tensor, val: &Tensor) -> (Tensor, Tensor, Vec<f32>, Vec<f32>) {
    let ([t, v], mean, std) = rescaled(train, &[train.shallow_clone(), val.shallow_clone()], false);
    (t, v, mean, std)
}

/// Each of `sets` with `train`'s per-channel mean over its valid steps removed (and divided by
/// its std with `scale`); steps without a usable hand stay zero. Also returns (mean, std).
fn rescaled<const N: usize>(
    train: &Tensor,
    sets: &[Tensor; N],
    scale: bool,
) -> ([Tensor; N], Vec<f32>, Vec<f32>) {
    let d = train.size()[2];
    let (_, mean, std) = valid_rows_stats(train, true);
    let (mean, std) = (Tensor::from_slice(&mean), Tensor::from_slice(&std));
    let divisor = if scale {
        std.shallow_clone()
    } else {
        Tensor::ones([d], (Kind::Float, tch::Device::Cpu))
    };
    let apply = |a: &Tensor| {
        let keep = a
            .abs()
            .sum_dim_intlist(-1, true, Kind::Float)
            .gt(0.0)
            .to_kind(Kind::Float);
        ((a - &mean) / &divisor) * keep
    };
    (
        std::array::from_fn(|i| apply(&sets[i])),
        Vec::<f32>::try_from(&mean).expect("f32"),
        Vec::<f32>::try_from(&std).expect("f32"),
    )
}

/// The added features with their clips permuted (the shuffled-cache control): every clip gets
/// another clip's HM features, so what they carry about *this* clip is gone.
pub fn shuffled(added: &Tensor, seed: u64) -> Tensor {
    use rand::seq::SliceRandom;
    use rand::SeedableRng;
    let n = added.size()[0];
    let mut perm: Vec<i64> = (0..n).collect();
    perm.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
    added.index_select(0, &Tensor::from_slice(&perm))
}

/// The cached features of a set's sequences as an added tensor [N, T, d] (zeros where a step is
/// invalid), for the task's steps. Fails fast on a missing clip or a width mismatch.
pub fn added_features(
    cache: &HmCache,
    set: &SequenceSet,
    task: Task,
) -> Result<Tensor, FusionError> {
    added_features_by(cache, set, task, &|_| Ok(cache))
}

/// [`added_features`] reading each clip from the cache `pick` gives for its video; `cache`'s
/// meta (width, steps) must hold for all of them.
fn added_features_by<'c>(
    cache: &HmCache,
    set: &SequenceSet,
    task: Task,
    pick: &dyn Fn(&str) -> Result<&'c HmCache, FusionError>,
) -> Result<Tensor, FusionError> {
    let d = cache.meta.dim;
    if d != set.dim() {
        return Err(FusionError::Mismatch(format!(
            "{}: cache width {d} does not match the {} branch features' width {}",
            cache.dir.display(),
            set.split,
            set.dim()
        )));
    }
    let (prefix, t) = match task {
        Task::Anticipation => ("anticipation", 14usize),
        Task::EarlyRecognition => ("early recognition", 8),
    };
    let from = cache
        .meta
        .steps
        .iter()
        .position(|n| n.starts_with(prefix))
        .filter(|_| {
            cache
                .meta
                .steps
                .iter()
                .filter(|n| n.starts_with(prefix))
                .count()
                == t
        });
    let Some(from) = from else {
        return Err(FusionError::Mismatch(format!("{}: the cache holds no {prefix} steps (its steps: {}); build it with --steps all or --steps {}", cache.dir.display(), cache.meta.steps.len(), prefix.replace(' ', "-"))));
    };
    let mut out = vec![0f32; set.len() * t * d];
    for (i, (id, video)) in set.ids.iter().zip(&set.videos).enumerate() {
        let source = pick(video)?;
        if source.meta.dim != d || source.meta.steps != cache.meta.steps {
            return Err(FusionError::Mismatch(format!(
                "{}: its width or steps differ from {}'s",
                source.dir.display(),
                cache.dir.display()
            )));
        }
        let c = source.get(id)?;
        for s in 0..t {
            if c.valid(from + s) {
                out[(i * t + s) * d..(i * t + s + 1) * d]
                    .copy_from_slice(&c.features[(from + s) * d..(from + s + 1) * d]);
            }
        }
    }
    Ok(Tensor::from_slice(&out).view([set.len() as i64, t as i64, d as i64]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centring_removes_the_training_mean_of_valid_steps_and_keeps_scale_and_gaps() {
        // [2 clips, 2 steps, 2 channels]; the last step of clip 1 has no usable hand (zeros)
        let train = Tensor::from_slice(&[1f32, 10., 3., 14., 5., 12., 0., 0.]).view([2, 2, 2]);
        let val = Tensor::from_slice(&[4f32, 13., 0., 0.]).view([1, 2, 2]);
        let (t, v, mean, _) = centred(&train, &val);
        assert_eq!(mean, vec![3.0, 12.0]);
        assert_eq!(
            Vec::<f32>::try_from(t.reshape([-1])).unwrap(),
            vec![-2., -2., 0., 2., 2., 0., 0., 0.]
        );
        assert_eq!(
            Vec::<f32>::try_from(v.reshape([-1])).unwrap(),
            vec![1., 1., 0., 0.]
        );
        let (ts, _, _, std) = standardised(&train, &val);
        assert!((std[0] - 2.0).abs() < 1e-6 && (std[1] - 2.0).abs() < 1e-6);
        assert_eq!(
            Vec::<f32>::try_from(ts.reshape([-1])).unwrap(),
            vec![-1., -1., 0., 1., 1., 0., 0., 0.]
        );
    }

    #[test]
    fn the_uniform_scale_is_the_ratio_of_total_spreads_and_the_matched_one_per_channel() {
        // [2 clips, 2 steps, 2 channels]; the latents of clip 1's last step are zeros (no usable
        // hand) and stay out of their statistics
        let xs = [[0f32, 0.], [2., 4.], [4., 0.], [6., 4.]];
        let av = [[1f32, 2.], [3., 6.], [5., 10.]];
        let x = Tensor::from_slice(xs.as_flattened()).view([2, 2, 2]);
        let a = Tensor::from_slice(&[av.as_flattened(), &[0., 0.]].concat()).view([2, 2, 2]);
        let sd = |rows: &[[f32; 2]], c: usize| {
            let n = rows.len() as f32;
            let m = rows.iter().map(|r| r[c]).sum::<f32>() / n;
            (rows.iter().map(|r| (r[c] - m).powi(2)).sum::<f32>() / (n - 1.0)).sqrt()
        };
        let (sx, sa) = ([sd(&xs, 0), sd(&xs, 1)], [sd(&av, 0), sd(&av, 1)]);
        let matched = matched_scale(&x, &a);
        for c in 0..2 {
            assert!((matched[c] - sx[c] / sa[c]).abs() < 1e-6);
        }
        let total = ((sx[0].powi(2) + sx[1].powi(2)) / (sa[0].powi(2) + sa[1].powi(2))).sqrt();
        let uniform = uniform_scale(&x, &a);
        assert_eq!(uniform.len(), 2);
        assert!(
            uniform.iter().all(|u| (u - total).abs() < 1e-6),
            "{uniform:?} against {total}"
        );
        assert_eq!(
            InjectionForm::AddProbeUniform.fixed_scale(&x, &a),
            uniform_scale(&x, &a)
        );
        assert_eq!(InjectionForm::AddProbe.fixed_scale(&x, &a), matched);
        assert_eq!(InjectionForm::AddProbeRunning.fixed_scale(&x, &a), uniform);
    }
}
