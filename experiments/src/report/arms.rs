//! The arms that isolate the forecast (`run --arms`): each arm against vanilla, and the forecast
//! (enhanced) against the observed track and against Uni-Hand's past tokens, step by step.

use super::{paired_table, ComparisonRow, Steps};
use crate::arms::{Arm, ArmResults};

/// One paired comparison between two arms over the same seeds (`minus` is the base).
#[derive(Debug, Clone, serde::Serialize)]
pub struct ArmComparison {
    pub arm: Arm,
    pub minus: Arm,
    /// `vanilla_*` fields hold `minus`, `enhanced_*` fields hold `arm`.
    pub rows: Vec<ComparisonRow>,
}

impl ArmComparison {
    fn label(&self) -> String {
        format!("{} − {}", self.arm.name(), self.minus.name())
    }
}

/// Every comparison the arms of a run allow: each arm minus vanilla, then enhanced minus each
/// other adding arm. Holm across the steps within each comparison.
pub fn arm_comparisons(arms: &ArmResults, step_header: &str, steps: Steps) -> Vec<ArmComparison> {
    let mut pairs: Vec<(Arm, Arm)> = vec![(Arm::Enhanced, Arm::Vanilla)];
    pairs.extend(arms.others.iter().map(|(a, _)| (*a, Arm::Vanilla)));
    pairs.extend(arms.others.iter().map(|(a, _)| (Arm::Enhanced, *a)));
    pairs
        .into_iter()
        .filter_map(|(arm, minus)| {
            let (a, b) = (arms.of(arm)?, arms.of(minus)?);
            Some(ArmComparison {
                arm,
                minus,
                rows: paired_table(b, a, step_header, steps).rows,
            })
        })
        .collect()
}

fn cell(r: &ComparisonRow) -> String {
    let mark = if r.p_holm < 0.05 { " *" } else { "" };
    format!(
        "{:+.2} [{:+.2}, {:+.2}]{mark}",
        r.diff_mean, r.diff_ci95.0, r.diff_ci95.1
    )
}

/// The step's verdict on the forecast against the observed track.
fn verdict(r: &ComparisonRow) -> &'static str {
    match (r.p_holm < 0.05, r.diff_mean > 0.0) {
        (true, true) => "the forecast beats the observed track",
        (true, false) => "the observed track beats the forecast",
        (false, _) => "no difference shown",
    }
}

/// The report's section (empty without extra arms) and a one-line verdict on the forecast
/// against the observed track (None without that arm).
pub fn arms_section(
    arms: &ArmResults,
    comparisons: &[ArmComparison],
    step_header: &str,
) -> (String, Option<String>) {
    if arms.others.is_empty() {
        return (String::new(), None);
    }
    let against_vanilla: Vec<&ArmComparison> = comparisons
        .iter()
        .filter(|c| c.minus == Arm::Vanilla)
        .collect();
    let forecast: Vec<&ArmComparison> = comparisons
        .iter()
        .filter(|c| c.arm == Arm::Enhanced && c.minus != Arm::Vanilla)
        .collect();
    let mut out = String::from("## Does the forecast add anything beyond the observed track?\n\nArms, all paired over the same seeds and trained with the same settings and injection:\n\n");
    for a in std::iter::once(Arm::Vanilla)
        .chain(std::iter::once(Arm::Enhanced))
        .chain(arms.others.iter().map(|(a, _)| *a))
    {
        out.push_str(&format!("- `{}`: {}\n", a.name(), a.describe()));
    }
    out.push_str("\nDifferences in top-5 action accuracy (points, validation), mean over seeds with a 95 % t interval; * = significant after Holm (5 %) over the steps of that comparison.\n\n");
    let header: Vec<String> = against_vanilla
        .iter()
        .chain(&forecast)
        .map(|c| c.label())
        .collect();
    out.push_str(&format!(
        "| {step_header} | vanilla (%) | {} |{}\n|---|---|{}{}\n",
        header.join(" | "),
        if forecast.iter().any(|c| c.minus == Arm::ObservedTrack) {
            " verdict |"
        } else {
            ""
        },
        "---|".repeat(header.len()),
        if forecast.iter().any(|c| c.minus == Arm::ObservedTrack) {
            "---|"
        } else {
            ""
        }
    ));
    let track = forecast.iter().find(|c| c.minus == Arm::ObservedTrack);
    let first = &against_vanilla[0].rows;
    for (i, r) in first.iter().enumerate() {
        let cells: Vec<String> = against_vanilla
            .iter()
            .chain(&forecast)
            .map(|c| cell(&c.rows[i]))
            .collect();
        let v = track
            .map(|t| format!(" {} |", verdict(&t.rows[i])))
            .unwrap_or_default();
        out.push_str(&format!(
            "| {} | {:.2} ± {:.2} | {} |{v}\n",
            r.step,
            r.vanilla_mean,
            r.vanilla_std,
            cells.join(" | ")
        ));
    }
    let line = track.map(|t| {
        let count = |w: &str| t.rows.iter().filter(|r| verdict(r) == w).count();
        format!(
            "Forecast against observed track: the forecast beats it at {} of {} steps, the observed track beats the forecast at {}, no difference shown at {}.",
            count("the forecast beats the observed track"),
            t.rows.len(),
            count("the observed track beats the forecast"),
            count("no difference shown")
        )
    });
    if let Some(l) = &line {
        out.push_str(&format!("\n{l}\n"));
    }
    out.push('\n');
    (out, line)
}
