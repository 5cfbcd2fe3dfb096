//! The DiffuSeq-style diffusion of Uni-Hand's predecessors (MMTwin / Diff-IP2D): the "sqrt"
//! schedule, partial noising of the future tokens only, the one-step posterior with the fixed
//! large variance, the gap loop used for sampling, and the x0-prediction training terms.
//!
//! The schedule is kept in float64 like the reference's NumPy arrays; per-timestep coefficients
//! are cast to float32 before use (`_extract_into_tensor`), so all tensor arithmetic is float32.

use tch::{Kind, Tensor};

/// alpha_bar(s) = 1 - sqrt(s + 1e-4) of the "sqrt" schedule.
fn sqrt_alpha_bar(s: f64) -> f64 {
    1.0 - (s + 0.0001).sqrt()
}

/// Every per-timestep array of a `GaussianDiffusion` built from `betas`.
#[derive(Debug, Clone, PartialEq)]
pub struct Schedule {
    pub betas: Vec<f64>,
    pub alphas_cumprod: Vec<f64>,
    pub alphas_cumprod_prev: Vec<f64>,
    pub alphas_cumprod_next: Vec<f64>,
    pub sqrt_alphas_cumprod: Vec<f64>,
    pub sqrt_one_minus_alphas_cumprod: Vec<f64>,
    pub log_one_minus_alphas_cumprod: Vec<f64>,
    pub sqrt_recip_alphas_cumprod: Vec<f64>,
    pub sqrt_recipm1_alphas_cumprod: Vec<f64>,
    pub posterior_variance: Vec<f64>,
    pub posterior_log_variance_clipped: Vec<f64>,
    pub posterior_mean_coef1: Vec<f64>,
    pub posterior_mean_coef2: Vec<f64>,
    /// The "fixed large" variance sampling uses: posterior_variance[1] at 0, beta_t elsewhere.
    pub model_variance: Vec<f64>,
    pub model_log_variance: Vec<f64>,
}

/// The raw "sqrt" betas: beta_i = min(1 - abar((i+1)/T) / abar(i/T), 0.999).
pub fn sqrt_betas(t: usize) -> Vec<f64> {
    (0..t)
        .map(|i| {
            (1.0 - sqrt_alpha_bar((i + 1) as f64 / t as f64) / sqrt_alpha_bar(i as f64 / t as f64))
                .min(0.999)
        })
        .collect()
}

impl Schedule {
    /// `GaussianDiffusion(betas)`.
    pub fn from_betas(betas: Vec<f64>) -> Self {
        let n = betas.len();
        let alphas: Vec<f64> = betas.iter().map(|b| 1.0 - b).collect();
        let mut ac = Vec::with_capacity(n);
        let mut p = 1.0;
        for a in &alphas {
            p *= a;
            ac.push(p);
        }
        let prev: Vec<f64> = std::iter::once(1.0)
            .chain(ac[..n - 1].iter().copied())
            .collect();
        let next: Vec<f64> = ac[1..]
            .iter()
            .copied()
            .chain(std::iter::once(0.0))
            .collect();
        let map = |f: &dyn Fn(usize) -> f64| (0..n).map(f).collect::<Vec<f64>>();
        let pv = map(&|i| betas[i] * (1.0 - prev[i]) / (1.0 - ac[i]));
        let model_variance = map(&|i| if i == 0 { pv[1] } else { betas[i] });
        Schedule {
            alphas_cumprod_prev: prev.clone(),
            alphas_cumprod_next: next,
            sqrt_alphas_cumprod: map(&|i| ac[i].sqrt()),
            sqrt_one_minus_alphas_cumprod: map(&|i| (1.0 - ac[i]).sqrt()),
            log_one_minus_alphas_cumprod: map(&|i| (1.0 - ac[i]).ln()),
            sqrt_recip_alphas_cumprod: map(&|i| (1.0 / ac[i]).sqrt()),
            sqrt_recipm1_alphas_cumprod: map(&|i| (1.0 / ac[i] - 1.0).sqrt()),
            posterior_log_variance_clipped: map(&|i| if i == 0 { pv[1].ln() } else { pv[i].ln() }),
            posterior_mean_coef1: map(&|i| betas[i] * prev[i].sqrt() / (1.0 - ac[i])),
            posterior_mean_coef2: map(&|i| (1.0 - prev[i]) * alphas[i].sqrt() / (1.0 - ac[i])),
            model_log_variance: model_variance.iter().map(|v| v.ln()).collect(),
            model_variance,
            posterior_variance: pv,
            alphas_cumprod: ac,
            betas,
        }
    }

    /// The plain `GaussianDiffusion` of the sqrt schedule with T steps.
    pub fn sqrt_base(t: usize) -> Self {
        Self::from_betas(sqrt_betas(t))
    }

    /// What `create_model_and_diffusion` builds: a `SpacedDiffusion` keeping every step, whose
    /// betas are recomputed as 1 - abar_t / abar_{t-1}.
    pub fn sqrt_spaced(t: usize) -> Self {
        let base = Self::sqrt_base(t);
        let mut last = 1.0;
        let betas = base
            .alphas_cumprod
            .iter()
            .map(|&a| {
                let b = 1.0 - a / last;
                last = a;
                b
            })
            .collect();
        Self::from_betas(betas)
    }

