//! The LSTM cell's pointwise half fused: from the gates z = x W_ih^T + b + h W_hh^T [rows, 4H]
//! and the cell state c [rows, H],
//!
//! i, f, g, o = σ(z_i), σ(z_f), tanh(z_g), σ(z_o);   c' = f c + i g;   h' = o tanh(c')
//!
//! one pass forward and one backward instead of libtorch's nine recorded ops, as one autograd
//! node (csrc/lstm_cell.cpp; tch cannot define a backward). The node keeps the activations and
//! tanh(c'), so the backward has no transcendental left:
//!
//! dc'' = dc' + dh' o (1 - tanh²c');  dz_o = dh' tanh(c') o (1 - o);  dz_i = dc'' g i (1 - i);
//! dz_f = dc'' c f (1 - f);  dz_g = dc'' i (1 - g²);  dc = dc'' f
//!
//! (the derivatives libtorch's sigmoid and tanh backwards use). Values match libtorch's ops to a
//! few float32 ulp (`common::vecmath`); every vector width gives the same bits.

use common::vecmath::{sigmoid_f32, tanh_f32};
use std::ffi::{c_char, c_int, CStr};
use tch::{Device, Kind, Tensor};

extern "C" {
    fn rulstm_lstm_cell(
        gates: *const torch_sys::C_tensor,
        c: *const torch_sys::C_tensor,
        forward_fn: i64,
        backward_fn: i64,
        h_out: *mut *mut torch_sys::C_tensor,
        c_out: *mut *mut torch_sys::C_tensor,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
}

/// One row of the forward: `z` [4H], `c` [H] -> h', c', tanh(c') [H], the activations [4H].
#[inline(always)]
fn forward_row(z: &[f32], c: &[f32], out: (&mut [f32], &mut [f32], &mut [f32]), act: &mut [f32]) {
    let hd = c.len();
    let (h_out, c_out, tanh_c) = out;
    let (zi, rest) = z.split_at(hd);
    let (zf, rest) = rest.split_at(hd);
    let (zg, zo) = rest.split_at(hd);
    let (ai, rest) = act.split_at_mut(hd);
    let (af, rest) = rest.split_at_mut(hd);
    let (ag, ao) = rest.split_at_mut(hd);
    for j in 0..hd {
        let (i, f, g, o) = (
            sigmoid_f32(zi[j]),
            sigmoid_f32(zf[j]),
            tanh_f32(zg[j]),
            sigmoid_f32(zo[j]),
        );
        let cn = f * c[j] + i * g;
        let th = tanh_f32(cn);
        (ai[j], af[j], ag[j], ao[j]) = (i, f, g, o);
        c_out[j] = cn;
        tanh_c[j] = th;
        h_out[j] = o * th;
    }
}

/// One row of the backward (module doc); `dh`, `dc` absent read as zero.
#[inline(always)]
fn backward_row(
    act: &[f32],
    (c, tanh_c): (&[f32], &[f32]),
    (dh, dc): (Option<&[f32]>, Option<&[f32]>),
    d_gates: &mut [f32],
    d_c: &mut [f32],
) {
    let hd = c.len();
    let (ai, rest) = act.split_at(hd);
    let (af, rest) = rest.split_at(hd);
    let (ag, ao) = rest.split_at(hd);
    let (di, rest) = d_gates.split_at_mut(hd);
    let (df, rest) = rest.split_at_mut(hd);
    let (dg, d_o) = rest.split_at_mut(hd);
    for j in 0..hd {
        let (i, f, g, o, th) = (ai[j], af[j], ag[j], ao[j], tanh_c[j]);
        let dhj = dh.map_or(0.0, |d| d[j]);
        let dcj = dc.map_or(0.0, |d| d[j]) + dhj * o * (1.0 - th * th);
        d_o[j] = dhj * th * (o * (1.0 - o));
        di[j] = dcj * g * (i * (1.0 - i));
        df[j] = dcj * c[j] * (f * (1.0 - f));
        dg[j] = dcj * i * (1.0 - g * g);
        d_c[j] = dcj * f;
    }
}

/// Raw row ranges as the glue passes them.
struct Span {
    hidden: usize,
    begin: usize,
    end: usize,
}

impl Span {
    fn new(hidden: i64, begin: i64, end: i64) -> Option<Span> {
        let s = |v: i64| usize::try_from(v).ok();
        let (hidden, begin, end) = (s(hidden)?, s(begin)?, s(end)?);
        (hidden > 0 && begin <= end).then_some(Span { hidden, begin, end })
    }

    /// Rows begin..end of a [rows, width x H] buffer.
    ///
    /// # Safety
    /// `p` addresses at least `end` rows of that width.
    unsafe fn rows<'a>(&self, p: *const f32, width: usize) -> &'a [f32] {
        let w = width * self.hidden;
        std::slice::from_raw_parts(p.add(self.begin * w), (self.end - self.begin) * w)
    }

    /// # Safety
    /// As [`rows`](Self::rows), and nothing else reads or writes those rows during the call.
    unsafe fn rows_mut<'a>(&self, p: *mut f32, width: usize) -> &'a mut [f32] {
        let w = width * self.hidden;
        std::slice::from_raw_parts_mut(p.add(self.begin * w), (self.end - self.begin) * w)
    }
}

/// The forward over whole rows, compiled once per vector width.
#[inline(always)]
fn forward_rows(
    z: &[f32],
    c: &[f32],
    h: &mut [f32],
    cn: &mut [f32],
    th: &mut [f32],
    act: &mut [f32],
    hd: usize,
) {
    let rows = c.len() / hd;
    for r in 0..rows {
        let (s, s4) = (r * hd..(r + 1) * hd, r * 4 * hd..(r + 1) * 4 * hd);
        forward_row(
            &z[s4.clone()],
            &c[s.clone()],
            (&mut h[s.clone()], &mut cn[s.clone()], &mut th[s]),
            &mut act[s4],
        );
    }
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn backward_rows(
    act: &[f32],
    c: &[f32],
    th: &[f32],
    dh: Option<&[f32]>,
    dc: Option<&[f32]>,
    d_gates: &mut [f32],
    d_c: &mut [f32],
    hd: usize,
) {
    let rows = c.len() / hd;
    for r in 0..rows {
        let (s, s4) = (r * hd..(r + 1) * hd, r * 4 * hd..(r + 1) * 4 * hd);
        backward_row(
            &act[s4.clone()],
            (&c[s.clone()], &th[s.clone()]),
            (dh.map(|d| &d[s.clone()]), dc.map(|d| &d[s.clone()])),
            &mut d_gates[s4],
            &mut d_c[s],
        );
    }
}

/// `$generic` under AVX-512 or AVX2 where the CPU has it (the same bits: no contraction).
macro_rules! dispatch {
    ($generic:ident, $avx512:ident, $avx2:ident, ($($arg:ident: $ty:ty),*)) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f")]
        unsafe fn $avx512($($arg: $ty),*) {
            $generic($($arg),*)
        }
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2")]
        unsafe fn $avx2($($arg: $ty),*) {
            $generic($($arg),*)
        }
    };
}

dispatch!(forward_rows, forward_avx512, forward_avx2, (z: &[f32], c: &[f32], h: &mut [f32], cn: &mut [f32], th: &mut [f32], act: &mut [f32], hd: usize));
dispatch!(backward_rows, backward_avx512, backward_avx2, (act: &[f32], c: &[f32], th: &[f32], dh: Option<&[f32]>, dc: Option<&[f32]>, d_gates: &mut [f32], d_c: &mut [f32], hd: usize));

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Width {
    Avx512,
    Avx2,
    Scalar,
}

fn width() -> Width {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            return Width::Avx512;
        }
        if std::is_x86_feature_detected!("avx2") {
            return Width::Avx2;
        }
    }
    Width::Scalar
}

