//! Optimisation: SGD with momentum written out (PyTorch's rule), so its state can be
//! checkpointed and restored exactly.

use tch::nn::VarStore;
use tch::Tensor;

/// SGD with momentum, PyTorch's rule without dampening or Nesterov: the buffer is the gradient at
/// the first step, then `momentum * buf + grad`; the weight moves by `-lr * buf`.
#[derive(Debug)]
pub struct Sgd {
    pub lr: f64,
    pub momentum: f64,
    /// One buffer per trainable variable, in `VarStore::trainable_variables` order; empty before
    /// the first step.
    pub buffers: Vec<Tensor>,
}

impl Sgd {
    pub fn new(_vs: &VarStore, lr: f64, momentum: f64) -> Self {
        Sgd { lr, momentum, buffers: Vec::new() }
    }

    /// zero_grad, backward, step.
    pub fn step(&mut self, vs: &VarStore, loss: &Tensor) {
        let vars = vs.trainable_variables();
        for v in &vars {
            let mut g = v.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
        loss.backward();
        tch::no_grad(|| {
            let first = self.buffers.is_empty();
            for (k, v) in vars.iter().enumerate() {
                let g = v.grad();
                let g = if g.defined() { g } else { v.zeros_like() };
                if first {
                    self.buffers.push(g.detach().copy());
                } else {
                    let b = &mut self.buffers[k];
                    let _ = b.g_mul_scalar_(self.momentum);
                    let _ = b.g_add_(&g);
                }
                let mut v = v.shallow_clone();
                let _ = v.g_sub_(&(&self.buffers[k] * self.lr));
            }
        });
    }
}
