//! The selective scan fused into one pass: h_t = exp(delta_t A) h_{t-1} + delta_t B_t x_t,
//! y_t = h_t . C_t + D x_t, per (batch row, channel) in registers.
//!
//! The tensor form (`MambaBlock::ssm`) materialises
//! [B, L, ED, N] tensors (235 MB each at the paper's sizes, batch 64) and walks them several
//! times, forward and backward; at a sampling visit that memory traffic, not the matmuls, was
//! the larger half of the time, and in a quick training step the scan's forward and backward
//! were three quarters of a Mamba block. Here each channel's N states live in registers and
//! only the [B, L, ED] inputs and outputs are read and written: [`selective_scan`] where no
//! input needs a gradient (sampling, the rollout of training), [`autograd::selective_scan`]
//! with its own backward ([`backward`]) where one does; in training the mixer's causal
//! depthwise conv and SiLU is one node too ([`autograd::conv_silu`], backward in
//! `conv_backward`), lane for lane the forward of [`mixer`]'s sampling kernel. CPU, float32.
//!
//! Each (row, channel) is computed alone and in the same order whatever the thread count,
//! batch split or instruction set (the vector path does lane for lane what the scalar one
//! does, without fused multiply-adds), so a window's output does not depend on them; the
//! gradients' sums over channels and rows run in a fixed order too.

pub mod autograd;
mod backward;
mod conv_backward;
pub mod mixer;
mod rows;

use common::vecmath::exp_f32;
use std::cell::Cell;
use std::fmt;
use std::str::FromStr;
use tch::{Device, Kind, Tensor};

/// How `MambaBlock::ssm` computes the scan: fused (these kernels, where they apply; the
/// default) or in the tensor form everywhere (for side-by-side benchmarks and checks).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScanForm {
    Fused,
    Tensor,
}

impl fmt::Display for ScanForm {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ScanForm::Fused => "fused",
            ScanForm::Tensor => "tensor",
        })
    }
}

/// A scan form name that is neither `fused` nor `tensor`.
#[derive(Debug, thiserror::Error)]
#[error("unknown scan form `{given}` (fused or tensor)")]
pub struct ScanFormError {
    pub given: String,
}

impl FromStr for ScanForm {
    type Err = ScanFormError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "fused" => Ok(ScanForm::Fused),
            "tensor" => Ok(ScanForm::Tensor),
            _ => Err(ScanFormError { given: s.into() }),
        }
    }
}

thread_local! {
    static FORM: Cell<ScanForm> = const { Cell::new(ScanForm::Fused) };
}

/// The scan form on this thread ([`with_scan_form`]).
pub fn scan_form() -> ScanForm {
    FORM.with(|f| f.get())
}

