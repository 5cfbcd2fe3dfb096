//! The sampling form of a Mamba mixer's elementwise work, fused around the scan, where nothing
//! records a gradient (sampling visits, cache builds). In the tensor form each step is its own
//! pass over a [B, L, ED] or [B, L, 2 ED] float32 tensor: an egomotion-aware layer's motion
//! terms and RMSNorm factor applied to in_proj's output, the conv's transposes and copies, SiLU,
//! softplus, D x, SiLU(z) and the gate; at a `paper` visit those passes took about as long as
//! the matmuls. Here two kernels do them: [`conv_silu`] (xz's x half, causal depthwise conv,
//! SiLU) and [`scan_gate`] (softplus(delta), the scan, + D x, times SiLU of xz's z half), both
//! reading xz as (pre + add) * scale without writing it. Like the scan, each (row, channel) is
//! computed alone in a fixed order, so a window's output depends on neither threads nor batch.

use super::rows::{parallel_rows, Rows};
use super::{
    advance, exp_f32, rows_best, scan_form, ChannelBlocks, InPlace, Parts, ScanForm, MAX_STATE,
};
use std::ffi::c_int;
use tch::{Device, Kind, Tensor};

extern "C" {
    fn hmf_grad_mode_enabled() -> c_int;
}

/// Whether libtorch records operations for autograd on this thread (off inside `no_grad`).
pub fn grad_mode_enabled() -> bool {
    // SAFETY: a read of libtorch's thread-local grad mode, no arguments.
    unsafe { hmf_grad_mode_enabled() != 0 }
}

/// The largest causal-conv width the fused conv takes (the reference's is 4).
pub const MAX_CONV: usize = 8;

/// A Mamba in_proj output xz [B, L, 2 ED] given as (pre + add) * scale: in an egomotion-aware
/// layer `add` [B, L, 2 ED] is the motion channels' precomputed term and `scale` [B, L, 1] the
/// RMSNorm factor of the whole token; elsewhere xz is `pre`.
#[derive(Debug)]
pub struct InProj {
    pub pre: Tensor,
    pub add: Option<Tensor>,
    pub scale: Option<Tensor>,
}

impl InProj {
    /// An in_proj output computed whole.
    pub fn whole(xz: Tensor) -> Self {
        InProj {
            pre: xz,
            add: None,
            scale: None,
        }
    }

    /// xz itself, by libtorch's ops (the form training differentiates).
    pub fn materialised(&self) -> Tensor {
        // new tensors, never in place: `pre` may be shared
        let xz = match &self.add {
            Some(add) => &self.pre + add,
            None => self.pre.shallow_clone(),
        };
        match &self.scale {
            Some(scale) => xz * scale,
            None => xz,
        }
    }

    fn tensors(&self) -> impl Iterator<Item = &Tensor> {
        std::iter::once(&self.pre)
            .chain(self.add.as_ref())
            .chain(self.scale.as_ref())
    }
}

/// Whether the fused kernels take a mixer with these inputs: no gradient recorded, the fused
/// scan form, float32 CPU tensors, N <= [`MAX_STATE`] and a conv of at most [`MAX_CONV`] taps.
pub fn applies(xz: &InProj, params: &[&Tensor], d_state: usize, d_conv: usize) -> bool {
    scan_form() == ScanForm::Fused
        && !grad_mode_enabled()
        && d_state <= MAX_STATE
        && (1..=MAX_CONV).contains(&d_conv)
        && xz.pre.dim() == 3
        && xz
            .tensors()
            .chain(params.iter().copied())
            .all(|t| t.device() == Device::Cpu && t.kind() == Kind::Float)
}

/// xz's values read in place, as (pre + add) * scale.
#[derive(Clone, Copy)]
struct XzView<'a> {
    pre: &'a [f32],
    add: Option<&'a [f32]>,
    scale: Option<&'a [f32]>,
    /// 2 ED
    width: usize,
}

impl XzView<'_> {
    /// W channels from `c0` of token `token` (= row * L + t), as the tensor form's add then
    /// multiply make them.
    #[inline(always)]
    fn get<const W: usize>(&self, token: usize, c0: usize) -> [f32; W] {
        let at = token * self.width + c0;
        let mut v = lanes::<W>(self.pre, at);
        if let Some(add) = self.add {
            let add = lanes::<W>(add, at);
            for j in 0..W {
                v[j] += add[j];
            }
        }
        if let Some(scale) = self.scale {
            let s = scale[token];
            for v in &mut v {
                *v *= s;
            }
        }
        v
    }
}

