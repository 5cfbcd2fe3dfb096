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
    /// All three.
    All,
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
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let file = a.out.join(format!("bench-{:?}.txt", a.which).to_lowercase());
    let tmp = file.with_extension("tmp");
    std::fs::write(&tmp, lines.join("\n") + "\n").and_then(|_| std::fs::rename(&tmp, &file)).with_context(|| format!("writing {}", file.display()))?;
    eprintln!("wrote {}", file.display());
    Ok(())
}
