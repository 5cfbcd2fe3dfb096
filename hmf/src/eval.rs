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
    MeanCi {
        mean: m,
        lo: m - h,
        hi: m + h,
        n: v.len(),
    }
}

/// How far the head moves over each window's future: the canvas translation of its last future
/// frame minus that of its last past frame (the true future egomotion, which only evaluation may
/// read). NaN where either homography is unknown.
pub fn future_head_motion(set: &WindowSet, idx: &[i64], n_past: usize) -> Vec<f64> {
    let e = set
        .batch
        .egomotion
        .index_select(0, &Tensor::from_slice(idx))
        .to_kind(Kind::Double);
    let (past, last) = (e.select(1, n_past as i64 - 1), e.select(1, -1));
    let rows = |m: &Tensor| Vec::<f64>::try_from(m.flatten(0, -1)).expect("f64");
    let (p, l) = (rows(&past), rows(&last));
    p.chunks(9)
        .zip(l.chunks(9))
        .map(|(p, l)| {
            if p[8] == 0.0 || l[8] == 0.0 {
                f64::NAN
            } else {
                (l[2] - p[2]).hypot(l[5] - p[5])
            }
        })
        .collect()
}

/// One stratum of a paired gain: the score range it covers and the gain's mean and interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Stratum {
    pub score_lo: f64,
    pub score_hi: f64,
    pub gain: MeanCi,
}

/// Paired per-window `gain`s within `strata` equal-count groups of ascending `score` (NaN
/// scores left out): where a gain comes from, e.g. terciles of the future head motion.
pub fn gain_by_strata(gain: &[f64], score: &[f64], strata: usize) -> Vec<Stratum> {
    let mut order: Vec<usize> = (0..gain.len().min(score.len()))
        .filter(|&i| score[i].is_finite())
        .collect();
    order.sort_by(|&a, &b| score[a].total_cmp(&score[b]));
    let n = order.len();
    (0..strata)
        .filter_map(|k| {
            let part = &order[k * n / strata..(k + 1) * n / strata];
            let (first, last) = (part.first()?, part.last()?);
            let g: Vec<f64> = part.iter().map(|&i| gain[i]).collect();
            Some(Stratum {
                score_lo: score[*first],
                score_hi: score[*last],
                gain: mean_ci(&g),
            })
        })
        .collect()
}

/// ADE and FDE of one method.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryErrors {
    pub ade: MeanCi,
    pub fde: MeanCi,
}

/// Per-window ADE (mean over future steps) and FDE (last step) of predictions [n, N_f, 2].
pub fn per_window_errors(pred: &Tensor, gt: &Tensor) -> (Vec<f64>, Vec<f64>) {
    let d = (pred - gt)
        .square()
        .sum_dim_intlist(-1, false, Kind::Float)
        .sqrt(); // [n, N_f]
    let ade = Vec::<f64>::try_from(d.mean_dim(1, false, Kind::Double)).expect("f64");
    let fde = Vec::<f64>::try_from(d.select(1, -1).to_kind(Kind::Double)).expect("f64");
    (ade, fde)
}

pub fn errors(pred: &Tensor, gt: &Tensor) -> TrajectoryErrors {
    let (a, f) = per_window_errors(pred, gt);
    TrajectoryErrors {
        ade: mean_ci(&a),
        fde: mean_ci(&f),
    }
}

/// Stationary: the last past waypoint (the latest observed position, after the backward fill)
/// held over the future.
pub fn stationary(set: &WindowSet, idx: &[i64], n_future: usize) -> Tensor {
    let wp = set
        .batch
        .past_waypoints
        .index_select(0, &Tensor::from_slice(idx));
    let np = wp.size()[1];
    wp.select(1, np - 1)
        .narrow(-1, 0, 2)
        .unsqueeze(1)
        .expand([-1, n_future as i64, 2], false)
        .contiguous()
}

