//! `experiments choose-gain BASE CANDIDATE...`: a probe-chosen form's gain chosen on the arms'
//! own selection scores. BASE is the x + a run (γ = 0), each CANDIDATE a run of the same world,
//! seeds and vanilla checkpoints with `--sum-gain γ`. A candidate's selection gain is its
//! enhanced arm's selection score at the best epoch minus vanilla's, per seed; the largest mean
//! wins (ties to the smaller γ), and a γ above 0 is kept only if its per-seed selection scores
//! beat x + a's with a paired t p below 0.05, else x + a. Only selection scores are read
//! (`checkpoints/<arm>-seed<k>/fine/state.json`); validation is not.

use anyhow::{bail, Context, Result};
use rulstm::train::RunState;
use std::path::{Path, PathBuf};

/// A γ above 0 must beat x + a's selection scores with a paired p below this.
const ALPHA: f64 = 0.05;

#[derive(clap::Args)]
pub struct ChooseGainArgs {
    /// The x + a run (`--injection add`), γ = 0.
    pub base: PathBuf,
    /// The candidates' runs (`--sum-gain γ`), with the same seeds and vanilla checkpoints.
    #[arg(required = true)]
    pub candidates: Vec<PathBuf>,
    /// Where the table goes (`.json` beside it); default `BASE/choose-gain.md`.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// One run's γ and per-seed selection scores (points).
#[derive(Debug, serde::Serialize)]
struct Candidate {
    run: PathBuf,
    gain: f64,
    vanilla: Vec<f64>,
    enhanced: Vec<f64>,
    /// Enhanced minus vanilla per seed.
    selection_gains: Vec<f64>,
    mean_selection_gain: f64,
    /// Paired t of the enhanced scores against x + a's, over seeds (none for x + a).
    p_vs_sum: Option<f64>,
    /// Top-5 action on the selection part at each scored step at the best epoch, mean over
    /// seeds (%), vanilla's and the enhanced arm's: where the selection score's gain comes from.
    vanilla_top5_by_step: Vec<f64>,
    enhanced_top5_by_step: Vec<f64>,
}

/// An arm's selection score at its best epoch (points) and that epoch's selection top-5 per
/// scored step (%; empty in runs from before it was recorded).
fn best_score(ckpt: &Path) -> Result<(f64, Vec<f64>)> {
    let path = ckpt.join("fine").join("state.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{}: an arm's training state", path.display()))?;
    let state: RunState = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a training state", path.display()))?;
    let by_step = state
        .history
        .iter()
        .find(|e| e.epoch == state.best_epoch)
        .map(|e| e.selection_top5.iter().map(|a| 100.0 * a).collect())
        .unwrap_or_default();
    Ok((100.0 * state.best_score, by_step))
}

/// The mean over seeds of per-step values, or nothing if a seed has none.
fn mean_by_step(seeds: &[Vec<f64>]) -> Vec<f64> {
    let n = seeds.first().map_or(0, Vec::len);
    if n == 0 || seeds.iter().any(|s| s.len() != n) {
        return Vec::new();
    }
    (0..n)
        .map(|i| seeds.iter().map(|s| s[i]).sum::<f64>() / seeds.len() as f64)
        .collect()
}

fn read(run: &Path, base: bool) -> Result<Candidate> {
    let results = run.join("results.json");
    let json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&results).with_context(|| format!("{}", results.display()))?,
    )
    .with_context(|| format!("{}: not JSON", results.display()))?;
    let seeds = json["seeds"]
        .as_u64()
        .with_context(|| format!("{}: no `seeds`", results.display()))? as usize;
    let gain = if base {
        if json["injection"] != "add" {
            bail!(
                "{}: the base run must be x + a (`--injection add`), not {}",
                run.display(),
                json["injection"]
            );
        }
        0.0
    } else {
        let path = run.join("injection").join("sum-gains-enhanced.json");
        let given: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(&path).with_context(|| format!("{}", path.display()))?,
        )
        .with_context(|| format!("{}: not JSON", path.display()))?;
        given["given"].as_f64().with_context(|| {
            format!(
                "{}: no `given` gain (a run with `--sum-gain`)",
                path.display()
            )
        })?
    };
    let scores = |arm: &str| -> Result<(Vec<f64>, Vec<f64>)> {
        let per_seed = (0..seeds)
            .map(|k| best_score(&run.join("checkpoints").join(format!("{arm}-seed{k}"))))
            .collect::<Result<Vec<_>>>()?;
        let by_step: Vec<Vec<f64>> = per_seed.iter().map(|(_, s)| s.clone()).collect();
        Ok((
            per_seed.iter().map(|(b, _)| *b).collect(),
            mean_by_step(&by_step),
        ))
    };
    let ((vanilla, vanilla_top5_by_step), (enhanced, enhanced_top5_by_step)) =
        (scores("vanilla")?, scores("enhanced")?);
    let selection_gains: Vec<f64> = enhanced.iter().zip(&vanilla).map(|(e, v)| e - v).collect();
    let mean_selection_gain = selection_gains.iter().sum::<f64>() / seeds.max(1) as f64;
    Ok(Candidate {
        run: run.to_path_buf(),
        gain,
        vanilla,
        enhanced,
        selection_gains,
        mean_selection_gain,
        p_vs_sum: None,
        vanilla_top5_by_step,
        enhanced_top5_by_step,
    })
}

