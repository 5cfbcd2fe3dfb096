//! The fixed map of `--injection add-probe-subspace`: x + a + γ (a M), M [A, F] writing the
//! latents' k most discriminative directions into the k directions where the features vary
//! least. An addition loses what the latents carry where it lays them over directions the
//! features' own signal uses (docs/runs.md: every amplifying form costs accuracy where the
//! features alone carry the answer); a rank-k map into the features' quietest directions adds
//! the latents' signal where the features have little to lose.

use tch::{Device, Kind, Tensor};

/// How many directions the map routes (the features' quietest k receive the latents' most
/// discriminative k). Fixed before any run of the form; a world whose features leave fewer
/// quiet directions pays for the excess in the probe that chooses γ.
pub const ROUTED_DIRECTIONS: usize = 8;

/// How loud the routed latents are at γ = 1.
#[derive(Clone, Copy, PartialEq, Eq, Debug, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Loudness {
    /// a M has the features' total spread, Σ_c var(x_c): each routed direction F / k times as
    /// loud as the features' average one (`add-probe-subspace`).
    Total,
    /// Each routed direction has the features' average spread, Σ_c var(x_c) / F
    /// (`add-probe-subspace-matched`).
    PerDirection,
}

/// Why a map could not be formed.
#[derive(Debug, thiserror::Error)]
pub enum SubspaceError {
    #[error("add-probe-subspace: {what} has {have} directions, fewer than the {k} routed ones")]
    TooNarrow {
        what: &'static str,
        have: usize,
        k: usize,
    },
    #[error("add-probe-subspace: {0} fit rows with a usable hand at the scored steps; need at least 2 per routed direction")]
    TooFewRows(usize),
}

/// M [A, F] for the fit part's `features` [N, T, F] and `added` [N, T, A], with `labels` the N
/// clips' targets (`classes` of them), read at the sequence `steps` (the arms' scored steps):
/// M = s V Uᵀ, V [A, k] an orthonormal basis of a's top-k Fisher directions (between-class over
/// within-class scatter, the within part ridge-regularised), U [F, k] the features' k
/// lowest-variance principal directions, s = sqrt(Σ_c var(x_c) / Σ var(a V)) so that a M has the
/// features' total spread ([`Loudness::Total`]), or sqrt(F / k) times less
/// ([`Loudness::PerDirection`]). Each basis column's largest entry is made positive, so the map
/// is a function of the data alone. Computed in f64 on the CPU.
pub fn subspace_map(
    features: &Tensor,
    added: &Tensor,
    labels: &[usize],
    classes: usize,
    steps: &[usize],
    k: usize,
    loudness: Loudness,
) -> Result<Tensor, SubspaceError> {
    let (f, a_dim) = (features.size()[2] as usize, added.size()[2] as usize);
    if a_dim < k {
        return Err(SubspaceError::TooNarrow {
            what: "the HM feature",
            have: a_dim,
            k,
        });
    }
    if f < k {
        return Err(SubspaceError::TooNarrow {
            what: "the branch input",
            have: f,
            k,
        });
    }
    let opts = (Kind::Double, Device::Cpu);
    let idx = Tensor::from_slice(&steps.iter().map(|&s| s as i64).collect::<Vec<_>>());
    let rows = |t: &Tensor| {
        let d = t.size()[2];
        t.to_device(Device::Cpu)
            .to_kind(Kind::Double)
            .index_select(1, &idx)
            .reshape([-1, d])
    };
    let (x, a) = (rows(features), rows(added));
    let y = Tensor::from_slice(
        &labels
            .iter()
            .flat_map(|&l| std::iter::repeat_n(l as i64, steps.len()))
            .collect::<Vec<_>>(),
    );
    // a's statistics over the rows with a usable hand (the others are zeros)
    let valid = a
        .abs()
        .sum_dim_intlist(-1, false, Kind::Double)
        .gt(0.0)
        .nonzero()
        .squeeze_dim(1);
    let (a, y) = (a.index_select(0, &valid), y.index_select(0, &valid));
    let n = a.size()[0];
    if n < 2 * k as i64 {
        return Err(SubspaceError::TooFewRows(n as usize));
    }
    let v = fisher_directions(&a, &y, classes, k, opts);
    let u = quietest_directions(&x, k);
    let spread = |t: &Tensor| {
        t.var_dim(0, true, false)
            .sum(Kind::Double)
            .double_value(&[])
    };
    let per = match loudness {
        Loudness::Total => 1.0,
        Loudness::PerDirection => k as f64 / f as f64,
    };
    let s = (per * spread(&x) / spread(&a.matmul(&v)).max(1e-12)).sqrt();
    Ok((v.matmul(&u.tr()) * s).to_kind(Kind::Float))
}