/// Constant velocity from the last two valid past waypoints (constant position with fewer).
pub fn constant_velocity(set: &WindowSet, idx: &[i64], n_future: usize) -> Tensor {
    let wp = set
        .batch
        .past_waypoints
        .index_select(0, &Tensor::from_slice(idx));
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
/// and the mean past visual feature, flattened and standardised, -> 2 hidden layers -> future
/// displacements from the anchor (standardised), trained with MSE on the training windows. A
/// tenth of the training videos is held out to pick the epoch (the best held-out MSE is kept),
/// so the 64 visual channels cannot overfit it. Predicting displacements makes staying put its
/// easy default, as for the anchored Uni-Hand.
pub struct MlpBaseline {
    _vs: nn::VarStore,
    net: nn::Sequential,
    n_future: i64,
    x_mean: Tensor,
    x_std: Tensor,
    y_std: f64,
    /// The epoch kept (1-based) and how many were run.
    pub epochs_kept: usize,
    pub epochs_run: usize,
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
    let rel = Tensor::cat(
        &[
            b.past_waypoints.narrow(-1, 0, 2) - &a,
            b.past_waypoints.narrow(-1, 2, 1),
        ],
        -1,
    );
    let x = Tensor::cat(
        &[
            rel.reshape([n, -1]),
            a.reshape([n, 2]),
            b.egomotion.narrow(1, 0, np).reshape([n, -1]),
            b.visual.narrow(1, 0, np).mean_dim(1, false, Kind::Float),
        ],
        1,
    );
    (x, a)
}

/// Whether a window's video is in the held-out tenth (a stable hash of the name).
fn held_out_video(video: &str) -> bool {
    common::hash::fnv1a(video.as_bytes()) % 10 == 0
}

impl MlpBaseline {
    pub fn train(
        set: &WindowSet,
        idx: &[i64],
        n_past: usize,
        n_future: usize,
        hidden: i64,
        max_epochs: usize,
        seed: i64,
    ) -> Self {
        let _rng = common::rng::torch_rng();
        tch::manual_seed(seed);
        let np = n_past as i64;
        let (fit, held): (Vec<i64>, Vec<i64>) = idx
            .iter()
            .partition(|&&i| !held_out_video(&set.keys[i as usize].video));
        let (fit, held) = if fit.is_empty() || held.is_empty() {
            (idx.to_vec(), Vec::new())
        } else {
            (fit, held)
        };
        let data = |ix: &[i64]| {
            let (x, a) = mlp_inputs(set, &Tensor::from_slice(ix), np);
            let y = (set
                .batch
                .future_waypoints
                .index_select(0, &Tensor::from_slice(ix))
                - a)
                .reshape([ix.len() as i64, -1]);
            (x, y)
        };
        let (x_fit, y_fit) = data(&fit);
        let x_mean = x_fit.mean_dim(0, true, Kind::Float);
        let x_std = x_fit.std_dim(0, false, true).clamp_min(1e-4);
        let y_std = f64::try_from(y_fit.std(false)).unwrap_or(1.0).max(1e-6);
        let prep = |x: &Tensor| (x - &x_mean) / &x_std;
        let (x_fit, y_fit) = (prep(&x_fit), y_fit / y_std);
        let held_xy = (!held.is_empty()).then(|| {
            let (x, y) = data(&held);
            (prep(&x), y / y_std)
        });
        let vs = nn::VarStore::new(Device::Cpu);
        let d = x_fit.size()[1];
        let p = vs.root();
        let net = nn::seq()
            .add(nn::linear(&p / "l0", d, hidden, Default::default()))
            .add_fn(|x| x.relu())
            .add(nn::linear(&p / "l1", hidden, hidden, Default::default()))
            .add_fn(|x| x.relu())
            .add(nn::linear(
                &p / "l2",
                hidden,
                2 * n_future as i64,
                Default::default(),
            ));
        let mut opt = nn::Adam::default().build(&vs, 1e-3).expect("adam");
        let n = fit.len() as i64;
        let snapshot = |vs: &nn::VarStore| -> Vec<(String, Tensor)> {
            vs.variables()
                .into_iter()
                .map(|(k, v)| (k, v.detach().copy()))
                .collect()
        };
        let (mut best, mut best_loss, mut epochs_kept) = (snapshot(&vs), f64::INFINITY, max_epochs);
        for epoch in 0..max_epochs {
            let perm = Tensor::randperm(n, (Kind::Int64, Device::Cpu));
            let mut s = 0;
            while s < n {
                let e = (s + 256).min(n);
                let bi = perm.narrow(0, s, e - s);
                let loss = net
                    .forward(&x_fit.index_select(0, &bi))
                    .mse_loss(&y_fit.index_select(0, &bi), tch::Reduction::Mean);
                opt.backward_step(&loss);
                s = e;
            }
            if let Some((xh, yh)) = &held_xy {
                let l = tch::no_grad(|| {
                    f64::try_from(net.forward(xh).mse_loss(yh, tch::Reduction::Mean))
                        .unwrap_or(f64::INFINITY)
                });
                if l < best_loss {
                    (best, best_loss, epochs_kept) = (snapshot(&vs), l, epoch + 1);
                }
            }
        }
        if held_xy.is_some() {
            tch::no_grad(|| {
                for (k, v) in vs.variables() {
                    if let Some((_, b)) = best.iter().find(|(n, _)| *n == k) {
                        let mut v = v;
                        v.copy_(b);
                    }
                }
            });
        }
        MlpBaseline {
            _vs: vs,
            net,
            n_future: n_future as i64,
            x_mean,
            x_std,
            y_std,
            epochs_kept,
            epochs_run: max_epochs,
        }
    }

    pub fn predict(&self, set: &WindowSet, idx: &[i64], n_past: usize) -> Tensor {
        tch::no_grad(|| {
            let (x, a) = mlp_inputs(set, &Tensor::from_slice(idx), n_past as i64);
            self.net.forward(&((x - &self.x_mean) / &self.x_std)).view([
                idx.len() as i64,
                self.n_future,
                2,
            ]) * self.y_std
                + a
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Moment;
    use crate::model::{Conditions, WindowBatch};
    use crate::tracks::Side;
    use crate::windows::{WindowKey, WindowStats};

    /// Windows whose hand moves with a constant velocity, hidden in the egomotion rows (the
    /// head turns with the hand), plus distracting visual noise.
    fn velocity_world(n: i64, seed: i64) -> WindowSet {
        tch::manual_seed(seed);
        let v = Tensor::randn([n, 1, 2], (Kind::Float, Device::Cpu)) * 0.03;
        let start = Tensor::rand([n, 1, 2], (Kind::Float, Device::Cpu)) * 0.5 + 0.25;
        let steps = Tensor::arange(14, (Kind::Float, Device::Cpu)).view([1, 14, 1]);
        let pos =
            &start + &v * &steps + Tensor::randn([n, 14, 2], (Kind::Float, Device::Cpu)) * 0.002;
        let past = Tensor::cat(
            &[
                pos.narrow(1, 0, 10),
                Tensor::ones([n, 10, 1], (Kind::Float, Device::Cpu)),
            ],
            -1,
        );
        let ego = Tensor::zeros([n, 14, 9], (Kind::Float, Device::Cpu));
        let _ = ego.narrow(2, 0, 1).fill_(1.0);
        let _ = ego.narrow(2, 4, 1).fill_(1.0);
        let _ = ego.narrow(2, 8, 1).fill_(1.0);
        ego.narrow(2, 2, 1)
            .copy_(&(v.narrow(2, 0, 1).expand([n, 14, 1], false)));
        let keys = (0..n)
            .map(|i| WindowKey {
                video: format!("P{:02}_{:02}", i % 40, i % 7),
                end_frame: i as u32,
                side: Side::Right,
            })
            .collect();
        WindowSet {
            keys,
            segment_ids: (0..n).map(|i| i.to_string()).collect(),
            moments: vec![Moment::Anticipation(0); n as usize],
            usable: vec![true; n as usize],
            batch: WindowBatch {
                past_waypoints: past,
                egomotion: ego,
                visual: Tensor::randn([n, 14, 16], (Kind::Float, Device::Cpu)),
                future_waypoints: pos.narrow(1, 10, 4),
                future_valid: Tensor::ones([n, 4], (Kind::Float, Device::Cpu)),
                conditions: Conditions::default(),
            },
            stats: WindowStats::default(),
        }
    }

    #[test]
    fn mlp_baseline_learns_motion_and_picks_its_epoch_on_held_out_videos() {
        let train = velocity_world(4000, 0);
        let val = velocity_world(500, 1);
        let idx: Vec<i64> = (0..4000).collect();
        assert!(
            idx.iter()
                .any(|&i| held_out_video(&train.keys[i as usize].video))
                && idx
                    .iter()
                    .any(|&i| !held_out_video(&train.keys[i as usize].video))
        );
        let mlp = MlpBaseline::train(&train, &idx, 10, 4, 64, 8, 0);
        assert!((1..=8).contains(&mlp.epochs_kept) && mlp.epochs_run == 8);
        let vi: Vec<i64> = (0..500).collect();
        let gt = val.batch.future_waypoints.shallow_clone();
        let (m, s) = (
            errors(&mlp.predict(&val, &vi, 10), &gt).ade.mean,
            errors(&stationary(&val, &vi, 4), &gt).ade.mean,
        );
        assert!(m < 0.3 * s, "MLP ADE {m} against stationary {s}");
    }

    #[test]
    fn future_head_motion_reads_the_last_rows_and_strata_split_by_score() {
        let set = velocity_world(3, 0);
        let _ = set.batch.egomotion.get(1).get(13).get(5).fill_(0.3);
        let _ = set.batch.egomotion.get(2).get(13).zero_();
        let m = future_head_motion(&set, &[0, 1, 2], 10);
        assert!(
            m[0].abs() < 1e-9 && (m[1] - 0.3).abs() < 1e-6 && m[2].is_nan(),
            "{m:?}"
        );
        let score = [5.0, 1.0, f64::NAN, 3.0, 2.0, 6.0, 4.0];
        let gain = [50.0, 10.0, 99.0, 30.0, 20.0, 60.0, 40.0];
        let st = gain_by_strata(&gain, &score, 3);
        assert_eq!(st.len(), 3);
        assert_eq!(
            (
                st[0].score_lo,
                st[0].score_hi,
                st[0].gain.mean,
                st[0].gain.n
            ),
            (1.0, 2.0, 15.0, 2)
        );
        assert_eq!(
            (st[2].score_lo, st[2].score_hi, st[2].gain.mean),
            (5.0, 6.0, 55.0)
        );
    }
}
