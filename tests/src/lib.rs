//! The one helper every crate's tests use to find their fixtures: `tests/fixtures/` of this
//! repository (golden sets in `golden/<set>`, real annotation files in `data/<name>`), or the
//! folder named by `UNIHAND_SHARED`, which must hold the same names. Sizes are always read from a
//! fixture's manifest, never written into a test, so any golden set placed there runs.

use std::path::{Path, PathBuf};

/// The environment variable that points the tests at another folder of fixtures.
pub const FIXTURES_ENV: &str = "UNIHAND_SHARED";

/// The workspace root (the folder of the top-level `Cargo.toml`).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ has a parent")
        .to_path_buf()
}

/// `$UNIHAND_SHARED` when set, else the repository's own `tests/fixtures`.
pub fn fixtures_dir() -> PathBuf {
    match std::env::var_os(FIXTURES_ENV) {
        Some(p) => PathBuf::from(p),
        None => workspace_root().join("tests").join("fixtures"),
    }
}

/// `golden/<set>` of the fixtures (e.g. `rulstm`, `unihand`); panics with a clear message when
/// absent.
pub fn golden_dir(set: &str) -> PathBuf {
    let d = fixtures_dir().join("golden").join(set);
    assert!(
        d.is_dir(),
        "golden set {} not found ({FIXTURES_ENV} must name a folder holding golden/{set})",
        d.display()
    );
    d
}

/// A golden set's `manifest.json`.
pub fn golden_manifest(set: &str) -> serde_json::Value {
    let p = golden_dir(set).join("manifest.json");
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// `data/<name>` of the fixtures (e.g. `ek55`, the real RU-LSTM split CSVs).
pub fn fixture_data(name: &str) -> PathBuf {
    let d = fixtures_dir().join("data").join(name);
    assert!(
        d.is_dir(),
        "fixture data {} not found ({FIXTURES_ENV} must name a folder holding data/{name})",
        d.display()
    );
    d
}

/// A learned behaviour judged over training seeds, so that the verdict does not rest on one
/// training run (float32 kernels differ between CPUs and thread counts, and so do the runs).
/// Each entry of `gains` is one seed's paired gain (for example the mean over validation windows
/// of the worse configuration's error minus the better one's); the verdict is that the two-sided
/// 95 % t interval of their mean, on n - 1 degrees of freedom, lies above 0: the margin is
/// t * sd / sqrt(n), the seed-to-seed spread measured in the same test.
#[derive(Debug, Clone)]
pub struct SeedGains {
    pub gains: Vec<f64>,
    pub mean: f64,
    /// Seed-to-seed standard deviation of the gains.
    pub sd: f64,
    pub lo: f64,
    pub hi: f64,
}

impl SeedGains {
    pub fn new(gains: Vec<f64>) -> Self {
        use statrs::distribution::{ContinuousCDF, StudentsT};
        let n = gains.len();
        assert!(
            n >= 2,
            "a seed-level verdict needs at least 2 seeds, got {n}"
        );
        let mean = gains.iter().sum::<f64>() / n as f64;
        let sd = (gains.iter().map(|g| (g - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt();
        let t = StudentsT::new(0.0, 1.0, (n - 1) as f64)
            .expect("n - 1 > 0 degrees of freedom")
            .inverse_cdf(0.975);
        let h = t * sd / (n as f64).sqrt();
        SeedGains {
            gains,
            mean,
            sd,
            lo: mean - h,
            hi: mean + h,
        }
    }

    /// The gain is positive at the seed level: its interval over seeds excludes 0.
    pub fn holds(&self) -> bool {
        self.lo > 0.0
    }
}

impl std::fmt::Display for SeedGains {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let per: Vec<String> = self.gains.iter().map(|g| format!("{g:+.4}")).collect();
        write!(
            f,
            "gain {:+.4} [{:+.4}, {:+.4}] over {} seeds (seed-to-seed sd {:.4}; per seed {})",
            self.mean,
            self.lo,
            self.hi,
            self.gains.len(),
            self.sd,
            per.join(" ")
        )
    }
}

#[cfg(test)]
mod tests {
    use super::SeedGains;

    #[test]
    fn seed_gains_use_the_t_interval_over_seeds() {
        let g = SeedGains::new(vec![1.0, 2.0, 3.0]);
        assert_eq!((g.mean, g.sd), (2.0, 1.0));
        // t(0.975, 2) = 4.3027
        assert!(
            (g.lo - (2.0 - 4.302_652_7 / 3f64.sqrt())).abs() < 1e-6,
            "{g}"
        );
        assert!(!g.holds());
        assert!(SeedGains::new(vec![0.05, 0.06, 0.055]).holds());
        assert!(!SeedGains::new(vec![0.05, 0.06, -0.01]).holds());
    }
}
