//! `experiments`: the suite's command line. It only composes the library crates.

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use experiments::data_root::DataRoot;
use experiments::probe::{run_probe, ProbeInputs};
use experiments::stats::{mcnemar_exact, paired_t};
use experiments::synth::{self, Preset, World, WorldConfig};
use std::path::{Path, PathBuf};

#[derive(Parser)]
#[command(name = "experiments", version, about = "Uni-Hand hand-motion features for RU-LSTM: data, training, caches, runs and reports")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Data roots: write the synthetic world, or validate a data root.
    #[command(subcommand)]
    Data(DataCommand),
    /// Linear probes at one anticipation time: features alone vs features plus hand tracks and egomotion.
    Probe {
        /// Data root (RU-LSTM layout plus hands.csv).
        #[arg(long)]
        data: PathBuf,
        /// Anticipation time in seconds (one of 2.0, 1.75, ..., 0.25).
        #[arg(long, default_value_t = 1.0)]
        time: f64,
    },
    /// The main job: vanilla vs HM-enhanced RU-LSTM on a task and branch.
    Run(RunArgs),
}

#[derive(Subcommand)]
enum DataCommand {
    /// Write the built-in synthetic Epic-Kitchens world (real file formats) into --out.
    Synth(SynthArgs),
    /// Open and validate a data root: every CSV row, store, track and homography, and every frame the samplers read.
    Check {
        #[arg(long)]
        data: PathBuf,
    },
}

#[derive(Args, Clone)]
struct SynthArgs {
    /// Output folder (written atomically; an existing identical world is reused).
    #[arg(long)]
    out: PathBuf,
    /// Size: tiny (tests), small (the main job's default), ek55 (real EK55 CSVs, 1024-d features).
    #[arg(long, value_enum, default_value_t = Preset::Small)]
    preset: Preset,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// How much hands and head reveal the upcoming action beyond the features, in [0, 1]; 0 is the negative control.
    #[arg(long, default_value_t = 1.0)]
    hand_signal: f64,
    /// Folder with the real EK55 CSVs (training.csv, validation.csv, actions.csv, many-shot lists); for --preset ek55.
    #[arg(long)]
    ek55_csvs: Option<PathBuf>,
    /// With --preset ek55: keep only the first N videos (by name), for a quick look.
    #[arg(long)]
    max_videos: Option<usize>,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
enum Task {
    Anticipation,
    EarlyRecognition,
    Recognition,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
enum Branch {
    Rgb,
    Flow,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
enum RunPreset {
    Quick,
    Paper,
}

#[derive(Args)]
struct RunArgs {
    #[arg(value_enum)]
    task: Task,
    #[arg(long, value_enum, default_value_t = Branch::Rgb)]
    branch: Branch,
    /// Data root; without it the built-in `small` world is generated once into .cache/worlds/.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Seeds per arm.
    #[arg(long, default_value_t = 5)]
    seeds: usize,
    /// Output folder (default runs/<date>-<task>-<branch>/).
    #[arg(long)]
    out: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = RunPreset::Quick)]
    preset: RunPreset,
    /// Hand signal of the built-in world (ignored with --data).
    #[arg(long, default_value_t = 1.0)]
    hand_signal: f64,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Data(DataCommand::Synth(a)) => {
            synth_world(&a)?;
        }
        Command::Data(DataCommand::Check { data }) => {
            let root = open_root(&data)?;
            let n = root.check_sampler_frames().with_context(|| format!("checking sampler frames of {}", data.display()))?;
            println!("{}: valid data root; {} frames read by the samplers are present in rgb and flow", data.display(), n);
        }
        Command::Probe { data, time } => {
            let root = open_root(&data)?;
            let (a, b) = (run_probe(&root, time, ProbeInputs::Features, 0)?, run_probe(&root, time, ProbeInputs::FeaturesAndTracks, 0)?);
            print_probe_pair(time, &a, &b);
        }
        Command::Run(a) => run(a)?,
    }
    Ok(())
}

fn synth_world(a: &SynthArgs) -> Result<synth::WorldSummary> {
    let mut cfg = WorldConfig::preset(a.preset, a.seed, a.hand_signal);
    cfg.max_videos = a.max_videos;
    let world = match a.preset {
        Preset::Ek55 => {
            let dir = a.ek55_csvs.clone().context("--preset ek55 needs --ek55-csvs DIR (the real EK55 split CSVs of RU-LSTM)")?;
            World::ek55(cfg, &dir).with_context(|| format!("reading EK55 CSVs in {}", dir.display()))?
        }
        _ => World::synthetic(cfg)?,
    };
    let bar = indicatif::ProgressBar::new_spinner();
    let summary = synth::generate(&world, &a.out, &|m| bar.set_message(m.to_string()))?;
    bar.finish_and_clear();
    eprintln!(
        "{}: {:?} world, seed {}, hand signal {}: {} training / {} validation segments, {} videos, {} actions, {} stored frames, {} hand rows, {} homography rows, {:.1} MB, {:.1} s",
        a.out.display(),
        summary.config.preset,
        summary.config.seed,
        summary.config.hand_signal,
        summary.training_segments,
        summary.validation_segments,
        summary.videos,
        summary.actions,
        summary.stored_frames,
        summary.hand_rows,
        summary.homography_rows,
        summary.bytes_on_disk as f64 / 1e6,
        summary.seconds
    );
    Ok(summary)
}