/// An orthonormal basis [A, k] of the k leading generalised eigenvectors of (S_b, S_w): the
/// directions along which the class means of `a` [n, A] differ most against the spread within
/// a class. S_w gets a ridge of 1e-3 of its mean eigenvalue, so rare classes cannot make it
/// singular.
fn fisher_directions(
    a: &Tensor,
    y: &Tensor,
    classes: usize,
    k: usize,
    opts: (Kind, Device),
) -> Tensor {
    let (n, d) = (a.size()[0], a.size()[1]);
    let mean = a.mean_dim(0, true, Kind::Double);
    let centred = a - &mean;
    let total = centred.tr().matmul(&centred) / n as f64;
    let counts = Tensor::zeros([classes as i64], opts).index_add(0, y, &Tensor::ones([n], opts));
    let sums = Tensor::zeros([classes as i64, d], opts).index_add(0, y, &centred);
    // class means (centred), weighted by their share of rows
    let means = &sums / counts.clamp_min(1.0).unsqueeze(1);
    let between = (means.tr() * (&counts / n as f64).unsqueeze(0)).matmul(&means);
    let within = &total - &between;
    let ridge = within.trace().double_value(&[]) / d as f64 * 1e-3;
    let within = within + Tensor::eye(d, opts) * ridge.max(1e-12);
    let l = within.linalg_cholesky(false);
    let l_inv = Tensor::linalg_inv(&l);
    let m = l_inv.matmul(&between).matmul(&l_inv.tr());
    let m = (&m + m.tr()) / 2.0;
    let (_, vecs) = m.linalg_eigh("L");
    // eigh sorts ascending: the last k are the leading ones
    let lead = vecs.narrow(1, d - k as i64, k as i64).flip([1]);
    let dirs = l_inv.tr().matmul(&lead);
    let (q, _) = Tensor::linalg_qr(&dirs, "reduced");
    signed(&q)
}

/// The k eigenvectors [F, k] of `x`'s covariance with the smallest eigenvalues.
fn quietest_directions(x: &Tensor, k: usize) -> Tensor {
    let centred = x - x.mean_dim(0, true, Kind::Double);
    let cov = centred.tr().matmul(&centred) / x.size()[0] as f64;
    let (_, vecs) = cov.linalg_eigh("L");
    signed(&vecs.narrow(1, 0, k as i64))
}

/// Each column flipped so that its entry of largest magnitude is positive.
fn signed(basis: &Tensor) -> Tensor {
    let largest = basis.abs().argmax(0, true);
    let sign = basis.gather(0, &largest, false).sign();
    basis * sign
}

#[cfg(test)]
mod tests {
    use super::*;

    /// n clips of 2 steps, F = A = 6: x is loud in channels 0-3 and quiet in 4-5; a carries the
    /// label in channel 0 and noise of the same size in channels 1-5.
    fn world(n: usize) -> (Tensor, Tensor, Vec<usize>) {
        let _rng = common::rng::torch_rng();
        tch::manual_seed(3);
        let labels: Vec<usize> = (0..n).map(|i| i % 3).collect();
        let code = Tensor::from_slice(&labels.iter().map(|&l| l as f32).collect::<Vec<_>>());
        let loud = Tensor::from_slice(&[10.0f32, 10.0, 10.0, 10.0, 0.1, 0.1]);
        let x = Tensor::randn([n as i64, 2, 6], (Kind::Float, Device::Cpu)) * loud;
        let a = Tensor::randn([n as i64, 2, 6], (Kind::Float, Device::Cpu));
        a.narrow(2, 0, 1)
            .copy_(&(code.view([-1, 1, 1]).expand([n as i64, 2, 1], false) * 3.0));
        (x, a, labels)
    }

