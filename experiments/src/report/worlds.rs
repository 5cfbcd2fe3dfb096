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
