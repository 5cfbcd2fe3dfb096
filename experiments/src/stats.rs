//! Paired statistics on top of statrs' distributions (statrs has no paired tests or intervals),
//! checked against scipy/statsmodels values in `tests/stats_fixtures.rs`.

use statrs::distribution::{Binomial, ContinuousCDF, DiscreteCDF, StudentsT};

/// Mean, 95 % t interval and two-sided p-value of paired differences (a one-sample t-test on
/// the differences). With fewer than two pairs, or no spread between them (every seed moved by
/// the same amount), the test has no standard error to judge the mean against: the interval is
/// the mean alone and p is 1, so such a step is never counted as significant.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PairedT {
    pub n: usize,
    pub mean: f64,
    pub sd: f64,
    pub ci95: (f64, f64),
    pub p: f64,
}

pub fn paired_t(diffs: &[f64]) -> PairedT {
    let n = diffs.len();
    let mean = diffs.iter().sum::<f64>() / n as f64;
    let var = if n > 1 {
        diffs.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / (n - 1) as f64
    } else {
        f64::NAN
    };
    let sd = var.sqrt();
    let se = sd / (n as f64).sqrt();
    // differences of accuracies are multiples of 100 / clips, so equal ones can still differ in
    // their last bits: a spread at rounding level is no spread
    if n < 2 || se <= 1e-9 * (1.0 + mean.abs()) || !se.is_finite() {
        return PairedT {
            n,
            mean,
            sd,
            ci95: (mean, mean),
            p: 1.0,
        };
    }
    let t = StudentsT::new(0.0, 1.0, (n - 1) as f64).expect("n >= 2");
    let q = t.inverse_cdf(0.975);
    let p = 2.0 * (1.0 - t.cdf((mean / se).abs()));
    PairedT {
        n,
        mean,
        sd,
        ci95: (mean - q * se, mean + q * se),
        p,
    }
}

/// Exact two-sided McNemar test on paired binary outcomes: a binomial test of the discordant
/// pairs. Returns (only_b, only_a, p) where only_b counts pairs that `b` got right and `a` wrong.
pub fn mcnemar_exact(a: &[bool], b: &[bool]) -> (usize, usize, f64) {
    assert_eq!(a.len(), b.len());
    let only_b = a.iter().zip(b).filter(|(x, y)| !**x && **y).count();
    let only_a = a.iter().zip(b).filter(|(x, y)| **x && !**y).count();
    let n = only_a + only_b;
    if n == 0 {
        return (only_b, only_a, 1.0);
    }
    let bin = Binomial::new(0.5, n as u64).expect("valid binomial");
    let p = (2.0 * bin.cdf(only_a.min(only_b) as u64)).min(1.0);
    (only_b, only_a, p)
}

/// Holm's step-down adjustment of p-values (same order as given).
pub fn holm(p: &[f64]) -> Vec<f64> {
    let m = p.len();
    let mut order: Vec<usize> = (0..m).collect();
    order.sort_by(|&a, &b| p[a].partial_cmp(&p[b]).unwrap_or(std::cmp::Ordering::Equal));
    let mut out = vec![0.0; m];
    let mut running = 0.0f64;
    for (rank, &i) in order.iter().enumerate() {
        running = running.max(((m - rank) as f64 * p[i]).min(1.0));
        out[i] = running;
    }
    out
}

