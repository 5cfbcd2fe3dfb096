//! `experiments reproduce`: every table, one run each, then an index with the verdicts.

use super::run::{run, Modality, Protocol, RunArgs};
use anyhow::{Context, Result};
use clap::Args;
use experiments::arms::Arm;
use experiments::fusion::{Control, InjectionForm};
use experiments::synth::Family;
use std::path::PathBuf;
use Protocol::{Anticipation, EarlyRecognition, Recognition};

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
    /// Built-in worlds per run (world seeds 0..N): every comparison is reported across worlds,
    /// the world as the unit, plus each world's own table.
    #[arg(long, default_value_t = 3, value_parser = super::positive)]
    pub worlds: usize,
    /// Cross-fit every run's HM features over K folds (`run --cross-fit K`, aligned).
    #[arg(long, value_parser = super::positive)]
    pub cross_fit: Option<usize>,
    /// Where the models run: cpu, cuda or cuda:N (a CUDA libtorch is needed; README).
    #[arg(long, default_value = "cpu")]
    pub device: common::device::ComputeDevice,
    /// The injection form of every run's adding arms (`run --injection`; default x + a).
    #[arg(long, value_enum)]
    pub injection: Option<InjectionForm>,
    /// The probe-chosen form's gain, given at every step of every run (`run --sum-gain`).
    #[arg(long)]
    pub sum_gain: Option<f64>,
    /// HM dropout of every run's adding arms (`run --hm-dropout`).
    #[arg(long, value_name = "Q")]
    pub hm_dropout: Option<f64>,
}

/// One table of the plan: its run's name, what it shows, and how it differs from a default run.
struct Planned {
    name: &'static str,
    what: &'static str,
    protocol: Protocol,
    branch: Modality,
    world: Family,
    hand_signal: f64,
    control: Control,
    /// The four arms that isolate the forecast, where the forecast is the question.
    four_arms: bool,
}

const fn planned(name: &'static str, what: &'static str, protocol: Protocol) -> Planned {
    Planned {
        name,
        what,
        protocol,
        branch: Modality::Rgb,
        world: Family::Layout,
        hand_signal: 1.0,
        control: Control::None,
        four_arms: false,
    }
}

/// Every table `reproduce` runs. Early recognition and recognition run on the `buildup` family
/// (the running action's evidence grows over the action, so vanilla sits below the ceiling;
/// docs/synthetic_world.md); `gaze` is the family whose target identity is in the egomotion.
const PLAN: [Planned; 11] = [
    Planned { four_arms: true, ..planned("anticipation-rgb", "Table: top-5 verb/noun/action per anticipation time, RGB; four arms (vanilla, future tokens, past tokens, observed track)", Anticipation) },
    Planned { branch: Modality::Flow, ..planned("anticipation-flow", "Table: top-5 verb/noun/action per anticipation time, flow", Anticipation) },
    Planned { world: Family::Buildup, ..planned("early-recognition-rgb", "Table: top-5 action per observation rate, RGB (buildup family)", EarlyRecognition) },
    Planned { world: Family::Buildup, branch: Modality::Flow, ..planned("early-recognition-flow", "Table: top-5 action per observation rate, flow (buildup family)", EarlyRecognition) },
    Planned { world: Family::Buildup, ..planned("recognition-rgb", "Table: top-5 action at 100 % observed, RGB (buildup family)", Recognition) },
    Planned { world: Family::Buildup, branch: Modality::Flow, ..planned("recognition-flow", "Table: top-5 action at 100 % observed, flow (buildup family)", Recognition) },
    Planned { hand_signal: 0.0, ..planned("control-hand-signal-0", "Control: hands and head carry no signal; the gain's CI must contain 0", Anticipation) },
    Planned { control: Control::ShuffledCache, ..planned("control-shuffled-cache", "Control: HM features permuted across clips; the gain's CI must contain 0", Anticipation) },
    Planned { control: Control::HandsOnly, ..planned("control-hands-only", "Control: Uni-Hand without visual input; most of the gain must remain", Anticipation) },
    Planned { world: Family::Gaze, four_arms: true, ..planned("gaze-anticipation-rgb", "Gaze family: the head centres the target, weak cue; the probes show what the HM features carry and what reaches RU-LSTM; four arms", Anticipation) },
    Planned { world: Family::Gaze, hand_signal: 0.0, ..planned("gaze-control-hand-signal-0", "Gaze family, hands and head carry no signal: no step may be significant", Anticipation) },
];

