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

use super::mixer::{silu_f32, softplus_f32};
use super::rows::{parallel_rows, Rows};
use super::{advance, step_inputs, Parts, LANES, MAX_STATE};
use common::vecmath::sigmoid_f32;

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
    /// A gated scan's: [rows, ED], each row's share of dD, summed over rows afterwards; and
    /// dz [rows, L, ED]. Empty for the plain scan.
    d: &'a mut [f32],
    z: &'a mut [f32],
}

/// The gate of a gated scan, y = (h . C + D x) SiLU(z) with delta = softplus(`Parts::delta`):
/// D [ED] and z [B, L, ED].
#[derive(Clone, Copy)]
pub(super) struct Gate<'a> {
    pub d: &'a [f32],
    pub z: &'a [f32],
}

/// A block's history and a row's lane-wise sums, reused from block to block.
struct Scratch<const W: usize> {
    /// h_t and a_t of every (step, state) of the current block: [L N].
    h: Vec<[f32; W]>,
    decay: Vec<[f32; W]>,
    /// The current row's dB and dC, still split over lanes: [L N].
    b: Vec<[f32; W]>,
    c: Vec<[f32; W]>,
    /// A gated scan's delta_t (after softplus) and h_t . C_t of every step: [L].
    dt: Vec<[f32; W]>,
    acc: Vec<[f32; W]>,
}

