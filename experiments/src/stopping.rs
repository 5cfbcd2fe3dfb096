//! Early-stopping rules judged on the selection part alone (`experiments tune-stopping`).
//!
//! An arm trained every epoch up to the cap with `run --patience 0 --selection-folds 2` records,
//! per epoch, the selection part's top-5 action accuracy at each anticipation step on each of
//! two folds of its videos. Each candidate rule then stops and keeps an epoch reading one fold
//! only, and is judged by the other fold's accuracy at the kept epoch (the mean over the 8
//! steps, the table's quantity), both ways round. Because the judging fold never decided
//! anything, a rule that trains longer gains no advantage from having more epochs to pick the
//! luckiest of; the validation split is not read.

use rulstm::train::{RunState, SelectionScore};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Index of 1 s among the 8 anticipation steps (2.0, 1.75, ..., 0.25 s).
const ONE_SECOND: usize = 4;

#[derive(Debug, thiserror::Error)]
pub enum StoppingError {
    #[error("{path}: {message}")]
    State { path: PathBuf, message: String },
    #[error("{path}: epoch {epoch} has no per-fold selection accuracy (train with `run --patience 0 --selection-folds 2`)")]
    NoFolds { path: PathBuf, epoch: usize },
    #[error("{path}: trained with early stopping (patience {patience}); the study needs every epoch up to the cap (`--patience 0`)")]
    Stopped { path: PathBuf, patience: usize },
    #[error("{path}: the per-step accuracies have {found} steps, not the 8 anticipation steps (the study reads anticipation runs only)")]
    Steps { path: PathBuf, found: usize },
    #[error("{dir}: no `checkpoints/<arm>-seed<k>/fine/state.json`")]
    NoArms { dir: PathBuf },
}

/// A stopping rule: what it reads and how long it waits for an improvement (`None`: trains
/// to the cap and keeps the best epoch).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Rule {
    pub score: SelectionScore,
    pub patience: Option<usize>,
}

impl Rule {
    /// The candidates, fixed before any study run was read.
    pub fn candidates() -> Vec<Rule> {
        let mut v = Vec::new();
        for score in [SelectionScore::Reference, SelectionScore::MeanOverSteps] {
            for patience in [Some(5), Some(10), None] {
                v.push(Rule { score, patience });
            }
        }
        v
    }

    pub fn name(&self) -> String {
        let score = match self.score {
            SelectionScore::Reference => "top-5 at 1 s",
            SelectionScore::MeanOverSteps => "mean top-5 over steps",
        };
        match self.patience {
            Some(p) => format!("{score}, patience {p}"),
            None => format!("{score}, every epoch"),
        }
    }

    /// The score this rule reads from one epoch's per-step top-5 accuracies.
    fn read(&self, top5: &[f64]) -> f64 {
        match self.score {
            SelectionScore::Reference => top5[ONE_SECOND],
            SelectionScore::MeanOverSteps => mean(top5),
        }
    }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// (epochs run, kept epoch) for a series of per-epoch scores, as `rulstm::train::fit` decides:
/// the best is the first epoch with the largest score so far (strictly larger replaces it), and
/// training ends once `patience` epochs in a row followed the best.
pub fn kept_epoch(scores: &[f64], patience: Option<usize>) -> (usize, usize) {
    let (mut best, mut best_score) = (0, f64::NEG_INFINITY);
    for (e, &s) in scores.iter().enumerate() {
        if s > best_score {
            (best, best_score) = (e, s);
        }
        if patience.is_some_and(|p| e - best >= p) {
            return (e + 1, best);
        }
    }
    (scores.len(), best)
}

/// One arm and seed of a study run: per epoch, per fold, the top-5 action accuracy per step.
#[derive(Debug, Clone)]
pub struct Trajectory {
    pub run: String,
    pub arm: String,
    pub seed: String,
    pub folds: Vec<Vec<Vec<f64>>>,
}

/// A rule's outcome on one trajectory, the mean of both ways round.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Outcome {
    /// Mean over the 8 steps of the judging fold's top-5 action accuracy at the kept epoch
    /// (fraction).
    pub held_out: f64,
    /// The judging fold's top-5 action accuracy at 1 s alone at the kept epoch (fraction): the
    /// reference's score, as a second yardstick.
    pub held_out_one_second: f64,
    pub epochs_run: f64,
    pub kept_epoch: f64,
}