/// The forward kernel as the glue calls it: 0, or 1 on sizes it cannot take or a panic.
extern "C" fn forward_kernel(
    z: *const f32,
    c: *const f32,
    h_out: *mut f32,
    c_out: *mut f32,
    act: *mut f32,
    tanh_c: *mut f32,
    hidden: i64,
    begin: i64,
    end: i64,
) -> c_int {
    let Some(span) = Span::new(hidden, begin, end) else {
        return 1;
    };
    let run = std::panic::catch_unwind(|| {
        // SAFETY: the glue passes contiguous float32 tensors of [rows, 4H] and [rows, H] with
        // rows >= end, the outputs freshly allocated; each thread gets its own row range.
        let (z, c, h, cn, th, a) = unsafe {
            (
                span.rows(z, 4),
                span.rows(c, 1),
                span.rows_mut(h_out, 1),
                span.rows_mut(c_out, 1),
                span.rows_mut(tanh_c, 1),
                span.rows_mut(act, 4),
            )
        };
        let hd = span.hidden;
        match width() {
            // SAFETY: the CPU was just found to have the feature the function enables.
            #[cfg(target_arch = "x86_64")]
            Width::Avx512 => unsafe { forward_avx512(z, c, h, cn, th, a, hd) },
            #[cfg(target_arch = "x86_64")]
            Width::Avx2 => unsafe { forward_avx2(z, c, h, cn, th, a, hd) },
            _ => forward_rows(z, c, h, cn, th, a, hd),
        }
    });
    c_int::from(run.is_err())
}

