//! `--precision f32|bf16`: the precision of matrix products.
//!
//! With `bf16`, every product that goes through [`linear`] or [`matmul`] (linear layers, attention
//! scores and mixing) casts its two operands to bfloat16, multiplies with float32 accumulation
//! (oneDNN's AVX512-BF16 / AMX kernels on a CPU that has them) and casts the product back to
//! float32 before anything else touches it: biases, norms, activations, softmax, the selective
//! scan, the diffusion schedule, losses, gradients' accumulation into parameters and optimiser
//! state all stay float32. Parameters stay float32 (the cast is differentiable, so their gradients
//! arrive in float32). Tests and parity checks run at the default, `f32`.
//!
//! The setting is per thread and scoped ([`with_precision`]), like libtorch's autocast, so tests
//! that run side by side in one process do not see each other's setting; a model's forward runs on
//! the thread that calls it.

use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::fmt;
use std::str::FromStr;
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// The precision of matrix products.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Precision {
    /// float32 products (the default; every test and parity check).
    #[default]
    F32,
    /// bfloat16 operands, float32 accumulation and result.
    Bf16,
}

/// A precision asked for by a name this build does not know.
#[derive(Debug, thiserror::Error)]
#[error("precision {given:?}: expected f32 or bf16")]
pub struct PrecisionError {
    pub given: String,
}