/// Cluster bootstrap of the pooled enhanced-minus-vanilla difference in hit rate: clips are
/// resampled with replacement, each keeping all its seeds together (a clip is one cluster), so
/// the interval reflects the clip sample as well as the seeds. `vanilla[s][c]`, `enhanced[s][c]`
/// are seed s's hit on clip c. Returns (pooled difference, 95 % percentile interval).
pub fn cluster_bootstrap(
    vanilla: &[Vec<bool>],
    enhanced: &[Vec<bool>],
    reps: usize,
    seed: u64,
) -> (f64, (f64, f64)) {
    use rand::{Rng, SeedableRng};
    let seeds = vanilla.len();
    let clips = vanilla.first().map_or(0, |v| v.len());
    // per clip: the sum over seeds of (enhanced - vanilla)
    let per_clip: Vec<f64> = (0..clips)
        .map(|c| {
            (0..seeds)
                .map(|s| enhanced[s][c] as u8 as f64 - vanilla[s][c] as u8 as f64)
                .sum()
        })
        .collect();
    let denom = (seeds * clips) as f64;
    let point = per_clip.iter().sum::<f64>() / denom;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut stats: Vec<f64> = (0..reps)
        .map(|_| {
            (0..clips)
                .map(|_| per_clip[rng.gen_range(0..clips)])
                .sum::<f64>()
                / denom
        })
        .collect();
    stats.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    let q = |p: f64| stats[((p * (reps - 1) as f64).round() as usize).min(reps - 1)];
    (point, (q(0.025), q(0.975)))
}

/// Power of a two-sided one-sample (paired) t-test at level `alpha` with `n` pairs when the true
/// mean difference is `effect` standard deviations: P(|T'| > t_crit) for the noncentral t with
/// n - 1 degrees of freedom and noncentrality effect * sqrt(n), integrated over the chi-square.
pub fn paired_t_power(effect: f64, n: usize, alpha: f64) -> f64 {
    use statrs::distribution::{ChiSquared, Continuous, Normal};
    let df = (n - 1) as f64;
    let crit = StudentsT::new(0.0, 1.0, df)
        .expect("df > 0")
        .inverse_cdf(1.0 - alpha / 2.0);
    let ncp = effect * (n as f64).sqrt();
    let z = Normal::new(0.0, 1.0).expect("standard normal");
    let chi = ChiSquared::new(df).expect("df > 0");
    // T' = (Z + ncp) / sqrt(V / df): P(T' > c) = E_V[P(Z > c sqrt(V/df) - ncp)], both tails.
    let hi = df + 40.0 * (2.0 * df).sqrt() + 40.0;
    let steps = 4000;
    let h = hi / steps as f64;
    let mut acc = 0.0;
    for k in 0..=steps {
        let v = k as f64 * h;
        let w = if k == 0 || k == steps {
            1.0
        } else if k % 2 == 1 {
            4.0
        } else {
            2.0
        };
        let f = if v == 0.0 {
            if df < 2.0 {
                0.0
            } else {
                chi.pdf(v)
            }
        } else {
            chi.pdf(v)
        };
        let c = crit * (v / df).sqrt();
        acc += w * f * ((1.0 - z.cdf(c - ncp)) + z.cdf(-c - ncp));
    }
    acc * h / 3.0
}

/// The minimum detectable effect of a paired t-test over `n` seeds: the smallest mean difference
/// (in the units of `sd`, the standard deviation of the per-seed differences) detected with
/// probability `power` at level `alpha`.
pub fn minimum_detectable_effect(sd: f64, n: usize, alpha: f64, power: f64) -> f64 {
    if n < 2 || !sd.is_finite() {
        return f64::NAN;
    }
    let (mut lo, mut hi) = (0.0f64, 50.0f64);
    for _ in 0..80 {
        let mid = 0.5 * (lo + hi);
        if paired_t_power(mid, n, alpha) < power {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi) * sd
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_spread_is_no_evidence() {
        // three seeds that all moved by +2 points: no standard error, not significant
        let t = paired_t(&[2.0, 2.0, 2.0]);
        assert_eq!((t.mean, t.p, t.ci95), (2.0, 1.0, (2.0, 2.0)));
        assert_eq!(paired_t(&[5.0]).p, 1.0);
        assert!(paired_t(&[2.0, 2.1, 1.9]).p < 0.05);
        // the same difference of two accuracies computed from other counts: equal up to rounding
        let d = [
            100.0 * (20.0 / 48.0) - 100.0 * (18.0 / 48.0),
            100.0 * (30.0 / 48.0) - 100.0 * (28.0 / 48.0),
        ];
        assert_ne!(d[0], d[1]);
        assert_eq!(paired_t(&d).p, 1.0);
    }
}
