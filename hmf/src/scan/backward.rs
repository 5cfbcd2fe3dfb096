//! The fused scan's backward. Per (row, channel, state), with a_t = exp(delta_t A) and
//! u_t = delta_t x_t B_t:
//!
//! forward   h_t = a_t h_{t-1} + u_t,            y_t = sum_k C_{t,k} h_{t,k}
//! backward  g_t = dy_t C_{t,k} + a_{t+1} g_{t+1}  (the adjoint, a scan in reverse)
//!           dC_{t,k} = sum_e dy_t h_t            dB_{t,k} = sum_e g_t delta_t x_t
//!           dx_t = sum_k g_t delta_t B_{t,k}     dA = sum_{rows, t} g_t h_{t-1} a_t delta_t
//!           d delta_t = sum_k g_t (x_t B_{t,k} + h_{t-1} a_t A)
//!
//! Each block of channels first runs the forward again, keeping every step's h_t and a_t
//! (L N lanes each, in cache), then the adjoint backwards through them. The sums over channels
//! (dB, dC) run lane-wise over the blocks in channel order and once across lanes per row; the
//! sum over rows (dA) runs after every thread has finished, in row order: no result depends on
//! the thread count or on how the rows are split.

use super::rows::{parallel_rows, Rows};
use super::{advance, step_inputs, Parts, LANES, MAX_STATE};

/// One thread's share of the gradients, for rows `first..` (each slice holds whole rows).
struct RowGrads<'a> {
    /// [rows, L, ED] each.
    delta: &'a mut [f32],
    x: &'a mut [f32],
    /// [rows, N, ED]: each row's share of dA (transposed), summed over rows afterwards.
    a_t: &'a mut [f32],
    /// [rows, L, N] each.
    b: &'a mut [f32],
    c: &'a mut [f32],
}

/// A block's history and a row's lane-wise sums, reused from block to block.
struct Scratch<const W: usize> {
    /// h_t and a_t of every (step, state) of the current block: [L N].
    h: Vec<[f32; W]>,
    decay: Vec<[f32; W]>,
    /// The current row's dB and dC, still split over lanes: [L N].
    b: Vec<[f32; W]>,
    c: Vec<[f32; W]>,
}

impl<const W: usize> Scratch<W> {
    fn new(l: usize, n: usize) -> Self {
        let v = || vec![[0f32; W]; l * n];
        Scratch {
            h: v(),
            decay: v(),
            b: v(),
            c: v(),
        }
    }
    fn start_row(&mut self) {
        self.b.fill([0.0; W]);
        self.c.fill([0.0; W]);
    }
}

/// Channels `e0..e0 + W` of batch row `row`; `local` is the row's index in `g`.
#[inline(always)]
fn block<const W: usize>(
    p: &Parts,
    dy: &[f32],
    (row, local, e0): (usize, usize, usize),
    g: &mut RowGrads,
    s: &mut Scratch<W>,
) {
    let (l, ed, n) = (p.l, p.ed, p.n);
    // the forward again, as `super::block` steps it
    let mut h = [[0f32; W]; MAX_STATE];
    for t in 0..l {
        let (dt, dx) = step_inputs::<W>(p, (row * l + t) * ed + e0);
        let bc = (row * l + t) * n;
        for (k, hk) in h.iter_mut().enumerate().take(n) {
            let a = &p.a_t[k * ed + e0..k * ed + e0 + W];
            s.decay[t * n + k] = advance(hk, (&dt, &dx), a, p.b[bc + k]);
            s.h[t * n + k] = *hk;
        }
    }
    // the adjoint, from the last step back
    let mut carry = [[0f32; W]; MAX_STATE]; // a_{t+1} g_{t+1}
    let mut da = [[0f32; W]; MAX_STATE];
    for t in (0..l).rev() {
        let at = (row * l + t) * ed + e0;
        let out = (local * l + t) * ed + e0;
        let mut dt = [0f32; W];
        let mut xv = [0f32; W];
        let mut dyv = [0f32; W];
        dt.copy_from_slice(&p.delta[at..at + W]);
        xv.copy_from_slice(&p.x[at..at + W]);
        dyv.copy_from_slice(&dy[at..at + W]);
        let bc = (row * l + t) * n;
        let mut d_dt = [0f32; W];
        let mut d_x = [0f32; W];
        for k in 0..n {
            let (bk, ck) = (p.b[bc + k], p.c[bc + k]);
            let a = &p.a_t[k * ed + e0..k * ed + e0 + W];
            let (ht, decay) = (s.h[t * n + k], s.decay[t * n + k]);
            let prev = if t > 0 {
                s.h[(t - 1) * n + k]
            } else {
                [0.0; W]
            };
            let (sb, sc) = (&mut s.b[t * n + k], &mut s.c[t * n + k]);
            for j in 0..W {
                let gt = dyv[j] * ck + carry[k][j];
                sc[j] += dyv[j] * ht[j];
                sb[j] += gt * (dt[j] * xv[j]);
                d_x[j] += gt * (dt[j] * bk);
                // the gradient reaching delta_t A through a_t
                let d_arg = gt * prev[j] * decay[j];
                d_dt[j] += gt * (xv[j] * bk) + d_arg * a[j];
                da[k][j] += d_arg * dt[j];
                carry[k][j] = decay[j] * gt;
            }
        }
        g.delta[out..out + W].copy_from_slice(&d_dt);
        g.x[out..out + W].copy_from_slice(&d_x);
    }
    for (k, dak) in da.iter().enumerate().take(n) {
        let o = (local * n + k) * ed + e0;
        g.a_t[o..o + W].copy_from_slice(dak);
    }
}

