//! The reference's metrics (utils.py / main.py `validate`): softmax over actions, verb and noun
//! scores by marginalising the action probabilities (with the placeholder for ids no action
//! uses), top-k accuracy per step, mean top-5 recall over many-shot classes, mean TtA(5).

use crate::annotations::ActionTable;
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;

/// Scores of N samples at S steps over C classes, row-major [N, S, C].
#[derive(Debug, Clone, PartialEq)]
pub struct StepScores {
    pub n: usize,
    pub steps: usize,
    pub classes: usize,
    pub data: Vec<f32>,
}

impl StepScores {
    pub fn new(n: usize, steps: usize, classes: usize, data: Vec<f32>) -> Self {
        assert_eq!(
            data.len(),
            n * steps * classes,
            "scores must hold n x steps x classes values"
        );
        StepScores {
            n,
            steps,
            classes,
            data,
        }
    }
    pub fn row(&self, i: usize, s: usize) -> &[f32] {
        let o = (i * self.steps + s) * self.classes;
        &self.data[o..o + self.classes]
    }

    /// `utils.softmax` in float32: exp(x - max) / sum.
    pub fn softmax(&self) -> StepScores {
        let mut out = self.data.clone();
        for row in out.chunks_mut(self.classes) {
            let m = row.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
            for v in row.iter_mut() {
                *v = (*v - m).exp();
            }
            let s: f32 = row.iter().sum();
            for v in row.iter_mut() {
                *v /= s;
            }
        }
        StepScores { data: out, ..*self }
    }

    /// `utils.marginalize`: column j is the sum of the listed action columns.
    pub fn marginalize(&self, indexes: &[Vec<usize>]) -> StepScores {
        let mut out = Vec::with_capacity(self.n * self.steps * indexes.len());
        for row in self.data.chunks(self.classes) {
            for list in indexes {
                out.push(list.iter().map(|&a| row[a]).sum::<f32>());
            }
        }
        StepScores {
            n: self.n,
            steps: self.steps,
            classes: indexes.len(),
            data: out,
        }
    }

    /// Classes ranked by score, best first (`argsort()[::-1]`: among equal scores the larger
    /// index comes first).
    pub fn ranking(&self, i: usize, s: usize, k: usize) -> Vec<usize> {
        let row = self.row(i, s);
        let mut idx: Vec<usize> = (0..self.classes).collect();
        idx.sort_by(|&a, &b| {
            row[b]
                .partial_cmp(&row[a])
                .unwrap_or(std::cmp::Ordering::Equal)
                .then(b.cmp(&a))
        });
        idx.truncate(k);
        idx
    }

    /// hits[i][s]: whether the label of sample i is in its top k at step s.
    pub fn topk_hits(&self, labels: &[usize], k: usize) -> Vec<Vec<bool>> {
        (0..self.n)
            .map(|i| {
                (0..self.steps)
                    .map(|s| self.ranking(i, s, k).contains(&labels[i]))
                    .collect()
            })
            .collect()
    }
}

/// `get_marginal_indexes(actions, mode)`: for every id from 0 to the largest used one, the
/// actions with that id; an id no action uses gets `[0]` (the reference's placeholder).
pub fn marginal_indexes(table: &ActionTable, verb: bool) -> Vec<Vec<usize>> {
    let key = |a: &crate::annotations::ActionEntry| if verb { a.verb } else { a.noun };
    let max = table.actions.iter().map(key).max().unwrap_or(0);
    (0..=max)
        .map(|v| {
            let l: Vec<usize> = table
                .actions
                .iter()
                .filter(|a| key(a) == v)
                .map(|a| a.id)
                .collect();
            if l.is_empty() {
                vec![0]
            } else {
                l
            }
        })
        .collect()
}

/// Top-k accuracy per step, as fractions.
pub fn topk_accuracy(hits: &[Vec<bool>]) -> Vec<f64> {
    let n = hits.len();
    let steps = hits.first().map_or(0, |h| h.len());
    (0..steps)
        .map(|s| hits.iter().filter(|h| h[s]).count() as f64 / n as f64)
        .collect()
}