pub fn choose_gain(args: ChooseGainArgs) -> Result<()> {
    let mut all = vec![read(&args.base, true)?];
    for c in &args.candidates {
        all.push(read(c, false)?);
    }
    for c in &all[1..] {
        if c.vanilla != all[0].vanilla {
            bail!(
                "{}: its vanilla arms' selection scores {:.2?} are not the base run's {:.2?}: the candidates must share the vanilla checkpoints",
                c.run.display(),
                c.vanilla,
                all[0].vanilla
            );
        }
    }
    let base_scores = all[0].enhanced.clone();
    for c in all.iter_mut().skip(1) {
        let diffs: Vec<f64> = c
            .enhanced
            .iter()
            .zip(&base_scores)
            .map(|(e, b)| e - b)
            .collect();
        c.p_vs_sum = Some(experiments::stats::paired_t(&diffs).p);
    }
    all.sort_by(|a, b| a.gain.total_cmp(&b.gain));
    let mut best = 0;
    for (k, c) in all.iter().enumerate() {
        if c.mean_selection_gain > all[best].mean_selection_gain {
            best = k;
        }
    }
    let kept = match all[best].p_vs_sum {
        Some(p) if p < ALPHA => best,
        _ => all.iter().position(|c| c.gain == 0.0).unwrap_or(0),
    };
    let mut md = vec![
        "# The gain chosen on the arms' selection scores".to_string(),
        String::new(),
        format!("Enhanced minus vanilla selection score at the arms' best epochs, points, per seed; the largest mean wins (ties to the smaller γ) and a γ above 0 is kept only if its enhanced arms beat x + a's with a paired t p below {ALPHA} over seeds. Only the selection part is read."),
        String::new(),
        "| γ | run | selection gain per seed | mean | paired t p against x + a |".to_string(),
        "|---|---|---|---|---|".to_string(),
    ];
    for c in &all {
        let per_seed: Vec<String> = c
            .selection_gains
            .iter()
            .map(|g| format!("{g:+.2}"))
            .collect();
        md.push(format!(
            "| {} | `{}` | {} | {:+.2} | {} |",
            c.gain,
            c.run.display(),
            per_seed.join(", "),
            c.mean_selection_gain,
            c.p_vs_sum.map_or("".into(), |p| format!("{p:.3}"))
        ));
    }
    if !all[0].vanilla_top5_by_step.is_empty() {
        md.push(String::new());
        md.push("Top-5 action on the selection part at each scored step (first to last), at the arms' best epochs, mean over seeds (%):".into());
        md.push(String::new());
        let row = |name: String, v: &[f64]| {
            let cells: Vec<String> = v.iter().map(|a| format!("{a:.2}")).collect();
            format!("| {name} | {} |", cells.join(" | "))
        };
        let n = all[0].vanilla_top5_by_step.len();
        let steps: Vec<String> = (1..=n).map(|k| k.to_string()).collect();
        md.push(format!("| arm \\ scored step | {} |", steps.join(" | ")));
        md.push(format!("|---|{}", "---|".repeat(n)));
        md.push(row("vanilla".into(), &all[0].vanilla_top5_by_step));
        for c in &all {
            md.push(row(format!("γ = {}", c.gain), &c.enhanced_top5_by_step));
        }
    }
    md.push(String::new());
    md.push(match kept == best {
        true => format!("Chosen: γ = {}.", all[kept].gain),
        false => format!(
            "Chosen: γ = 0 (x + a): the best mean, γ = {}, does not beat x + a beyond chance (p {:.3}).",
            all[best].gain,
            all[best].p_vs_sum.unwrap_or(1.0)
        ),
    });
    let md = md.join("\n") + "\n";
    let out = args.out.unwrap_or_else(|| args.base.join("choose-gain.md"));
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    common::fs::write_atomic(&out, md.as_bytes())
        .with_context(|| format!("writing {}", out.display()))?;
    let json = serde_json::json!({"candidates": all, "chosen": all[kept].gain, "alpha": ALPHA});
    common::fs::write_atomic(
        &out.with_extension("json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    print!("{md}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run folder with `seeds` seeds: its arms' best selection scores, and a given γ.
    fn run_folder(
        dir: &Path,
        name: &str,
        gain: Option<f64>,
        vanilla: &[f64],
        enhanced: &[f64],
    ) -> PathBuf {
        let run = dir.join(name);
        let injection = match gain {
            None => "add",
            Some(_) => "add-probe-uniform",
        };
        let results = serde_json::json!({"seeds": vanilla.len(), "injection": injection});
        std::fs::create_dir_all(&run).unwrap();
        std::fs::write(run.join("results.json"), results.to_string()).unwrap();
        if let Some(g) = gain {
            std::fs::create_dir_all(run.join("injection")).unwrap();
            let given = serde_json::json!({"given": g});
            std::fs::write(
                run.join("injection/sum-gains-enhanced.json"),
                given.to_string(),
            )
            .unwrap();
        }
        for (arm, scores) in [("vanilla", vanilla), ("enhanced", enhanced)] {
            for (k, s) in scores.iter().enumerate() {
                let record = |epoch: usize, top5: f64| rulstm::train::EpochRecord {
                    epoch,
                    train_loss: 1.0,
                    selection_score: *s,
                    selection_top5: vec![top5, *s],
                    selection_folds_top5: Vec::new(),
                };
                let state = RunState {
                    config: rulstm::train::TrainConfig::default(),
                    epochs_done: 2,
                    best_epoch: 1,
                    best_score: *s,
                    history: vec![record(0, 0.0), record(1, 0.5)],
                };
                let d = run.join(format!("checkpoints/{arm}-seed{k}/fine"));
                std::fs::create_dir_all(&d).unwrap();
                std::fs::write(d.join("state.json"), serde_json::to_string(&state).unwrap())
                    .unwrap();
            }
        }
        run
    }

    fn chosen(base: &Path) -> f64 {
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(base.join("choose-gain.json")).unwrap())
                .unwrap();
        json["chosen"].as_f64().unwrap()
    }

    #[test]
    fn a_gain_is_kept_only_where_the_arms_gain_beyond_chance() {
        let dir = tempfile::tempdir().unwrap();
        let v = [0.20, 0.22, 0.21];
        let base = run_folder(dir.path(), "add", None, &v, &[0.21, 0.22, 0.22]);
        // γ = 1 beats x + a in every seed by about 5 points; γ = 2 is better on average by one
        // seed's luck
        let one = run_folder(dir.path(), "g1", Some(1.0), &v, &[0.26, 0.27, 0.265]);
        let two = run_folder(dir.path(), "g2", Some(2.0), &v, &[0.21, 0.22, 0.45]);
        choose_gain(ChooseGainArgs {
            base: base.clone(),
            candidates: vec![one.clone(), two.clone()],
            out: None,
        })
        .unwrap();
        // the best mean is γ = 2's, which is not beyond chance: x + a stays
        assert_eq!(chosen(&base), 0.0);
        choose_gain(ChooseGainArgs {
            base: base.clone(),
            candidates: vec![one.clone()],
            out: None,
        })
        .unwrap();
        assert_eq!(chosen(&base), 1.0);
        let md = std::fs::read_to_string(base.join("choose-gain.md")).unwrap();
        assert!(md.contains("Chosen: γ = 1."), "{md}");
        // with where the selection score's gain comes from: the best epoch's steps
        assert!(md.contains("| γ = 1 | 50.00 | 26.50 |"), "{md}");
        // a candidate with other vanilla arms is refused, named
        let other = run_folder(dir.path(), "other", Some(0.5), &[0.3, 0.3, 0.3], &v);
        let e = choose_gain(ChooseGainArgs {
            base: base.clone(),
            candidates: vec![other],
            out: None,
        })
        .unwrap_err();
        assert!(format!("{e:#}").contains("other"), "{e:#}");
        // a candidate without a given gain is refused, named
        let e = choose_gain(ChooseGainArgs {
            base: base.clone(),
            candidates: vec![base.clone()],
            out: None,
        })
        .unwrap_err();
        assert!(
            format!("{e:#}").contains("sum-gains-enhanced.json"),
            "{e:#}"
        );
    }
}