/// The backward kernel as the glue calls it: 0, or 1 on sizes it cannot take or a panic.
#[allow(clippy::too_many_arguments)]
extern "C" fn backward_kernel(
    act: *const f32,
    c: *const f32,
    tanh_c: *const f32,
    dh: *const f32,
    dc: *const f32,
    d_gates: *mut f32,
    d_c: *mut f32,
    hidden: i64,
    begin: i64,
    end: i64,
) -> c_int {
    let Some(span) = Span::new(hidden, begin, end) else {
        return 1;
    };
    let run = std::panic::catch_unwind(|| {
        // SAFETY: as in `forward_kernel`; a null gradient is one that did not reach the node.
        let (a, c, th, dh, dc, dg, dcp) = unsafe {
            (
                span.rows(act, 4),
                span.rows(c, 1),
                span.rows(tanh_c, 1),
                (!dh.is_null()).then(|| span.rows(dh, 1)),
                (!dc.is_null()).then(|| span.rows(dc, 1)),
                span.rows_mut(d_gates, 4),
                span.rows_mut(d_c, 1),
            )
        };
        let hd = span.hidden;
        match width() {
            // SAFETY: the CPU was just found to have the feature the function enables.
            #[cfg(target_arch = "x86_64")]
            Width::Avx512 => unsafe { backward_avx512(a, c, th, dh, dc, dg, dcp, hd) },
            #[cfg(target_arch = "x86_64")]
            Width::Avx2 => unsafe { backward_avx2(a, c, th, dh, dc, dg, dcp, hd) },
            _ => backward_rows(a, c, th, dh, dc, dg, dcp, hd),
        }
    });
    c_int::from(run.is_err())
}

/// How [`step`] computes the cell: fused (the default) or by libtorch's ops (the reference's
/// arithmetic, kept for benchmarks side by side and for devices the fused form does not take).
#[derive(Clone, Copy, PartialEq, Eq, Debug, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CellForm {
    Fused,
    Ops,
}

impl std::fmt::Display for CellForm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            CellForm::Fused => "fused",
            CellForm::Ops => "ops",
        })
    }
}

