//! What the trainer trains: a single branch (optionally with the opt-in adapter for added
//! features of another width) or the MATT fusion of branches.

use crate::model::{RuLstm, RuLstmConfig, RuLstmFusion, Unroll};
use tch::nn::{self, Module};
use tch::Tensor;

/// A model that maps per-modality inputs [B, T, F_m] to logits of the steps `first_step..T`.
pub trait SequenceModel {
    fn logits(
        &self,
        inputs: &[Tensor],
        added: Option<&Tensor>,
        unroll: Unroll,
        first_step: usize,
        train: bool,
    ) -> Tensor;
}

/// One RU-LSTM branch. With `adapter`, added features of width A enter as x + W a (a learned
/// linear map A -> F, parameters `adapter.weight` / `adapter.bias`); without it, added features
/// must already be summed into the inputs (x' = x + a, the paper's additive fusion).
#[derive(Debug)]
pub struct Branch {
    pub net: RuLstm,
    pub adapter: Option<nn::Linear>,
}

impl Branch {
    pub fn new(p: &nn::Path, cfg: &RuLstmConfig, adapter_from: Option<usize>) -> Self {
        let adapter = adapter_from.map(|a| {
            nn::linear(
                p / "adapter",
                a as i64,
                cfg.feat_in as i64,
                Default::default(),
            )
        });
        Branch {
            net: RuLstm::new(p, cfg),
            adapter,
        }
    }
}

impl SequenceModel for Branch {
    fn logits(
        &self,
        inputs: &[Tensor],
        added: Option<&Tensor>,
        unroll: Unroll,
        first_step: usize,
        train: bool,
    ) -> Tensor {
        let x = match (&self.adapter, added) {
            (Some(ad), Some(a)) => &inputs[0] + ad.forward(a),
            _ => inputs[0].shallow_clone(),
        };
        self.net.forward(&x, unroll, first_step, train).logits
    }
}

impl SequenceModel for RuLstmFusion {
    fn logits(
        &self,
        inputs: &[Tensor],
        _added: Option<&Tensor>,
        unroll: Unroll,
        first_step: usize,
        train: bool,
    ) -> Tensor {
        self.forward(inputs, unroll, first_step, train).logits
    }
}