/// Every channel of `rows` batch rows from `first`.
#[inline(always)]
fn rows(p: &Parts, dy: &[f32], first: usize, rows: usize, g: &mut RowGrads) {
    let (l, n) = (p.l, p.n);
    let full = p.ed / LANES * LANES;
    let mut wide = Scratch::<LANES>::new(l, n);
    let mut tail = Scratch::<1>::new(l, n);
    for local in 0..rows {
        wide.start_row();
        tail.start_row();
        for e0 in (0..full).step_by(LANES) {
            block::<LANES>(p, dy, (first + local, local, e0), g, &mut wide);
        }
        for e0 in full..p.ed {
            block::<1>(p, dy, (first + local, local, e0), g, &mut tail);
        }
        for i in 0..l * n {
            let o = local * l * n + i;
            g.b[o] = wide.b[i].iter().sum::<f32>() + tail.b[i][0];
            g.c[o] = wide.c[i].iter().sum::<f32>() + tail.c[i][0];
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn rows_avx2(p: &Parts, dy: &[f32], first: usize, n: usize, g: &mut RowGrads) {
    rows(p, dy, first, n, g)
}

fn rows_best(p: &Parts, dy: &[f32], first: usize, n: usize, g: &mut RowGrads) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU was just found to have AVX2, the only feature the function enables.
        return unsafe { rows_avx2(p, dy, first, n, g) };
    }
    rows(p, dy, first, n, g)
}

/// The gradients of the scan (no skip term) for `dy` [B, L, ED]: into d_delta, d_x [B, L, ED],
/// d_a_t [N, ED], d_b, d_c [B, L, N], batch rows split over libtorch's threads.
pub(super) fn scan_backward(
    p: &Parts,
    dy: &[f32],
    batch: usize,
    [d_delta, d_x, d_a_t, d_b, d_c]: [&mut [f32]; 5],
) {
    let (l, ed, n) = (p.l, p.ed, p.n);
    let mut per_row_a = vec![0f32; batch * n * ed];
    let outs = [
        Rows::new(d_delta, l * ed),
        Rows::new(d_x, l * ed),
        Rows::new(&mut per_row_a, n * ed),
        Rows::new(d_b, l * n),
        Rows::new(d_c, l * n),
    ];
    parallel_rows(batch, batch * l * ed * n, |begin, end| {
        // SAFETY: each range's rows are its own.
        let [delta, x, a_t, b, c] = [0, 1, 2, 3, 4].map(|i| unsafe { outs[i].rows(begin, end) });
        let mut g = RowGrads {
            delta,
            x,
            a_t,
            b,
            c,
        };
        rows_best(p, dy, begin, end - begin, &mut g);
    });
    sum_rows(&per_row_a, d_a_t);
}

/// Per-row shares (dA; the conv's dw and d bias) summed in row order.
pub(super) fn sum_rows(per_row: &[f32], total: &mut [f32]) {
    total.fill(0.0);
    for share in per_row.chunks(total.len()) {
        for (acc, v) in total.iter_mut().zip(share) {
            *acc += v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scan::tests::case;
    use tch::{Device, Kind, Tensor};

    fn floats(t: &Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(t.contiguous().view(-1)).unwrap()
    }

    #[test]
    fn the_gradients_do_not_depend_on_how_the_rows_are_split() {
        tch::manual_seed(11);
        // channels a multiple of the lanes and a tail, past the parallel threshold
        let (batch, l, ed, n) = (12usize, 14, 300, 64);
        let inputs = case(batch as i64, l as i64, ed as i64, n as i64);
        let (delta, x, a_t, b, c) = (
            floats(&inputs[0]),
            floats(&inputs[1]),
            floats(&inputs[2].transpose(0, 1)),
            floats(&inputs[3]),
            floats(&inputs[4]),
        );
        let dy = floats(&Tensor::randn(
            [batch as i64, l as i64, ed as i64],
            (Kind::Float, Device::Cpu),
        ));
        let p = Parts {
            delta: &delta,
            x: &x,
            a_t: &a_t,
            b: &b,
            c: &c,
            dx: None,
            l,
            ed,
            n,
        };
        assert!(batch * l * ed * n >= crate::scan::PARALLEL_WORK);
        let sizes = [
            batch * l * ed,
            batch * l * ed,
            n * ed,
            batch * l * n,
            batch * l * n,
        ];
        let whole = {
            let mut g = sizes.map(|len| vec![0f32; len]);
            let [g0, g1, g2, g3, g4] = &mut g;
            scan_backward(&p, &dy, batch, [g0, g1, g2, g3, g4]);
            g
        };
        assert!(whole.iter().all(|g| g.iter().any(|v| *v != 0.0)));
        // rows in pieces of 1, 5 and 12, on the scalar path and on the best one
        for piece in [1, 5, 12] {
            for scalar in [true, false] {
                let mut g = sizes.map(|len| vec![0f32; len]);
                let mut per_row_a = vec![0f32; batch * n * ed];
                for first in (0..batch).step_by(piece) {
                    let count = piece.min(batch - first);
                    let span = |per: usize| first * per..(first + count) * per;
                    let [g0, g1, _, g3, g4] = &mut g;
                    let mut rg = RowGrads {
                        delta: &mut g0[span(l * ed)],
                        x: &mut g1[span(l * ed)],
                        a_t: &mut per_row_a[span(n * ed)],
                        b: &mut g3[span(l * n)],
                        c: &mut g4[span(l * n)],
                    };
                    if scalar {
                        rows(&p, &dy, first, count, &mut rg);
                    } else {
                        rows_best(&p, &dy, first, count, &mut rg);
                    }
                }
                sum_rows(&per_row_a, &mut g[2]);
                assert!(g == whole, "pieces of {piece}, scalar {scalar}");
            }
        }
    }
}