/// (name, what it shows, arguments)
fn plan(out: &std::path::Path, args: &ReproduceArgs) -> Vec<(&'static str, &'static str, RunArgs)> {
    PLAN.iter()
        .map(|p| {
            let mut run = RunArgs::new(p.protocol, p.branch, out.join(p.name));
            run.seeds = args.seeds;
            run.cross_fit = args.cross_fit;
            run.device = args.device;
            run.injection = args.injection;
            run.sum_gain = args.sum_gain;
            run.hm_dropout = args.hm_dropout;
            run.world = p.world;
            run.hand_signal = p.hand_signal;
            run.control = p.control;
            if p.four_arms {
                run.arms = vec![
                    Arm::Vanilla,
                    Arm::Enhanced,
                    Arm::PastTokens,
                    Arm::ObservedTrack,
                ];
            }
            (p.name, p.what, run)
        })
        .collect()
}

pub fn reproduce(args: ReproduceArgs) -> Result<()> {
    use experiments::report::worlds::ESTIMATOR;
    let t0 = std::time::Instant::now();
    let out = args.out.clone().unwrap_or_else(|| {
        let date = experiments::report::utc_date();
        PathBuf::from(format!("runs/{}-reproduce", date.trim()))
    });
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let mut index = vec![
        "# Reproduction of every table".to_string(),
        String::new(),
        format!("Each run is repeated on {} built-in world{} (world seeds 0..{}, each with {} training seeds); each row links the run's comparison across worlds and each world's own report. All numbers on the built-in worlds are synthetic.", args.worlds, if args.worlds == 1 { "" } else { "s" }, args.worlds, args.seeds),
        match args.cross_fit {
            Some(k) => format!("HM features cross-fitted over {k} folds by video (`run --cross-fit {k}`, aligned to the full Uni-Hand; docs/runs.md)."),
            None => "HM features in sample (no cross-fitting; `--cross-fit K` turns it on).".into(),
        },
        {
            let form = args.injection.unwrap_or_default();
            let name = clap::ValueEnum::to_possible_value(&form).map(|v| v.get_name().to_string());
            let given = match args.sum_gain {
                Some(g) => format!(" with the gain given, `--sum-gain {g}`"),
                None => String::new(),
            };
            format!(
                "The adding arms inject the HM features as `--injection {}`{given}, {} (docs/runs.md, \"How the HM features enter the branch\").",
                name.unwrap_or_default(),
                form.describe()
            )
        },
        String::new(),
        ESTIMATOR.to_string(),
        String::new(),
        "| run | what it shows | best step across worlds: mean difference [95 % CI] (points) | Holm p | steps with a significant gain / loss across worlds (Holm 5 %) | worlds' own verdicts: steps with a gain | wall time |".to_string(),
        "|---|---|---|---|---|---|---|".to_string(),
    ];
    let mut verdicts = Vec::new();
    let write = |index: &[String], verdicts: &[String], tail: &str| {
        std::fs::write(
            out.join("README.md"),
            index.join("\n") + "\n\n## Verdicts\n\n" + &verdicts.join("\n") + "\n" + tail,
        )
    };
    for (name, what, run_args) in plan(&out, &args) {
        if args.only.as_deref().is_some_and(|o| !name.contains(o)) {
            continue;
        }
        let (row, verdict) = across_worlds_entry(name, what, &run_args, args.worlds, &out)?;
        index.push(row);
        verdicts.push(verdict);
        write(&index, &verdicts, "")?;
    }
    let total = format!(
        "\nWall time of this invocation: {:.0} s (runs already finished are resumed, not retrained).\n",
        t0.elapsed().as_secs_f64()
    );
    write(&index, &verdicts, &total)?;
    eprintln!("wrote {}", out.join("README.md").display());
    Ok(())
}

