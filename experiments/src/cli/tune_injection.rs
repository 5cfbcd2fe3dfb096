//! `experiments tune-injection`: the documented choice of the default injection form. For each
//! built-in world family and each form, the main job's anticipation run (rgb) with the same seeds;
//! a form's score is the enhanced arm's selection score minus the vanilla arm's (the arms'
//! early-stopping score), averaged over seeds, then over the families. The
//! form with the best mean wins (the hand-signal-0 nulls are not part of the score and must be run
//! before a form becomes the default). Only selection scores enter the choice and its table; each run
//! still writes its own report (validation) in its folder. The vanilla arm is trained once per
//! family and shared by the forms' runs. `ridge` is tried once per `--ridge-decays` value, each a
//! candidate of its own; `--hand-signal 0` runs the same candidates in the null worlds (the table
//! then checks the nulls rather than choosing).

use super::run::{run, Modality, Protocol, RunArgs};
use anyhow::{Context, Result};
use clap::Args;
use experiments::fusion::InjectionForm;
use experiments::synth::Family;
use std::path::PathBuf;

#[derive(Args)]
pub struct TuneInjectionArgs {
    /// Injection forms to compare.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "add,gain,affine,matched"
    )]
    pub forms: Vec<InjectionForm>,
    /// The ridge form's weights λ, each tried as a candidate (with `ridge` in --forms).
    #[arg(long, value_delimiter = ',', default_value = "0.01")]
    pub ridge_decays: Vec<f64>,
    /// Hand signal of the built-in worlds: 1 chooses; 0 runs the candidates in the null worlds.
    #[arg(long, default_value_t = 1.0)]
    pub hand_signal: f64,
    /// Built-in world families (seed 0, hand signal 1) the choice is made on.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "layout,gaze")]
    pub worlds: Vec<Family>,
    /// Seeds per arm.
    #[arg(long, default_value_t = 3, value_parser = super::positive)]
    pub seeds: usize,
    /// Output folder: `<family>/<form>/` run folders and `<family>/vanilla/`; a rerun resumes.
    #[arg(long, default_value = "runs/tune-injection")]
    pub out: PathBuf,
    /// Where the models run: cpu, cuda or cuda:N (a CUDA libtorch is needed; README).
    #[arg(long, default_value = "cpu")]
    pub device: common::device::ComputeDevice,
}

/// An injection form and, for `ridge`, its λ.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
struct Candidate {
    form: InjectionForm,
    #[serde(skip_serializing_if = "Option::is_none")]
    ridge_decay: Option<f64>,
}

impl Candidate {
    fn all(args: &TuneInjectionArgs) -> Vec<Candidate> {
        let mut out = Vec::new();
        for &form in &args.forms {
            if form == InjectionForm::Ridge {
                out.extend(args.ridge_decays.iter().map(|&l| Candidate {
                    form,
                    ridge_decay: Some(l),
                }));
            } else {
                out.push(Candidate {
                    form,
                    ridge_decay: None,
                });
            }
        }
        out
    }

    /// The run folder's name: the form's, with λ for `ridge`.
    fn folder(&self) -> String {
        let name = serde_json::to_value(self.form)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_else(|| "form".into());
        match self.ridge_decay {
            Some(l) => format!("{name}-{l}"),
            None => name,
        }
    }

    fn describe(&self) -> String {
        match self.ridge_decay {
            Some(l) => format!("{}, λ = {l}", self.form.describe()),
            None => self.form.describe().into(),
        }
    }
}

/// One candidate on one family: the per-seed selection gains (points).
#[derive(Debug, serde::Serialize)]
struct Trial {
    world: Family,
    #[serde(flatten)]
    candidate: Candidate,
    selection_gains: Vec<f64>,
    mean_selection_gain: f64,
    /// The learned scalars of `gain` (s) and the gates (g; the mean of a per-step or per-channel
    /// gate's entries), per seed.
    learned_gains: Vec<f64>,
    /// ||W||_F of the learned map, per seed (forms with one).
    weight_norms: Vec<f64>,
}