/// The in-place handles behind an [`XzView`], kept alive while it is read.
struct XzValues(InPlace, Option<InPlace>, Option<InPlace>);

impl XzValues {
    fn new(xz: &InProj) -> Self {
        XzValues(
            InPlace::new(&xz.pre),
            xz.add.as_ref().map(InPlace::new),
            xz.scale.as_ref().map(InPlace::new),
        )
    }

    fn view(&self, width: usize) -> XzView<'_> {
        XzView {
            pre: self.0.values(),
            add: self.1.as_ref().map(InPlace::values),
            scale: self.2.as_ref().map(InPlace::values),
            width,
        }
    }
}

/// W values from `at`, as an array (one bounds check, then loops the compiler vectorises).
#[inline(always)]
fn lanes<const W: usize>(v: &[f32], at: usize) -> [f32; W] {
    v[at..at + W].try_into().expect("W lanes")
}

/// SiLU(x) = x / (1 + exp(-x)), as libtorch writes it.
#[inline(always)]
fn silu_f32(x: f32) -> f32 {
    x / (1.0 + exp_f32(-x))
}

/// ln(x) for normal finite x > 0 (Cephes' `logf`: x = m 2^e with m in [sqrt(1/2), sqrt(2)),
/// a degree-8 polynomial in m - 1, ln 2 split in two; within 2 ulp). Adds, multiplies and bit
/// moves only, so a block of lanes vectorises.
#[inline(always)]
fn ln_f32(x: f32) -> f32 {
    let bits = x.to_bits();
    let mut e = ((bits >> 23) & 0xff) as i32 - 126;
    let m = f32::from_bits((bits & 0x807f_ffff) | 0x3f00_0000); // in [0.5, 1)
    let small = m < std::f32::consts::FRAC_1_SQRT_2;
    e -= small as i32;
    let m = if small { m + m - 1.0 } else { m - 1.0 };
    let ef = e as f32;
    let z = m * m;
    let mut y = 7.037_683_6e-2_f32;
    for c in [
        -1.151_461e-1,
        1.167_699_9e-1,
        -1.242_014_1e-1,
        1.424_932_3e-1,
        -1.666_805_8e-1,
        2.000_071_4e-1,
        -2.499_999_4e-1,
        3.333_333e-1,
    ] {
        y = y * m + c;
    }
    let y = y * m * z + ef * -2.121_944_4e-4 - 0.5 * z;
    m + y + ef * 0.693_359_4
}

/// softplus(x) = ln(1 + e^x), x itself above 20 (libtorch's threshold); ln(1 + u) as
/// ln(w) u / (w - 1) with w = 1 + u, exact where 1 + u rounds (Goldberg's form of log1p).
#[inline(always)]
fn softplus_f32(x: f32) -> f32 {
    let u = exp_f32(x);
    let w = 1.0 + u;
    let log1p = if w == 1.0 {
        u
    } else {
        ln_f32(w) * (u / (w - 1.0))
    };
    if x > 20.0 {
        x
    } else {
        log1p
    }
}

/// The conv's inputs: xz, its weight transposed to [K, ED] (a block of channels reads one
/// tap's weights contiguously) and bias [ED].
struct Conv<'a> {
    xz: XzView<'a>,
    w_t: &'a [f32],
    bias: &'a [f32],
    k: usize,
    l: usize,
    ed: usize,
}

/// out[t] = SiLU(bias + sum_j w[j] x[t - (K - 1) + j]) for channels e0..e0 + W of `row`, the
/// inputs before t = 0 zero (the reference's left padding of K - 1, cropped to L).
#[inline(always)]
fn conv_block<const W: usize>(c: &Conv, row: usize, e0: usize, out: &mut [f32]) {
    let (k, ed) = (c.k, c.ed);
    let mut past = [[0f32; W]; MAX_CONV]; // the last K - 1 inputs, oldest first
    for t in 0..c.l {
        let v = c.xz.get::<W>(row * c.l + t, e0);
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
        let out: &mut [f32; W] = (&mut out[t * ed + e0..t * ed + e0 + W])
            .try_into()
            .expect("W lanes");
        for i in 0..W {
            out[i] = silu_f32(acc[i]);
        }
    }
}

