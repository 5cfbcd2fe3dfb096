//! `experiments bench`: the suite's benchmarks (the same code as `cargo bench`), with the result
//! lines written to `--out` as well as printed.

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use std::path::PathBuf;

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum Which {
    /// RU-LSTM training and evaluation at the reference configuration.
    Rulstm,
    /// Uni-Hand training step and sampling (see --preset).
    Unihand,
    /// HM-cache build speed and peak memory over 1x, 2x, 4x clips.
    Cache,
    /// All three above.
    All,
    /// The EMF ablation on the world where the head leads and on its two control worlds
    /// (`train-hmf --ablation`, resumable under --out; about 20 min per world at 6 epochs here).
    /// Not part of `all`.
    Emf,
}

#[derive(Args)]
pub struct BenchArgs {
    #[arg(value_enum, default_value_t = Which::All)]
    pub which: Which,
    /// Timed repetitions (after one warm-up) for rulstm and unihand.
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    /// Uni-Hand preset for `unihand`.
    #[arg(long, value_enum, default_value_t = super::RunPreset::Paper)]
    pub preset: super::RunPreset,
    /// Clips of the smallest cache build (1x).
    #[arg(long, default_value_t = 64)]
    pub cache_clips: usize,
    /// Also build paper-preset caches of these clip counts (about 2 minutes a clip).
    #[arg(long, value_delimiter = ',')]
    pub cache_paper: Option<Vec<usize>>,
    /// Epochs of both models in `emf`.
    #[arg(long, default_value_t = 6)]
    pub emf_epochs: usize,
    /// Where the result lines go (`bench-<which>.txt`).
    #[arg(long, default_value = "runs/bench")]
    pub out: PathBuf,
}

pub fn bench(a: BenchArgs) -> Result<()> {
    let mut lines = vec![format!("# experiments bench {:?} ({} threads, git {})", a.which, tch::get_num_threads(), experiments::report::git_commit())];
    if matches!(a.which, Which::Rulstm | Which::All) {
        lines.push("## rulstm".into());
        lines.extend(rulstm::bench::throughput(a.reps));
    }
    if matches!(a.which, Which::Unihand | Which::All) {
        let cfg = match a.preset {
            super::RunPreset::Quick => hmf::model::UniHandConfig::quick(64),
            super::RunPreset::Paper => hmf::model::UniHandConfig::paper(1024),
        };
        lines.push("## unihand".into());
        lines.extend(hmf::bench::unihand(cfg, a.reps));
    }
    if matches!(a.which, Which::Cache | Which::All) {
        let exe = std::env::current_exe().context("locating the experiments binary")?;
        lines.push("## cache".into());
        lines.extend(experiments::bench::cache(&exe, &std::env::current_dir()?, a.cache_clips, a.cache_paper.clone()));
    }
    if a.which == Which::Emf {
        lines.push("## emf".into());
        lines.extend(emf_controls(&a.out.join("emf"), a.emf_epochs)?);
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let file = a.out.join(format!("bench-{:?}.txt", a.which).to_lowercase());
    let tmp = file.with_extension("tmp");
    std::fs::write(&tmp, lines.join("\n") + "\n").and_then(|_| std::fs::rename(&tmp, &file)).with_context(|| format!("writing {}", file.display()))?;
    eprintln!("wrote {}", file.display());
    Ok(())
}

/// #4's EMF criterion: the paired EMF gain (w/o EMF minus Uni-Hand) must exclude 0 where the head
/// leads the hand and contain 0 on a control world, here split by terciles of future head motion.
fn emf_controls(out: &std::path::Path, epochs: usize) -> Result<Vec<String>> {
    use clap::Parser;
    // each step parsed as a user would type it, so the CLI's defaults apply
    #[derive(Parser)]
    struct TrainHmf {
        #[command(flatten)]
        args: super::hmf::TrainHmfArgs,
    }
    #[derive(Parser)]
    struct Synth {
        #[command(flatten)]
        args: super::data::SynthArgs,
    }
    let worlds = [("head leads", "small-seed0-hs1", None), ("no head lead", "small-seed0-hs1-nohead", Some("--no-head-lead")), ("independent head", "small-seed0-hs1-indephead", Some("--independent-head"))];
    let mut lines = vec![
        format!("EMF gain = w/o EMF minus Uni-Hand, paired over the same validation windows (quick, {epochs} epochs each; 95 % intervals)"),
        "| world | Uni-Hand ADE | w/o EMF ADE | EMF gain ADE | EMF gain FDE | gain ADE by future head motion (still / middle / moving) | criterion |".into(),
        "|---|---|---|---|---|---|---|".into(),
    ];
    for (label, dir, flag) in worlds {
        let data = std::path::Path::new(".cache/worlds").join(dir);
        let mut synth = vec!["experiments", "--out", data.to_str().context("world path")?];
        synth.extend(flag);
        super::data::synth_world(&Synth::try_parse_from(synth)?.args)?;
        let run = out.join(dir);
        let epochs = epochs.to_string();
        let t = TrainHmf::try_parse_from(["train-hmf", "--data", data.to_str().context("world path")?, "--out", run.to_str().context("output path")?, "--epochs", &epochs, "--ablation", "--resume"])?;
        super::hmf::train_hmf(t.args)?;
        let file = run.join("trajectory_eval.json");
        let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&file).with_context(|| format!("reading {}", file.display()))?)?;
        let ci = |v: &serde_json::Value| -> Result<hmf::eval::MeanCi> { serde_json::from_value(v.clone()).with_context(|| format!("{}: an interval", file.display())) };
        let r = &j["reports"];
        let (with, without) = (ci(&r["unihand"]["unihand"]["ade"])?, ci(&r["without_emf"]["unihand"]["ade"])?);
        let (ga, gf) = (ci(&r["emf_gain"]["ade"])?, ci(&r["emf_gain"]["fde"])?);
        let strata: Vec<hmf::eval::Stratum> = serde_json::from_value(r["emf_gain"]["ade_by_future_head_motion"].clone()).with_context(|| format!("{}: emf_gain.ade_by_future_head_motion", file.display()))?;
        let f = |c: &hmf::eval::MeanCi| format!("{:+.4} [{:+.4}, {:+.4}]", c.mean, c.lo, c.hi);
        let by: Vec<String> = strata.iter().map(|s| f(&s.gain)).collect();
        let verdict = match flag {
            None if ga.lo > 0.0 => "met: EMF helps",
            None => "not met: no gain",
            Some(_) if ga.lo <= 0.0 && ga.hi >= 0.0 => "met: the gain vanishes",
            Some(_) => "not met: the interval excludes 0",
        };
        lines.push(format!("| {label} (`{dir}`) | {:.4} | {:.4} | {} | {} | {} | {verdict} |", with.mean, without.mean, f(&ga), f(&gf), by.join(" / ")));
    }
    Ok(lines)
}
