//! Paired statistics on top of statrs' distributions (statrs has no paired tests or intervals).

use statrs::distribution::{Binomial, ContinuousCDF, DiscreteCDF, StudentsT};

/// Mean, 95 % t interval and two-sided p-value of paired differences (a one-sample t-test on
/// the differences).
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
    let var = if n > 1 { diffs.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / (n - 1) as f64 } else { f64::NAN };
    let sd = var.sqrt();
    let se = sd / (n as f64).sqrt();
    if n < 2 || se == 0.0 || !se.is_finite() {
        let p = if mean == 0.0 { 1.0 } else { 0.0 };
        return PairedT { n, mean, sd, ci95: (mean, mean), p };
    }
    let t = StudentsT::new(0.0, 1.0, (n - 1) as f64).expect("n >= 2");
    let q = t.inverse_cdf(0.975);
    let p = 2.0 * (1.0 - t.cdf((mean / se).abs()));
    PairedT { n, mean, sd, ci95: (mean - q * se, mean + q * se), p }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paired_t_matches_scipy() {
        // scipy.stats.ttest_1samp([0.1, -0.2, 0.3, 0.4, 0.0, 0.25], 0): t = 1.57705, p = 0.175610
        let r = paired_t(&[0.1, -0.2, 0.3, 0.4, 0.0, 0.25]);
        assert!((r.p - 0.175610).abs() < 1e-5, "{r:?}");
        assert!((r.mean - 0.141666).abs() < 1e-5);
        // scipy.stats.t.interval(0.95, 5, loc=mean, scale=sem) = (-0.089249, 0.372582)
        assert!((r.ci95.0 + 0.089249).abs() < 1e-5 && (r.ci95.1 - 0.372582).abs() < 1e-5, "{r:?}");
    }

    #[test]
    fn holm_matches_statsmodels() {
        // statsmodels.stats.multitest.multipletests([0.01, 0.04, 0.03, 0.2], method='holm')[1]
        // = [0.04, 0.09, 0.09, 0.2]
        let h = holm(&[0.01, 0.04, 0.03, 0.2]);
        for (a, b) in h.iter().zip([0.04, 0.09, 0.09, 0.2]) {
            assert!((a - b).abs() < 1e-12, "{h:?}");
        }
    }

    #[test]
    fn mcnemar_matches_scipy_binomtest() {
        // 12 discordant pairs, 10 favour b: scipy.stats.binomtest(2, 12, 0.5).pvalue = 0.038574
        let a: Vec<bool> = (0..30).map(|k| k < 2 || (12..20).contains(&k)).collect();
        let b: Vec<bool> = (0..30).map(|k| (2..12).contains(&k) || (12..20).contains(&k)).collect();
        let (ob, oa, p) = mcnemar_exact(&a, &b);
        assert_eq!((ob, oa), (10, 2));
        assert!((p - 0.038574).abs() < 1e-5, "{p}");
    }
}
