//! The report of one `experiments run`: what was compared, the paired table, each arm's top-5,
//! Uni-Hand's trajectories and every deviation from the paper's settings.

use super::{top5_table, Comparison, Steps};
use crate::arms::{ArmResults, RuLstmPreset};
use crate::fusion::{Control, HmScaling, InjectionForm};
use crate::unihand_job::TrajectoryTable;
use feature_cache::hm_cache::HmCache;
use hmf::model::UniHandConfig;
use rulstm::dataset::Task;
use std::path::Path;

/// Everything `report.md` shows.
pub struct RunReport<'a> {
    /// "Anticipation, rgb branch".
    pub title: String,
    pub data: &'a Path,
    /// The built-in synthetic world's description, e.g. "`small`, layout family, seed 0" (every
    /// number is then synthetic); `None` for a given data root.
    pub synthetic: Option<String>,
    pub seeds: usize,
    pub preset: &'a RuLstmPreset,
    pub control: Control,
    /// Where the models ran (`--device`).
    pub device: String,
    /// The precision of the matrix products (`--precision`), described.
    pub precision: String,
    pub seconds: f64,
    pub comparison: &'a Comparison,
    pub arms: &'a ArmResults,
    pub step_header: &'a str,
    pub steps: Steps,
    /// None when the HM features came from a given cache.
    pub trajectories: Option<&'a TrajectoryTable>,
    /// How Uni-Hand trained (epochs, thread counts, final loss), described; None with a given
    /// cache.
    pub unihand_training: Option<String>,
    pub deviations: Vec<String>,
    /// The three splits, as `Splits::describe` gives them.
    pub splits: String,
    /// The linear probes on the run's tensors at each reported step.
    pub probes: &'a [crate::probe::ProbeStep],
    /// Top-5 accuracy of the five most frequent fit-part actions on validation (fraction).
    pub class_prior: f64,
    pub injection: InjectionForm,
    /// The arms section (`super::arms::arms_section`; empty without extra arms).
    pub arms_section: String,
    /// How the observed-track arm's features were made, when it ran.
    pub observed_track: Option<String>,
    /// The folds and the in-sample vs cross-fitted trajectories (`run --cross-fit K`).
    pub cross_fit: Option<&'a crate::cross_fit::CrossFitRecord>,
}

impl RunReport<'_> {
    pub fn markdown(&self) -> String {
        let synthetic = match &self.synthetic {
            Some(w) => format!(" (built-in synthetic world, {w}: every number here is synthetic)"),
            None => String::new(),
        };
        let mut lines = vec![
            format!("# {}", self.title),
            String::new(),
            format!("Data root: `{}`{synthetic}.", self.data.display()),
            format!(
                "Splits: {}. Every decision (best epoch, early stopping, probe regularisation) is made on the selection part; validation is only reported.",
                self.splits
            ),
            format!(
                "Seeds: {}. Preset: {}. Control: {}. Device: {}. Products: {}. Wall time: {:.1} s.",
                self.seeds,
                self.preset.name,
                self.control.describe(),
                self.device,
                self.precision,
                self.seconds
            ),
            String::new(),
            "## Top-5 action accuracy, vanilla vs enhanced (validation split)".into(),
            String::new(),
            self.comparison.table.clone(),
            self.comparison.verdict.clone(),
            String::new(),
            probe_section(&self.comparison.rows, self.probes, self.class_prior),
            signal_section(&self.comparison.rows, self.probes, self.injection),
            self.arms_section.clone(),
            "## Vanilla RU-LSTM, verb / noun / action".into(),
            String::new(),
            top5_table(&self.arms.vanilla, self.step_header, self.steps),
            "## Enhanced RU-LSTM (HM latents added to the branch input), verb / noun / action".into(),
            String::new(),
            top5_table(&self.arms.enhanced, self.step_header, self.steps),
        ];
        for (arm, results) in &self.arms.others {
            lines.push(format!(
                "## RU-LSTM, `{}` arm, verb / noun / action: {}",
                arm.name(),
                arm.describe()
            ));
            lines.push(String::new());
            lines.push(top5_table(results, self.step_header, self.steps));
        }
        if let Some(t) = &self.observed_track {
            lines.push(format!("Observed-track features: {t}.\n"));
        }
        lines.extend([
            "## Hand trajectories: Uni-Hand vs baselines (ADE / FDE, normalised canvas units, 95 % CI over windows)".into(),
            String::new(),
            self.trajectories.map(|t| t.markdown()).unwrap_or_else(|| {
                "Not evaluated: the HM features came from a given cache (--cache).\n".into()
            }),
        ]);
        if let Some(u) = &self.unihand_training {
            lines.push(format!("Uni-Hand: {u}.\n"));
        }
        if let Some(c) = self.cross_fit {
            lines.extend(["## Cross-fitting".into(), String::new(), c.markdown()]);
        }
        lines.extend([
            "## Deviations from the paper's settings".into(),
            String::new(),
        ]);
        lines.extend(self.deviations.iter().map(|d| format!("- {d}")));
        lines.join("\n") + "\n"
    }
}

