//! Two runs' arms paired by seed (`experiments compare-runs A B`): what a setting that should
//! not change the answer (`--precision bf16`, another device) moves each arm's top-5 action
//! accuracy by, against run A's seed-to-seed spread. Rule: at a step, B agrees with A when the
//! 95 % t interval (over seeds) of B minus A lies inside plus or minus A's seed-to-seed standard
//! deviation at that step. Each step also carries the paired t-test's p-value and its Holm
//! adjustment over the arm's steps, for runs that should differ (two injections over the same
//! vanilla arms: is B's enhanced arm better or worse than A's?).

use crate::arms::ArmResult;
use crate::report::mean_std;
use crate::stats::{holm, paired_t};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum TwoRunsError {
    #[error("{path}: {message}")]
    Read { path: PathBuf, message: String },
    #[error("{path}: field `{field}`: {message}")]
    Field {
        path: PathBuf,
        field: String,
        message: String,
    },
    #[error("arm `{arm}`: run A has seeds {a:?}, run B {b:?}; pairing needs the same seeds")]
    Seeds {
        arm: String,
        a: Vec<u64>,
        b: Vec<u64>,
    },
    #[error("arm `{arm}`: run A scores steps {a:?}, run B {b:?}")]
    Steps {
        arm: String,
        a: Vec<f64>,
        b: Vec<f64>,
    },
    #[error("the runs share no arm (A: {a:?}, B: {b:?})")]
    NoArm { a: Vec<String>, b: Vec<String> },
}

/// What `compare-runs` reads of a run folder's `results.json`.
#[derive(Debug, Clone)]
pub struct RunResults {
    pub dir: PathBuf,
    pub results: Vec<ArmResult>,
    /// `precision` and `device` as the run recorded them (absent in older runs: f32, cpu).
    pub precision: String,
    pub device: String,
    /// Uni-Hand's validation ADE / FDE, when the run trained one.
    pub ade_fde: Option<(f64, f64)>,
}

