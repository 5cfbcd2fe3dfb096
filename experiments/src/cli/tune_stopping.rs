//! `experiments tune-stopping`: the documented choice of the arms' early-stopping rule, made on
//! the selection part alone (`experiments::stopping`). It reads run folders whose arms trained
//! every epoch up to the cap with per-fold selection accuracies recorded (`run anticipation
//! --patience 0 --selection-folds 2`; `scripts/tune_stopping.sh` runs the documented set) and
//! replays every candidate rule on those trajectories, stopping on one fold of the selection
//! videos and judged on the other. The runs' own reports (validation) are not read.

use anyhow::{Context, Result};
use clap::Args;
use experiments::stopping::{choose, read_run, study, RuleRow, Trajectory};
use std::path::PathBuf;

#[derive(Args)]
pub struct TuneStoppingArgs {
    /// Run folders of `run anticipation --patience 0 --selection-folds 2` (each labelled by its
    /// folder name).
    #[arg(long, value_delimiter = ',', required = true)]
    pub runs: Vec<PathBuf>,
    /// Points within which a rule that trains fewer epochs is preferred to the best one.
    #[arg(long, default_value_t = 0.25)]
    pub tolerance: f64,
    /// Output folder for `stopping.md` and `stopping.json`.
    #[arg(long, default_value = "runs/tune-stopping")]
    pub out: PathBuf,
}

pub fn tune_stopping(args: TuneStoppingArgs) -> Result<()> {
    let mut trajectories: Vec<Trajectory> = Vec::new();
    for dir in &args.runs {
        let label = dir.file_name().map_or_else(
            || dir.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        for t in
            read_run(dir, &label).with_context(|| format!("tune-stopping: {}", dir.display()))?
        {
            // an arm trained on the same inputs twice (the vanilla arm of a world that differs
            // only in its hands) has the same trajectory: it enters once
            match trajectories
                .iter()
                .find(|x| x.arm == t.arm && x.seed == t.seed && x.folds == t.folds)
            {
                Some(x) => eprintln!(
                    "tune-stopping: {label} {} seed {} repeats {}'s; counted once",
                    t.arm, t.seed, x.run
                ),
                None => trajectories.push(t),
            }
        }
    }
    let rows = study(&trajectories);
    let chosen = choose(&rows, args.tolerance).context("no rule")?;
    let table = table(&args, &trajectories, &rows, chosen);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    std::fs::write(args.out.join("stopping.md"), &table)?;
    let cells: Vec<serde_json::Value> = trajectories
        .iter()
        .map(|t| serde_json::json!({"run": t.run, "arm": t.arm, "seed": t.seed, "epochs": t.folds.len()}))
        .collect();
    let json = serde_json::json!({"runs": args.runs, "trajectories": cells, "rules": rows,
        "chosen": chosen.name, "tolerance_points": args.tolerance,
        "provenance": experiments::report::provenance(serde_json::Value::Null)});
    std::fs::write(
        args.out.join("stopping.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    println!("{table}");
    Ok(())
}

/// stopping.md: each rule's held-out score per (run, arm), over seeds, and the choice.
fn table(
    args: &TuneStoppingArgs,
    trajectories: &[Trajectory],
    rows: &[RuleRow],
    chosen: &RuleRow,
) -> String {
    let mut cells: Vec<(String, String)> = Vec::new();
    for t in trajectories {
        let c = (t.run.clone(), t.arm.clone());
        if !cells.contains(&c) {
            cells.push(c);
        }
    }
    let mut s = format!(
        "Held-out selection score = top-5 action accuracy on one fold of the selection part's videos at the epoch a rule kept reading the other fold, mean over the 8 anticipation steps, both ways round; %, mean over seeds (min .. max); each arm trained every epoch up to its cap ({} epochs). \"At 1 s only\" judges the same kept epochs by the judging fold's top-5 at 1 s (the reference's score; not part of the choice). Shortfall = the largest loss of any arm and seed against the same score read at every epoch (points). The validation split is not read.\n\n| rule | {} | mean | at 1 s only | epochs run | worst shortfall |\n|---|{}---|---|---|---|\n",
        trajectories.iter().map(|t| t.folds.len()).max().unwrap_or(0),
        cells
            .iter()
            .map(|(r, a)| format!("{r} {a}"))
            .collect::<Vec<_>>()
            .join(" | "),
        "---|".repeat(cells.len())
    );
    for row in rows {
        let per: Vec<String> = cells
            .iter()
            .map(|(r, a)| {
                let v: Vec<f64> = trajectories
                    .iter()
                    .zip(&row.outcomes)
                    .filter(|(t, _)| &t.run == r && &t.arm == a)
                    .map(|(_, o)| 100.0 * o.held_out)
                    .collect();
                let m = v.iter().sum::<f64>() / v.len().max(1) as f64;
                let (lo, hi) = v
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &x| {
                        (l.min(x), h.max(x))
                    });
                format!("{m:.2} ({lo:.1} .. {hi:.1})")
            })
            .collect();
        let name = if row.name == chosen.name {
            format!("**{}**", row.name)
        } else {
            row.name.clone()
        };
        s += &format!(
            "| {name} | {} | {:.2} | {:.2} | {:.1} | {:.2} |\n",
            per.join(" | "),
            100.0 * row.mean_held_out,
            100.0 * row.mean_held_out_one_second,
            row.mean_epochs_run,
            row.worst_shortfall
        );
    }
    s += &format!(
        "\nChosen: {} (the largest mean held-out score; among rules within {} points of it, the one that trains the fewest epochs).\n",
        chosen.name, args.tolerance
    );
    s
}
