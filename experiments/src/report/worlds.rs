//! Comparisons across built-in worlds (`reproduce --worlds N`): the world is the unit, the seeds
//! are nested inside it.

use super::ComparisonRow;
use crate::stats::{holm, paired_t};

/// The estimator and the decision rule, stated before any number.
pub const ESTIMATOR: &str = "Estimator: at each step, the mean over the N worlds of each world's paired difference (its mean over seeds of the arm minus its base, in points), with a 95 % t interval on N - 1 degrees of freedom and a one-sample t-test against 0; Holm over the steps. Decision: a step gains (loses) when its Holm p is below 0.05 and the mean is positive (negative). With one world there is no interval across worlds.";

/// One step of a comparison across worlds.
#[derive(Debug, Clone, serde::Serialize)]
pub struct WorldRow {
    pub step: f64,
    /// Each world's mean difference over its seeds, in world order.
    pub per_world: Vec<f64>,
    pub mean: f64,
    pub ci95: (f64, f64),
    pub p: f64,
    pub p_holm: f64,
}

/// The per-step comparison across worlds from each world's rows (same steps in every world).
pub fn across_worlds(per_world: &[Vec<ComparisonRow>]) -> Vec<WorldRow> {
    let Some(first) = per_world.first() else {
        return Vec::new();
    };
    let mut rows: Vec<WorldRow> = first
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let d: Vec<f64> = per_world.iter().map(|w| w[i].diff_mean).collect();
            let t = paired_t(&d);
            WorldRow {
                step: r.step,
                per_world: d,
                mean: t.mean,
                ci95: t.ci95,
                p: t.p,
                p_holm: 0.0,
            }
        })
        .collect();
    let adj = holm(&rows.iter().map(|r| r.p).collect::<Vec<_>>());
    for (r, a) in rows.iter_mut().zip(adj) {
        r.p_holm = a;
    }
    rows
}

/// Steps with a significant gain and loss across worlds.
pub fn significant(rows: &[WorldRow]) -> (Vec<f64>, Vec<f64>) {
    let pick = |gain: bool| {
        rows.iter()
            .filter(|r| r.p_holm < 0.05 && (r.mean > 0.0) == gain)
            .map(|r| r.step)
            .collect()
    };
    (pick(true), pick(false))
}