impl ChannelBlocks for Conv<'_> {
    fn dims(&self) -> (usize, usize) {
        (self.l, self.ed)
    }
    #[inline(always)]
    fn block<const W: usize>(&self, row: usize, e0: usize, y: &mut [f32]) {
        conv_block::<W>(self, row, e0, y)
    }
}

/// The scan's inputs with softplus still to apply to `delta`, plus D [ED] and xz for the gate.
struct Gated<'a> {
    scan: Parts<'a>,
    d: &'a [f32],
    xz: XzView<'a>,
}

/// y[t] = (h_t . C_t + D x_t) SiLU(z_t) for channels e0..e0 + W of `row`, delta_t =
/// softplus(dt_proj output); the state update is the scan's own ([`advance`]).
#[inline(always)]
fn gate_block<const W: usize>(g: &Gated, row: usize, e0: usize, y: &mut [f32]) {
    let p = &g.scan;
    let (l, ed, n) = (p.l, p.ed, p.n);
    let mut h = [[0f32; W]; MAX_STATE];
    for t in 0..l {
        let at = (row * l + t) * ed + e0;
        let (raw, x) = (lanes::<W>(p.delta, at), lanes::<W>(p.x, at));
        let (mut dt, mut dx) = ([0f32; W], [0f32; W]);
        for j in 0..W {
            dt[j] = softplus_f32(raw[j]);
            dx[j] = dt[j] * x[j];
        }
        let bc = (row * l + t) * n;
        let mut acc = [0f32; W];
        for (k, hk) in h.iter_mut().enumerate().take(n) {
            let (bk, ck) = (p.b[bc + k], p.c[bc + k]);
            advance(hk, (&dt, &dx), &p.a_t[k * ed + e0..k * ed + e0 + W], bk);
            for j in 0..W {
                acc[j] += hk[j] * ck;
            }
        }
        let (z, d) = (g.xz.get::<W>(row * l + t, ed + e0), lanes::<W>(g.d, e0));
        let y: &mut [f32; W] = (&mut y[t * ed + e0..t * ed + e0 + W])
            .try_into()
            .expect("W lanes");
        for j in 0..W {
            y[j] = (acc[j] + d[j] * x[j]) * silu_f32(z[j]);
        }
    }
}

impl ChannelBlocks for Gated<'_> {
    fn dims(&self) -> (usize, usize) {
        (self.scan.l, self.scan.ed)
    }
    #[inline(always)]
    fn block<const W: usize>(&self, row: usize, e0: usize, y: &mut [f32]) {
        gate_block::<W>(self, row, e0, y)
    }
}

/// A fresh [B, L, ED] float32 tensor whose rows `body(first, rows)` writes, rows split over
/// libtorch's threads (`work` updates in all).
fn rows_into(
    (batch, l, ed): (usize, usize, usize),
    work: usize,
    body: impl Fn(usize, &mut [f32]) + Sync,
) -> Tensor {
    let y = Tensor::empty(
        [batch as i64, l as i64, ed as i64],
        (Kind::Float, Device::Cpu),
    );
    let len = y.numel();
    if len > 0 {
        // SAFETY: `y` is a fresh contiguous float32 tensor of `len` values, written only here;
        // the bodies write every one of them, each its own rows.
        let out = unsafe { std::slice::from_raw_parts_mut(y.data_ptr() as *mut f32, len) };
        let out = Rows::new(out, l * ed);
        parallel_rows(batch, work, |begin, end| {
            // SAFETY: each range's rows are its own.
            body(begin, unsafe { out.rows(begin, end) })
        });
    }
    y
}

/// xz's [B, L, ED] x half through the causal depthwise conv (`weight` [ED, 1, K], `bias` [ED],
/// left padding K - 1, cropped to L) and SiLU; call where [`applies`].
pub fn conv_silu(xz: &InProj, weight: &Tensor, bias: &Tensor) -> Tensor {
    let (batch, l, width) = xz.pre.size3().expect("xz is [B, L, 2 ED]");
    let (ed, k) = (width as usize / 2, weight.size()[2] as usize);
    let values = XzValues::new(xz);
    let (w_t, b) = (
        InPlace::new(&weight.squeeze_dim(1).transpose(0, 1)),
        InPlace::new(bias),
    );
    let c = Conv {
        xz: values.view(width as usize),
        w_t: w_t.values(),
        bias: b.values(),
        k,
        l: l as usize,
        ed,
    };
    let (batch, l) = (batch as usize, l as usize);
    rows_into((batch, l, ed), batch * l * ed * k, |first, out| {
        rows_best(&c, first, out)
    })
}