/// One table's run on world seeds 0..`worlds` into `out/<name>/world-<w>/`, its comparison across
/// worlds written to `out/<name>/worlds.md`; returns its index row and verdict line.
fn across_worlds_entry(
    name: &str,
    what: &str,
    run_args: &RunArgs,
    worlds: usize,
    out: &std::path::Path,
) -> Result<(String, String)> {
    use experiments::report::worlds::{
        across_worlds, base_levels, markdown, significant, CEILING, ESTIMATOR,
    };
    let header = match run_args.protocol {
        Protocol::Anticipation => "anticipation time (s)",
        _ => "observed fraction",
    };
    let (mut rows, mut track, mut own, mut seconds) = (Vec::new(), Vec::new(), Vec::new(), 0.0);
    let mut md = format!("# {name} across worlds\n\n{what}\n\n{ESTIMATOR}\n\n");
    for w in 0..worlds as u64 {
        let mut a = run_args.clone();
        a.out = Some(out.join(name).join(format!("world-{w}")));
        a.world_seed = w;
        eprintln!("reproduce: {name}, world {w}");
        let r = run(a).with_context(|| format!("reproduce: run {name}, world {w}"))?;
        let gains = r
            .rows
            .iter()
            .filter(|x| x.p_holm < 0.05 && x.diff_mean > 0.0);
        own.push(gains.count().to_string());
        let t = r.forecast_vs_track.as_deref().map(|t| format!(" {t}"));
        md.push_str(&format!(
            "- [world {w}](world-{w}/report.md): {}{}\n",
            r.verdict,
            t.unwrap_or_default()
        ));
        seconds += r.seconds;
        let forecast_vs_track = r
            .arm_comparisons
            .iter()
            .find(|c| c.arm == Arm::Enhanced && c.minus == Arm::ObservedTrack);
        if let Some(c) = forecast_vs_track {
            track.push(c.rows.clone());
        }
        rows.push(r.rows);
    }
    let across = across_worlds(&rows);
    md.push('\n');
    let (levels, off_ceiling) = base_levels("vanilla", header, &rows);
    md.push_str(&levels);
    md.push_str(&markdown("enhanced − vanilla", header, &across));
    if !track.is_empty() && track.len() == rows.len() {
        let title = "enhanced − observed-track (does the forecast beat the observed track?)";
        md.push_str(&markdown(title, header, &across_worlds(&track)));
    }
    std::fs::write(out.join(name).join("worlds.md"), &md)?;
    let best = across.iter().max_by(|x, y| {
        x.mean
            .partial_cmp(&y.mean)
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    let cell = best
        .map(|b| {
            format!(
                "{}: {:+.2} [{:+.2}, {:+.2}]",
                b.step, b.mean, b.ci95.0, b.ci95.1
            )
        })
        .unwrap_or_default();
    let holm = best.map(|b| format!("{:.3}", b.p_holm)).unwrap_or_default();
    let (gains, losses) = significant(&across);
    let n = across.len();
    let row = format!(
        "| [{name}]({name}/worlds.md) | {what} | {cell} | {holm} | {} / {} of {n} | {} of {n} | {seconds:.0} s |",
        gains.len(),
        losses.len(),
        own.join(", "),
    );
    let verdict = format!(
        "- **{name}**: across {worlds} world(s), a significant gain at {} of {n} steps and a significant loss at {}; vanilla {} (see {name}/worlds.md).",
        gains.len(),
        losses.len(),
        if off_ceiling {
            format!("below {CEILING} % top-5 at every step in every world")
        } else {
            format!("at or above {CEILING} % top-5 at some step: the table cannot show a difference there")
        }
    );
    Ok((row, verdict))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_planned_run_takes_the_injection_seeds_and_cross_fitting() {
        let args = ReproduceArgs {
            out: None,
            seeds: 2,
            only: None,
            worlds: 1,
            cross_fit: Some(3),
            device: common::device::ComputeDevice::CPU,
            injection: Some(InjectionForm::AddProbe),
            sum_gain: Some(0.5),
            hm_dropout: Some(0.25),
        };
        let runs = plan(std::path::Path::new("out"), &args);
        assert_eq!(runs.len(), PLAN.len());
        for (name, _, run) in &runs {
            assert_eq!(run.injection(), InjectionForm::AddProbe, "{name}");
            assert_eq!(run.sum_gain, Some(0.5), "{name}");
            assert_eq!(run.hm_dropout, Some(0.25), "{name}");
            assert_eq!((run.seeds, run.cross_fit), (2, Some(3)), "{name}");
            assert_eq!(
                run.out.as_deref(),
                Some(std::path::Path::new("out").join(name).as_path())
            );
        }
        let default = ReproduceArgs {
            injection: None,
            ..args
        };
        let runs = plan(std::path::Path::new("out"), &default);
        assert!(runs
            .iter()
            .all(|(_, _, r)| r.injection() == InjectionForm::Add));
    }
}
