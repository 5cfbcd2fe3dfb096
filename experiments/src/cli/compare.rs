//! `compare-runs A B`: two run folders' arms paired by seed (`report::two_runs`).

use anyhow::{Context, Result};
use experiments::report::two_runs::{compare, markdown, RunResults};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct CompareArgs {
    /// Run folder A (the reference, e.g. the f32 run): its `results.json` is read.
    pub a: PathBuf,
    /// Run folder B (e.g. the same run with `--precision bf16`).
    pub b: PathBuf,
    /// Where the markdown table goes (and `.json` beside it); default `B/compare-with-A.md`.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn compare_runs(args: CompareArgs) -> Result<()> {
    let a = RunResults::read(&args.a)?;
    let b = RunResults::read(&args.b)?;
    let arms = compare(&a, &b)?;
    let header = match a.results.first().map(|r| r.metrics.tta5.is_some()) {
        Some(false) => "observed fraction",
        _ => "anticipation time (s)",
    };
    let md = markdown(&a, &b, &arms, header);
    print!("{md}");
    let out = args.out.unwrap_or_else(|| {
        let name = args
            .a
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "a".into());
        args.b.join(format!("compare-with-{name}.md"))
    });
    std::fs::write(&out, &md).with_context(|| format!("writing {}", out.display()))?;
    let json = out.with_extension("json");
    std::fs::write(&json, serde_json::to_string_pretty(&arms)?)
        .with_context(|| format!("writing {}", json.display()))?;
    eprintln!("wrote {} and {}", out.display(), json.display());
    Ok(())
}