/// Stops and keeps on each fold in turn, judged on the others.
pub fn judge(t: &Trajectory, rule: Rule) -> Outcome {
    let k = t.folds.first().map_or(0, |e| e.len());
    let (mut held, mut held_1s, mut run, mut kept) = (0.0, 0.0, 0.0, 0.0);
    for f in 0..k {
        let series: Vec<f64> = t.folds.iter().map(|e| rule.read(&e[f])).collect();
        let (r, e) = kept_epoch(&series, rule.patience);
        let others: Vec<f64> = (0..k)
            .filter(|&g| g != f)
            .map(|g| mean(&t.folds[e][g]))
            .collect();
        held += mean(&others);
        held_1s += mean(
            &(0..k)
                .filter(|&g| g != f)
                .map(|g| t.folds[e][g][ONE_SECOND])
                .collect::<Vec<_>>(),
        );
        run += r as f64;
        kept += e as f64;
    }
    let k = k.max(1) as f64;
    Outcome {
        held_out: held / k,
        held_out_one_second: held_1s / k,
        epochs_run: run / k,
        kept_epoch: kept / k,
    }
}

/// The trajectories of every arm and seed in a run folder.
pub fn read_run(dir: &Path, label: &str) -> Result<Vec<Trajectory>, StoppingError> {
    let ck = dir.join("checkpoints");
    let mut names: Vec<String> = std::fs::read_dir(&ck)
        .map_err(|_| StoppingError::NoArms {
            dir: dir.to_path_buf(),
        })?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("-seed"))
        .collect();
    names.sort();
    let mut out = Vec::new();
    for name in names {
        let path = ck.join(&name).join("fine").join("state.json");
        if !path.exists() {
            continue;
        }
        let err = |message: String| StoppingError::State {
            path: path.clone(),
            message,
        };
        let text = std::fs::read_to_string(&path).map_err(|e| err(e.to_string()))?;
        let state: RunState = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
        if let Some(patience) = state.config.patience {
            return Err(StoppingError::Stopped { path, patience });
        }
        let mut folds = Vec::new();
        for rec in &state.history {
            if rec.selection_folds_top5.len() < 2 {
                return Err(StoppingError::NoFolds {
                    path,
                    epoch: rec.epoch,
                });
            }
            if let Some(f) = rec.selection_folds_top5.iter().find(|f| f.len() != 8) {
                return Err(StoppingError::Steps {
                    path,
                    found: f.len(),
                });
            }
            folds.push(rec.selection_folds_top5.clone());
        }
        let (arm, seed) = name.split_once("-seed").unwrap_or((&name, ""));
        out.push(Trajectory {
            run: label.to_string(),
            arm: arm.to_string(),
            seed: seed.to_string(),
            folds,
        });
    }
    if out.is_empty() {
        return Err(StoppingError::NoArms {
            dir: dir.to_path_buf(),
        });
    }
    Ok(out)
}

/// A rule's outcomes over every trajectory, in their order, and the summary the choice reads.
#[derive(Debug, Clone, Serialize)]
pub struct RuleRow {
    pub rule: Rule,
    pub name: String,
    pub outcomes: Vec<Outcome>,
    /// Mean held-out score over every trajectory (fraction).
    pub mean_held_out: f64,
    /// The same judged at 1 s only (not part of the choice).
    pub mean_held_out_one_second: f64,
    pub mean_epochs_run: f64,
    /// The largest shortfall of any trajectory against the same score read at every epoch
    /// (points): how badly the rule can stop too early.
    pub worst_shortfall: f64,
}

