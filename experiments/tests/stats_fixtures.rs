//! The suite's statistics against values computed independently with scipy and statsmodels
//! (`scripts/stats_fixtures.py` writes `fixtures/stats_scipy.json`), and the cluster bootstrap
//! against its normal approximation.

use experiments::stats::{
    cluster_bootstrap, holm, mcnemar_exact, minimum_detectable_effect, paired_t, paired_t_power,
};

fn fixture() -> serde_json::Value {
    let p =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/stats_scipy.json");
    serde_json::from_str(
        &std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())),
    )
    .unwrap()
}

fn f(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap()
}

#[test]
fn paired_t_holm_and_binomial_match_scipy() {
    let fx = fixture();
    for c in fx["paired_t"].as_array().unwrap() {
        let d: Vec<f64> = c["diffs"].as_array().unwrap().iter().map(f).collect();
        let r = paired_t(&d);
        assert!((r.mean - f(&c["mean"])).abs() < 1e-12);
        assert!((r.p - f(&c["p"])).abs() < 1e-9, "{} vs {}", r.p, c["p"]);
        assert!(
            (r.ci95.0 - f(&c["ci95"][0])).abs() < 1e-9
                && (r.ci95.1 - f(&c["ci95"][1])).abs() < 1e-9
        );
    }
    for c in fx["holm"].as_array().unwrap() {
        let p: Vec<f64> = c["p"].as_array().unwrap().iter().map(f).collect();
        for (a, b) in holm(&p).iter().zip(c["adjusted"].as_array().unwrap()) {
            assert!((a - f(b)).abs() < 1e-12);
        }
    }
    for c in fx["binomtest"].as_array().unwrap() {
        let (k, n) = (
            c["k"].as_u64().unwrap() as usize,
            c["n"].as_u64().unwrap() as usize,
        );
        // k pairs favour a, n - k favour b
        let a: Vec<bool> = (0..n).map(|i| i < k).collect();
        let b: Vec<bool> = (0..n).map(|i| i >= k).collect();
        let (_, _, p) = mcnemar_exact(&a, &b);
        assert!(
            (p - f(&c["p"])).abs() < 1e-9,
            "k {k} n {n}: {p} vs {}",
            c["p"]
        );
    }
}

#[test]
fn power_and_minimum_detectable_effect_match_statsmodels() {
    let fx = fixture();
    for c in fx["power_at"].as_array().unwrap() {
        let p = paired_t_power(
            f(&c["effect"]),
            c["n"].as_u64().unwrap() as usize,
            f(&c["alpha"]),
        );
        assert!((p - f(&c["power"])).abs() < 1e-5, "{p} vs {}", c["power"]);
    }
    for c in fx["power"].as_array().unwrap() {
        let n = c["n"].as_u64().unwrap() as usize;
        let e = minimum_detectable_effect(2.0, n, f(&c["alpha"]), f(&c["power"]));
        assert!(
            (e / 2.0 - f(&c["effect"])).abs() < 1e-4,
            "n {n}: {} vs {}",
            e / 2.0,
            c["effect"]
        );
    }
}

#[test]
fn cluster_bootstrap_agrees_with_its_normal_approximation() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let (seeds, clips) = (5, 2000);
    // clips differ in difficulty (shared by the seeds of a clip), the enhanced arm hits 3 points more often
    let difficulty: Vec<f64> = (0..clips).map(|_| rng.gen_range(0.1..0.9)).collect();
    let v: Vec<Vec<bool>> = (0..seeds)
        .map(|_| difficulty.iter().map(|&p| rng.gen_bool(p)).collect())
        .collect();
    let e: Vec<Vec<bool>> = (0..seeds)
        .map(|_| {
            difficulty
                .iter()
                .map(|&p| rng.gen_bool((p + 0.03).min(1.0)))
                .collect()
        })
        .collect();
    let (point, (lo, hi)) = cluster_bootstrap(&v, &e, 4000, 7);
    let per_clip: Vec<f64> = (0..clips)
        .map(|c| {
            (0..seeds)
                .map(|s| e[s][c] as u8 as f64 - v[s][c] as u8 as f64)
                .sum::<f64>()
                / seeds as f64
        })
        .collect();
    let m = per_clip.iter().sum::<f64>() / clips as f64;
    let sd = (per_clip.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (clips - 1) as f64).sqrt();
    let half = 1.96 * sd / (clips as f64).sqrt();
    assert!((point - m).abs() < 1e-12);
    assert!(
        ((hi - lo) / 2.0 - half).abs() < 0.1 * half,
        "bootstrap half-width {} vs normal {half}",
        (hi - lo) / 2.0
    );
    assert!(lo < point && point < hi);
}