    /// The respaced diffusion over the visited timesteps `visits` (any order): betas
    /// 1 - abar[t_k] / abar[t_{k-1}] over the ascending visits, so each visit's posterior jumps to
    /// the next visited level (improved-diffusion's `SpacedDiffusion(use_timesteps)`). Returns the
    /// schedule (indexed by k) and the original timestep of each k.
    pub fn respaced(&self, visits: &[i64]) -> (Schedule, Vec<i64>) {
        let mut ts: Vec<i64> = visits.to_vec();
        ts.sort_unstable();
        ts.dedup();
        let mut last = 1.0;
        let betas = ts
            .iter()
            .map(|&t| {
                let a = self.alphas_cumprod[t as usize];
                let b = 1.0 - a / last;
                last = a;
                b
            })
            .collect();
        (Self::from_betas(betas), ts)
    }

    pub fn num_timesteps(&self) -> usize {
        self.betas.len()
    }

    /// `_extract_into_tensor`: arr[t] as float32, shaped [B, 1, 1] for broadcasting over [B, L, D].
    pub fn extract(&self, arr: &[f64], t: &Tensor) -> Tensor {
        let idx = Vec::<i64>::try_from(t).expect("int64 timesteps");
        let v: Vec<f32> = idx.iter().map(|&i| arr[i as usize] as f32).collect();
        Tensor::from_slice(&v)
            .view([-1, 1, 1])
            .to_device(t.device())
    }

    /// The float timesteps the denoiser receives (`rescale_timesteps`: t * 1000 / T).
    pub fn scale_timesteps(&self, t: &Tensor) -> Tensor {
        t.to_kind(Kind::Float) * (1000.0 / self.num_timesteps() as f64)
    }

    /// Partial noising: sqrt(abar_t) x0 + sqrt(1 - abar_t) eps where `mask` is 1 (future
    /// tokens), x0 exactly where it is 0. `mask` is [B, L].
    pub fn q_sample(
        &self,
        x_start: &Tensor,
        t: &Tensor,
        noise: &Tensor,
        mask: Option<&Tensor>,
    ) -> Tensor {
        let xt = self.extract(&self.sqrt_alphas_cumprod, t) * x_start
            + self.extract(&self.sqrt_one_minus_alphas_cumprod, t) * noise;
        match mask {
            None => xt,
            Some(m) => x_start.where_self(&m.unsqueeze(-1).eq(0.0), &xt),
        }
    }

    /// `p_mean_variance` given the denoiser's x0 prediction: (mean, variance, log variance, x0).
    pub fn p_mean_variance(
        &self,
        x0_hat: &Tensor,
        x_t: &Tensor,
        t: &Tensor,
        clip: bool,
    ) -> (Tensor, Tensor, Tensor, Tensor) {
        let x0 = if clip {
            x0_hat.clamp(-1.0, 1.0)
        } else {
            x0_hat.shallow_clone()
        };
        let mean = self.extract(&self.posterior_mean_coef1, t) * &x0
            + self.extract(&self.posterior_mean_coef2, t) * x_t;
        let var = self.extract(&self.model_variance, t).expand_as(x_t);
        let logv = self.extract(&self.model_log_variance, t).expand_as(x_t);
        (mean, var, logv, x0)
    }

    /// `p_sample`: mean + [t != 0] exp(0.5 log var) noise, then the observed tokens (`observed`
    /// = 1) re-anchored to `x_start`.
    pub fn p_sample(
        &self,
        x0_hat: &Tensor,
        x_t: &Tensor,
        t: &Tensor,
        noise: &Tensor,
        x_start: &Tensor,
        observed: &Tensor,
    ) -> Tensor {
        let (mean, _, logv, _) = self.p_mean_variance(x0_hat, x_t, t, false);
        let nonzero = t.ne(0).to_kind(Kind::Float).view([-1, 1, 1]);
        let s = mean + nonzero * (logv * 0.5).exp() * noise;
        x_start.where_self(&observed.unsqueeze(-1).eq(1.0), &s)
    }

    /// The visited timesteps of the gap loop, as the public `p_sample_loop` visits them: T-1,
    /// T-1-g, ... down to the last one >= 0. It reaches t = 0 only when g divides T-1 (g = 9:
    /// 112 visits, the public setting; g = 999: t = 999 then 0); otherwise (g = 50: 999 ... 49)
    /// the last visit still adds its posterior noise, as in the reference. With the respaced
    /// posterior ([`respaced`](Self::respaced)) the last visit is level 0 and adds none.
    pub fn gap_indices(&self, gap: usize) -> Vec<i64> {
        (0..self.num_timesteps() as i64)
            .rev()
            .step_by(gap.max(1))
            .collect()
    }

