//! Reports: tables in the paper's layout (markdown), and every number with provenance (JSON, CSV).

use crate::arms::ArmResult;
use serde_json::json;

/// Mean and sample standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let s = if v.len() > 1 { (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt() } else { 0.0 };
    (m, s)
}

/// Top-5 verb / noun / action accuracy per step, mean ± std over seeds, one row per step.
pub fn top5_table(results: &[ArmResult], step_header: &str) -> String {
    let Some(first) = results.first() else { return String::new() };
    let mut out = format!("| {step_header} | verb top-5 (%) | noun top-5 (%) | action top-5 (%) |\n|---|---|---|---|\n");
    for (s, label) in first.metrics.step_labels.iter().enumerate() {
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

/// The provenance block of `results.json`.
pub fn provenance(extra: serde_json::Value) -> serde_json::Value {
    let commit = std::process::Command::new("git").args(["rev-parse", "HEAD"]).output().ok().and_then(|o| String::from_utf8(o.stdout).ok()).map(|s| s.trim().to_string());
    json!({
        "git_commit": commit,
        "experiments_version": env!("CARGO_PKG_VERSION"),
        "torch_threads": tch::get_num_threads(),
        "extra": extra,
    })
}