impl Precision {
    /// The kind of a product's operands.
    pub fn operand_kind(self) -> Kind {
        match self {
            Precision::F32 => Kind::Float,
            Precision::Bf16 => Kind::BFloat16,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Precision {
    type Err = PrecisionError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "f32" | "float32" => Ok(Precision::F32),
            "bf16" | "bfloat16" => Ok(Precision::Bf16),
            _ => Err(PrecisionError { given: s.into() }),
        }
    }
}

thread_local! {
    static CURRENT: Cell<Precision> = const { Cell::new(Precision::F32) };
    /// bf16 copies of weight operands while [`with_frozen_weights`] runs, keyed by the float32
    /// operand's address, sizes and strides; each entry keeps that operand alive, so its address
    /// cannot be reused by another tensor while the entry exists.
    static FROZEN: RefCell<Option<HashMap<WeightKey, (Tensor, Tensor)>>> = const { RefCell::new(None) };
}

type WeightKey = (usize, Vec<i64>, Vec<i64>);

/// Runs `f` with the bf16 copy of every weight operand made once and reused: for sampling, where
/// the same parameters meet every denoiser visit and nothing updates them. Without it each
/// product casts its weight again (and makes a strided slice contiguous), which at the paper's
/// widths cost more than the bf16 product saved. `f` runs without gradients (the copies are
/// detached) and must not change any parameter in place; nested calls share the outer scope's
/// copies; at f32 nothing is copied.
pub fn with_frozen_weights<T>(f: impl FnOnce() -> T) -> T {
    let outer = FROZEN.with(|c| c.borrow().is_some());
    if outer {
        return tch::no_grad(f);
    }
    struct Clear;
    impl Drop for Clear {
        fn drop(&mut self) {
            FROZEN.with(|c| *c.borrow_mut() = None);
        }
    }
    FROZEN.with(|c| *c.borrow_mut() = Some(HashMap::new()));
    let _clear = Clear;
    tch::no_grad(f)
}

/// The bf16 operand of a weight: from the frozen copies when a scope is open, else a fresh cast.
fn weight_operand(w: &Tensor) -> Tensor {
    if w.kind() == Kind::BFloat16 {
        return w.shallow_clone();
    }
    FROZEN.with(|c| match c.borrow_mut().as_mut() {
        None => w.to_kind(Kind::BFloat16),
        Some(map) => {
            let key = (w.data_ptr() as usize, w.size(), w.stride());
            map.entry(key)
                .or_insert_with(|| {
                    (
                        w.shallow_clone(),
                        w.detach().to_kind(Kind::BFloat16).contiguous(),
                    )
                })
                .1
                .shallow_clone()
        }
    })
}

/// A weight's operand for the many products of one forward (a recurrence's weight meets every
/// step): at bf16 its bf16 copy, cast once here and differentiable (the gradient reaches the
/// float32 weight; within [`with_frozen_weights`] the scope's copy), at f32 the weight itself.
/// [`linear`] and [`matmul`] take it as it is.
pub fn product_operand(w: &Tensor) -> Tensor {
    match current() {
        Precision::F32 => w.shallow_clone(),
        Precision::Bf16 => weight_operand(w),
    }
}

/// The precision of this thread's matrix products.
pub fn current() -> Precision {
    CURRENT.with(|c| c.get())
}

/// Runs `f` with this thread's matrix products at `p`, restoring the previous setting after
/// (also when `f` panics).
pub fn with_precision<T>(p: Precision, f: impl FnOnce() -> T) -> T {
    let _scope = scoped(p);
    f()
}

/// This thread's matrix products at `p` until the returned guard drops, which restores the
/// previous setting (also on a panic or an early return).
#[must_use = "the precision reverts when the guard drops"]
pub fn scoped(p: Precision) -> PrecisionScope {
    PrecisionScope(CURRENT.with(|c| c.replace(p)))
}

/// The guard of [`scoped`]: holds the setting to restore.
pub struct PrecisionScope(Precision);

impl Drop for PrecisionScope {
    fn drop(&mut self) {
        CURRENT.with(|c| c.set(self.0));
    }
}

fn operand(t: &Tensor) -> Tensor {
    if t.kind() == Kind::BFloat16 {
        t.shallow_clone()
    } else {
        t.to_kind(Kind::BFloat16)
    }
}

/// x W^T + b, with the product at this thread's precision and the bias added in float32.
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Tensor {
    match current() {
        Precision::F32 => x.linear(w, b),
        Precision::Bf16 => {
            // row-major, so a [B, L, F] input folds into one product: a permuted layout (the
            // conv's transposed output) made libtorch expand the weight per batch row and copy it
            let y = operand(x)
                .contiguous()
                .linear(&weight_operand(w), None::<Tensor>)
                .to_kind(x.kind());
            match b {
                Some(b) => y + b,
                None => y,
            }
        }
    }
}

/// a @ b (batched like `Tensor::matmul`), at this thread's precision.
pub fn matmul(a: &Tensor, b: &Tensor) -> Tensor {
    match current() {
        Precision::F32 => a.matmul(b),
        // row-major first, as in `linear`: a permuted [T, B, F] input (RU-LSTM's time-major
        // view) cannot fold into one product, and libtorch's batched bf16 path then copied
        // the expanded weight for every batch row
        Precision::Bf16 => operand(a)
            .contiguous()
            .matmul(&operand(b))
            .to_kind(a.kind()),
    }
}

/// A linear layer whose product follows [`current`]; its parameters are tch's `nn::Linear`'s
/// (`weight` [out, in], `bias` [out]), so state dicts and checkpoints are unchanged.
#[derive(Debug)]
pub struct Linear {
    pub ws: Tensor,
    pub bs: Option<Tensor>,
}

/// Creates a [`Linear`] under `vs` exactly as `nn::linear` would (same names, same init).
pub fn linear_layer<'a, T: std::borrow::Borrow<nn::Path<'a>>>(
    vs: T,
    in_dim: i64,
    out_dim: i64,
    c: nn::LinearConfig,
) -> Linear {
    let l = nn::linear(vs, in_dim, out_dim, c);
    Linear { ws: l.ws, bs: l.bs }
}

impl Module for Linear {
    fn forward(&self, xs: &Tensor) -> Tensor {
        linear(xs, &self.ws, self.bs.as_ref())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn inputs() -> (Tensor, Tensor, Tensor) {
        let _g = crate::rng::torch_rng();
        tch::manual_seed(3);
        (
            Tensor::randn([5, 7, 48], (Kind::Float, tch::Device::Cpu)),
            Tensor::randn([40, 48], (Kind::Float, tch::Device::Cpu)),
            Tensor::randn([40], (Kind::Float, tch::Device::Cpu)),
        )
    }

    #[test]
    fn f32_is_tch_linear_bit_for_bit() {
        let (x, w, b) = inputs();
        let ours = linear(&x, &w, Some(&b));
        assert!(ours.equal(&x.linear(&w, Some(&b))));
        assert!(matmul(&x, &w.tr()).equal(&x.matmul(&w.tr())));
    }

    #[test]
    fn bf16_products_are_float32_and_within_bf16_rounding() {
        let (x, w, b) = inputs();
        let exact = x.linear(&w, Some(&b));
        let (y, m) = with_precision(Precision::Bf16, || {
            (linear(&x, &w, Some(&b)), matmul(&x, &w.tr()))
        });
        assert_eq!(y.kind(), Kind::Float);
        assert_eq!(m.kind(), Kind::Float);
        // operands rounded to 8 significant bits: relative error of a 48-term sum ~ 2^-8
        let rel = |t: &Tensor, r: &Tensor| {
            f64::try_from((t - r).norm()).unwrap() / f64::try_from(r.norm()).unwrap()
        };
        let e = rel(&y, &exact);
        assert!(e > 0.0 && e < 1e-2, "bf16 linear relative error {e}");
        assert!(rel(&m, &(&exact - &b)) < 1e-2);
        // the setting is scoped
        assert_eq!(current(), Precision::F32);
        assert!(linear(&x, &w, Some(&b)).equal(&exact));
    }

    #[test]
    fn bf16_gradients_reach_float32_parameters() {
        let (x, w, b) = inputs();
        let w = w.set_requires_grad(true);
        let loss = with_precision(Precision::Bf16, || {
            linear(&x, &w, Some(&b)).square().sum(Kind::Float)
        });
        loss.backward();
        let g = w.grad();
        assert_eq!(g.kind(), Kind::Float);
        let exact = {
            let w2 = w.detach().set_requires_grad(true);
            x.linear(&w2, Some(&b)).square().sum(Kind::Float).backward();
            w2.grad()
        };
        let rel =
            f64::try_from((&g - &exact).norm()).unwrap() / f64::try_from(exact.norm()).unwrap();
        assert!(rel < 2e-2, "bf16 gradient relative error {rel}");
    }

    #[test]
    fn frozen_weights_give_the_same_bf16_products_and_are_dropped_after() {
        let (x, w, b) = inputs();
        let fresh = with_precision(Precision::Bf16, || linear(&x, &w, Some(&b)));
        let slice = w.narrow(1, 8, 16);
        let xs = x.narrow(2, 0, 16);
        let fresh_slice = with_precision(Precision::Bf16, || linear(&xs, &slice, None));
        let (frozen, frozen_slice, cached) = with_precision(Precision::Bf16, || {
            with_frozen_weights(|| {
                let a = linear(&x, &w, Some(&b));
                let a2 = linear(&x, &w, Some(&b));
                assert!(a.equal(&a2));
                let s = linear(&xs, &slice, None);
                (a, s, FROZEN.with(|c| c.borrow().as_ref().map(|m| m.len())))
            })
        });
        assert!(frozen.equal(&fresh));
        assert!(frozen_slice.equal(&fresh_slice));
        assert_eq!(cached, Some(2), "one copy per distinct weight operand");
        assert!(FROZEN.with(|c| c.borrow().is_none()));
    }

    #[test]
    fn names_parse_and_print() {
        for p in [Precision::F32, Precision::Bf16] {
            assert_eq!(p.name().parse::<Precision>().unwrap(), p);
        }
        let e = "fp8".parse::<Precision>().unwrap_err();
        assert!(e.to_string().contains("fp8"));
    }

    #[test]
    fn layer_keeps_nn_linear_names() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let _l = linear_layer(vs.root() / "proj", 4, 3, Default::default());
        let mut names: Vec<String> = vs.variables().into_keys().collect();
        names.sort();
        assert_eq!(names, ["proj.bias", "proj.weight"]);
    }
}
