//! Trajectory evaluation: ADE and FDE in normalised canvas units, against constant velocity
//! (CVH) and an MLP on the same inputs; mean and 95 % interval (normal approximation, n large).

use crate::dataset::WindowSet;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

/// Mean with a 95 % interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeanCi {
    pub mean: f64,
    pub lo: f64,
    pub hi: f64,
    pub n: usize,
}

pub fn mean_ci(v: &[f64]) -> MeanCi {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let sd = (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt();
    let h = 1.96 * sd / n.sqrt();
    MeanCi { mean: m, lo: m - h, hi: m + h, n: v.len() }
}

/// ADE and FDE of one method.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryErrors {
    pub ade: MeanCi,
    pub fde: MeanCi,
}

/// Per-window ADE (mean over future steps) and FDE (last step) of predictions [n, N_f, 2].
pub fn per_window_errors(pred: &Tensor, gt: &Tensor) -> (Vec<f64>, Vec<f64>) {
    let d = (pred - gt).square().sum_dim_intlist(-1, false, Kind::Float).sqrt(); // [n, N_f]
    let ade = Vec::<f64>::try_from(d.mean_dim(1, false, Kind::Double)).expect("f64");
    let fde = Vec::<f64>::try_from(d.select(1, -1).to_kind(Kind::Double)).expect("f64");
    (ade, fde)
}

pub fn errors(pred: &Tensor, gt: &Tensor) -> TrajectoryErrors {
    let (a, f) = per_window_errors(pred, gt);
    TrajectoryErrors { ade: mean_ci(&a), fde: mean_ci(&f) }
}

/// Stationary: the last past waypoint (the latest observed position, after the backward fill)
/// held over the future.
pub fn stationary(set: &WindowSet, idx: &[i64], n_future: usize) -> Tensor {
    let wp = set.batch.past_waypoints.index_select(0, &Tensor::from_slice(idx));
    let np = wp.size()[1];
    wp.select(1, np - 1).narrow(-1, 0, 2).unsqueeze(1).expand([-1, n_future as i64, 2], false).contiguous()
}

/// Constant velocity from the last two valid past waypoints (constant position with fewer).
pub fn constant_velocity(set: &WindowSet, idx: &[i64], n_future: usize) -> Tensor {
    let wp = set.batch.past_waypoints.index_select(0, &Tensor::from_slice(idx));
    let rows = Vec::<f32>::try_from(wp.flatten(0, -1)).expect("f32");
    let np = wp.size()[1] as usize;
    let mut out = Vec::with_capacity(idx.len() * n_future * 2);
    for w in rows.chunks(np * 3) {
        let valid: Vec<usize> = (0..np).filter(|&j| w[j * 3 + 2] > 0.5).collect();
        let (x, y, vx, vy) = match valid.as_slice() {
            [.., a, b] => {
                let (xa, ya, xb, yb) = (w[a * 3], w[a * 3 + 1], w[b * 3], w[b * 3 + 1]);
                let dt = (*b - *a) as f32;
                (xb, yb, (xb - xa) / dt, (yb - ya) / dt)
            }
            [b] => (w[b * 3], w[b * 3 + 1], 0.0, 0.0),
            [] => (w[(np - 1) * 3], w[(np - 1) * 3 + 1], 0.0, 0.0),
        };
        let last = *valid.last().unwrap_or(&(np - 1));
        for k in 1..=n_future {
            let steps = (np - 1 - last + k) as f32;
            out.extend([x + vx * steps, y + vy * steps]);
        }
    }
    Tensor::from_slice(&out).view([idx.len() as i64, n_future as i64, 2])
}

/// The MLP baseline: past waypoints relative to the last one (plus that anchor), past egomotion
/// and the mean past visual feature, flattened, -> 2 hidden layers -> future displacements from
/// the anchor, trained with MSE on the training windows. Predicting displacements (not absolute
/// positions) makes staying put its easy default, as for the anchored Uni-Hand.
pub struct MlpBaseline {
    _vs: nn::VarStore,
    net: nn::Sequential,
    n_future: i64,
}

/// The last past waypoint [n, 1, 2].
fn mlp_anchor(wp: &Tensor) -> Tensor {
    let np = wp.size()[1];
    wp.narrow(1, np - 1, 1).narrow(-1, 0, 2)
}

fn mlp_inputs(set: &WindowSet, idx: &Tensor, np: i64) -> (Tensor, Tensor) {
    let b = set.select(idx);
    let n = idx.size()[0];
    let a = mlp_anchor(&b.past_waypoints);
    let rel = Tensor::cat(&[b.past_waypoints.narrow(-1, 0, 2) - &a, b.past_waypoints.narrow(-1, 2, 1)], -1);
    let x = Tensor::cat(&[rel.reshape([n, -1]), a.reshape([n, 2]), b.egomotion.narrow(1, 0, np).reshape([n, -1]), b.visual.narrow(1, 0, np).mean_dim(1, false, Kind::Float)], 1);
    (x, a)
}

impl MlpBaseline {
    pub fn train(set: &WindowSet, idx: &[i64], n_past: usize, n_future: usize, hidden: i64, epochs: usize, seed: i64) -> Self {
        let _rng = rulstm::train::torch_rng();
        tch::manual_seed(seed);
        let np = n_past as i64;
        let (x_all, anchor) = mlp_inputs(set, &Tensor::from_slice(idx), np);
        let y_all = (set.batch.future_waypoints.index_select(0, &Tensor::from_slice(idx)) - anchor).reshape([idx.len() as i64, -1]);
        let vs = nn::VarStore::new(Device::Cpu);
        let d = x_all.size()[1];
        let p = vs.root();
        let net = nn::seq()
            .add(nn::linear(&p / "l0", d, hidden, Default::default()))
            .add_fn(|x| x.relu())
            .add(nn::linear(&p / "l1", hidden, hidden, Default::default()))
            .add_fn(|x| x.relu())
            .add(nn::linear(&p / "l2", hidden, 2 * n_future as i64, Default::default()));
        let mut opt = nn::Adam::default().build(&vs, 1e-3).expect("adam");
        let n = idx.len() as i64;
        for _ in 0..epochs {
            let perm = Tensor::randperm(n, (Kind::Int64, Device::Cpu));
            let mut s = 0;
            while s < n {
                let e = (s + 256).min(n);
                let bi = perm.narrow(0, s, e - s);
                let loss = net.forward(&x_all.index_select(0, &bi)).mse_loss(&y_all.index_select(0, &bi), tch::Reduction::Mean);
                opt.backward_step(&loss);
                s = e;
            }
        }
        MlpBaseline { _vs: vs, net, n_future: n_future as i64 }
    }

    pub fn predict(&self, set: &WindowSet, idx: &[i64], n_past: usize) -> Tensor {
        tch::no_grad(|| {
            let (x, a) = mlp_inputs(set, &Tensor::from_slice(idx), n_past as i64);
            self.net.forward(&x).view([idx.len() as i64, self.n_future, 2]) + a
        })
    }
}