    /// Mean over tokens and channels of ((target - out) * mask_valid)^2 per sample, with the
    /// unperturbed x0 as target where t = 0 (DiffuSeq's `training_losses_seq2seq`).
    pub fn x0_mse(
        &self,
        x_start: &Tensor,
        x_start_perturbed: &Tensor,
        out: &Tensor,
        t: &Tensor,
        mask_valid: &Tensor,
    ) -> Tensor {
        let m = mask_valid.unsqueeze(-1);
        let mse = (x_start_perturbed * &m - out * &m).square().mean_dim(
            &[1i64, 2][..],
            false,
            Kind::Float,
        );
        let t0 = (x_start * &m - out * &m)
            .square()
            .mean_dim(&[1i64, 2][..], false, Kind::Float);
        t0.where_self(&t.eq(0), &mse)
    }

    /// The tT prior term: mean of (sqrt(abar_{T-1}) x0)^2 per sample.
    pub fn t_t_loss(&self, x_start: &Tensor) -> Tensor {
        let c = self.sqrt_alphas_cumprod[self.num_timesteps() - 1] as f32;
        (x_start * c as f64)
            .square()
            .mean_dim(&[1i64, 2][..], false, Kind::Float)
    }
}

/// Sinusoidal timestep embedding (cos half first, then sin; a zero column for odd `dim`),
/// computed with the reference's float32 operations in the reference's order.
pub fn timestep_embedding(t: &Tensor, dim: usize, max_period: f64) -> Tensor {
    let half = (dim / 2) as i64;
    // `/ half` with an integer scalar, as the reference divides by the Python int.
    let freqs = (Tensor::arange(half, (Kind::Float, t.device())) * (-max_period.ln()) / half).exp();
    let args = t.to_kind(Kind::Float).unsqueeze(1) * freqs.unsqueeze(0);
    let emb = Tensor::cat(&[args.cos(), args.sin()], -1);
    if dim % 2 == 1 {
        Tensor::cat(&[emb.shallow_clone(), emb.narrow(1, 0, 1).zeros_like()], -1)
    } else {
        emb
    }
}

/// The loss-aware timestep sampler ("second-moment resampler" of improved DDPM): keeps the last
/// `history` losses per timestep; once every timestep has them, samples t with probability
/// proportional to sqrt(E[loss^2]) (mixed with 1e-3 uniform) and returns importance weights
/// 1 / (T p_t); before that, uniform with weight 1.
#[derive(Debug, Clone)]
pub struct LossAwareSampler {
    history: usize,
    losses: Vec<Vec<f64>>,
}

impl LossAwareSampler {
    pub fn new(num_timesteps: usize) -> Self {
        LossAwareSampler {
            history: 10,
            losses: vec![Vec::new(); num_timesteps],
        }
    }

    fn weights(&self) -> Vec<f64> {
        let n = self.losses.len();
        if self.losses.iter().any(|l| l.len() < self.history) {
            return vec![1.0 / n as f64; n];
        }
        let w: Vec<f64> = self
            .losses
            .iter()
            .map(|l| (l.iter().map(|x| x * x).sum::<f64>() / l.len() as f64).sqrt())
            .collect();
        let s: f64 = w.iter().sum();
        w.iter()
            .map(|x| x / s * (1.0 - 1e-3) + 1e-3 / n as f64)
            .collect()
    }

    /// Draws `batch` timesteps with a generator; returns (t, importance weights).
    pub fn sample(&self, batch: usize, rng: &mut impl rand::Rng) -> (Vec<i64>, Vec<f32>) {
        let p = self.weights();
        let dist = rand::distributions::WeightedIndex::new(&p).expect("positive weights");
        let n = p.len() as f64;
        let t: Vec<i64> = (0..batch)
            .map(|_| rand::distributions::Distribution::sample(&dist, rng) as i64)
            .collect();
        let w = t
            .iter()
            .map(|&i| (1.0 / (n * p[i as usize])) as f32)
            .collect();
        (t, w)
    }

    /// Records the per-sample losses of the drawn timesteps.
    pub fn update(&mut self, t: &[i64], losses: &[f64]) {
        for (&ti, &l) in t.iter().zip(losses) {
            let h = &mut self.losses[ti as usize];
            if h.len() == self.history {
                h.remove(0);
            }
            h.push(l);
        }
    }

    /// The state, for checkpoints.
    pub fn state(&self) -> &Vec<Vec<f64>> {
        &self.losses
    }
    pub fn restore(&mut self, losses: Vec<Vec<f64>>) {
        self.losses = losses;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gap_loop_visits_as_the_reference() {
        let s = Schedule::sqrt_spaced(1000);
        // a gap that divides T - 1 ends at t = 0
        let v9 = s.gap_indices(9);
        assert_eq!((v9.len(), v9[0], v9[111]), (112, 999, 0));
        assert_eq!(s.gap_indices(999), vec![999, 0]);
        // one that does not never reaches t = 0: the reference's last step still adds noise
        let v50 = s.gap_indices(50);
        assert_eq!(v50, (0..20).map(|k| 999 - 50 * k).collect::<Vec<i64>>());
        assert_eq!(*v50.last().unwrap(), 49);
        // the respaced posterior makes that last visit its level 0 (no noise added)
        let (_, map) = s.respaced(&v50);
        assert_eq!((map[0], map.len()), (49, 20));
    }
}
