//! Uni-Hand's training losses in the public code's form (`netscripts/epoch_feat.py`): sums of
//! squared errors over masked steps, the angle loss between successive displacements, the
//! regularisation on decoded clean latents, contact BCE, and their weighted total.

use tch::{Kind, Reduction, Tensor};

/// Loss weights: regularisation, angle, x0-MSE (configs/traineval.yaml: 0.2, 0.01, 1.0).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LossWeights {
    pub regularisation: f64,
    pub angle: f64,
    pub mse: f64,
    /// Interaction-state BCE (a mean over steps, so 1.0 weighs it like one token).
    #[serde(default = "one")]
    pub contact: f64,
    /// Scale of the trajectory SSE and the regularisation (not in the public code, which uses
    /// 1): squared errors in normalised image units are small next to the latent x0 MSE.
    #[serde(default = "one")]
    pub trajectory: f64,
}

fn one() -> f64 {
    1.0
}

impl Default for LossWeights {
    fn default() -> Self {
        LossWeights {
            regularisation: 0.2,
            angle: 0.01,
            mse: 1.0,
            contact: 1.0,
            trajectory: 1.0,
        }
    }
}

/// Per-sample sum over steps and coordinates of ((a - b) * mask)^2; a, b [B, T, C], mask [B, T].
pub fn masked_sse(a: &Tensor, b: &Tensor, mask: &Tensor) -> Tensor {
    let m = mask.unsqueeze(-1);
    (a * &m - b * &m)
        .square()
        .sum_dim_intlist(&[1i64, 2][..], false, Kind::Float)
}

/// Cosine similarity of successive displacements [B, T-1] (torch eps 1e-8 semantics: a zero
/// step gives similarity 0).
pub fn step_cosine(pred: &Tensor, gt: &Tensor) -> Tensor {
    let t = pred.size()[1];
    let dp = pred.narrow(1, 1, t - 1) - pred.narrow(1, 0, t - 1);
    let dg = gt.narrow(1, 1, t - 1) - gt.narrow(1, 0, t - 1);
    let dot = (&dp * &dg).sum_dim_intlist(-1, false, Kind::Float);
    // max(|d|, eps) as sqrt(max(|d|^2, eps^2)): the same value, and no infinite gradient of
    // sqrt at a zero step.
    let np = dp
        .square()
        .sum_dim_intlist(-1, false, Kind::Float)
        .clamp_min(1e-16)
        .sqrt();
    let ng = dg
        .square()
        .sum_dim_intlist(-1, false, Kind::Float)
        .clamp_min(1e-16)
        .sqrt();
    dot / (np * ng)
}

/// (1 - cos) with a 0 appended, times the unobserved mask: the step from frame t to t+1 counts
/// when frame t is unobserved. Returns [B, T].
pub fn angle_distance(pred: &Tensor, gt: &Tensor, mask_unobserved: &Tensor) -> Tensor {
    let c = step_cosine(pred, gt);
    let d = Tensor::cat(
        &[(1.0 - c), mask_unobserved.narrow(1, 0, 1).zeros_like()],
        1,
    );
    d * mask_unobserved
}

/// Contact BCE (mean over all B*T entries, logs clamped at -100): predicted [B, T] probabilities
/// and 0/1 (or count) targets, both already masked.
pub fn contact_bce(pred: &Tensor, target: &Tensor) -> Tensor {
    pred.binary_cross_entropy::<Tensor>(target, None, Reduction::Mean)
}

/// Every term of the total loss, per sample where it is per sample.
#[derive(Debug)]
pub struct LossTerms {
    pub regularisation: Tensor,
    pub angle: Tensor,
    pub trajectory: Tensor,
    pub per_sample: Tensor,
    pub total: Tensor,
}

/// losses_r = w_mse mse + tT + traj + w_reg sse(vanilla) + w_ang sum(angle distance);
/// total = mean(losses_r * sampler weights) + contact.
#[allow(clippy::too_many_arguments)]
pub fn total_loss(
    pred: &Tensor,
    vanilla: &Tensor,
    gt: &Tensor,
    mask_valid: &Tensor,
    mask_unobserved: &Tensor,
    mse: &Tensor,
    t_t: &Tensor,
    sampler_weights: &Tensor,
    contact: Option<&Tensor>,
    w: &LossWeights,
) -> LossTerms {
    let regularisation = masked_sse(vanilla, gt, mask_valid) * (w.regularisation * w.trajectory);
    let angle =
        angle_distance(pred, gt, mask_unobserved).sum_dim_intlist(1, false, Kind::Float) * w.angle;
    let trajectory = masked_sse(pred, gt, mask_valid) * w.trajectory;
    let per_sample = mse * w.mse + t_t + &trajectory + &regularisation + &angle;
    let mut total = (&per_sample * sampler_weights).mean(Kind::Float);
    if let Some(c) = contact {
        total += c * w.contact;
    }
    LossTerms {
        regularisation,
        angle,
        trajectory,
        per_sample,
        total,
    }
}