/// Runs `f` with every scan on this thread in `form`, then restores the previous form.
pub fn with_scan_form<T>(form: ScanForm, f: impl FnOnce() -> T) -> T {
    struct Restore(ScanForm);
    impl Drop for Restore {
        fn drop(&mut self) {
            FORM.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(FORM.with(|c| c.replace(form)));
    f()
}

/// Channels per vector block (AVX2: 8 f32 lanes).
const LANES: usize = 8;
/// The largest state size N the fused scan takes (the paper's is 16); larger ones use the
/// tensor form.
pub const MAX_STATE: usize = 64;
/// Below this many (row, step, channel, state) updates one thread is faster than several.
pub(crate) const PARALLEL_WORK: usize = 1 << 16;

/// The inputs of one scan, as flat float32 rows.
pub(crate) struct Parts<'a> {
    /// [B, L, ED] after softplus, and the conv's output x.
    delta: &'a [f32],
    x: &'a [f32],
    /// A transposed to [N, ED], so a block of channels reads one state's values contiguously.
    a_t: &'a [f32],
    /// [B, L, N] each.
    b: &'a [f32],
    c: &'a [f32],
    /// D x [B, L, ED], the skip term, or none (added outside, with its own gradient).
    dx: Option<&'a [f32]>,
    l: usize,
    ed: usize,
    n: usize,
}

/// delta_t and delta_t x_t of W channels from flat index `at` of the [B, L, ED] inputs.
#[inline(always)]
fn step_inputs<const W: usize>(p: &Parts, at: usize) -> ([f32; W], [f32; W]) {
    let mut dt = [0f32; W];
    let mut dx = [0f32; W];
    for j in 0..W {
        dt[j] = p.delta[at + j];
        dx[j] = dt[j] * p.x[at + j];
    }
    (dt, dx)
}

/// One state's step over W channels, h = exp(delta A) h + (delta x) B; returns exp(delta A).
/// The forward and the backward's replay of it both step through here, so they agree to the bit.
#[inline(always)]
fn advance<const W: usize>(
    h: &mut [f32; W],
    (dt, dx): (&[f32; W], &[f32; W]),
    a: &[f32],
    bk: f32,
) -> [f32; W] {
    let mut decay = [0f32; W];
    for j in 0..W {
        decay[j] = exp_f32(dt[j] * a[j]);
        h[j] = decay[j] * h[j] + dx[j] * bk;
    }
    decay
}

/// Channels `e0..e0 + W` of batch row `row` over every step; `y` is that row's [L, ED] output.
#[inline(always)]
fn block<const W: usize>(p: &Parts, row: usize, e0: usize, y: &mut [f32]) {
    let (l, ed, n) = (p.l, p.ed, p.n);
    let mut h = [[0f32; W]; MAX_STATE];
    for t in 0..l {
        let at = (row * l + t) * ed + e0;
        let (dt, dx) = step_inputs::<W>(p, at);
        let bc = (row * l + t) * n;
        let mut acc = [0f32; W];
        for (k, hk) in h.iter_mut().enumerate().take(n) {
            let (bk, ck) = (p.b[bc + k], p.c[bc + k]);
            advance(hk, (&dt, &dx), &p.a_t[k * ed + e0..k * ed + e0 + W], bk);
            for j in 0..W {
                acc[j] += hk[j] * ck;
            }
        }
        match p.dx {
            Some(dx) => {
                for j in 0..W {
                    y[t * ed + e0 + j] = acc[j] + dx[at + j];
                }
            }
            None => y[t * ed + e0..t * ed + e0 + W].copy_from_slice(&acc),
        }
    }
}

/// A kernel computed per (batch row, block of W channels), each block alone and in the same
/// order at any W, so that neither the vector width nor the split of rows changes a bit.
pub(crate) trait ChannelBlocks: Sync {
    /// (L, ED) of the [B, L, ED] output.
    fn dims(&self) -> (usize, usize);
    /// Channels `e0..e0 + W` of batch row `row`, into that row's [L, ED] output `y`.
    fn block<const W: usize>(&self, row: usize, e0: usize, y: &mut [f32]);
}

impl ChannelBlocks for Parts<'_> {
    fn dims(&self) -> (usize, usize) {
        (self.l, self.ed)
    }
    #[inline(always)]
    fn block<const W: usize>(&self, row: usize, e0: usize, y: &mut [f32]) {
        block::<W>(self, row, e0, y)
    }
}

/// Every channel of the batch rows whose outputs are `ys` (one [L, ED] slice each), from row
/// `first`, in blocks of W channels (the rest one by one).
#[inline(always)]
fn rows_of<const W: usize, K: ChannelBlocks>(k: &K, first: usize, ys: &mut [f32]) {
    let (l, ed) = k.dims();
    let full = ed / W * W;
    for (i, y) in ys.chunks_mut(l * ed).enumerate() {
        for e0 in (0..full).step_by(W) {
            k.block::<W>(first + i, e0, y);
        }
        for e0 in full..ed {
            k.block::<1>(first + i, e0, y);
        }
    }
}

#[inline(always)]
fn rows<K: ChannelBlocks>(k: &K, first: usize, ys: &mut [f32]) {
    rows_of::<LANES, K>(k, first, ys)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn rows_avx2<K: ChannelBlocks>(k: &K, first: usize, ys: &mut [f32]) {
    rows(k, first, ys)
}

/// 16 channels a block in AVX-512 registers: half the instructions of the AVX2 path.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn rows_avx512<K: ChannelBlocks>(k: &K, first: usize, ys: &mut [f32]) {
    rows_of::<{ 2 * LANES }, K>(k, first, ys)
}