pub fn tune_injection(args: TuneInjectionArgs) -> Result<()> {
    let t0 = std::time::Instant::now();
    let candidates = Candidate::all(&args);
    let mut trials = Vec::new();
    for &world in &args.worlds {
        for &c in &candidates {
            trials.push(trial(&args, world, c)?);
        }
    }
    let score = |c: Candidate| {
        let g: Vec<f64> = trials
            .iter()
            .filter(|t| t.candidate == c)
            .map(|t| t.mean_selection_gain)
            .collect();
        g.iter().sum::<f64>() / g.len().max(1) as f64
    };
    let chosen = candidates
        .iter()
        .copied()
        .max_by(|a, b| score(*a).total_cmp(&score(*b)))
        .context("no form to compare")?;
    let table = table(&args, &trials, chosen, &score, t0.elapsed().as_secs_f64());
    std::fs::create_dir_all(&args.out)?;
    std::fs::write(args.out.join("tune.md"), &table)?;
    let json = serde_json::json!({"trials": trials, "chosen": chosen, "seeds": args.seeds,
        "provenance": experiments::report::provenance(serde_json::Value::Null)});
    std::fs::write(
        args.out.join("tune.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    println!("{table}");
    Ok(())
}

/// One form on one family: the run (the vanilla arm shared by the family's forms) and its
/// selection gains.
fn trial(args: &TuneInjectionArgs, world: Family, candidate: Candidate) -> Result<Trial> {
    let family_dir = args.out.join(world.name());
    let mut r = RunArgs::new(
        Protocol::Anticipation,
        Modality::Rgb,
        family_dir.join(candidate.folder()),
    );
    let form = candidate.form;
    r.world = world;
    r.hand_signal = args.hand_signal;
    r.seeds = args.seeds;
    r.injection = Some(form);
    if let Some(l) = candidate.ridge_decay {
        r.ridge_decay = l;
    }
    r.shared_vanilla = Some(family_dir.join("vanilla"));
    r.device = args.device;
    let label = candidate.folder();
    eprintln!("tune-injection: {} world, {label}", world.name());
    let outcome = run(r).with_context(|| format!("tune-injection: {} / {label}", world.name()))?;
    let gains: Vec<f64> = outcome
        .arms
        .vanilla
        .iter()
        .zip(&outcome.arms.enhanced)
        .map(|(v, e)| 100.0 * (e.state.best_score - v.state.best_score))
        .collect();
    let mean = gains.iter().sum::<f64>() / gains.len().max(1) as f64;
    eprintln!(
        "tune-injection: {} / {label}: selection gain {mean:+.2} points {gains:.2?}",
        world.name()
    );
    Ok(Trial {
        world,
        candidate,
        selection_gains: gains,
        mean_selection_gain: mean,
        learned_gains: outcome
            .arms
            .enhanced
            .iter()
            .filter_map(|e| e.injection_gain)
            .collect(),
        weight_norms: outcome
            .arms
            .enhanced
            .iter()
            .filter_map(|e| e.injection_weight_norm)
            .collect(),
    })
}

/// tune.md: each form's selection gain per family and the choice.
fn table(
    args: &TuneInjectionArgs,
    trials: &[Trial],
    chosen: Candidate,
    score: &dyn Fn(Candidate) -> f64,
    seconds: f64,
) -> String {
    let worlds: Vec<&str> = args.worlds.iter().map(|w| w.name()).collect();
    let mut table = format!(
        "Selection gain = enhanced minus vanilla selection score (the arms' early-stopping score: {}), points, mean over {} seeds; anticipation, rgb, quick preset, built-in worlds (seed 0, hand signal {}; synthetic).\n\n| form | {} | mean over families |\n|---|{}---|\n",
        experiments::arms::RuLstmPreset::quick(rulstm::dataset::Task::Anticipation)
            .selection_description(rulstm::dataset::Task::Anticipation),
        args.seeds,
        args.hand_signal,
        worlds.join(" | "),
        "---|".repeat(worlds.len())
    );
    for c in Candidate::all(args) {
        let cells: Vec<String> = args
            .worlds
            .iter()
            .map(|w| {
                trials
                    .iter()
                    .find(|t| t.candidate == c && t.world == *w)
                    .map(|t| {
                        let mut cell =
                            format!("{:+.2} {:.2?}", t.mean_selection_gain, t.selection_gains);
                        if !t.learned_gains.is_empty() {
                            cell += &format!(
                                ", learned gain or gate (mean of its entries) {:.2?}",
                                t.learned_gains
                            );
                        }
                        if !t.weight_norms.is_empty() {
                            cell += &format!(", ‖W‖ {:.2?}", t.weight_norms);
                        }
                        cell
                    })
                    .unwrap_or_default()
            })
            .collect();
        table += &format!(
            "| {} | {} | {:+.2} |\n",
            c.describe(),
            cells.join(" | "),
            score(c)
        );
    }
    table += &if args.hand_signal == 1.0 {
        format!(
            "\nChosen: {} (best mean over families). The score does not include the hand-signal-0 nulls: run them before making a form the default (docs/runs.md). Wall time {:.0} s.\n",
            chosen.describe(),
            seconds
        )
    } else {
        format!(
            "\nHand signal {}: a null check, no choice (a form's gain here is not the hands' signal). Wall time {:.0} s.\n",
            args.hand_signal, seconds
        )
    };
    table
}