/// Every way a run departs from the paper's settings: the preset's, the HM scaling, the injection,
/// Uni-Hand's (or the given cache's) and the selection protocol.
pub fn deviations(
    preset: &RuLstmPreset,
    task: Task,
    scaling: HmScaling,
    injection: InjectionForm,
    ridge_decay: f64,
    unihand: Option<&UniHandConfig>,
    cache: &HmCache,
) -> Vec<String> {
    let mut out = preset.deviations(task);
    match scaling {
        HmScaling::Raw => {}
        HmScaling::Centred => out.push("HM features centred per channel (training-split mean removed, scale kept) before the addition (the paper adds them raw)".into()),
        HmScaling::Standardised => out.push("HM features standardised per channel with training-split statistics before the addition (the paper adds them raw)".into()),
    }
    if injection != InjectionForm::Add {
        out.push(format!(
            "HM features enter the enhanced branch as {}{} (the paper's x + a)",
            injection.describe(),
            if injection == InjectionForm::Ridge {
                format!(", λ = {ridge_decay}")
            } else {
                String::new()
            }
        ));
    }
    match unihand {
        Some(c) => {
            if c.ablation.respaced_sampling {
                out.push("Uni-Hand sampled (both branches) with the posterior respaced over the visited timesteps, not the public code's one-step posterior".into());
            }
            out.push(unihand_settings(c));
        }
        None => out.push(format!(
            "HM features from the given cache {} (its meta: {})",
            cache.dir.display(),
            serde_json::to_string(&cache.meta.unihand_config).unwrap_or_default()
        )),
    }
    out.push("best epoch and early stopping decided on a selection part carved from the training videos, validation only reported (the reference selects and reports on validation)".into());
    out
}

fn unihand_settings(c: &UniHandConfig) -> String {
    let conditioned = if c.ablation.visit_training {
        "the sampler's visits"
    } else {
        "t = T - 1"
    };
    let motion = if c.ablation.sampled_motion {
        "EMF's sampled forecast"
    } else {
        "EMF's x0 at its own t (public form)"
    };
    format!(
        "Uni-Hand preset `{}` (latent {}, EMF {} layers, HMF {} EAM layers, d_state {}, HMF gap {}, {} epochs x {:?} windows, lr {}, anchored waypoints {}, trajectory terms x {}; egomotion scale {:?}, displacement scale {:?}, forecast fraction {} at {}, HMF conditioned on {}, rollout training {}); visual input: the data root's rgb features instead of GLIP",
        c.preset, c.latent, c.emf_layers, c.hmf_layers, c.d_state, c.hmf_gap, c.recipe.epochs,
        c.recipe.max_windows_per_epoch, c.recipe.lr, c.ablation.anchored_waypoints,
        c.recipe.loss.trajectory, c.ablation.egomotion_scale, c.ablation.displacement_scale, c.ablation.forecast_fraction,
        conditioned, motion, c.ablation.rollout_training
    )
}

/// The baseline's strength: vanilla against a linear probe on the same features, step by step.
fn probe_section(
    rows: &[super::ComparisonRow],
    probes: &[crate::probe::ProbeStep],
    class_prior: f64,
) -> String {
    if probes.is_empty() {
        return String::new();
    }
    let mut out = String::from(
        "## Baseline strength: vanilla vs a linear probe on the same features (validation split)\n\n\
         The probe: multinomial logistic regression on the branch's feature at the step's frame, fitted on the fit part, L2 weight chosen on the selection part.\n\n\
         | step | probe top-5 (%) | probe L2 | vanilla top-5 (%) | vanilla - probe (points) |\n|---|---|---|---|---|\n",
    );
    let mut within = 0;
    let mut compared = 0;
    for r in rows {
        let Some(p) = probes.iter().find(|p| (p.time_s - r.step).abs() < 1e-9) else {
            continue;
        };
        let gap = r.vanilla_mean - 100.0 * p.top5_accuracy;
        compared += 1;
        if gap >= -1.0 {
            within += 1;
        }
        out += &format!(
            "| {:.2} | {:.2} | {} | {:.2} | {:+.2} |\n",
            r.step,
            100.0 * p.top5_accuracy,
            p.l2,
            r.vanilla_mean,
            gap
        );
    }
    out += &format!(
        "\nVanilla is within 1 point of the probe or above at {within} of {compared} steps. The class prior (the five most frequent fit-part actions) scores {:.2} % top-5 on validation.\n",
        100.0 * class_prior
    );
    out
}

