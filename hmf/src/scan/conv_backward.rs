//! The backward of the fused causal depthwise conv and SiLU ([`super::mixer`]'s `Conv`),
//! xs_t = SiLU(pre_t), pre_t = bias + sum_j w_j x_{t - (K - 1) + j} (inputs before t = 0 zero):
//!
//! g_t = dxs_t SiLU'(pre_t) = dxs_t s_t (1 + pre_t (1 - s_t)),  s = sigmoid(pre)
//! dx_u = sum_j w_j g_{u + (K - 1) - j},  dw_j = sum_{rows, t} g_t x_{t - (K - 1) + j},
//! d bias = sum_{rows, t} g_t
//!
//! per (row, block of channels), pre_t recomputed as the forward computes it. The sums over
//! rows (dw, d bias) run after every thread has finished, in row order, so no result depends
//! on the thread count or on how the rows are split.

use super::backward::sum_rows;
use super::mixer::MAX_CONV;
use super::rows::{parallel_rows, Rows};
use super::LANES;
use common::vecmath::sigmoid_f32;

/// The conv's inputs: x [B, L, ED] (a token's row `width` apart, x at its first ED), w_t
/// [K, ED], bias [ED].
pub(super) struct ConvParts<'a> {
    pub x: &'a [f32],
    pub width: usize,
    pub w_t: &'a [f32],
    pub bias: &'a [f32],
    pub k: usize,
    pub l: usize,
    pub ed: usize,
}

#[inline(always)]
fn lanes<const W: usize>(v: &[f32], at: usize) -> [f32; W] {
    v[at..at + W].try_into().expect("W lanes")
}

/// One thread's share: dx [rows, L, ED]; each row's dw [rows, K, ED] and d bias [rows, ED].
struct ConvGrads<'a> {
    x: &'a mut [f32],
    w_t: &'a mut [f32],
    bias: &'a mut [f32],
}

/// Channels e0..e0 + W of batch row `row` (`local` its index in `g`); `g_t` scratch [L].
#[inline(always)]
fn block<const W: usize>(
    c: &ConvParts,
    dxs: &[f32],
    (row, local, e0): (usize, usize, usize),
    g: &mut ConvGrads,
    gs: &mut [[f32; W]],
) {
    let (k, l, ed) = (c.k, c.l, c.ed);
    let x = |t: usize| lanes::<W>(c.x, (row * l + t) * c.width + e0);
    // pre_t as the forward sums it, then g_t
    let mut past = [[0f32; W]; MAX_CONV];
    for (t, gt) in gs.iter_mut().enumerate().take(l) {
        let v = x(t);
        let mut acc = lanes::<W>(c.bias, e0);
        for (j, p) in past.iter().enumerate().take(k - 1) {
            let w = lanes::<W>(c.w_t, j * ed + e0);
            for i in 0..W {
                acc[i] += w[i] * p[i];
            }
        }
        let w = lanes::<W>(c.w_t, (k - 1) * ed + e0);
        for i in 0..W {
            acc[i] += w[i] * v[i];
        }
        if k > 1 {
            past.copy_within(1..k - 1, 0);
            past[k - 2] = v;
        }
        let d = lanes::<W>(dxs, (row * l + t) * ed + e0);
        for i in 0..W {
            let s = sigmoid_f32(acc[i]);
            gt[i] = d[i] * (s * (1.0 + acc[i] * (1.0 - s)));
        }
    }
    let mut dw = [[0f32; W]; MAX_CONV];
    let mut db = [0f32; W];
    for u in 0..l {
        let v = x(u);
        let mut dx = [0f32; W];
        // tap j of output t = u + (K - 1) - j reads x_u
        for (j, dwj) in dw.iter_mut().enumerate().take(k) {
            let t = u + (k - 1) - j;
            if t >= l {
                continue;
            }
            let w = lanes::<W>(c.w_t, j * ed + e0);
            for i in 0..W {
                dx[i] += w[i] * gs[t][i];
                dwj[i] += gs[t][i] * v[i];
            }
        }
        for i in 0..W {
            db[i] += gs[u][i];
        }
        let o = (local * l + u) * ed + e0;
        g.x[o..o + W].copy_from_slice(&dx);
    }
    for (j, dwj) in dw.iter().enumerate().take(k) {
        let o = (local * k + j) * ed + e0;
        g.w_t[o..o + W].copy_from_slice(dwj);
    }
    g.bias[local * ed + e0..local * ed + e0 + W].copy_from_slice(&db);
}

