//! The fused scan where its inputs need a gradient: one autograd node whose forward and backward
//! are the Rust kernels ([`super::scan_into`], [`super::backward`]), registered through
//! libtorch's `torch::autograd::Function` in csrc/selective_scan.cpp (tch cannot define a
//! backward). The node saves the [B, L, ED] and [B, L, N] inputs, nothing of size
//! [B, L, ED, N].

use super::backward::scan_backward;
use super::conv_backward::{conv_silu_backward, ConvParts};
use super::mixer::{conv_silu_into, MAX_CONV};
use super::{scan_into, Parts, MAX_STATE};
use std::ffi::{c_char, c_int, CStr};
use tch::{Device, Kind, Tensor};

extern "C" {
    fn hmf_selective_scan(
        delta: *const torch_sys::C_tensor,
        x: *const torch_sys::C_tensor,
        a: *const torch_sys::C_tensor,
        b: *const torch_sys::C_tensor,
        c: *const torch_sys::C_tensor,
        forward_fn: i64,
        backward_fn: i64,
        out: *mut *mut torch_sys::C_tensor,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
    fn hmf_conv_silu(
        x: *const torch_sys::C_tensor,
        weight: *const torch_sys::C_tensor,
        bias: *const torch_sys::C_tensor,
        forward_fn: i64,
        backward_fn: i64,
        out: *mut *mut torch_sys::C_tensor,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
}

/// The inputs behind the raw pointers the glue passes, as [`Parts`] without a skip term.
///
/// # Safety
/// Each pointer addresses a contiguous float32 buffer of the size its shape says.
unsafe fn parts<'a>(
    [delta, x, a_t, b, c]: [*const f32; 5],
    (batch, l, ed, n): (usize, usize, usize, usize),
) -> Parts<'a> {
    let big = batch * l * ed;
    let small = batch * l * n;
    Parts {
        delta: std::slice::from_raw_parts(delta, big),
        x: std::slice::from_raw_parts(x, big),
        a_t: std::slice::from_raw_parts(a_t, n * ed),
        b: std::slice::from_raw_parts(b, small),
        c: std::slice::from_raw_parts(c, small),
        dx: None,
        l,
        ed,
        n,
    }
}

fn sizes(batch: i64, l: i64, ed: i64, n: i64) -> Option<(usize, usize, usize, usize)> {
    let s = |v: i64| usize::try_from(v).ok();
    let n = s(n).filter(|&n| n <= MAX_STATE)?;
    Some((s(batch)?, s(l)?, s(ed)?, n))
}

/// The forward kernel as the glue calls it: 0, or 1 on sizes it cannot take or a panic.
extern "C" fn forward_kernel(
    delta: *const f32,
    x: *const f32,
    a_t: *const f32,
    b: *const f32,
    c: *const f32,
    y: *mut f32,
    batch: i64,
    l: i64,
    ed: i64,
    n: i64,
) -> c_int {
    let Some(dims) = sizes(batch, l, ed, n) else {
        return 1;
    };
    let run = std::panic::catch_unwind(|| {
        // SAFETY: the glue passes contiguous float32 tensors of the checked shapes.
        let p = unsafe { parts([delta, x, a_t, b, c], dims) };
        let y = unsafe { std::slice::from_raw_parts_mut(y, dims.0 * dims.1 * dims.2) };
        scan_into(&p, dims.0, y);
    });
    c_int::from(run.is_err())
}

/// The backward kernel as the glue calls it: 0, or 1 on sizes it cannot take or a panic.
extern "C" fn backward_kernel(
    delta: *const f32,
    x: *const f32,
    a_t: *const f32,
    b: *const f32,
    c: *const f32,
    dy: *const f32,
    d_delta: *mut f32,
    d_x: *mut f32,
    d_a_t: *mut f32,
    d_b: *mut f32,
    d_c: *mut f32,
    batch: i64,
    l: i64,
    ed: i64,
    n: i64,
) -> c_int {
    let Some(dims) = sizes(batch, l, ed, n) else {
        return 1;
    };
    let run = std::panic::catch_unwind(|| {
        let (batch, l, ed, n) = dims;
        let (big, small) = (batch * l * ed, batch * l * n);
        // SAFETY: the glue passes contiguous float32 tensors of the checked shapes, the
        // gradients freshly allocated (no overlap with the inputs or each other).
        let p = unsafe { parts([delta, x, a_t, b, c], dims) };
        let (dy, grads) = unsafe {
            (
                std::slice::from_raw_parts(dy, big),
                [
                    std::slice::from_raw_parts_mut(d_delta, big),
                    std::slice::from_raw_parts_mut(d_x, big),
                    std::slice::from_raw_parts_mut(d_a_t, n * ed),
                    std::slice::from_raw_parts_mut(d_b, small),
                    std::slice::from_raw_parts_mut(d_c, small),
                ],
            )
        };
        scan_backward(&p, dy, batch, grads);
    });
    c_int::from(run.is_err())
}