/// Every candidate on every trajectory.
pub fn study(trajectories: &[Trajectory]) -> Vec<RuleRow> {
    let rules = Rule::candidates();
    rules
        .iter()
        .map(|&rule| {
            let outcomes: Vec<Outcome> = trajectories.iter().map(|t| judge(t, rule)).collect();
            let full = Rule {
                patience: None,
                ..rule
            };
            let worst = trajectories
                .iter()
                .zip(&outcomes)
                .map(|(t, o)| 100.0 * (judge(t, full).held_out - o.held_out))
                .fold(f64::NEG_INFINITY, f64::max);
            let n = outcomes.len().max(1) as f64;
            RuleRow {
                rule,
                name: rule.name(),
                mean_held_out: outcomes.iter().map(|o| o.held_out).sum::<f64>() / n,
                mean_held_out_one_second: outcomes
                    .iter()
                    .map(|o| o.held_out_one_second)
                    .sum::<f64>()
                    / n,
                mean_epochs_run: outcomes.iter().map(|o| o.epochs_run).sum::<f64>() / n,
                worst_shortfall: worst.max(0.0),
                outcomes,
            }
        })
        .collect()
}

/// The declared choice: the largest mean held-out score; among the rules within `tolerance`
/// points of it, the one that trains the fewest epochs on average.
pub fn choose(rows: &[RuleRow], tolerance: f64) -> Option<&RuleRow> {
    let best = rows
        .iter()
        .map(|r| r.mean_held_out)
        .fold(f64::NEG_INFINITY, f64::max);
    rows.iter()
        .filter(|r| 100.0 * (best - r.mean_held_out) <= tolerance)
        .min_by(|a, b| a.mean_epochs_run.total_cmp(&b.mean_epochs_run))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_kept_epoch_follows_the_trainer() {
        let s = [0.1, 0.3, 0.2, 0.3, 0.25, 0.2, 0.2, 0.5];
        // patience 2: best 1, epochs 2 and 3 do not beat it strictly, stop after epoch 3
        assert_eq!(kept_epoch(&s, Some(2)), (4, 1));
        assert_eq!(kept_epoch(&s, Some(6)), (8, 7));
        assert_eq!(kept_epoch(&s, None), (8, 7));
    }

    fn epoch(a: [f64; 8], b: [f64; 8]) -> Vec<Vec<f64>> {
        vec![a.to_vec(), b.to_vec()]
    }

    #[test]
    fn a_rule_is_judged_on_the_fold_it_did_not_read() {
        // fold 0 peaks at epoch 0 at 1 s, fold 1 at epoch 1; the judging fold's mean decides
        let t = Trajectory {
            run: "r".into(),
            arm: "vanilla".into(),
            seed: "0".into(),
            folds: vec![epoch([0.5; 8], [0.2; 8]), epoch([0.1; 8], [0.4; 8])],
        };
        let o = judge(
            &t,
            Rule {
                score: SelectionScore::Reference,
                patience: None,
            },
        );
        // reading fold 0 keeps epoch 0, judged by fold 1 there: 0.2; reading fold 1 keeps
        // epoch 1, judged by fold 0 there: 0.1
        assert!((o.held_out - 0.15).abs() < 1e-12);
        assert!((o.kept_epoch - 0.5).abs() < 1e-12);
    }

    #[test]
    fn the_choice_prefers_the_cheaper_of_two_close_rules() {
        let row = |name: &str, held: f64, epochs: f64| RuleRow {
            rule: Rule {
                score: SelectionScore::Reference,
                patience: None,
            },
            name: name.into(),
            outcomes: Vec::new(),
            mean_held_out: held,
            mean_held_out_one_second: held,
            mean_epochs_run: epochs,
            worst_shortfall: 0.0,
        };
        let rows = [
            row("a", 0.500, 40.0),
            row("b", 0.499, 20.0),
            row("c", 0.49, 10.0),
        ];
        assert_eq!(choose(&rows, 0.25).map(|r| r.name.as_str()), Some("b"));
    }
}