impl<const W: usize> Scratch<W> {
    fn new(l: usize, n: usize) -> Self {
        let v = || vec![[0f32; W]; l * n];
        Scratch {
            h: v(),
            decay: v(),
            b: v(),
            c: v(),
            dt: vec![[0f32; W]; l],
            acc: vec![[0f32; W]; l],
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
        let (dt, xv, dyv) = (
            lanes::<W>(p.delta, at),
            lanes::<W>(p.x, at),
            lanes::<W>(dy, at),
        );
        let (d_dt, d_x) = adjoint_step(p, s, (row, t, e0), (&dt, &xv, &dyv), &mut carry, &mut da);
        g.delta[out..out + W].copy_from_slice(&d_dt);
        g.x[out..out + W].copy_from_slice(&d_x);
    }
    for (k, dak) in da.iter().enumerate().take(n) {
        let o = (local * n + k) * ed + e0;
        g.a_t[o..o + W].copy_from_slice(dak);
    }
}

/// [`block`] for a gated scan: the replay applies softplus and keeps h_t . C_t; the adjoint
/// starts from the gate's (y = (h . C + D x) SiLU(z)):
/// dz = dy (h . C + D x) SiLU'(z), dy_scan = dy SiLU(z), dD += dy_scan x, dx += dy_scan D,
/// and d delta_raw = d delta sigmoid(delta_raw) (softplus' derivative).
#[inline(always)]
fn gated_block<const W: usize>(
    p: &Parts,
    gate: &Gate,
    dy: &[f32],
    (row, local, e0): (usize, usize, usize),
    g: &mut RowGrads,
    s: &mut Scratch<W>,
) {
    let (l, ed, n) = (p.l, p.ed, p.n);
    let mut h = [[0f32; W]; MAX_STATE];
    for t in 0..l {
        let at = (row * l + t) * ed + e0;
        let (raw, xv) = (lanes::<W>(p.delta, at), lanes::<W>(p.x, at));
        let (mut dt, mut dx) = ([0f32; W], [0f32; W]);
        for j in 0..W {
            dt[j] = softplus_f32(raw[j]);
            dx[j] = dt[j] * xv[j];
        }
        let bc = (row * l + t) * n;
        let mut acc = [0f32; W];
        for (k, hk) in h.iter_mut().enumerate().take(n) {
            let (bk, ck) = (p.b[bc + k], p.c[bc + k]);
            let a = &p.a_t[k * ed + e0..k * ed + e0 + W];
            s.decay[t * n + k] = advance(hk, (&dt, &dx), a, bk);
            s.h[t * n + k] = *hk;
            for j in 0..W {
                acc[j] += hk[j] * ck;
            }
        }
        (s.dt[t], s.acc[t]) = (dt, acc);
    }
    let d = lanes::<W>(gate.d, e0);
    let mut carry = [[0f32; W]; MAX_STATE];
    let mut da = [[0f32; W]; MAX_STATE];
    let mut dd = [0f32; W];
    for t in (0..l).rev() {
        let at = (row * l + t) * ed + e0;
        let out = (local * l + t) * ed + e0;
        let (raw, xv, dyv, z) = (
            lanes::<W>(p.delta, at),
            lanes::<W>(p.x, at),
            lanes::<W>(dy, at),
            lanes::<W>(gate.z, at),
        );
        let (dt, acc) = (s.dt[t], s.acc[t]);
        let (mut dys, mut dz) = ([0f32; W], [0f32; W]);
        for j in 0..W {
            let sg = sigmoid_f32(z[j]);
            dz[j] = dyv[j] * (acc[j] + d[j] * xv[j]) * (sg * (1.0 + z[j] * (1.0 - sg)));
            dys[j] = dyv[j] * silu_f32(z[j]);
            dd[j] += dys[j] * xv[j];
        }
        let (d_dt, mut d_x) =
            adjoint_step(p, s, (row, t, e0), (&dt, &xv, &dys), &mut carry, &mut da);
        let mut d_raw = [0f32; W];
        for j in 0..W {
            d_raw[j] = d_dt[j] * sigmoid_f32(raw[j]);
            d_x[j] += dys[j] * d[j];
        }
        g.delta[out..out + W].copy_from_slice(&d_raw);
        g.x[out..out + W].copy_from_slice(&d_x);
        g.z[out..out + W].copy_from_slice(&dz);
    }
    for (k, dak) in da.iter().enumerate().take(n) {
        let o = (local * n + k) * ed + e0;
        g.a_t[o..o + W].copy_from_slice(dak);
    }
    g.d[local * ed + e0..local * ed + e0 + W].copy_from_slice(&dd);
}

/// W values from `at`, as an array.
#[inline(always)]
fn lanes<const W: usize>(v: &[f32], at: usize) -> [f32; W] {
    v[at..at + W].try_into().expect("W lanes")
}

/// The adjoint of step `t` over every state of a block (module doc), for the scan output's
/// gradient `dyv`, from the block's replayed history in `s`: returns d delta_t and d x_t;
/// dB and dC (in `s`), dA and the carry a_t g_t accumulate.
#[inline(always)]
fn adjoint_step<const W: usize>(
    p: &Parts,
    s: &mut Scratch<W>,
    (row, t, e0): (usize, usize, usize),
    (dt, xv, dyv): (&[f32; W], &[f32; W], &[f32; W]),
    carry: &mut [[f32; W]; MAX_STATE],
    da: &mut [[f32; W]; MAX_STATE],
) -> ([f32; W], [f32; W]) {
    let (l, ed, n) = (p.l, p.ed, p.n);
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
    (d_dt, d_x)
}

/// Every channel of `rows` batch rows from `first`.
#[inline(always)]
fn rows(p: &Parts, gate: Option<&Gate>, dy: &[f32], first: usize, rows: usize, g: &mut RowGrads) {
    let (l, n) = (p.l, p.n);
    let full = p.ed / LANES * LANES;
    let mut wide = Scratch::<LANES>::new(l, n);
    let mut tail = Scratch::<1>::new(l, n);
    for local in 0..rows {
        wide.start_row();
        tail.start_row();
        let at = |e0| (first + local, local, e0);
        match gate {
            None => {
                for e0 in (0..full).step_by(LANES) {
                    block::<LANES>(p, dy, at(e0), g, &mut wide);
                }
                for e0 in full..p.ed {
                    block::<1>(p, dy, at(e0), g, &mut tail);
                }
            }
            Some(gate) => {
                for e0 in (0..full).step_by(LANES) {
                    gated_block::<LANES>(p, gate, dy, at(e0), g, &mut wide);
                }
                for e0 in full..p.ed {
                    gated_block::<1>(p, gate, dy, at(e0), g, &mut tail);
                }
            }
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
unsafe fn rows_avx2(
    p: &Parts,
    gate: Option<&Gate>,
    dy: &[f32],
    first: usize,
    n: usize,
    g: &mut RowGrads,
) {
    rows(p, gate, dy, first, n, g)
}

fn rows_best(p: &Parts, gate: Option<&Gate>, dy: &[f32], first: usize, n: usize, g: &mut RowGrads) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU was just found to have AVX2, the only feature the function enables.
        return unsafe { rows_avx2(p, gate, dy, first, n, g) };
    }
    rows(p, gate, dy, first, n, g)
}

/// The gradients of the scan (no skip term) for `dy` [B, L, ED]: into d_delta, d_x [B, L, ED],
/// d_a_t [N, ED], d_b, d_c [B, L, N], batch rows split over libtorch's threads.
pub(super) fn scan_backward(
    p: &Parts,
    dy: &[f32],
    batch: usize,
    [d_delta, d_x, d_a_t, d_b, d_c]: [&mut [f32]; 5],
) {
    backward_rows(
        p,
        None,
        dy,
        batch,
        [d_delta, d_x, d_a_t, d_b, d_c, &mut [], &mut []],
    );
}

/// The gradients of a gated scan ([`Gate`]) for `dy` [B, L, ED]: into d_delta_raw, d_x
/// [B, L, ED], d_a_t [N, ED], d_b, d_c [B, L, N], d_d [ED] and d_z [B, L, ED].
pub(super) fn gated_scan_backward(
    p: &Parts,
    gate: &Gate,
    dy: &[f32],
    batch: usize,
    grads: [&mut [f32]; 7],
) {
    backward_rows(p, Some(gate), dy, batch, grads);
}

fn backward_rows(
    p: &Parts,
    gate: Option<&Gate>,
    dy: &[f32],
    batch: usize,
    [d_delta, d_x, d_a_t, d_b, d_c, d_d, d_z]: [&mut [f32]; 7],
) {
    let (l, ed, n) = (p.l, p.ed, p.n);
    let gated = gate.is_some();
    let mut per_row_a = vec![0f32; batch * n * ed];
    let mut per_row_d = vec![0f32; if gated { batch * ed } else { 0 }];
    let outs = [
        Rows::new(d_delta, l * ed),
        Rows::new(d_x, l * ed),
        Rows::new(&mut per_row_a, n * ed),
        Rows::new(d_b, l * n),
        Rows::new(d_c, l * n),
        Rows::new(&mut per_row_d, if gated { ed } else { 0 }),
        Rows::new(d_z, if gated { l * ed } else { 0 }),
    ];
    parallel_rows(batch, batch * l * ed * n, |begin, end| {
        // SAFETY: each range's rows are its own.
        let [delta, x, a_t, b, c, d, z] =
            [0, 1, 2, 3, 4, 5, 6].map(|i| unsafe { outs[i].rows(begin, end) });
        let mut g = RowGrads {
            delta,
            x,
            a_t,
            b,
            c,
            d,
            z,
        };
        rows_best(p, gate, dy, begin, end - begin, &mut g);
    });
    sum_rows(&per_row_a, d_a_t);
    if gated {
        sum_rows(&per_row_d, d_d);
    }
}

/// Per-row shares (dA, dD, the conv's dw and d bias) summed in row order.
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
        let (d, z) = (
            floats(&Tensor::randn([ed as i64], (Kind::Float, Device::Cpu))),
            floats(&Tensor::randn(
                [batch as i64, l as i64, ed as i64],
                (Kind::Float, Device::Cpu),
            )),
        );
        // the plain scan and the gated one (whose D and z gradients are the last two)
        for gate in [None, Some(Gate { d: &d, z: &z })] {
            let gated = gate.is_some();
            let sizes = [
                batch * l * ed,
                batch * l * ed,
                n * ed,
                batch * l * n,
                batch * l * n,
                if gated { ed } else { 0 },
                if gated { batch * l * ed } else { 0 },
            ];
            let whole = {
                let mut g = sizes.map(|len| vec![0f32; len]);
                let [g0, g1, g2, g3, g4, g5, g6] = &mut g;
                backward_rows(&p, gate.as_ref(), &dy, batch, [g0, g1, g2, g3, g4, g5, g6]);
                g
            };
            assert!(whole
                .iter()
                .all(|g| g.is_empty() || g.iter().any(|v| *v != 0.0)));
            // rows in pieces of 1, 5 and 12, on the scalar path and on the best one
            for piece in [1, 5, 12] {
                for scalar in [true, false] {
                    let mut g = sizes.map(|len| vec![0f32; len]);
                    let mut per_row_a = vec![0f32; batch * n * ed];
                    let mut per_row_d = vec![0f32; if gated { batch * ed } else { 0 }];
                    let per_d = if gated { ed } else { 0 };
                    for first in (0..batch).step_by(piece) {
                        let count = piece.min(batch - first);
                        let span = |per: usize| first * per..(first + count) * per;
                        let [g0, g1, _, g3, g4, _, g6] = &mut g;
                        let mut rg = RowGrads {
                            delta: &mut g0[span(l * ed)],
                            x: &mut g1[span(l * ed)],
                            a_t: &mut per_row_a[span(n * ed)],
                            b: &mut g3[span(l * n)],
                            c: &mut g4[span(l * n)],
                            d: &mut per_row_d[span(per_d)],
                            z: &mut g6[span(if gated { l * ed } else { 0 })],
                        };
                        if scalar {
                            rows(&p, gate.as_ref(), &dy, first, count, &mut rg);
                        } else {
                            rows_best(&p, gate.as_ref(), &dy, first, count, &mut rg);
                        }
                    }
                    sum_rows(&per_row_a, &mut g[2]);
                    if gated {
                        sum_rows(&per_row_d, &mut g[5]);
                    }
                    assert!(
                        g == whole,
                        "gated {gated}, pieces of {piece}, scalar {scalar}"
                    );
                }
            }
        }
    }
}