/// y_t = h_t . C_t (no skip term) for delta, x [B, L, ED], A [ED, N], B, C [B, L, N], as one
/// autograd node; `None` where the fused form does not apply (not float32 on the CPU, or
/// N > [`MAX_STATE`]), and the caller uses the tensor form.
pub fn selective_scan(
    delta: &Tensor,
    x: &Tensor,
    a: &Tensor,
    b: &Tensor,
    c: &Tensor,
) -> Option<Tensor> {
    let inputs = [delta, x, a, b, c];
    let applies = inputs
        .iter()
        .all(|t| t.device() == Device::Cpu && t.kind() == Kind::Float);
    if !applies || a.dim() != 2 || a.size()[1] as usize > MAX_STATE {
        return None;
    }
    let forward: extern "C" fn(_, _, _, _, _, _, _, _, _, _) -> c_int = forward_kernel;
    let backward: extern "C" fn(_, _, _, _, _, _, _, _, _, _, _, _, _, _, _) -> c_int =
        backward_kernel;
    let mut out = std::ptr::null_mut();
    let mut err = [0 as c_char; 512];
    // SAFETY: every tensor outlives the call; the glue checks shapes, kinds and devices and
    // either sets `out` to a new tensor (owned from here) or writes a message into `err`.
    let status = unsafe {
        hmf_selective_scan(
            delta.as_ptr(),
            x.as_ptr(),
            a.as_ptr(),
            b.as_ptr(),
            c.as_ptr(),
            forward as usize as i64,
            backward as usize as i64,
            &mut out,
            err.as_mut_ptr(),
            err.len(),
        )
    };
    // SAFETY: `out` and `err` as the glue call above left them.
    Some(unsafe { glue_output(status, out, &err) })
}

/// The conv's inputs behind the glue's pointers.
///
/// # Safety
/// `x` addresses B L rows `width` apart, each with at least ED values; `w_t` K ED values and
/// `bias` ED.
unsafe fn conv_parts<'a>(
    (x, width, w_t, bias): (*const f32, i64, *const f32, *const f32),
    (batch, l, ed, k): (i64, i64, i64, i64),
) -> Option<(ConvParts<'a>, usize)> {
    let s = |v: i64| usize::try_from(v).ok();
    let (batch, l, ed, k, width) = (s(batch)?, s(l)?, s(ed)?, s(k)?, s(width)?);
    if !(1..=MAX_CONV).contains(&k) || width < ed {
        return None;
    }
    let tokens = batch * l;
    let len = if tokens == 0 {
        0
    } else {
        (tokens - 1) * width + ed
    };
    Some((
        ConvParts {
            x: std::slice::from_raw_parts(x, len),
            width,
            w_t: std::slice::from_raw_parts(w_t, k * ed),
            bias: std::slice::from_raw_parts(bias, ed),
            k,
            l,
            ed,
        },
        batch,
    ))
}

/// The conv's forward as the glue calls it: 0, or 1 on sizes it cannot take or a panic.
#[allow(clippy::too_many_arguments)]
extern "C" fn conv_forward_kernel(
    x: *const f32,
    width: i64,
    w_t: *const f32,
    bias: *const f32,
    y: *mut f32,
    batch: i64,
    l: i64,
    ed: i64,
    k: i64,
) -> c_int {
    // SAFETY: the glue passes float32 buffers of the checked shapes.
    let Some((c, batch)) = (unsafe { conv_parts((x, width, w_t, bias), (batch, l, ed, k)) }) else {
        return 1;
    };
    let run = std::panic::catch_unwind(|| {
        // SAFETY: `y` is a fresh contiguous [B, L, ED] buffer.
        let y = unsafe { std::slice::from_raw_parts_mut(y, batch * c.l * c.ed) };
        conv_silu_into(c.x, c.width, (c.w_t, c.bias), (c.k, c.l, c.ed), batch, y);
    });
    c_int::from(run.is_err())
}