/// The markdown table of one comparison across worlds, with its verdict line.
pub fn markdown(title: &str, step_header: &str, rows: &[WorldRow]) -> String {
    let n = rows.first().map_or(0, |r| r.per_world.len());
    let worlds: Vec<String> = (0..n).map(|w| format!("world {w}")).collect();
    let mut out = format!(
        "### {title}\n\n| {step_header} | {} | mean over worlds [95 % t CI] | t p | Holm p |\n|---|{}---|---|---|\n",
        worlds.join(" | "),
        "---|".repeat(n)
    );
    for r in rows {
        let cells: Vec<String> = r.per_world.iter().map(|d| format!("{d:+.2}")).collect();
        out.push_str(&format!(
            "| {} | {} | {:+.2} [{:+.2}, {:+.2}] | {:.3} | {:.3} |\n",
            r.step,
            cells.join(" | "),
            r.mean,
            r.ci95.0,
            r.ci95.1,
            r.p,
            r.p_holm
        ));
    }
    let (gains, losses) = significant(rows);
    let list = |v: &[f64]| {
        v.iter()
            .map(|s| format!("{s}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    out.push_str(&format!(
        "\nAcross {n} world{}: a significant gain at {} of {} steps{}, a significant loss at {}{}.\n\n",
        if n == 1 { "" } else { "s" },
        gains.len(),
        rows.len(),
        if gains.is_empty() { String::new() } else { format!(" ({})", list(&gains)) },
        losses.len(),
        if losses.is_empty() { String::new() } else { format!(" ({})", list(&losses)) },
    ));
    out
}

/// Top-5 accuracy (%) from which a step counts as at the ceiling: there, no arm can gain more
/// than 5 points, so a table cannot show a difference or its absence.
pub const CEILING: f64 = 95.0;

/// The base arm's own level across worlds: each world's mean over seeds at every step, the
/// highest, and whether every step of every world sits below [`CEILING`] (the early-recognition
/// table's precondition). Returns the markdown and that verdict.
pub fn base_levels(
    base: &str,
    step_header: &str,
    per_world: &[Vec<ComparisonRow>],
) -> (String, bool) {
    let n = per_world.len();
    let steps = per_world.first().map_or(0, Vec::len);
    let worlds: Vec<String> = (0..n).map(|w| format!("world {w}")).collect();
    let mut out = format!(
        "### {base}: top-5 action (%), each world's mean over its seeds\n\n| {step_header} | {} | highest |\n|---|{}---|\n",
        worlds.join(" | "),
        "---|".repeat(n)
    );
    let mut off = true;
    for i in 0..steps {
        let levels: Vec<f64> = per_world.iter().map(|w| w[i].vanilla_mean).collect();
        let top = levels.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        off &= top < CEILING;
        let cells: Vec<String> = levels.iter().map(|v| format!("{v:.2}")).collect();
        out.push_str(&format!(
            "| {} | {} | {top:.2} |\n",
            per_world[0][i].step,
            cells.join(" | ")
        ));
    }
    out.push_str(&format!(
        "\n{base} is {} the ceiling (top-5 below {CEILING} % at every step in every world: {}).\n\n",
        if off { "off" } else { "at" },
        if off { "yes" } else { "no" }
    ));
    (out, off)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(step: f64, diff: f64) -> ComparisonRow {
        ComparisonRow {
            step,
            vanilla_mean: 0.0,
            vanilla_std: 0.0,
            enhanced_mean: diff,
            enhanced_std: 0.0,
            diff_mean: diff,
            diff_ci95: (diff, diff),
            p: 0.5,
            p_holm: 0.5,
            mcnemar_p: vec![],
            pooled_diff: diff,
            bootstrap_ci95: (diff, diff),
            mde: 0.0,
        }
    }

    #[test]
    fn the_world_is_the_unit() {
        // three worlds: a steady gain at step 1, a sign that flips at step 2
        let worlds = vec![
            vec![row(1.0, 5.0), row(2.0, 4.0)],
            vec![row(1.0, 5.5), row(2.0, -4.0)],
            vec![row(1.0, 4.5), row(2.0, 1.0)],
        ];
        let rows = across_worlds(&worlds);
        assert_eq!(rows[0].per_world, vec![5.0, 5.5, 4.5]);
        assert!((rows[0].mean - 5.0).abs() < 1e-12);
        // sd 0.5 over 3 worlds: t = 5 / (0.5 / sqrt 3) on 2 df, two-sided p = 1 - t / sqrt(t^2 + 2)
        assert!((rows[0].p - 0.003_316_76).abs() < 1e-6, "{}", rows[0].p);
        assert!(rows[1].p > 0.5);
        assert_eq!(significant(&rows), (vec![1.0], vec![]));
        let md = markdown("enhanced − vanilla", "anticipation time (s)", &rows);
        let (levels, off) = base_levels("vanilla", "observed fraction", &worlds);
        assert!(
            off && levels.contains("| 1 | 0.00 | 0.00 | 0.00 | 0.00 |"),
            "{levels}"
        );
        let mut high = worlds.clone();
        high[2][1].vanilla_mean = 96.0;
        let (levels, off) = base_levels("vanilla", "observed fraction", &high);
        assert!(
            !off && levels.contains("vanilla is at the ceiling"),
            "{levels}"
        );
        assert!(md.contains("| world 0 | world 1 | world 2 |"), "{md}");
        assert!(
            md.contains("a significant gain at 1 of 2 steps (1)"),
            "{md}"
        );
        // one world: no interval, nothing significant
        let one = across_worlds(&worlds[..1]);
        assert_eq!(one[0].p, 1.0);
    }
}