fn open_root(data: &Path) -> Result<DataRoot> {
    let root = DataRoot::open(data).with_context(|| format!("opening data root {}", data.display()))?;
    if root.homographies.is_none() {
        eprintln!("note: {} has no homographies.csv; egomotion is the identity", data.display());
    }
    Ok(root)
}

fn print_probe_pair(time: f64, a: &experiments::probe::ProbeResult, b: &experiments::probe::ProbeResult) -> String {
    let d: Vec<f64> = a.top5_hits.iter().zip(&b.top5_hits).map(|(x, y)| *y as u8 as f64 - *x as u8 as f64).collect();
    let t = paired_t(&d);
    let (ob, oa, p) = mcnemar_exact(&a.top5_hits, &b.top5_hits);
    let s = format!(
        "probe at {time:.2} s, {} validation clips: top-5 action accuracy features {:.2} %, features+tracks {:.2} %; paired gain {:+.2} points (95 % CI {:+.2} .. {:+.2}); exact McNemar {ob} vs {oa} discordant, p = {p:.3e}",
        d.len(),
        100.0 * a.top5_accuracy,
        100.0 * b.top5_accuracy,
        100.0 * t.mean,
        100.0 * t.ci95.0,
        100.0 * t.ci95.1
    );
    println!("{s}");
    s
}

fn run(a: RunArgs) -> Result<()> {
    if a.preset == RunPreset::Paper {
        eprintln!("note: --preset paper is not available yet (Uni-Hand and RU-LSTM training land in later issues)");
    }
    let t0 = std::time::Instant::now();
    let data = match &a.data {
        Some(d) => d.clone(),
        None => {
            let d = PathBuf::from(format!(".cache/worlds/small-seed0-hs{}", a.hand_signal));
            std::fs::create_dir_all(".cache/worlds").context("creating .cache/worlds")?;
            synth_world(&SynthArgs { out: d.clone(), preset: Preset::Small, seed: 0, hand_signal: a.hand_signal, ek55_csvs: None, max_videos: None })?;
            d
        }
    };
    let root = open_root(&data)?;
    let frames = root.check_sampler_frames()?;
    eprintln!("{}: valid data root ({} sampler frames present)", data.display(), frames);
    let out = a.out.clone().unwrap_or_else(|| {
        let date = std::process::Command::new("date").arg("+%Y-%m-%d").output().ok().and_then(|o| String::from_utf8(o.stdout).ok()).unwrap_or_default();
        PathBuf::from(format!("runs/{}-{:?}-{:?}", date.trim(), a.task, a.branch).to_lowercase())
    });
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    if a.task != Task::Anticipation {
        bail!("{:?}: only the anticipation probes exist so far; RU-LSTM early recognition and recognition land with the RU-LSTM issue", a.task);
    }
    let mut lines = vec![
        "# Run report (partial pipeline)".to_string(),
        String::new(),
        format!("Data root: `{}`. Task: {:?}, branch: {:?}.", data.display(), a.task, a.branch),
        String::new(),
        "What ran: the data root was opened and validated, then linear probes (multinomial logistic regression on the training split, scored on validation) measured top-5 action accuracy from the visual features alone and from the features plus causal hand-track / egomotion summaries.".to_string(),
        "What did not run yet: Uni-Hand training, the HM-latent cache and the RU-LSTM arms (later issues). No vanilla-vs-enhanced RU-LSTM number is reported.".to_string(),
        String::new(),
    ];
    let mut results = Vec::new();
    for time in [2.0, 1.0, 0.25] {
        let (f, ft) = (run_probe(&root, time, ProbeInputs::Features, 0)?, run_probe(&root, time, ProbeInputs::FeaturesAndTracks, 0)?);
        lines.push(format!("- {}", print_probe_pair(time, &f, &ft)));
        results.push(serde_json::json!({"time_s": time, "features_top5": f.top5_accuracy, "features_tracks_top5": ft.top5_accuracy, "clips": f.top5_hits.len()}));
    }
    lines.push(String::new());
    lines.push(format!("Wall time: {:.1} s.", t0.elapsed().as_secs_f64()));
    std::fs::write(out.join("report.md"), lines.join("\n") + "\n").with_context(|| format!("writing {}", out.join("report.md").display()))?;
    std::fs::write(out.join("results.json"), serde_json::to_string_pretty(&serde_json::json!({"data": data, "probes": results}))?)?;
    eprintln!("wrote {}/report.md and results.json ({:.1} s)", out.display(), t0.elapsed().as_secs_f64());
    Ok(())
}