impl std::str::FromStr for CellForm {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "fused" => Ok(CellForm::Fused),
            "ops" => Ok(CellForm::Ops),
            _ => Err(format!("unknown LSTM cell form '{s}' (fused or ops)")),
        }
    }
}

thread_local! {
    static FORM: std::cell::Cell<CellForm> = const { std::cell::Cell::new(CellForm::Fused) };
}

/// `f` with [`step`] computing the cell in `form` on this thread.
pub fn with_cell_form<T>(form: CellForm, f: impl FnOnce() -> T) -> T {
    struct Restore(CellForm);
    impl Drop for Restore {
        fn drop(&mut self) {
            FORM.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(FORM.with(|c| c.replace(form)));
    f()
}

/// One step's (h', c') from its gates and cell state: fused where it applies and is chosen.
pub fn step(gates: &Tensor, c: &Tensor) -> (Tensor, Tensor) {
    let fused = match FORM.with(|f| f.get()) {
        CellForm::Fused => lstm_cell(gates, c),
        CellForm::Ops => None,
    };
    fused.unwrap_or_else(|| lstm_cell_ops(gates, c))
}

/// (h', c') for gates [rows, 4H] and c [rows, H] as one autograd node; `None` where the fused
/// form does not apply (not float32 on the CPU), and the caller uses libtorch's ops.
pub fn lstm_cell(gates: &Tensor, c: &Tensor) -> Option<(Tensor, Tensor)> {
    let applies = [gates, c]
        .iter()
        .all(|t| t.device() == Device::Cpu && t.kind() == Kind::Float && t.dim() == 2);
    if !applies {
        return None;
    }
    type Forward = extern "C" fn(
        *const f32,
        *const f32,
        *mut f32,
        *mut f32,
        *mut f32,
        *mut f32,
        i64,
        i64,
        i64,
    ) -> c_int;
    type Backward = extern "C" fn(
        *const f32,
        *const f32,
        *const f32,
        *const f32,
        *const f32,
        *mut f32,
        *mut f32,
        i64,
        i64,
        i64,
    ) -> c_int;
    let (forward, backward): (Forward, Backward) = (forward_kernel, backward_kernel);
    let (mut h_out, mut c_out) = (std::ptr::null_mut(), std::ptr::null_mut());
    let mut err = [0 as c_char; 512];
    // SAFETY: both tensors outlive the call; the glue checks shapes, kinds and devices and
    // either sets both outputs to new tensors (owned from here) or writes a message into `err`.
    let status = unsafe {
        rulstm_lstm_cell(
            gates.as_ptr(),
            c.as_ptr(),
            forward as usize as i64,
            backward as usize as i64,
            &mut h_out,
            &mut c_out,
            err.as_mut_ptr(),
            err.len(),
        )
    };
    if status != 0 {
        // shapes the model never makes: a programming error, not a user's input
        // SAFETY: the glue wrote a NUL-terminated message into `err`.
        let msg = unsafe { CStr::from_ptr(err.as_ptr()) }.to_string_lossy();
        panic!("{msg}");
    }
    // SAFETY: the glue allocated both tensors for us.
    Some(unsafe { (Tensor::from_ptr(h_out), Tensor::from_ptr(c_out)) })
}

/// The same step by libtorch's ops (the reference's arithmetic; any device and kind).
pub fn lstm_cell_ops(gates: &Tensor, c: &Tensor) -> (Tensor, Tensor) {
    let g = gates.chunk(4, -1);
    let (i, f, cc, o) = (g[0].sigmoid(), g[1].sigmoid(), g[2].tanh(), g[3].sigmoid());
    let c = f * c + i * cc;
    let h = o * c.tanh();
    (h, c)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).abs().max().double_value(&[])
    }

    /// Forward values and every input's gradient against libtorch's ops, with one output's
    /// gradient absent, the other's, or both present.
    #[test]
    fn the_fused_cell_matches_libtorchs_ops_forward_and_backward() {
        // libtorch's generator is the process's: a test beside this one may seed and draw
        let _rng = common::rng::torch_rng();
        tch::manual_seed(3);
        for (rows, hd) in [(1, 1), (3, 5), (32, 128), (70, 17)] {
            for use_h in [true, false] {
                for use_c in [true, false] {
                    if !use_h && !use_c {
                        continue;
                    }
                    let z0 = (Tensor::randn([rows, 4 * hd], (Kind::Float, Device::Cpu)) * 3.0)
                        .set_requires_grad(true);
                    let c0 = Tensor::randn([rows, hd], (Kind::Float, Device::Cpu))
                        .set_requires_grad(true);
                    let wh = Tensor::randn([rows, hd], (Kind::Float, Device::Cpu));
                    let wc = Tensor::randn([rows, hd], (Kind::Float, Device::Cpu));
                    let run = |fused: bool| {
                        let (h, c) = if fused {
                            lstm_cell(&z0, &c0).expect("float32 on the CPU")
                        } else {
                            lstm_cell_ops(&z0, &c0)
                        };
                        let mut loss = Tensor::zeros([], (Kind::Float, Device::Cpu));
                        if use_h {
                            loss += (&h * &wh).sum(Kind::Float);
                        }
                        if use_c {
                            loss += (&c * &wc).sum(Kind::Float);
                        }
                        let g = Tensor::run_backward(&[loss], &[&z0, &c0], false, false);
                        (
                            h.detach(),
                            c.detach(),
                            g[0].shallow_clone(),
                            g[1].shallow_clone(),
                        )
                    };
                    let (fh, fc, fz, fcg) = run(true);
                    let (h, c, z, cg) = run(false);
                    for (what, a, b) in [
                        ("h", &fh, &h),
                        ("c", &fc, &c),
                        ("dz", &fz, &z),
                        ("dc", &fcg, &cg),
                    ] {
                        let d = max_abs(a, b);
                        assert!(
                            d < 2e-6,
                            "{what} at rows {rows}, H {hd}, h {use_h}, c {use_c}: {d}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn every_vector_width_gives_the_same_bits() {
        let hd = 37;
        let n = 3 * hd;
        let z: Vec<f32> = (0..4 * n)
            .map(|k| ((k * 7919) % 1000) as f32 / 50.0 - 10.0)
            .collect();
        let c: Vec<f32> = (0..n)
            .map(|k| ((k * 104_729) % 1000) as f32 / 200.0 - 2.5)
            .collect();
        let run = |w: Width| {
            let (mut h, mut cn, mut th, mut act) = (
                vec![0f32; n],
                vec![0f32; n],
                vec![0f32; n],
                vec![0f32; 4 * n],
            );
            match w {
                #[cfg(target_arch = "x86_64")]
                Width::Avx512 => unsafe {
                    forward_avx512(&z, &c, &mut h, &mut cn, &mut th, &mut act, hd)
                },
                #[cfg(target_arch = "x86_64")]
                Width::Avx2 => unsafe {
                    forward_avx2(&z, &c, &mut h, &mut cn, &mut th, &mut act, hd)
                },
                _ => forward_rows(&z, &c, &mut h, &mut cn, &mut th, &mut act, hd),
            }
            let (mut dg, mut dc) = (vec![0f32; 4 * n], vec![0f32; n]);
            backward_rows(&act, &c, &th, Some(&h), Some(&cn), &mut dg, &mut dc, hd);
            [h, cn, th, act, dg, dc]
        };
        let want = run(Width::Scalar);
        let best = width();
        if best != Width::Scalar {
            assert_eq!(run(best), want, "{best:?} differs from the scalar loop");
        }
        #[cfg(target_arch = "x86_64")]
        if best == Width::Avx512 {
            assert_eq!(run(Width::Avx2), want, "AVX2 differs from the scalar loop");
        }
    }
}
