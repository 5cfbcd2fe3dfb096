//! Optimisers written out, so their state is named by variable and checkpoints: SGD with
//! momentum (RU-LSTM's, PyTorch's rule) and AdamW (Uni-Hand's).

use std::collections::HashMap;
use tch::nn::VarStore;
use tch::Tensor;

/// Zeroes every gradient of `vs`, back-propagates `loss`, and returns the variables by name.
pub fn zero_grad_and_backward(vs: &VarStore, loss: &Tensor) -> HashMap<String, Tensor> {
    let vars = vs.variables();
    for v in vars.values() {
        let mut g = v.grad();
        if g.defined() {
            let _ = g.zero_();
        }
    }
    loss.backward();
    vars
}

/// SGD with momentum, PyTorch's rule without dampening or Nesterov: the buffer is the gradient at
/// the first step, then `momentum * buf + grad`; the weight moves by `-lr * buf`. Buffers are
/// keyed by variable name so they can be checkpointed.
#[derive(Debug)]
pub struct Sgd {
    pub lr: f64,
    pub momentum: f64,
    pub buffers: HashMap<String, Tensor>,
}

impl Sgd {
    pub fn new(_vs: &VarStore, lr: f64, momentum: f64) -> Self {
        Sgd {
            lr,
            momentum,
            buffers: HashMap::new(),
        }
    }

    /// zero_grad, backward, step.
    pub fn step(&mut self, vs: &VarStore, loss: &Tensor) {
        let vars = zero_grad_and_backward(vs, loss);
        tch::no_grad(|| {
            for (name, v) in vars.iter() {
                if !v.requires_grad() {
                    continue;
                }
                let g = v.grad();
                let g = if g.defined() { g } else { v.zeros_like() };
                match self.buffers.get_mut(name) {
                    None => {
                        self.buffers.insert(name.clone(), g.detach().copy());
                    }
                    Some(b) => {
                        let _ = b.g_mul_scalar_(self.momentum);
                        let _ = b.g_add_(&g);
                    }
                }
                let mut v = v.shallow_clone();
                let _ = v.g_sub_(&(&self.buffers[name] * self.lr));
            }
        });
    }
}

/// AdamW (decoupled weight decay; Adam's bias correction) with per-name state.
#[derive(Debug)]
pub struct AdamW {
    pub lr: f64,
    pub betas: (f64, f64),
    pub eps: f64,
    pub step: i64,
    pub m: HashMap<String, Tensor>,
    pub v: HashMap<String, Tensor>,
}

impl AdamW {
    pub fn new(lr: f64) -> Self {
        AdamW {
            lr,
            betas: (0.9, 0.999),
            eps: 1e-8,
            step: 0,
            m: HashMap::new(),
            v: HashMap::new(),
        }
    }

    /// zero_grad, backward, update; `decay(name)` gives each variable's weight decay.
    pub fn step(&mut self, vs: &VarStore, loss: &Tensor, decay: &dyn Fn(&str) -> f64) {
        let vars = zero_grad_and_backward(vs, loss);
        self.step += 1;
        let (b1, b2) = self.betas;
        let bc1 = 1.0 - b1.powi(self.step as i32);
        let bc2 = 1.0 - b2.powi(self.step as i32);
        tch::no_grad(|| {
            for (name, v) in vars.iter() {
                let g = v.grad();
                if !g.defined() {
                    continue;
                }
                let m = self.m.entry(name.clone()).or_insert_with(|| v.zeros_like());
                let _ = m.g_mul_scalar_(b1);
                let _ = m.g_add_(&(&g * (1.0 - b1)));
                let vv = self.v.entry(name.clone()).or_insert_with(|| v.zeros_like());
                let _ = vv.g_mul_scalar_(b2);
                let _ = vv.g_add_(&(g.square() * (1.0 - b2)));
                let mut p = v.shallow_clone();
                let wd = decay(name);
                if wd > 0.0 {
                    let _ = p.g_mul_scalar_(1.0 - self.lr * wd);
                }
                let upd = (&*m / bc1) / ((&*vv / bc2).sqrt() + self.eps) * self.lr;
                let _ = p.g_sub_(&upd);
            }
        });
    }
}