/// The gated scan output (h . C + D x) SiLU(z) [B, L, ED] for `delta` the dt_proj output
/// before softplus and `x` the conv's output [B, L, ED], A [ED, N], B, C [B, L, N], D [ED] and
/// xz's z half; call where [`applies`].
pub fn scan_gate(
    delta: &Tensor,
    x: &Tensor,
    a: &Tensor,
    (b, c): (&Tensor, &Tensor),
    d: &Tensor,
    xz: &InProj,
) -> Tensor {
    let (batch, l, ed) = delta.size3().expect("delta is [B, L, ED]");
    let n = a.size()[1] as usize;
    let (delta_v, x_v, a_t, b_v, c_v, d_v) = (
        InPlace::new(delta),
        InPlace::new(x),
        InPlace::new(&a.transpose(0, 1)),
        InPlace::new(b),
        InPlace::new(c),
        InPlace::new(d),
    );
    let values = XzValues::new(xz);
    let (batch, l, ed) = (batch as usize, l as usize, ed as usize);
    let g = Gated {
        scan: Parts {
            delta: delta_v.values(),
            x: x_v.values(),
            a_t: a_t.values(),
            b: b_v.values(),
            c: c_v.values(),
            dx: None,
            l,
            ed,
            n,
        },
        d: d_v.values(),
        xz: values.view(2 * ed),
    };
    rows_into((batch, l, ed), batch * l * ed * n, |first, out| {
        rows_best(&g, first, out)
    })
}

/// SiLU(causal depthwise conv(x)) over flat inputs into `out` [B, L, ED]: x a token's row
/// `width` apart (its first ED values), w_t [K, ED], bias [ED]; batch rows split over
/// libtorch's threads. The forward of the trainable conv, lane for lane [`conv_silu`]'s.
#[allow(clippy::too_many_arguments)]
pub(super) fn conv_silu_into(
    x: &[f32],
    width: usize,
    (w_t, bias): (&[f32], &[f32]),
    (k, l, ed): (usize, usize, usize),
    batch: usize,
    out: &mut [f32],
) {
    let c = Conv {
        xz: XzView {
            pre: x,
            add: None,
            scale: None,
            width,
        },
        w_t,
        bias,
        k,
        l,
        ed,
    };
    let rows = Rows::new(out, l * ed);
    parallel_rows(batch, batch * l * ed * k, |begin, end| {
        // SAFETY: each range's rows are its own.
        rows_best(&c, begin, unsafe { rows.rows(begin, end) })
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulps(got: f32, want: f64) -> f64 {
        let w = want as f32;
        let ulp = (w.abs().next_up() - w.abs()) as f64;
        (got as f64 - want).abs() / ulp
    }

    #[test]
    fn the_polynomial_log_is_within_two_ulp() {
        let mut worst = 0f64;
        for i in 0..=200_000 {
            let x = (1.0f64 + 1e-7 * i as f64).max(1.0) as f32;
            let y = 1.0 + (i as f32) * 0.37;
            for x in [x, y, y * 1e4] {
                worst = worst.max(ulps(ln_f32(x), (x as f64).ln()));
            }
        }
        assert!(worst <= 2.0, "{worst} ulp");
        assert_eq!(ln_f32(1.0), 0.0);
    }

    #[test]
    fn softplus_and_silu_match_libtorch() {
        let xs: Vec<f32> = (0..=60_000).map(|i| -60.0 + i as f32 * 2e-3).collect();
        let t = Tensor::from_slice(&xs);
        let sp = Vec::<f32>::try_from(t.softplus()).unwrap();
        let si = Vec::<f32>::try_from(t.silu()).unwrap();
        for (i, &x) in xs.iter().enumerate() {
            let (got, want) = (softplus_f32(x), sp[i]);
            let tol = 4e-7 * want.abs().max(1e-30);
            assert!((got - want).abs() <= tol, "softplus({x}): {got} vs {want}");
            let (got, want) = (silu_f32(x), si[i]);
            let tol = 4e-7 * want.abs().max(1e-30);
            assert!((got - want).abs() <= tol, "silu({x}): {got} vs {want}");
        }
    }
}
