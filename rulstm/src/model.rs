//! The RU-LSTM model (Furnari & Farinella, TPAMI 2020), parameter for parameter the reference's
//! `RULSTM` and `RULSTMFusion` (fpv-iplab/rulstm, models.py), so its state-dict names load here.
//!
//! Semantics kept exactly: the rolling LSTM reads the 14 dropped-out inputs; at every step t an
//! unrolling LSTM starts from the rolling state (h_t, c_t) and reads the *current* input repeated
//! `T - t + 1` times (each copy with its own dropout mask), or, for sequence-completion
//! pre-training, the real future inputs `x_t .. x_{T-1}`; its last hidden state goes through
//! Dropout + Linear. Speed-ups that keep those semantics: the independent unrolls run as one batch
//! (a shrinking prefix of blocks, since unroll t is one step shorter than unroll t-1), input
//! projections are computed once where no dropout differs (eval), and only requested output steps
//! are unrolled.
//!
//! Every matrix product (input and recurrent projections, classifier, MATT) goes through
//! `common::precision`, so `--precision bf16` multiplies bf16 operands with float32 results; the
//! gates' nonlinearities, the cell update, biases and dropout stay float32.

use common::precision;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// Sizes and dropout of one branch (the reference's `RULSTM(num_class, feat_in, hidden, dropout)`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RuLstmConfig {
    pub feat_in: usize,
    pub hidden: usize,
    pub num_class: usize,
    /// Dropout at the three reference places: rolling input, unrolling input, before the classifier.
    pub dropout: f64,
}

impl RuLstmConfig {
    /// Width of the context vector [unrolled hidden; rolling cell] used by the fusion.
    pub fn context_dim(&self) -> usize {
        2 * self.hidden
    }
}

/// How the unrolling LSTM is fed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Unroll {
    /// The current input repeated `T - t + 1` times (anticipation; fine-tuning and inference).
    Repeat,
    /// The real future inputs `x_t .. x_{T-1}` (sequence-completion pre-training).
    SequenceCompletion,
}

/// One LSTM layer with PyTorch's parameters (`weight_ih_l0` [4H, F], `weight_hh_l0` [4H, H],
/// `bias_ih_l0`, `bias_hh_l0`; gates in the order input, forget, cell, output).
#[derive(Debug)]
pub struct Lstm {
    pub weight_ih: Tensor,
    pub weight_hh: Tensor,
    pub bias_ih: Tensor,
    pub bias_hh: Tensor,
}

impl Lstm {
    /// PyTorch's default initialisation: every parameter U(-1/sqrt(H), 1/sqrt(H)).
    pub fn new(p: nn::Path, feat_in: usize, hidden: usize) -> Self {
        let k = 1.0 / (hidden as f64).sqrt();
        let init = nn::Init::Uniform { lo: -k, up: k };
        let (f, h) = (feat_in as i64, hidden as i64);
        Lstm {
            weight_ih: p.var("weight_ih_l0", &[4 * h, f], init),
            weight_hh: p.var("weight_hh_l0", &[4 * h, h], init),
            bias_ih: p.var("bias_ih_l0", &[4 * h], init),
            bias_hh: p.var("bias_hh_l0", &[4 * h], init),
        }
    }

    /// W_ih^T and W_hh^T as the products of one forward take them (at bf16 cast once, not at
    /// every step).
    pub fn operands(&self) -> LstmOperands {
        LstmOperands {
            ih_t: precision::product_operand(&self.weight_ih.tr()),
            hh_t: precision::product_operand(&self.weight_hh.tr()),
        }
    }

    /// Input projection x W_ih^T + b_ih + b_hh (any leading shape).
    pub fn project(&self, w: &LstmOperands, x: &Tensor) -> Tensor {
        precision::matmul(x, &w.ih_t) + &self.bias_ih + &self.bias_hh
    }

    /// One step from a projected input: gates = gx + h W_hh^T; c' = f c + i g; h' = o tanh(c').
    pub fn step(&self, w: &LstmOperands, gx: &Tensor, h: &Tensor, c: &Tensor) -> (Tensor, Tensor) {
        let gates = gx + precision::matmul(h, &w.hh_t);
        crate::cell::step(&gates, c)
    }
}

/// An [`Lstm`]'s transposed weights for the products of one forward ([`Lstm::operands`]).
pub struct LstmOperands {
    ih_t: Tensor,
    hh_t: Tensor,
}

/// Outputs of one branch for the requested steps `first_step..T`.
#[derive(Debug)]
pub struct RuLstmOutput {
    /// [B, T - first_step, num_class]
    pub logits: Tensor,
    /// [B, T - first_step, 2H]: the unrolled final hidden state, then the rolling cell state (the
    /// reference's `return_context`; it is the cell, not the hidden state, despite its comment).
    pub context: Tensor,
}

/// One RU-LSTM branch (`rolling_lstm.lstm.*`, `unrolling_lstm.*`, `classifier.1.*`).
#[derive(Debug)]
pub struct RuLstm {
    pub rolling: Lstm,
    pub unrolling: Lstm,
    pub classifier: precision::Linear,
    pub cfg: RuLstmConfig,
}