    #[test]
    fn the_latents_discriminative_direction_lands_in_the_features_quiet_ones() {
        let (x, a, labels) = world(900);
        let m = subspace_map(&x, &a, &labels, 3, &[0, 1], 1, Loudness::Total).expect("a map");
        assert_eq!(m.size(), [6, 6]);
        // rank 1: row 0 (a's label channel) carries it, into columns 4-5 (x's quiet channels)
        let abs = m.abs();
        let row0 = abs.select(0, 0);
        let into_quiet = row0.narrow(0, 4, 2).sum(Kind::Float).double_value(&[]);
        let total = abs.sum(Kind::Float).double_value(&[]);
        assert!(into_quiet / total > 0.95, "{m}");
        // a M has the features' total spread
        let am = a.reshape([-1, 6]).matmul(&m);
        let spread = |t: &Tensor| t.var_dim(0, true, false).sum(Kind::Float).double_value(&[]);
        let ratio = spread(&am) / spread(&x.reshape([-1, 6]));
        assert!((ratio - 1.0).abs() < 0.05, "{ratio}");
        // per direction: the one routed direction has the features' average spread, 1/6 of it
        let even = subspace_map(&x, &a, &labels, 3, &[0, 1], 1, Loudness::PerDirection).unwrap();
        let ratio_even = spread(&a.reshape([-1, 6]).matmul(&even)) / spread(&am);
        assert!((ratio_even - 1.0 / 6.0).abs() < 1e-4, "{ratio_even}");
        // a function of the data: the same inputs give the same bits
        let again = subspace_map(&x, &a, &labels, 3, &[0, 1], 1, Loudness::Total).expect("a map");
        assert!(m.equal(&again));
    }

    #[test]
    fn every_direction_routed_is_a_rotation_at_the_uniform_scale() {
        let (x, a, labels) = world(900);
        let m = subspace_map(&x, &a, &labels, 3, &[0, 1], 6, Loudness::PerDirection).unwrap();
        let flat = |t: &Tensor| t.reshape([-1, 6]);
        let spread = |t: &Tensor| t.var_dim(0, true, false).sum(Kind::Float).double_value(&[]);
        // M = s R with R orthogonal and s = sqrt(Σ var x / Σ var a): a R keeps a's spectrum
        let s2 = spread(&flat(&x)) / spread(&flat(&a));
        let gram = m.matmul(&m.tr()) / s2;
        let off = (gram - Tensor::eye(6, (Kind::Float, Device::Cpu)))
            .abs()
            .max();
        assert!(off.double_value(&[]) < 1e-3, "{m}");
        let ratio = spread(&flat(&a).matmul(&m)) / spread(&flat(&x));
        assert!((ratio - 1.0).abs() < 1e-3, "{ratio}");
        // a's label channel still lands in x's quietest directions
        let row0 = m.abs().select(0, 0);
        let into_quiet = row0.narrow(0, 4, 2).sum(Kind::Float) / row0.sum(Kind::Float);
        assert!(into_quiet.double_value(&[]) > 0.95, "{m}");
    }

    #[test]
    fn too_few_directions_or_rows_are_named() {
        let (x, a, labels) = world(30);
        let wide = subspace_map(&x, &a, &labels, 3, &[0], 7, Loudness::Total).unwrap_err();
        assert!(
            wide.to_string().contains("HM feature has 6 directions"),
            "{wide}"
        );
        let none = Tensor::zeros([30, 2, 6], (Kind::Float, Device::Cpu));
        let empty = subspace_map(&x, &none, &labels, 3, &[0], 2, Loudness::Total).unwrap_err();
        assert!(matches!(empty, SubspaceError::TooFewRows(0)), "{empty}");
    }
}
