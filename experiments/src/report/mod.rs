//! Reports: tables in the paper's layout (markdown), and every number with provenance (JSON, CSV).

use crate::arms::ArmResult;
use serde_json::json;

pub mod arms;
pub mod run;
pub mod two_runs;
pub mod worlds;

/// Mean and sample standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let s = if v.len() > 1 {
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    } else {
        0.0
    };
    (m, s)
}

/// Which steps of a task a table shows: all, or only the last (recognition: 100 % observed).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Steps {
    All,
    Last,
}

impl Steps {
    pub fn keep(self, s: usize, n: usize) -> bool {
        self == Steps::All || s + 1 == n
    }
}

/// Top-5 verb / noun / action accuracy per step, mean ± std over seeds, one row per step.
pub fn top5_table(results: &[ArmResult], step_header: &str, which: Steps) -> String {
    let Some(first) = results.first() else {
        return String::new();
    };
    let mut out = format!("| {step_header} | verb top-5 (%) | noun top-5 (%) | action top-5 (%) |\n|---|---|---|---|\n");
    let n = first.metrics.step_labels.len();
    for (s, label) in first
        .metrics
        .step_labels
        .iter()
        .enumerate()
        .filter(|(s, _)| which.keep(*s, n))
    {
        let cell = |f: &dyn Fn(&ArmResult) -> f64| {
            let v: Vec<f64> = results.iter().map(|r| 100.0 * f(r)).collect();
            let (m, sd) = mean_std(&v);
            format!("{m:.2} ± {sd:.2}")
        };
        out.push_str(&format!(
            "| {label} | {} | {} | {} |\n",
            cell(&|r| r.metrics.top5.verb[s]),
            cell(&|r| r.metrics.top5.noun[s]),
            cell(&|r| r.metrics.top5.action[s])
        ));
    }
    out
}

/// One CSV row per (arm, seed, step, metric).
pub fn results_csv(results: &[ArmResult]) -> String {
    let mut out = String::from("arm,seed,step,metric,value\n");
    for r in results {
        for (s, label) in r.metrics.step_labels.iter().enumerate() {
            for (name, v) in [
                ("verb_top1", r.metrics.top1.verb[s]),
                ("noun_top1", r.metrics.top1.noun[s]),
                ("action_top1", r.metrics.top1.action[s]),
                ("verb_top5", r.metrics.top5.verb[s]),
                ("noun_top5", r.metrics.top5.noun[s]),
                ("action_top5", r.metrics.top5.action[s]),
            ] {
                out.push_str(&format!("{},{},{label},{name},{v}\n", r.arm, r.seed));
            }
        }
    }
    out
}

/// The checkout's git commit, or "unknown" outside a repository.
pub fn git_commit() -> String {
    std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|| "unknown".into())
}

/// Today's UTC date as `YYYY-MM-DD`, from the system clock (for default run folder names).
pub fn utc_date() -> String {
    let days = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs() / 86_400);
    civil_date(days as i64)
}

/// The proleptic Gregorian date of a day count since 1970-01-01 (H. Hinnant's `civil_from_days`).
pub fn civil_date(days: i64) -> String {
    let z = days + 719_468;
    let (era, doe) = (z.div_euclid(146_097), z.rem_euclid(146_097));
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let (d, m) = (
        doy - (153 * mp + 2) / 5 + 1,
        if mp < 10 { mp + 3 } else { mp - 9 },
    );
    format!("{:04}-{m:02}-{d:02}", yoe + era * 400 + (m <= 2) as i64)
}

/// The provenance block of `results.json`.
pub fn provenance(extra: serde_json::Value) -> serde_json::Value {
    let commit = git_commit();
    json!({
        "git_commit": commit,
        "experiments_version": env!("CARGO_PKG_VERSION"),
        "torch_threads": tch::get_num_threads(),
        "extra": extra,
    })
}

/// One row of the vanilla-vs-enhanced comparison (top-5 action accuracy, points).
#[derive(Debug, Clone, serde::Serialize)]
pub struct ComparisonRow {
    pub step: f64,
    pub vanilla_mean: f64,
    pub vanilla_std: f64,
    pub enhanced_mean: f64,
    pub enhanced_std: f64,
    pub diff_mean: f64,
    pub diff_ci95: (f64, f64),
    pub p: f64,
    pub p_holm: f64,
    /// Per-seed exact McNemar p on top-5 action hits at this step.
    pub mcnemar_p: Vec<f64>,
    /// Pooled difference over seeds and clips with a cluster-bootstrap 95 % interval (clips
    /// resampled, all seeds of a clip kept together), points.
    pub pooled_diff: f64,
    pub bootstrap_ci95: (f64, f64),
    /// The smallest true difference the paired t-test over these seeds detects with 80 % power
    /// at 5 %, from the observed spread of the per-seed differences, points.
    pub mde: f64,
}

pub struct Comparison {
    pub rows: Vec<ComparisonRow>,
    pub table: String,
    pub verdict: String,
}