/// [`rows_of`] at the widest vector width the CPU has (AVX-512, AVX2, else 8 lanes the
/// compiler may or may not vectorise).
fn rows_best<K: ChannelBlocks>(k: &K, first: usize, ys: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU was just found to have AVX-512F, the only feature enabled.
            return unsafe { rows_avx512(k, first, ys) };
        }
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU was just found to have AVX2, the only feature the function enables.
            return unsafe { rows_avx2(k, first, ys) };
        }
    }
    rows(k, first, ys)
}

/// The scan over flat inputs into `y` [B, L, ED], batch rows split over libtorch's threads.
fn scan_into(p: &Parts, batch: usize, y: &mut [f32]) {
    let per_row = p.l * p.ed;
    let out = rows::Rows::new(y, per_row);
    rows::parallel_rows(batch, batch * per_row * p.n, |begin, end| {
        // SAFETY: each range's rows are its own.
        rows_best(p, begin, unsafe { out.rows(begin, end) })
    });
}

/// A float32 CPU tensor's values read in place: the tensor made contiguous (no copy where it
/// is), kept alive as long as its slice.
struct InPlace(Tensor);

impl InPlace {
    fn new(t: &Tensor) -> Self {
        debug_assert!(t.kind() == Kind::Float && t.device() == Device::Cpu);
        InPlace(t.contiguous())
    }

    fn values(&self) -> &[f32] {
        let n = self.0.numel();
        if n == 0 {
            return &[];
        }
        // SAFETY: a contiguous float32 CPU tensor holds `n` f32 from its data pointer, and
        // `self` owns a handle on its storage for the slice's life.
        unsafe { std::slice::from_raw_parts(self.0.data_ptr() as *const f32, n) }
    }
}

