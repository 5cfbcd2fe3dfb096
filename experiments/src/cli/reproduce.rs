//! `experiments reproduce`: every table, one run each, then an index with the verdicts.

use super::run::{run, Modality, Protocol, RunArgs};
use anyhow::{Context, Result};
use clap::Args;
use experiments::arms::Arm;
use experiments::fusion::Control;
use experiments::synth::Family;
use std::path::PathBuf;

#[derive(Args)]
pub struct ReproduceArgs {
    /// Output folder (default runs/<date>-reproduce/); each table goes to a subfolder.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Seeds per arm in every run.
    #[arg(long, default_value_t = 5, value_parser = super::positive)]
    pub seeds: usize,
    /// Only the runs whose name contains this (e.g. `control`, `flow`).
    #[arg(long)]
    pub only: Option<String>,
}

/// (name, what it shows, arguments)
fn plan(out: &std::path::Path, seeds: usize) -> Vec<(&'static str, &'static str, RunArgs)> {
    let mk = |name: &str, task, branch| {
        let mut run = RunArgs::new(task, branch, out.join(name));
        run.seeds = seeds;
        run
    };
    // the four arms that isolate the forecast, where the forecast is the question
    let four = |mut run: RunArgs| {
        run.arms = vec![
            Arm::Vanilla,
            Arm::Enhanced,
            Arm::PastTokens,
            Arm::ObservedTrack,
        ];
        run
    };
    let mut v = vec![
        (
            "anticipation-rgb",
            "Table: top-5 verb/noun/action per anticipation time, RGB; four arms (vanilla, future tokens, past tokens, observed track)",
            four(mk("anticipation-rgb", Protocol::Anticipation, Modality::Rgb)),
        ),
        (
            "anticipation-flow",
            "Table: top-5 verb/noun/action per anticipation time, flow",
            mk("anticipation-flow", Protocol::Anticipation, Modality::Flow),
        ),
        (
            "early-recognition-rgb",
            "Table: top-5 action per observation rate, RGB",
            mk(
                "early-recognition-rgb",
                Protocol::EarlyRecognition,
                Modality::Rgb,
            ),
        ),
        (
            "early-recognition-flow",
            "Table: top-5 action per observation rate, flow",
            mk(
                "early-recognition-flow",
                Protocol::EarlyRecognition,
                Modality::Flow,
            ),
        ),
        (
            "recognition-rgb",
            "Table: top-5 action at 100 % observed, RGB",
            mk("recognition-rgb", Protocol::Recognition, Modality::Rgb),
        ),
        (
            "recognition-flow",
            "Table: top-5 action at 100 % observed, flow",
            mk("recognition-flow", Protocol::Recognition, Modality::Flow),
        ),
    ];
    let mut hs0 = mk(
        "control-hand-signal-0",
        Protocol::Anticipation,
        Modality::Rgb,
    );
    hs0.hand_signal = 0.0;
    v.push((
        "control-hand-signal-0",
        "Control: hands and head carry no signal; the gain's CI must contain 0",
        hs0,
    ));
    let mut sh = mk(
        "control-shuffled-cache",
        Protocol::Anticipation,
        Modality::Rgb,
    );
    sh.control = Control::ShuffledCache;
    v.push((
        "control-shuffled-cache",
        "Control: HM features permuted across clips; the gain's CI must contain 0",
        sh,
    ));
    let mut ho = mk("control-hands-only", Protocol::Anticipation, Modality::Rgb);
    ho.control = Control::HandsOnly;
    v.push((
        "control-hands-only",
        "Control: Uni-Hand without visual input; most of the gain must remain",
        ho,
    ));
    // the second family: the target's identity in the egomotion and the canvas path
    let mut gaze = mk(
        "gaze-anticipation-rgb",
        Protocol::Anticipation,
        Modality::Rgb,
    );
    gaze.world = Family::Gaze;
    v.push((
        "gaze-anticipation-rgb",
        "Gaze family: the head centres the target, weak cue; the probes show what the HM features carry and what reaches RU-LSTM; four arms",
        four(gaze),
    ));
    let mut gaze0 = mk(
        "gaze-control-hand-signal-0",
        Protocol::Anticipation,
        Modality::Rgb,
    );
    gaze0.world = Family::Gaze;
    gaze0.hand_signal = 0.0;
    v.push((
        "gaze-control-hand-signal-0",
        "Gaze family, hands and head carry no signal: no step may be significant",
        gaze0,
    ));
    v
}

pub fn reproduce(args: ReproduceArgs) -> Result<()> {
    let out = args.out.clone().unwrap_or_else(|| {
        let date = experiments::report::utc_date();
        PathBuf::from(format!("runs/{}-reproduce", date.trim()))
    });
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let mut index = vec!["# Reproduction of every table".to_string(), String::new(), "Each row links a run folder with its report, results.json/csv and plots. All numbers on the built-in world are synthetic.".to_string(), String::new(), "| run | what it shows | best step: difference [95 % CI] (points) | Holm p | steps with a significant gain / loss (Holm 5 %) | all intervals within | wall time |".to_string(), "|---|---|---|---|---|---|---|".to_string()];
    let mut verdicts = Vec::new();
    for (name, what, run_args) in plan(&out, args.seeds) {
        if args.only.as_deref().is_some_and(|o| !name.contains(o)) {
            continue;
        }
        eprintln!("reproduce: {name}");
        let r = run(run_args).with_context(|| format!("reproduce: run {name}"))?;
        let best = r.rows.iter().max_by(|x, y| {
            x.diff_mean
                .partial_cmp(&y.diff_mean)
                .unwrap_or(std::cmp::Ordering::Equal)
        });
        let cell = best
            .map(|b| {
                format!(
                    "{}: {:+.2} [{:+.2}, {:+.2}]",
                    b.step, b.diff_mean, b.diff_ci95.0, b.diff_ci95.1
                )
            })
            .unwrap_or_default();
        let holm = best.map(|b| format!("{:.3}", b.p_holm)).unwrap_or_default();
        // what the controls are judged on: every step's interval, not only the best one
        let gains = r
            .rows
            .iter()
            .filter(|x| x.p_holm < 0.05 && x.diff_mean > 0.0)
            .count();
        let losses = r
            .rows
            .iter()
            .filter(|x| x.p_holm < 0.05 && x.diff_mean < 0.0)
            .count();
        let lo = r
            .rows
            .iter()
            .map(|x| x.diff_ci95.0)
            .fold(f64::INFINITY, f64::min);
        let hi = r
            .rows
            .iter()
            .map(|x| x.diff_ci95.1)
            .fold(f64::NEG_INFINITY, f64::max);
        index.push(format!("| [{name}]({name}/report.md) | {what} | {cell} | {holm} | {gains} / {losses} of {} | [{lo:+.2}, {hi:+.2}] | {:.0} s |", r.rows.len(), r.seconds));
        verdicts.push(format!(
            "- **{name}**: {}{}",
            r.verdict,
            r.forecast_vs_track
                .as_deref()
                .map(|t| format!(" {t}"))
                .unwrap_or_default()
        ));
        std::fs::write(
            out.join("README.md"),
            index.join("\n") + "\n\n## Verdicts\n\n" + &verdicts.join("\n") + "\n",
        )?;
    }
    eprintln!("wrote {}", out.join("README.md").display());
    Ok(())
}