/// Enhanced minus vanilla per step: mean ± std over seeds, the paired difference with a 95 % t
/// interval over seeds and a paired t-test, Holm across the steps; per seed an exact McNemar test
/// on the clips' top-5 hits (never pooled over seeds).
pub fn paired_table(
    vanilla: &[ArmResult],
    enhanced: &[ArmResult],
    step_header: &str,
    which: Steps,
) -> Comparison {
    use crate::stats::{
        cluster_bootstrap, holm, mcnemar_exact, minimum_detectable_effect, paired_t,
    };
    let steps = vanilla
        .first()
        .map(|r| r.metrics.step_labels.clone())
        .unwrap_or_default();
    let mut rows = Vec::new();
    for (s, &label) in steps
        .iter()
        .enumerate()
        .filter(|(s, _)| which.keep(*s, steps.len()))
    {
        let v: Vec<f64> = vanilla
            .iter()
            .map(|r| 100.0 * r.metrics.top5.action[s])
            .collect();
        let e: Vec<f64> = enhanced
            .iter()
            .map(|r| 100.0 * r.metrics.top5.action[s])
            .collect();
        let d: Vec<f64> = e.iter().zip(&v).map(|(a, b)| a - b).collect();
        let t = paired_t(&d);
        let hits = |r: &ArmResult| -> Vec<bool> {
            r.metrics.top5_hits.action.iter().map(|h| h[s]).collect()
        };
        let (hv, he): (Vec<Vec<bool>>, Vec<Vec<bool>>) = (
            vanilla.iter().map(hits).collect(),
            enhanced.iter().map(hits).collect(),
        );
        let mc = hv
            .iter()
            .zip(&he)
            .map(|(a, b)| mcnemar_exact(a, b).2)
            .collect();
        let (pooled, ci) = cluster_bootstrap(&hv, &he, 2000, s as u64);
        let ((vm, vs), (em, es)) = (mean_std(&v), mean_std(&e));
        rows.push(ComparisonRow {
            step: label,
            vanilla_mean: vm,
            vanilla_std: vs,
            enhanced_mean: em,
            enhanced_std: es,
            diff_mean: t.mean,
            diff_ci95: t.ci95,
            p: t.p,
            p_holm: 0.0,
            mcnemar_p: mc,
            pooled_diff: 100.0 * pooled,
            bootstrap_ci95: (100.0 * ci.0, 100.0 * ci.1),
            mde: minimum_detectable_effect(t.sd, d.len(), 0.05, 0.8),
        });
    }
    let adj = holm(&rows.iter().map(|r| r.p).collect::<Vec<_>>());
    for (r, a) in rows.iter_mut().zip(adj) {
        r.p_holm = a;
    }
    let mut table = format!("| {step_header} | vanilla (%) | enhanced (%) | difference, 95 % t CI over seeds (points) | cluster bootstrap 95 % CI | MDE (80 %) | paired t p | Holm p | McNemar p per seed |\n|---|---|---|---|---|---|---|---|---|\n");
    for r in &rows {
        table.push_str(&format!(
            "| {} | {:.2} ± {:.2} | {:.2} ± {:.2} | {:+.2} [{:+.2}, {:+.2}] | [{:+.2}, {:+.2}] | {:.2} | {:.3} | {:.3} | {} |\n",
            r.step, r.vanilla_mean, r.vanilla_std, r.enhanced_mean, r.enhanced_std, r.diff_mean, r.diff_ci95.0, r.diff_ci95.1, r.bootstrap_ci95.0, r.bootstrap_ci95.1, r.mde, r.p, r.p_holm,
            r.mcnemar_p.iter().map(|p| format!("{p:.1e}")).collect::<Vec<_>>().join(", ")
        ));
    }
    let sig: Vec<String> = rows
        .iter()
        .filter(|r| r.p_holm < 0.05 && r.diff_mean > 0.0)
        .map(|r| format!("{}", r.step))
        .collect();
    let harm: Vec<String> = rows
        .iter()
        .filter(|r| r.p_holm < 0.05 && r.diff_mean < 0.0)
        .map(|r| format!("{} ({:+.2})", r.step, r.diff_mean))
        .collect();
    let best = rows.iter().max_by(|a, b| {
        a.diff_mean
            .partial_cmp(&b.diff_mean)
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    let verdict = match best {
        None => String::new(),
        Some(b) if sig.is_empty() => format!("Verdict: no step shows a gain that survives Holm's correction at 5 % over {} seeds; the largest mean difference is {:+.2} points at {} (95 % CI {:+.2} .. {:+.2}).", vanilla.len(), b.diff_mean, b.step, b.diff_ci95.0, b.diff_ci95.1),
        Some(b) => format!("Verdict: the enhanced arm's gain is significant after Holm (5 %) at {} of {} steps ({}); the largest mean gain is {:+.2} points at {} (95 % CI {:+.2} .. {:+.2}, Holm p = {:.3}).", sig.len(), rows.len(), sig.join(", "), b.diff_mean, b.step, b.diff_ci95.0, b.diff_ci95.1, b.p_holm),
    };
    let verdict = if harm.is_empty() {
        verdict
    } else {
        format!(
            "{verdict} The enhanced arm is significantly worse after Holm at {} step(s): {}.",
            harm.len(),
            harm.join(", ")
        )
    };
    Comparison {
        rows,
        table,
        verdict,
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn civil_dates_match_the_calendar() {
        let got: Vec<String> = [0, 59, 11_016, 20_804, 20_805]
            .iter()
            .map(|&d| super::civil_date(d))
            .collect();
        assert_eq!(
            got,
            [
                "1970-01-01",
                "1970-03-01",
                "2000-02-29",
                "2026-12-17",
                "2026-12-18"
            ]
        );
    }
}