/// The fused scan for delta, x [B, L, ED], A [ED, N], B, C [B, L, N] and the skip term D x
/// [B, L, ED] (passed made, so that it needs a gradient exactly when D does outside
/// `no_grad`), or `None` where it does not apply (an input needs a gradient, is not float32
/// or not on the CPU, or N > [`MAX_STATE`]); the caller then uses the tensor form.
pub fn selective_scan(
    delta: &Tensor,
    x: &Tensor,
    a: &Tensor,
    b: &Tensor,
    c: &Tensor,
    skip: &Tensor,
) -> Option<Tensor> {
    let inputs = [delta, x, a, b, c, skip];
    let applies = inputs
        .iter()
        .all(|t| !t.requires_grad() && t.device() == Device::Cpu && t.kind() == Kind::Float);
    let (batch, l, ed) = delta.size3().ok()?;
    let n = a.size()[1] as usize;
    if !applies || n > MAX_STATE {
        return None;
    }
    // read in place and written in place: at a `paper` sampling visit these are [B, L, 4096]
    // tensors, whose copies were serial work on the calling thread
    let (delta_v, x_v, a_t, b_v, c_v, dx_v) = (
        InPlace::new(delta),
        InPlace::new(x),
        InPlace::new(&a.transpose(0, 1)),
        InPlace::new(b),
        InPlace::new(c),
        InPlace::new(skip),
    );
    let p = Parts {
        delta: delta_v.values(),
        x: x_v.values(),
        a_t: a_t.values(),
        b: b_v.values(),
        c: c_v.values(),
        dx: Some(dx_v.values()),
        l: l as usize,
        ed: ed as usize,
        n,
    };
    let y = Tensor::empty([batch, l, ed], (Kind::Float, Device::Cpu));
    let len = y.numel();
    if len > 0 {
        // SAFETY: `y` is a fresh contiguous float32 tensor of `len` values, written only here;
        // the scan writes every one of them.
        let out = unsafe { std::slice::from_raw_parts_mut(y.data_ptr() as *mut f32, len) };
        scan_into(&p, batch as usize, out);
    }
    Some(y)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan_flat(p: &Parts, batch: usize) -> Vec<f32> {
        let mut y = vec![0f32; batch * p.l * p.ed];
        scan_into(p, batch, &mut y);
        y
    }

    fn floats(t: &Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(t.contiguous().view(-1)).expect("a float32 tensor")
    }

    pub(super) fn case(batch: i64, l: i64, ed: i64, n: i64) -> [Tensor; 6] {
        let f = (Kind::Float, Device::Cpu);
        [
            Tensor::rand([batch, l, ed], f) * 0.5 + 1e-3,
            Tensor::randn([batch, l, ed], f),
            -Tensor::arange_start(1, n + 1, f)
                .log()
                .repeat([ed, 1])
                .exp()
                * (Tensor::rand([ed, n], f) + 0.5),
            Tensor::randn([batch, l, n], f),
            Tensor::randn([batch, l, n], f),
            Tensor::randn([ed], f),
        ]
    }

    /// The tensor form of the scan, as `MambaBlock::ssm` computes it.
    fn tensor_scan([delta, x, a, b, c, d]: &[Tensor; 6]) -> Tensor {
        let da = (delta.unsqueeze(-1) * a).exp();
        let bx = (delta * x).unsqueeze(-1) * b.unsqueeze(2);
        let mut h = Tensor::zeros(
            [x.size()[0], x.size()[2], a.size()[1]],
            (Kind::Float, Device::Cpu),
        );
        let mut ys = Vec::new();
        for t in 0..x.size()[1] {
            h = da.select(1, t) * &h + bx.select(1, t);
            ys.push(h.matmul(&c.select(1, t).unsqueeze(-1)).squeeze_dim(-1));
        }
        Tensor::stack(&ys, 1) + d * x
    }

    #[test]
    fn the_fused_scan_equals_the_tensor_form() {
        tch::manual_seed(7);
        // channels a multiple of the lanes and not, the paper's N and the quick preset's
        for (batch, l, ed, n) in [(3, 14, 64, 16), (2, 5, 13, 8), (1, 1, 8, 1)] {
            let inputs = case(batch, l, ed, n);
            let [delta, x, a, b, c, d] = &inputs;
            let got = selective_scan(delta, x, a, b, c, &(d * x)).expect("applies");
            let want = tensor_scan(&inputs);
            let diff = f64::try_from((&got - &want).abs().max()).unwrap();
            let scale = f64::try_from(want.abs().max()).unwrap();
            assert!(
                diff <= 1e-5 * scale.max(1.0),
                "[{batch}, {l}, {ed}], N {n}: {diff}"
            );
        }
    }

    #[test]
    fn threads_and_batch_splits_change_no_bit() {
        tch::manual_seed(8);
        let inputs = case(5, 6, 40, 16);
        let v = |t: &Tensor| floats(t);
        let a_t = v(&inputs[2].transpose(0, 1));
        let (delta, x, b, c, dx) = (
            v(&inputs[0]),
            v(&inputs[1]),
            v(&inputs[3]),
            v(&inputs[4]),
            v(&(&inputs[5] * &inputs[1])),
        );
        let p = Parts {
            delta: &delta,
            x: &x,
            a_t: &a_t,
            b: &b,
            c: &c,
            dx: Some(&dx),
            l: 6,
            ed: 40,
            n: 16,
        };
        let one = scan_flat(&p, 5);
        // past the threshold, several threads split the rows
        let mut split = vec![0f32; one.len()];
        let per_row = 6 * 40;
        std::thread::scope(|s| {
            for (i, part) in split.chunks_mut(2 * per_row).enumerate() {
                let p = &p;
                s.spawn(move || rows(p, 2 * i, part));
            }
        });
        assert_eq!(one, split);
        // the scalar path does lane for lane what the vector paths do, at either block width
        let mut scalar = vec![0f32; one.len()];
        rows(&p, 0, &mut scalar);
        assert_eq!(one, scalar);
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            let mut avx2 = vec![0f32; one.len()];
            // SAFETY: the CPU has AVX2
            unsafe { rows_avx2(&p, 0, &mut avx2) };
            assert_eq!(one, avx2);
        }
        let mut wide = vec![0f32; one.len()];
        rows_of::<16, _>(&p, 0, &mut wide);
        assert_eq!(one, wide);
    }

    #[test]
    fn the_sampling_scan_refuses_inputs_that_need_a_gradient() {
        let inputs = case(1, 3, 8, 4);
        let [delta, x, a, b, c, d] = &inputs;
        let needs = delta.copy().set_requires_grad(true);
        assert!(selective_scan(&needs, x, a, b, c, &(d * x)).is_none());
        // a parameter D outside no_grad makes the skip term need one
        let d = d.copy().set_requires_grad(true);
        assert!(selective_scan(delta, x, a, b, c, &(&d * x)).is_none());
        assert!(tch::no_grad(|| selective_scan(delta, x, a, b, c, &(&d * x))).is_some());
    }

    /// max |got - want| / max(max |want|, 1) over the two tensors.
    fn rel_diff(got: &Tensor, want: &Tensor) -> f64 {
        let diff = f64::try_from((got - want).abs().max()).unwrap();
        diff / f64::try_from(want.abs().max()).unwrap().max(1.0)
    }

    #[test]
    fn the_trainable_scan_has_the_tensor_forms_output_and_gradients() {
        tch::manual_seed(9);
        for (batch, l, ed, n) in [(3, 14, 64, 16), (2, 5, 13, 8), (1, 1, 8, 1), (4, 7, 20, 3)] {
            let inputs = case(batch, l, ed, n);
            let weight = Tensor::randn([batch, l, ed], (Kind::Float, Device::Cpu));
            // output and gradients of delta, x, A, B, C (D's term is outside the node)
            let run = |fused: bool| {
                let leaves: Vec<Tensor> = inputs[..5]
                    .iter()
                    .map(|t| t.copy().set_requires_grad(true))
                    .collect();
                let [delta, x, a, b, c] = [0, 1, 2, 3, 4].map(|i| &leaves[i]);
                let y = if fused {
                    autograd::selective_scan(delta, x, a, b, c).expect("applies")
                } else {
                    let zero = Tensor::zeros([ed], (Kind::Float, Device::Cpu));
                    tensor_scan(&[delta, x, a, b, c, &zero].map(|t| t.shallow_clone()))
                };
                (&y * &weight).sum(Kind::Float).backward();
                let mut out = vec![y.detach()];
                out.extend(leaves.iter().map(|t| t.grad()));
                out
            };
            let (got, want) = (run(true), run(false));
            for (i, name) in ["y", "delta", "x", "A", "B", "C"].iter().enumerate() {
                let d = rel_diff(&got[i], &want[i]);
                assert!(
                    d <= 2e-5,
                    "[{batch}, {l}, {ed}], N {n}: {name} differs by {d}"
                );
            }
        }
    }

    #[test]
    fn the_trainable_conv_agrees_with_the_sampling_kernel_to_the_bit() {
        let _rng = common::rng::torch_rng();
        tch::manual_seed(14);
        let (batch, l, ed, k) = (3, 9, 21, 4);
        let f = (Kind::Float, Device::Cpu);
        let xz = Tensor::randn([batch, l, 2 * ed], f);
        let (weight, bias) = (Tensor::randn([ed, 1, k], f), Tensor::randn([ed], f));
        let sampled = tch::no_grad(|| {
            mixer::conv_silu(&mixer::InProj::whole(xz.shallow_clone()), &weight, &bias)
        });
        // the x half read in place, and a contiguous copy of it
        let leaf = xz.copy().set_requires_grad(true);
        for x in [leaf.narrow(2, 0, ed), leaf.narrow(2, 0, ed).contiguous()] {
            let trained = autograd::conv_silu(&x, &weight, &bias).expect("applies");
            assert!(trained.requires_grad());
            assert_eq!(floats(&trained.detach()), floats(&sampled));
        }
    }

    #[test]
    fn the_trainable_scan_agrees_with_the_sampling_scan_to_the_bit() {
        tch::manual_seed(10);
        let inputs = case(3, 9, 24, 8);
        let [delta, x, a, b, c, d] = &inputs;
        let skip = d * x;
        let sampled = selective_scan(delta, x, a, b, c, &skip).expect("applies");
        let leaf = delta.copy().set_requires_grad(true);
        let trained = autograd::selective_scan(&leaf, x, a, b, c).expect("applies") + &skip;
        assert!(trained.requires_grad());
        assert_eq!(
            Vec::<f32>::try_from(trained.detach().view(-1)).unwrap(),
            floats(&sampled)
        );
    }
}
