//! The fused scan where its inputs need a gradient: one autograd node whose forward and backward
//! are the Rust kernels ([`super::scan_into`], [`super::backward`]), registered through
//! libtorch's `torch::autograd::Function` in csrc/selective_scan.cpp (tch cannot define a
//! backward). The node saves the [B, L, ED] and [B, L, N] inputs, nothing of size
//! [B, L, ED, N].

use super::{backward::scan_backward, scan_into, Parts, MAX_STATE};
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
    if status != 0 {
        // shapes the model never makes: a programming error, not a user's input
        // SAFETY: the glue wrote a NUL-terminated message into `err`.
        let msg = unsafe { CStr::from_ptr(err.as_ptr()) }.to_string_lossy();
        panic!("{msg}");
    }
    // SAFETY: `out` is a tensor the glue allocated for us.
    Some(unsafe { Tensor::from_ptr(out) })
}