/// The conv's backward as the glue calls it: 0, or 1 on sizes it cannot take or a panic.
#[allow(clippy::too_many_arguments)]
extern "C" fn conv_backward_kernel(
    x: *const f32,
    width: i64,
    w_t: *const f32,
    bias: *const f32,
    dy: *const f32,
    d_x: *mut f32,
    d_w_t: *mut f32,
    d_bias: *mut f32,
    batch: i64,
    l: i64,
    ed: i64,
    k: i64,
) -> c_int {
    // SAFETY: as in `conv_forward_kernel`.
    let Some((c, batch)) = (unsafe { conv_parts((x, width, w_t, bias), (batch, l, ed, k)) }) else {
        return 1;
    };
    let run = std::panic::catch_unwind(|| {
        let big = batch * c.l * c.ed;
        // SAFETY: dy and d_x contiguous [B, L, ED], d_w_t [K, ED], d_bias [ED], the gradients
        // fresh (no overlap with the inputs or each other).
        let (dy, grads) = unsafe {
            (
                std::slice::from_raw_parts(dy, big),
                [
                    std::slice::from_raw_parts_mut(d_x, big),
                    std::slice::from_raw_parts_mut(d_w_t, c.k * c.ed),
                    std::slice::from_raw_parts_mut(d_bias, c.ed),
                ],
            )
        };
        conv_silu_backward(&c, dy, batch, grads);
    });
    c_int::from(run.is_err())
}

/// SiLU(causal depthwise conv(x)) [B, L, ED] (left padding K - 1, cropped to L) as one
/// autograd node, for x [B, L, ED] (in_proj's output's x half, read in place), weight
/// [ED, 1, K] and bias [ED]; lane for lane the sampling kernel's ([`super::mixer::conv_silu`]).
/// `None` where it does not apply (not float32 on the CPU, or K > [`MAX_CONV`]).
pub fn conv_silu(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Option<Tensor> {
    let applies = [x, weight, bias]
        .iter()
        .all(|t| t.device() == Device::Cpu && t.kind() == Kind::Float);
    if !applies || weight.dim() != 3 || weight.size()[2] as usize > MAX_CONV {
        return None;
    }
    type Forward = extern "C" fn(
        *const f32,
        i64,
        *const f32,
        *const f32,
        *mut f32,
        i64,
        i64,
        i64,
        i64,
    ) -> c_int;
    #[rustfmt::skip]
    type Backward = extern "C" fn(*const f32, i64, *const f32, *const f32, *const f32, *mut f32, *mut f32, *mut f32, i64, i64, i64, i64) -> c_int;
    let (forward, backward): (Forward, Backward) = (conv_forward_kernel, conv_backward_kernel);
    let mut out = std::ptr::null_mut();
    let mut err = [0 as c_char; 512];
    // SAFETY: as in `selective_scan`.
    let status = unsafe {
        hmf_conv_silu(
            x.as_ptr(),
            weight.as_ptr(),
            bias.as_ptr(),
            forward as usize as i64,
            backward as usize as i64,
            &mut out,
            err.as_mut_ptr(),
            err.len(),
        )
    };
    // SAFETY: `out` and `err` as the glue call above left them.
    Some(unsafe { glue_output(status, out, &err) })
}

/// The tensor a glue call made, or its message as a panic: the glue refuses only shapes the
/// model never makes, a programming error rather than a user's input.
///
/// # Safety
/// `out` is the glue's new tensor where `status` is 0; else `err` holds a NUL-terminated message.
unsafe fn glue_output(status: c_int, out: *mut torch_sys::C_tensor, err: &[c_char]) -> Tensor {
    if status != 0 {
        let msg = CStr::from_ptr(err.as_ptr()).to_string_lossy();
        panic!("{msg}");
    }
    Tensor::from_ptr(out)
}
