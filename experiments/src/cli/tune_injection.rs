//! `experiments tune-injection`: the documented choice of the default injection form. For each
//! built-in world family and each form, the main job's anticipation run (rgb) with the same seeds;
//! a form's score is the enhanced arm's selection score minus the vanilla arm's (top-5 action on
//! the selection part at the selection step), averaged over seeds, then over the families. The
//! form with the best mean wins (the hand-signal-0 nulls are not part of the score and must be run
//! before a form becomes the default). Only selection scores enter the choice and its table; each run
//! still writes its own report (validation) in its folder. The vanilla arm is trained once per
//! family and shared by the forms' runs.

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

/// One form on one family: the per-seed selection gains (points).
#[derive(Debug, serde::Serialize)]
struct Trial {
    world: Family,
    form: InjectionForm,
    selection_gains: Vec<f64>,
    mean_selection_gain: f64,
    /// The learned scalar gains s of `gain`, per seed.
    learned_gains: Vec<f64>,
}

pub fn tune_injection(args: TuneInjectionArgs) -> Result<()> {
    let t0 = std::time::Instant::now();
    let mut trials = Vec::new();
    for &world in &args.worlds {
        for &form in &args.forms {
            trials.push(trial(&args, world, form)?);
        }
    }
    let score = |form: InjectionForm| {
        let g: Vec<f64> = trials
            .iter()
            .filter(|t| t.form == form)
            .map(|t| t.mean_selection_gain)
            .collect();
        g.iter().sum::<f64>() / g.len().max(1) as f64
    };
    let chosen = args
        .forms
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
fn trial(args: &TuneInjectionArgs, world: Family, form: InjectionForm) -> Result<Trial> {
    let family_dir = args.out.join(world.name());
    let mut r = RunArgs::new(
        Protocol::Anticipation,
        Modality::Rgb,
        family_dir.join(serde_json::to_value(form)?.as_str().unwrap_or("form")),
    );
    r.world = world;
    r.seeds = args.seeds;
    r.injection = Some(form);
    r.shared_vanilla = Some(family_dir.join("vanilla"));
    r.device = args.device;
    eprintln!("tune-injection: {} world, {form:?}", world.name());
    let outcome = run(r).with_context(|| format!("tune-injection: {} / {form:?}", world.name()))?;
    let gains: Vec<f64> = outcome
        .arms
        .vanilla
        .iter()
        .zip(&outcome.arms.enhanced)
        .map(|(v, e)| 100.0 * (e.state.best_score - v.state.best_score))
        .collect();
    let mean = gains.iter().sum::<f64>() / gains.len().max(1) as f64;
    eprintln!(
        "tune-injection: {} / {form:?}: selection gain {mean:+.2} points {gains:.2?}",
        world.name()
    );
    Ok(Trial {
        world,
        form,
        selection_gains: gains,
        mean_selection_gain: mean,
        learned_gains: outcome
            .arms
            .enhanced
            .iter()
            .filter_map(|e| e.injection_gain)
            .collect(),
    })
}

/// tune.md: each form's selection gain per family and the choice.
fn table(
    args: &TuneInjectionArgs,
    trials: &[Trial],
    chosen: InjectionForm,
    score: &dyn Fn(InjectionForm) -> f64,
    seconds: f64,
) -> String {
    let worlds: Vec<&str> = args.worlds.iter().map(|w| w.name()).collect();
    let mut table = format!(
        "Selection gain = enhanced minus vanilla selection score (top-5 action on the selection part at 1 s, the arms' early-stopping score), points, mean over {} seeds; anticipation, rgb, quick preset, built-in worlds (seed 0, hand signal 1; synthetic).\n\n| form | {} | mean over families |\n|---|{}---|\n",
        args.seeds,
        worlds.join(" | "),
        "---|".repeat(worlds.len())
    );
    for &form in &args.forms {
        let cells: Vec<String> = args
            .worlds
            .iter()
            .map(|w| {
                trials
                    .iter()
                    .find(|t| t.form == form && t.world == *w)
                    .map(|t| format!("{:+.2} {:.2?}", t.mean_selection_gain, t.selection_gains))
                    .unwrap_or_default()
            })
            .collect();
        table += &format!(
            "| {} | {} | {:+.2} |\n",
            form.describe(),
            cells.join(" | "),
            score(form)
        );
    }
    table += &format!(
        "\nChosen: {} (best mean over families). The score does not include the hand-signal-0 nulls: run them before making a form the default (docs/runs.md). Wall time {:.0} s.\n",
        chosen.describe(),
        seconds
    );
    table
}