#[inline(always)]
fn rows(c: &ConvParts, dxs: &[f32], first: usize, rows: usize, g: &mut ConvGrads) {
    let full = c.ed / LANES * LANES;
    let mut wide = vec![[0f32; LANES]; c.l];
    let mut tail = vec![[0f32; 1]; c.l];
    for local in 0..rows {
        for e0 in (0..full).step_by(LANES) {
            block::<LANES>(c, dxs, (first + local, local, e0), g, &mut wide);
        }
        for e0 in full..c.ed {
            block::<1>(c, dxs, (first + local, local, e0), g, &mut tail);
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn rows_avx2(c: &ConvParts, dxs: &[f32], first: usize, n: usize, g: &mut ConvGrads) {
    rows(c, dxs, first, n, g)
}

fn rows_best(c: &ConvParts, dxs: &[f32], first: usize, n: usize, g: &mut ConvGrads) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU was just found to have AVX2, the only feature the function enables.
        return unsafe { rows_avx2(c, dxs, first, n, g) };
    }
    rows(c, dxs, first, n, g)
}

/// The gradients of the conv and SiLU for `dxs` [B, L, ED]: into dx [B, L, ED], dw_t [K, ED]
/// and d bias [ED], batch rows split over libtorch's threads.
pub(super) fn conv_silu_backward(
    c: &ConvParts,
    dxs: &[f32],
    batch: usize,
    [d_x, d_w_t, d_bias]: [&mut [f32]; 3],
) {
    let (k, l, ed) = (c.k, c.l, c.ed);
    let mut per_row_w = vec![0f32; batch * k * ed];
    let mut per_row_b = vec![0f32; batch * ed];
    let outs = [
        Rows::new(d_x, l * ed),
        Rows::new(&mut per_row_w, k * ed),
        Rows::new(&mut per_row_b, ed),
    ];
    parallel_rows(batch, batch * l * ed * k, |begin, end| {
        // SAFETY: each range's rows are its own.
        let [x, w_t, bias] = [0, 1, 2].map(|i| unsafe { outs[i].rows(begin, end) });
        rows_best(c, dxs, begin, end - begin, &mut ConvGrads { x, w_t, bias });
    });
    sum_rows(&per_row_w, d_w_t);
    sum_rows(&per_row_b, d_bias);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_gradients_do_not_depend_on_how_the_rows_are_split() {
        let (batch, l, ed, k) = (7usize, 11, 37, 4);
        let width = 2 * ed;
        let v = |len: usize, seed: usize| -> Vec<f32> {
            (0..len)
                .map(|i| (((i * 7919 + seed * 104_729) % 2001) as f32 - 1000.0) / 400.0)
                .collect()
        };
        let (x, w_t, bias, dxs) = (
            v(batch * l * width, 1),
            v(k * ed, 2),
            v(ed, 3),
            v(batch * l * ed, 4),
        );
        let c = ConvParts {
            x: &x,
            width,
            w_t: &w_t,
            bias: &bias,
            k,
            l,
            ed,
        };
        let sizes = [batch * l * ed, k * ed, ed];
        let whole = {
            let mut g = sizes.map(|len| vec![0f32; len]);
            let [g0, g1, g2] = &mut g;
            conv_silu_backward(&c, &dxs, batch, [g0, g1, g2]);
            g
        };
        assert!(whole.iter().all(|g| g.iter().any(|v| *v != 0.0)));
        for piece in [1, 3, 7] {
            for scalar in [true, false] {
                let mut dx = vec![0f32; batch * l * ed];
                let (mut per_w, mut per_b) = (vec![0f32; batch * k * ed], vec![0f32; batch * ed]);
                for first in (0..batch).step_by(piece) {
                    let count = piece.min(batch - first);
                    let span = |per: usize| first * per..(first + count) * per;
                    let mut g = ConvGrads {
                        x: &mut dx[span(l * ed)],
                        w_t: &mut per_w[span(k * ed)],
                        bias: &mut per_b[span(ed)],
                    };
                    if scalar {
                        rows(&c, &dxs, first, count, &mut g);
                    } else {
                        rows_best(&c, &dxs, first, count, &mut g);
                    }
                }
                let (mut dw, mut db) = (vec![0f32; k * ed], vec![0f32; ed]);
                sum_rows(&per_w, &mut dw);
                sum_rows(&per_b, &mut db);
                assert!([dx, dw, db] == whole, "pieces of {piece}, scalar {scalar}");
            }
        }
    }
}
