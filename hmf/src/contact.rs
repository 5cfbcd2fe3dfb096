//! Interaction-state timing: when the hand touches (contact onset) and releases
//! (separation) within the future, from per-step states, and the median-timing baseline.
//!
//! Timing is in future steps: for a window whose last past state is 0 (separated), the onset is
//! the first future step k (1..=N_f) with state 1, and N_f + 1 when none comes; for a window
//! whose last past state is 1, the separation is the first future step with state 0 (N_f + 1
//! when none). Predicted states are probabilities thresholded at 0.5.

/// The first future step (1-based) whose state differs from `from`, or N_f + 1.
pub fn transition_step(states: &[f32], from: bool) -> usize {
    states
        .iter()
        .position(|&p| (p >= 0.5) != from)
        .map(|k| k + 1)
        .unwrap_or(states.len() + 1)
}

/// The median of training timings (lower median), the baseline that ignores the window.
pub fn median_timing(train: &[usize]) -> usize {
    let mut v = train.to_vec();
    v.sort_unstable();
    v.get(v.len().saturating_sub(1) / 2).copied().unwrap_or(1)
}

/// Per-window absolute timing errors in steps.
pub fn timing_errors(pred: &[usize], truth: &[usize]) -> Vec<f64> {
    pred.iter()
        .zip(truth)
        .map(|(&p, &t)| (p as f64 - t as f64).abs())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn transitions_and_median() {
        assert_eq!(transition_step(&[0.1, 0.2, 0.7, 0.9], false), 3);
        assert_eq!(transition_step(&[0.9, 0.8, 0.7, 0.6], false), 1);
        assert_eq!(transition_step(&[0.1, 0.2, 0.3, 0.4], false), 5);
        assert_eq!(transition_step(&[0.9, 0.8, 0.2, 0.9], true), 3);
        assert_eq!(median_timing(&[5, 1, 3, 2]), 2);
        assert_eq!(timing_errors(&[1, 5], &[3, 5]), vec![2.0, 0.0]);
    }
}