/// Where the hand signal goes, step by step: what a linear reader gets from the HM features
/// concatenated to the branch's features, what is left once they are added (x + a), and the
/// RU-LSTM's gain; the last column is the share of the concatenated probe's gain that reaches
/// the recogniser (where that gain's interval lies above 0). The probe's gains get Holm's
/// adjustment over the steps as the RU-LSTM's do, and the verdict line says at which steps both
/// hold and how much of the probe's gain the recogniser keeps there.
fn signal_section(
    rows: &[super::ComparisonRow],
    probes: &[crate::probe::ProbeStep],
    injection: InjectionForm,
) -> String {
    let paired: Vec<_> = rows
        .iter()
        .filter_map(|r| {
            probes
                .iter()
                .find(|p| (p.time_s - r.step).abs() < 1e-9)
                .map(|p| (r, p))
        })
        .collect();
    if paired.is_empty() {
        return String::new();
    }
    // a step whose clips never differ has no p (all-zero differences): it carries nothing
    let probe_p: Vec<f64> = paired
        .iter()
        .map(|(_, p)| {
            let c = &p.concatenated_gain;
            if c.p.is_finite() && c.mean > 0.0 {
                c.p
            } else {
                1.0
            }
        })
        .collect();
    let probe_holm = crate::stats::holm(&probe_p);
    let mut out = format!(
        "## Where the hand signal goes: probe gains and the RU-LSTM gain (validation split)\n\n\
         Gains over the features-only probe, paired over validation clips (95 % t interval; Holm over the steps, for a gain above 0): the HM features concatenated ([x, a], their scale chosen on the selection part) and added (x + a, the enhanced arm's input with this run's scaling). The RU-LSTM gain is enhanced minus vanilla over seeds ({}); the last column is its share of the concatenated probe's gain.\n\n\
         | step | features probe (%) | concatenated gain | its Holm p | added gain | RU-LSTM gain | p (Holm) | RU-LSTM / concatenated |\n|---|---|---|---|---|---|---|---|\n",
        injection.describe()
    );
    let ci = |m: f64, (lo, hi): (f64, f64)| format!("{m:+.2} [{lo:+.2}, {hi:+.2}]");
    let (mut carried, mut kept, mut least_share) = (Vec::new(), Vec::new(), f64::INFINITY);
    for ((r, p), &holm) in paired.iter().zip(&probe_holm) {
        let c = &p.concatenated_gain;
        let share = if c.ci95.0 > 0.0 {
            format!("{:.0} %", 100.0 * r.diff_mean / c.mean)
        } else {
            "(no gain to share)".into()
        };
        if holm < 0.05 {
            carried.push(format!("{}", r.step));
            if r.p_holm < 0.05 && r.diff_mean > 0.0 {
                kept.push(format!("{}", r.step));
            }
            least_share = least_share.min(100.0 * r.diff_mean / c.mean);
        }
        out += &format!(
            "| {:.3} | {:.2} | {} | {:.3} | {} | {} | {:.3} | {} |\n",
            r.step,
            100.0 * p.top5_accuracy,
            ci(c.mean, c.ci95),
            holm,
            ci(p.added_gain.mean, p.added_gain.ci95),
            ci(r.diff_mean, r.diff_ci95),
            r.p_holm,
            share
        );
    }
    out += &if carried.is_empty() {
        "\nThe concatenated probe's gain is significant after Holm at no step: the HM features carry nothing a linear reader finds here.\n".to_string()
    } else {
        format!(
            "\nThe concatenated probe's gain is significant after Holm at {} of {} steps ({} s); the RU-LSTM gain is significant after Holm at {} of them ({}), and at those {} steps it keeps at least {least_share:.0} % of the probe's gain.\n",
            carried.len(),
            paired.len(),
            carried.join(", "),
            kept.len(),
            if kept.is_empty() { "none".to_string() } else { format!("{} s", kept.join(", ")) },
            carried.len(),
        )
    };
    out + "\n"
}