impl RuLstm {
    pub fn new(p: &nn::Path, cfg: &RuLstmConfig) -> Self {
        RuLstm {
            rolling: Lstm::new(p / "rolling_lstm" / "lstm", cfg.feat_in, cfg.hidden),
            unrolling: Lstm::new(p / "unrolling_lstm", cfg.feat_in, cfg.hidden),
            classifier: precision::linear_layer(
                p / "classifier" / "1",
                cfg.hidden as i64,
                cfg.num_class as i64,
                Default::default(),
            ),
            cfg: cfg.clone(),
        }
    }

    /// Rolling-unrolling forward on inputs [B, T, F] (batch first), returning the outputs of the
    /// steps `first_step..T`. `train` switches the dropouts on.
    pub fn forward(
        &self,
        inputs: &Tensor,
        unroll: Unroll,
        first_step: usize,
        train: bool,
    ) -> RuLstmOutput {
        let p = self.cfg.dropout;
        let (b, t_len, _) = inputs.size3().expect("inputs are [batch, time, features]");
        let t0 = first_step as i64;
        assert!(
            t0 < t_len,
            "first_step {first_step} must be below the sequence length {t_len}"
        );
        let x = inputs.transpose(0, 1); // [T, B, F]
        let hd = self.cfg.hidden as i64;

        // Rolling LSTM over the dropped-out inputs, from the zero state.
        let (roll_w, unroll_w) = (self.rolling.operands(), self.unrolling.operands());
        let gx_roll = self.rolling.project(&roll_w, &x.dropout(p, train));
        let mut h = Tensor::zeros([b, hd], (x.kind(), x.device()));
        let mut c = h.zeros_like();
        let (mut hs, mut cs) = (
            Vec::with_capacity(t_len as usize),
            Vec::with_capacity(t_len as usize),
        );
        for t in 0..t_len {
            let (nh, nc) = self.rolling.step(&roll_w, &gx_roll.get(t), &h, &c);
            hs.push(nh.shallow_clone());
            cs.push(nc.shallow_clone());
            h = nh;
            c = nc;
        }
        let n_out = t_len - t0;
        let roll_c = Tensor::stack(&cs[t0 as usize..], 1); // [B, n_out, H]

        // All unrolls t0..T at once: block j (= step t0 + j) is rows j*B .. (j+1)*B.
        let unroll_len = |t: i64| match unroll {
            Unroll::Repeat => t_len - t + 1,
            Unroll::SequenceCompletion => t_len - t,
        };
        let mut uh = Tensor::cat(&hs[t0 as usize..], 0);
        let mut uc = Tensor::cat(&cs[t0 as usize..], 0);
        // Without dropout every copy of x_t projects to the same gates: project once.
        // Unrolls t0.. read only inputs t0..T.
        let shared_proj = (!train || p == 0.0)
            .then(|| self.unrolling.project(&unroll_w, &x.narrow(0, t0, n_out)));
        let mut finals: Vec<Option<Tensor>> = (0..n_out).map(|_| None).collect();
        for k in 0..unroll_len(t0) {
            let active = (t0..t_len).filter(|&t| unroll_len(t) > k).count() as i64;
            if active == 0 {
                break;
            }
            let first_input = match unroll {
                Unroll::Repeat => t0,
                Unroll::SequenceCompletion => t0 + k,
            };
            let gx = match &shared_proj {
                Some(proj) => proj.narrow(0, first_input - t0, active),
                None => self.unrolling.project(
                    &unroll_w,
                    &x.narrow(0, first_input, active).dropout(p, true),
                ),
            }
            .reshape([active * b, 4 * hd]);
            let rows = active * b;
            let (nh, nc) = self.unrolling.step(
                &unroll_w,
                &gx,
                &uh.narrow(0, 0, rows),
                &uc.narrow(0, 0, rows),
            );
            for j in 0..active {
                if unroll_len(t0 + j) == k + 1 {
                    finals[j as usize] = Some(nh.narrow(0, j * b, b));
                }
            }
            uh = nh;
            uc = nc;
        }
        let unrolled = Tensor::stack(
            &finals
                .into_iter()
                .map(|f| f.expect("every unroll finishes"))
                .collect::<Vec<_>>(),
            1,
        ); // [B, n_out, H]
        let logits = unrolled.dropout(p, train).apply(&self.classifier);
        let context = Tensor::cat(&[unrolled, roll_c], 2);
        RuLstmOutput { logits, context }
    }
}

/// The reference's `RULSTMFusion`: branches plus the modality attention network MATT
/// (`MATT.0`, `MATT.3`, `MATT.6`: in/4, in/8, n_branches), whose softmax weights the branch
/// logits per time step.
#[derive(Debug)]
pub struct RuLstmFusion {
    pub branches: Vec<RuLstm>,
    pub matt: [precision::Linear; 3],
    pub dropout: f64,
}