impl RunResults {
    pub fn read(dir: &Path) -> Result<Self, TwoRunsError> {
        let path = dir.join("results.json");
        let text = std::fs::read_to_string(&path).map_err(|e| TwoRunsError::Read {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let json: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| TwoRunsError::Read {
                path: path.clone(),
                message: e.to_string(),
            })?;
        let field = |f: &str, message: String| TwoRunsError::Field {
            path: path.clone(),
            field: f.into(),
            message,
        };
        let results: Vec<ArmResult> = serde_json::from_value(json["results"].clone())
            .map_err(|e| field("results", e.to_string()))?;
        let text_or = |f: &str, default: &str| {
            json.get(f)
                .and_then(|v| v.as_str())
                .unwrap_or(default)
                .to_string()
        };
        let u = &json["trajectories"]["validation"]["unihand"];
        let ade_fde = match (u["ade"]["mean"].as_f64(), u["fde"]["mean"].as_f64()) {
            (Some(a), Some(f)) => Some((a, f)),
            _ => None,
        };
        Ok(RunResults {
            dir: dir.to_path_buf(),
            results,
            precision: text_or("precision", "f32"),
            device: text_or("device", "cpu"),
            ade_fde,
        })
    }

    fn arm(&self, name: &str) -> Vec<&ArmResult> {
        let mut v: Vec<&ArmResult> = self.results.iter().filter(|r| r.arm == name).collect();
        v.sort_by_key(|r| r.seed);
        v
    }

    fn arm_names(&self) -> Vec<String> {
        let mut names: Vec<String> = Vec::new();
        for r in &self.results {
            if !names.contains(&r.arm) {
                names.push(r.arm.clone());
            }
        }
        names
    }
}

/// One step of one arm: A and B over the same seeds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StepAgreement {
    pub step: f64,
    /// Mean and seed-to-seed standard deviation of top-5 action accuracy, points.
    pub a: (f64, f64),
    pub b: (f64, f64),
    /// Mean of B minus A over seeds, with its 95 % t interval, points.
    pub diff_mean: f64,
    pub diff_ci95: (f64, f64),
    /// The interval lies inside plus or minus A's standard deviation.
    pub within_spread: bool,
    /// Two-sided paired t-test of B minus A, and its Holm adjustment over the arm's steps.
    pub p: f64,
    pub p_holm: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ArmAgreement {
    pub arm: String,
    pub seeds: Vec<u64>,
    pub steps: Vec<StepAgreement>,
}

/// Every arm both runs trained, paired by seed.
pub fn compare(a: &RunResults, b: &RunResults) -> Result<Vec<ArmAgreement>, TwoRunsError> {
    let shared: Vec<String> = a
        .arm_names()
        .into_iter()
        .filter(|n| b.arm_names().contains(n))
        .collect();
    if shared.is_empty() {
        return Err(TwoRunsError::NoArm {
            a: a.arm_names(),
            b: b.arm_names(),
        });
    }
    shared
        .into_iter()
        .map(|arm| {
            let (ra, rb) = (a.arm(&arm), b.arm(&arm));
            let seeds = |r: &[&ArmResult]| r.iter().map(|x| x.seed).collect::<Vec<_>>();
            if seeds(&ra) != seeds(&rb) {
                return Err(TwoRunsError::Seeds {
                    arm,
                    a: seeds(&ra),
                    b: seeds(&rb),
                });
            }
            let (la, lb) = (&ra[0].metrics.step_labels, &rb[0].metrics.step_labels);
            if la != lb {
                return Err(TwoRunsError::Steps {
                    arm,
                    a: la.clone(),
                    b: lb.clone(),
                });
            }
            let mut steps: Vec<StepAgreement> = la
                .iter()
                .enumerate()
                .map(|(s, &step)| {
                    let top5 = |r: &[&ArmResult]| -> Vec<f64> {
                        r.iter().map(|x| 100.0 * x.metrics.top5.action[s]).collect()
                    };
                    let (va, vb) = (top5(&ra), top5(&rb));
                    let d: Vec<f64> = vb.iter().zip(&va).map(|(y, x)| y - x).collect();
                    let t = paired_t(&d);
                    let a = mean_std(&va);
                    StepAgreement {
                        step,
                        a,
                        b: mean_std(&vb),
                        diff_mean: t.mean,
                        diff_ci95: t.ci95,
                        within_spread: t.ci95.0 >= -a.1 && t.ci95.1 <= a.1,
                        p: t.p,
                        p_holm: f64::NAN,
                    }
                })
                .collect();
            let adjusted = holm(&steps.iter().map(|s| s.p).collect::<Vec<_>>());
            for (s, p) in steps.iter_mut().zip(adjusted) {
                s.p_holm = p;
            }
            Ok(ArmAgreement {
                seeds: seeds(&ra),
                arm,
                steps,
            })
        })
        .collect()
}

/// The comparison as markdown: the rule, Uni-Hand's ADE / FDE in both, one table per arm.
pub fn markdown(
    a: &RunResults,
    b: &RunResults,
    arms: &[ArmAgreement],
    step_header: &str,
) -> String {
    let side = |r: &RunResults| {
        format!(
            "`{}` (precision {}, device {})",
            r.dir.display(),
            r.precision,
            r.device
        )
    };
    let mut out = format!(
        "# Two runs paired by seed\n\nA: {}\nB: {}\n\nRule: at a step B agrees with A when the 95 % t interval over seeds of B minus A (top-5 action, validation) lies inside plus or minus A's seed-to-seed standard deviation at that step. Where the runs should differ, p is the paired t-test of B minus A and Holm adjusts it over the arm's steps.\n\n",
        side(a),
        side(b)
    );
    if let (Some(x), Some(y)) = (a.ade_fde, b.ade_fde) {
        out += &format!(
            "Uni-Hand (validation windows): ADE {:.4} in A, {:.4} in B ({:+.4}); FDE {:.4} in A, {:.4} in B ({:+.4}). One trained model each: the paired per-window comparison of one model sampled both ways is `experiments bench precision`.\n\n",
            x.0, y.0, y.0 - x.0, x.1, y.1, y.1 - x.1
        );
    }
    for arm in arms {
        out += &format!(
            "## {} (seeds {:?})\n\n| {step_header} | A (%) | B (%) | B - A, 95 % t CI (points) | A's seed SD | within | p | Holm p |\n|---|---|---|---|---|---|---|---|\n",
            arm.arm, arm.seeds
        );
        for s in &arm.steps {
            out += &format!(
                "| {} | {:.2} ± {:.2} | {:.2} ± {:.2} | {:+.2} [{:+.2}, {:+.2}] | {:.2} | {} | {:.3} | {:.3} |\n",
                s.step,
                s.a.0,
                s.a.1,
                s.b.0,
                s.b.1,
                s.diff_mean,
                s.diff_ci95.0,
                s.diff_ci95.1,
                s.a.1,
                if s.within_spread { "yes" } else { "no" },
                s.p,
                s.p_holm
            );
        }
        let k = arm.steps.iter().filter(|s| s.within_spread).count();
        out += &format!(
            "\nVerdict: B agrees with A at {k} of {} steps.\n\n",
            arm.steps.len()
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rulstm::metrics::{Metrics, Vna};
    use rulstm::train::{RunState, TrainConfig};

    fn result(arm: &str, seed: u64, top5: &[f64]) -> ArmResult {
        let metrics = Metrics {
            step_labels: vec![1.0, 0.5],
            top1: Vna::default(),
            top5: Vna {
                action: top5.to_vec(),
                ..Vna::default()
            },
            many_shot_recall5: None,
            tta5: None,
            top5_hits: Vna::default(),
        };
        ArmResult {
            arm: arm.into(),
            seed,
            metrics,
            state: RunState {
                config: TrainConfig::default(),
                epochs_done: 0,
                best_epoch: 0,
                best_score: 0.0,
                history: Vec::new(),
            },
            seconds: 0.0,
            injection_gain: None,
            injection_weight_norm: None,
        }
    }

    fn run(results: Vec<ArmResult>) -> RunResults {
        RunResults {
            dir: "r".into(),
            results,
            precision: "f32".into(),
            device: "cpu".into(),
            ade_fde: None,
        }
    }

    #[test]
    fn a_shift_inside_the_seed_spread_agrees_and_one_outside_does_not() {
        // A at step 0: 40, 42, 44 (SD 2); at step 1: 60, 60.5, 61 (SD 0.5)
        let a = run(vec![
            result("vanilla", 0, &[0.40, 0.600]),
            result("vanilla", 1, &[0.42, 0.605]),
            result("vanilla", 2, &[0.44, 0.610]),
        ]);
        // B: +0.5 points (+-0.1) at step 0, +3 points at step 1
        let b = run(vec![
            result("vanilla", 0, &[0.404, 0.630]),
            result("vanilla", 1, &[0.425, 0.635]),
            result("vanilla", 2, &[0.446, 0.640]),
        ]);
        let c = compare(&a, &b).unwrap();
        assert_eq!(c.len(), 1);
        let s = &c[0].steps;
        assert!((s[0].diff_mean - 0.5).abs() < 1e-9, "{}", s[0].diff_mean);
        assert!(s[0].within_spread);
        assert!((s[1].diff_mean - 3.0).abs() < 1e-9);
        assert!(!s[1].within_spread);
        let md = markdown(&a, &b, &c, "anticipation time (s)");
        assert!(md.contains("agrees with A at 1 of 2 steps"), "{md}");
    }

    #[test]
    fn a_consistent_difference_is_significant_after_holm_and_noise_is_not() {
        // enhanced B - A: +3 points (2.9-3.1) at step 0, -0.5 .. +0.5 at step 1
        let a = run((0..4)
            .map(|s| result("enhanced", s, &[0.40, 0.60]))
            .collect());
        let b = run(vec![
            result("enhanced", 0, &[0.429, 0.605]),
            result("enhanced", 1, &[0.431, 0.595]),
            result("enhanced", 2, &[0.430, 0.603]),
            result("enhanced", 3, &[0.430, 0.597]),
        ]);
        let c = compare(&a, &b).unwrap();
        let s = &c[0].steps;
        let (t0, t1) = (
            paired_t(&[2.9, 3.1, 3.0, 3.0]),
            paired_t(&[0.5, -0.5, 0.3, -0.3]),
        );
        assert!((s[0].p - t0.p).abs() < 1e-9 && (s[1].p - t1.p).abs() < 1e-9);
        // Holm over two steps: the smaller p doubled, the larger kept (never below it)
        assert!((s[0].p_holm - 2.0 * t0.p).abs() < 1e-9, "{}", s[0].p_holm);
        assert!((s[1].p_holm - t1.p.max(2.0 * t0.p)).abs() < 1e-9);
        assert!(s[0].p_holm < 0.05 && s[1].p_holm > 0.5);
        let md = markdown(&a, &b, &c, "anticipation time (s)");
        assert!(md.contains("| Holm p |"), "{md}");
    }

    #[test]
    fn runs_with_other_seeds_are_refused_naming_the_arm() {
        let a = run(vec![
            result("vanilla", 0, &[0.4, 0.6]),
            result("vanilla", 1, &[0.4, 0.6]),
        ]);
        let b = run(vec![
            result("vanilla", 0, &[0.4, 0.6]),
            result("vanilla", 2, &[0.4, 0.6]),
        ]);
        let e = compare(&a, &b).unwrap_err().to_string();
        assert!(e.contains("arm `vanilla`") && e.contains("[0, 2]"), "{e}");
    }
}