/// Mean top-k recall per step over `classes ∩ labels` (all present classes when `None`).
pub fn mean_topk_recall(
    hits: &[Vec<bool>],
    labels: &[usize],
    classes: Option<&BTreeSet<usize>>,
) -> Vec<f64> {
    let present: BTreeSet<usize> = labels.iter().copied().collect();
    let cls: Vec<usize> = match classes {
        Some(c) => c.intersection(&present).copied().collect(),
        None => present.into_iter().collect(),
    };
    let steps = hits.first().map_or(0, |h| h.len());
    (0..steps)
        .map(|s| {
            let mut sum = 0.0f64;
            for &c in &cls {
                let (mut k, mut n) = (0usize, 0usize);
                for (h, &l) in hits.iter().zip(labels) {
                    if l == c {
                        n += 1;
                        k += h[s] as usize;
                    }
                }
                sum += k as f64 / n as f64;
            }
            sum / cls.len() as f64
        })
        .collect()
}

/// Mean time to action at top-5 (`utils.tta`): per sample the anticipation time of the earliest
/// step whose top 5 holds the label, 0 s when none does. `times` are the steps' times in seconds.
pub fn mean_tta(hits5: &[Vec<bool>], times: &[f64]) -> f64 {
    let total: f64 = hits5
        .iter()
        .map(|h| h.iter().position(|&x| x).map_or(0.0, |s| times[s]))
        .sum();
    total / hits5.len() as f64
}

/// Verb / noun / action triple.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Vna<T> {
    pub verb: T,
    pub noun: T,
    pub action: T,
}

/// Every metric of an evaluation, per step, plus per-sample hits for paired statistics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Seconds before the start (anticipation) or observed fraction (early recognition) per step.
    pub step_labels: Vec<f64>,
    pub top1: Vna<Vec<f64>>,
    pub top5: Vna<Vec<f64>>,
    /// Mean top-5 recall over many-shot classes (present in the labels); `None` without lists.
    pub many_shot_recall5: Option<Vna<Vec<f64>>>,
    /// Mean TtA(5) in seconds (anticipation only).
    pub tta5: Option<Vna<f64>>,
    /// top5_hits.action[i][s]: per-sample hits, the input of paired tests.
    pub top5_hits: Vna<Vec<Vec<bool>>>,
}

/// Many-shot class lists (an action is many-shot when its verb or its noun is).
pub use crate::annotations::ManyShot;

/// Computes all metrics from action scores (logits) and action labels.
pub fn evaluate(
    scores: &StepScores,
    actions: &[usize],
    table: &ActionTable,
    many_shot: Option<&ManyShot>,
    step_labels: &[f64],
    tta_times: Option<&[f64]>,
) -> Metrics {
    let probs = scores.softmax();
    let verb_scores = probs.marginalize(&marginal_indexes(table, true));
    let noun_scores = probs.marginalize(&marginal_indexes(table, false));
    let verbs: Vec<usize> = actions.iter().map(|&a| table.actions[a].verb).collect();
    let nouns: Vec<usize> = actions.iter().map(|&a| table.actions[a].noun).collect();
    let hits = |s: &StepScores, l: &[usize], k| s.topk_hits(l, k);
    let h1 = Vna {
        verb: hits(&verb_scores, &verbs, 1),
        noun: hits(&noun_scores, &nouns, 1),
        action: hits(scores, actions, 1),
    };
    let h5 = Vna {
        verb: hits(&verb_scores, &verbs, 5),
        noun: hits(&noun_scores, &nouns, 5),
        action: hits(scores, actions, 5),
    };
    let acc = |h: &Vna<Vec<Vec<bool>>>| Vna {
        verb: topk_accuracy(&h.verb),
        noun: topk_accuracy(&h.noun),
        action: topk_accuracy(&h.action),
    };
    let many_shot_recall5 = many_shot.map(|m| Vna {
        verb: mean_topk_recall(&h5.verb, &verbs, Some(&m.verbs)),
        noun: mean_topk_recall(&h5.noun, &nouns, Some(&m.nouns)),
        action: mean_topk_recall(&h5.action, actions, Some(&m.actions)),
    });
    let tta5 = tta_times.map(|t| Vna {
        verb: mean_tta(&h5.verb, t),
        noun: mean_tta(&h5.noun, t),
        action: mean_tta(&h5.action, t),
    });
    Metrics {
        step_labels: step_labels.to_vec(),
        top1: acc(&h1),
        top5: acc(&h5),
        many_shot_recall5,
        tta5,
        top5_hits: h5,
    }
}