/// Fusion outputs.
#[derive(Debug)]
pub struct FusionOutput {
    pub logits: Tensor,
    /// [B, T', n_branches] raw MATT output and its softmax.
    pub matt_logits: Tensor,
    pub matt_weights: Tensor,
    pub branch_logits: Vec<Tensor>,
}

impl RuLstmFusion {
    pub fn new(p: &nn::Path, branches: &[RuLstmConfig], dropout: f64) -> Self {
        let bp = p / "branches";
        let branches: Vec<RuLstm> = branches
            .iter()
            .enumerate()
            .map(|(i, c)| RuLstm::new(&(&bp / i), c))
            .collect();
        let in_size: i64 = branches.iter().map(|b| b.cfg.context_dim() as i64).sum();
        let mp = p / "MATT";
        let n = branches.len() as i64;
        let matt = [
            precision::linear_layer(&mp / "0", in_size, in_size / 4, Default::default()),
            precision::linear_layer(&mp / "3", in_size / 4, in_size / 8, Default::default()),
            precision::linear_layer(&mp / "6", in_size / 8, n, Default::default()),
        ];
        RuLstmFusion {
            branches,
            matt,
            dropout,
        }
    }

    pub fn forward(
        &self,
        inputs: &[Tensor],
        unroll: Unroll,
        first_step: usize,
        train: bool,
    ) -> FusionOutput {
        assert_eq!(inputs.len(), self.branches.len(), "one input per branch");
        let outs: Vec<RuLstmOutput> = self
            .branches
            .iter()
            .zip(inputs)
            .map(|(b, x)| b.forward(x, unroll, first_step, train))
            .collect();
        let ctx = Tensor::cat(
            &outs
                .iter()
                .map(|o| o.context.shallow_clone())
                .collect::<Vec<_>>(),
            2,
        );
        let (b, t, d) = ctx.size3().expect("context is [B, T, D]");
        let p = self.dropout;
        let a = ctx.reshape([b * t, d]);
        let a = self.matt[0].forward(&a).relu().dropout(p, train);
        let a = self.matt[1].forward(&a).relu().dropout(p, train);
        let matt_logits = self.matt[2].forward(&a).reshape([b, t, -1]);
        let matt_weights = matt_logits.softmax(-1, Kind::Float);
        let branch_logits: Vec<Tensor> = outs.into_iter().map(|o| o.logits).collect();
        let stacked = Tensor::stack(&branch_logits, -1); // [B, T, C, n]
        let logits = (stacked * matt_weights.unsqueeze(2)).sum_dim_intlist(-1, false, Kind::Float);
        FusionOutput {
            logits,
            matt_logits,
            matt_weights,
            branch_logits,
        }
    }
}

/// Mean cross-entropy over the anticipation outputs with the label repeated at every step, as
/// the reference's `trainval`: logits [B, S, C] flattened to [B*S, C].
pub fn anticipation_loss(logits: &Tensor, labels: &Tensor) -> Tensor {
    let (b, s, c) = logits.size3().expect("logits are [B, S, C]");
    let targets = labels.view([-1, 1]).expand([b, s], false).reshape([b * s]);
    logits
        .reshape([b * s, c])
        .cross_entropy_for_logits(&targets)
}

#[cfg(test)]
mod tests {
    use super::*;
    use common::precision::{with_precision, Precision};

    /// At bf16 the branch multiplies bf16 operands (8 mantissa bits) and keeps everything else in
    /// float32: its logits stay float32 and close to the f32 forward's, and gradients still reach
    /// every parameter in float32.
    #[test]
    fn bf16_products_keep_float32_outputs_close_to_f32() {
        let _rng = common::rng::torch_rng();
        tch::manual_seed(3);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let cfg = RuLstmConfig {
            feat_in: 16,
            hidden: 32,
            num_class: 10,
            dropout: 0.0,
        };
        let m = RuLstm::new(&vs.root(), &cfg);
        let x = Tensor::randn([4, 14, 16], (Kind::Float, tch::Device::Cpu));
        let f32_logits = m.forward(&x, Unroll::Repeat, 6, false).logits;
        let out = with_precision(Precision::Bf16, || m.forward(&x, Unroll::Repeat, 6, false));
        assert_eq!(out.logits.kind(), Kind::Float);
        assert_eq!(out.context.kind(), Kind::Float);
        let scale = f32_logits.abs().max().double_value(&[]);
        let gap = (&out.logits - &f32_logits).abs().max().double_value(&[]);
        assert!(gap > 0.0, "bf16 products must differ from f32 somewhere");
        assert!(gap < 0.05 * scale, "gap {gap} against logits up to {scale}");
        let y = Tensor::from_slice(&[0i64, 3, 5, 9]);
        let loss = with_precision(Precision::Bf16, || {
            anticipation_loss(&m.forward(&x, Unroll::Repeat, 6, true).logits, &y)
        });
        loss.backward();
        for (name, p) in vs.variables() {
            let g = p.grad();
            assert_eq!(g.kind(), Kind::Float, "{name}");
            assert!(g.abs().sum(Kind::Double).double_value(&[]) > 0.0, "{name}");
        }
    }
}
