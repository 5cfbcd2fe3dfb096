//! Mamba as pure tensor ops (the `mambapy` port the public Uni-Hand code uses), with a sequential
//! selective scan: exact, autograd-friendly, and cheap at L <= 14. Parameter names follow the
//! reference state dict (`layers.N.mixer.in_proj.weight`, ..., `layers.N.norm.weight`).

use crate::scan::mixer::{self, InProj};
use common::precision;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// `MambaConfig` of the reference.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MambaConfig {
    pub d_model: usize,
    pub n_layers: usize,
    pub d_state: usize,
    pub expand_factor: usize,
    pub d_conv: usize,
    pub rms_norm_eps: f64,
    pub dt_min: f64,
    pub dt_max: f64,
}

impl MambaConfig {
    pub fn new(d_model: usize, n_layers: usize) -> Self {
        MambaConfig {
            d_model,
            n_layers,
            d_state: 16,
            expand_factor: 2,
            d_conv: 4,
            rms_norm_eps: 1e-5,
            dt_min: 1e-3,
            dt_max: 0.1,
        }
    }
    /// E * D.
    pub fn d_inner(&self) -> usize {
        self.expand_factor * self.d_model
    }
    /// R = ceil(D / 16).
    pub fn dt_rank(&self) -> usize {
        self.d_model.div_ceil(16)
    }
}

/// `RMSNorm`: x / sqrt(mean(x^2) + eps) * weight.
#[derive(Debug)]
pub struct RmsNorm {
    pub weight: Tensor,
    pub eps: f64,
}

impl RmsNorm {
    pub fn new(p: nn::Path, d: usize, eps: f64) -> Self {
        RmsNorm {
            weight: p.var("weight", &[d as i64], nn::Init::Const(1.0)),
            eps,
        }
    }
}

impl Module for RmsNorm {
    fn forward(&self, x: &Tensor) -> Tensor {
        x * (x.square().mean_dim(-1, true, Kind::Float) + self.eps).rsqrt() * &self.weight
    }
}

/// One `MambaBlock` (the mixer).
#[derive(Debug)]
pub struct MambaBlock {
    pub in_proj: precision::Linear,
    pub conv_weight: Tensor,
    pub conv_bias: Tensor,
    pub x_proj: precision::Linear,
    pub dt_proj: precision::Linear,
    pub a_log: Tensor,
    pub d: Tensor,
    pub out_proj: precision::Linear,
    pub cfg: MambaConfig,
}

fn no_bias() -> nn::LinearConfig {
    nn::LinearConfig {
        bias: false,
        ..Default::default()
    }
}

impl MambaBlock {
    /// The reference initialisation: default Linear/Conv init, dt_proj weight U(+-R^-0.5), dt bias
    /// = softplus^-1(dt) with dt log-uniform in [dt_min, dt_max] (floored at 1e-4),
    /// A_log = log(1..N), D = 1.
    pub fn new(p: nn::Path, cfg: &MambaConfig) -> Self {
        let (d, ei, n, r) = (
            cfg.d_model as i64,
            cfg.d_inner() as i64,
            cfg.d_state as i64,
            cfg.dt_rank() as i64,
        );
        let k = cfg.d_conv as i64;
        let bound = 1.0 / (k as f64).sqrt();
        let conv_weight = (&p / "conv1d").var(
            "weight",
            &[ei, 1, k],
            nn::Init::Uniform {
                lo: -bound,
                up: bound,
            },
        );
        let conv_bias = (&p / "conv1d").var(
            "bias",
            &[ei],
            nn::Init::Uniform {
                lo: -bound,
                up: bound,
            },
        );
        let dt_std = (r as f64).powf(-0.5);
        let dt_proj = precision::linear_layer(
            &p / "dt_proj",
            r,
            ei,
            nn::LinearConfig {
                ws_init: nn::Init::Uniform {
                    lo: -dt_std,
                    up: dt_std,
                },
                ..Default::default()
            },
        );
        tch::no_grad(|| {
            let u = Tensor::rand([ei], (Kind::Float, p.device()));
            let dt = (u * (cfg.dt_max.ln() - cfg.dt_min.ln()) + cfg.dt_min.ln())
                .exp()
                .clamp_min(1e-4);
            let inv = &dt + (-(-&dt).expm1()).log();
            dt_proj
                .bs
                .as_ref()
                .expect("dt_proj has a bias")
                .shallow_clone()
                .copy_(&inv);
        });
        let a_log = p.var_copy(
            "A_log",
            &Tensor::arange_start(1, n + 1, (Kind::Float, p.device()))
                .log()
                .repeat([ei, 1]),
        );
        MambaBlock {
            in_proj: precision::linear_layer(&p / "in_proj", d, 2 * ei, no_bias()),
            conv_weight,
            conv_bias,
            x_proj: precision::linear_layer(&p / "x_proj", ei, r + 2 * n, no_bias()),
            dt_proj,
            a_log,
            d: p.var("D", &[ei], nn::Init::Const(1.0)),
            out_proj: precision::linear_layer(&p / "out_proj", ei, d, no_bias()),
            cfg: cfg.clone(),
        }
    }

    /// The selective scan h_t = exp(delta_t A) h_{t-1} + delta_t B_t x_t, y_t = h_t . C_t + D x_t,
    /// for x [B, L, ED] (after the conv and SiLU).
    pub fn ssm(&self, x: &Tensor) -> Tensor {
        let (r, n) = (self.cfg.dt_rank() as i64, self.cfg.d_state as i64);
        let a = -self.a_log.exp(); // [ED, N]
        let dbc = self.x_proj.forward(x);
        let parts = dbc.split_with_sizes([r, n, n], -1);
        let delta = self.dt_proj.forward(&parts[0]).softplus(); // [B, L, ED]
        let (b, c) = (&parts[1], &parts[2]); // [B, L, N]
        let skip = &self.d * x;
        if crate::scan::scan_form() == crate::scan::ScanForm::Fused {
            if let Some(y) = crate::scan::selective_scan(&delta, x, &a, b, c, &skip) {
                return y; // sampling: the fused form, no [B, L, ED, N] tensor
            }
            if let Some(y) = crate::scan::autograd::selective_scan(&delta, x, &a, b, c) {
                return y + skip; // training: the fused form with its own backward
            }
        }
        let delta_a = (delta.unsqueeze(-1) * &a).exp(); // [B, L, ED, N]
        let bx = (&delta * x).unsqueeze(-1) * b.unsqueeze(2); // [B, L, ED, N]
                                                              // unbind (one stack in the backward) rather than select per step (a full-size zero
                                                              // gradient per step): the scan is memory-bound, this keeps it linear in L.
        let (da, bx, cs) = (delta_a.unbind(1), bx.unbind(1), c.unsqueeze(-1).unbind(1));
        let mut h = Tensor::zeros([x.size()[0], x.size()[2], n], (x.kind(), x.device()));
        let mut ys = Vec::with_capacity(da.len());
        for ((a_t, b_t), c_t) in da.iter().zip(&bx).zip(&cs) {
            h = a_t * &h + b_t;
            ys.push(h.matmul(c_t).squeeze_dim(-1)); // [B, ED]
        }
        Tensor::stack(&ys, 1) + skip
    }

    /// in_proj -> (x, z); x: causal depthwise conv (crop to L), SiLU, scan; out_proj(y * SiLU(z)).
    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.mix(
            &InProj::whole(self.in_proj.forward(x)),
            self.out_proj.ws.size()[0],
        )
    }

    /// Everything after in_proj, for its output `xz` [B, L, 2 ED], with only the first
    /// `out_rows` output channels of out_proj computed.
    fn mix(&self, xz: &InProj, out_rows: i64) -> Tensor {
        let y = match self.gated_fused(xz) {
            Some(y) => y,
            None => self.gated(&xz.materialised()),
        };
        if out_rows == self.out_proj.ws.size()[0] {
            self.out_proj.forward(&y)
        } else {
            precision::linear(&y, &self.out_proj.ws.narrow(0, 0, out_rows), None)
        }
    }

    /// ssm(SiLU(conv(x))) * SiLU(z), for xz [B, L, 2 ED], with a gradient: the conv with SiLU
    /// one autograd node where the fused scan form applies ([`crate::scan::autograd::conv_silu`]),
    /// libtorch's ops otherwise.
    fn gated(&self, xz: &Tensor) -> Tensor {
        let l = xz.size()[1];
        let ei = self.cfg.d_inner() as i64;
        let parts = xz.split(ei, -1);
        let xs = self
            .conv_fused(xz)
            .then(|| {
                crate::scan::autograd::conv_silu(&parts[0], &self.conv_weight, &self.conv_bias)
            })
            .flatten()
            .unwrap_or_else(|| {
                parts[0]
                    .transpose(1, 2)
                    .conv1d(
                        &self.conv_weight,
                        Some(&self.conv_bias),
                        [1],
                        [self.cfg.d_conv as i64 - 1],
                        [1],
                        ei,
                    )
                    .narrow(2, 0, l)
                    .transpose(1, 2)
                    .silu()
            });
        self.ssm(&xs) * parts[1].silu()
    }

    /// [`gated`](Self::gated) by the fused sampling kernels, where they apply (no gradient
    /// recorded): the same values to float32 rounding, without the elementwise passes.
    fn gated_fused(&self, xz: &InProj) -> Option<Tensor> {
        let params = [&self.conv_weight, &self.conv_bias, &self.a_log, &self.d];
        if !mixer::applies(xz, &params, self.cfg.d_state, self.cfg.d_conv) {
            return None;
        }
        let (r, n) = (self.cfg.dt_rank() as i64, self.cfg.d_state as i64);
        let xs = mixer::conv_silu(xz, &self.conv_weight, &self.conv_bias);
        let dbc = self.x_proj.forward(&xs);
        let parts = dbc.split_with_sizes([r, n, n], -1);
        let delta = self.dt_proj.forward(&parts[0]); // softplus inside the kernel
        let a = -self.a_log.exp();
        Some(mixer::scan_gate(
            &delta,
            &xs,
            &a,
            (&parts[1], &parts[2]),
            &self.d,
            xz,
        ))
    }

    /// Whether the trainable fused conv takes this block with in_proj's output `xz`: the
    /// fused scan form, a conv of at most [`mixer::MAX_CONV`] taps, float32 CPU tensors.
    fn conv_fused(&self, xz: &Tensor) -> bool {
        crate::scan::scan_form() == crate::scan::ScanForm::Fused
            && (1..=mixer::MAX_CONV).contains(&self.cfg.d_conv)
            && [xz, &self.conv_weight, &self.conv_bias]
                .iter()
                .all(|t| t.device() == tch::Device::Cpu && t.kind() == Kind::Float)
    }
}

/// `ResidualBlock`: x + MambaBlock(RMSNorm(x)).
#[derive(Debug)]
pub struct ResidualBlock {
    pub mixer: MambaBlock,
    pub norm: RmsNorm,
}

impl ResidualBlock {
    pub fn new(p: nn::Path, cfg: &MambaConfig) -> Self {
        ResidualBlock {
            mixer: MambaBlock::new(&p / "mixer", cfg),
            norm: RmsNorm::new(&p / "norm", cfg.d_model, cfg.rms_norm_eps),
        }
    }
    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.mixer.forward(&self.norm.forward(x)) + x
    }
}

/// A stack of residual blocks (`layers.N`), no final norm.
#[derive(Debug)]
pub struct Mamba {
    pub layers: Vec<ResidualBlock>,
}

impl Mamba {
    pub fn new(p: &nn::Path, cfg: &MambaConfig) -> Self {
        let lp = p / "layers";
        Mamba {
            layers: (0..cfg.n_layers)
                .map(|i| ResidualBlock::new(&lp / i, cfg))
                .collect(),
        }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.layers
            .iter()
            .fold(x.shallow_clone(), |h, l| l.forward(&h))
    }

    /// The motion channels' share of every layer of [`forward_kept`](Self::forward_kept):
    /// fixed for a sampling run, so computed once for all its visits.
    pub fn motion_terms(&self, motion: &Tensor, keep: i64) -> MotionTerms {
        let m = motion.size()[2];
        let layers = self
            .layers
            .iter()
            .map(|l| {
                let w_in = l.mixer.in_proj.ws.narrow(1, keep, m);
                (
                    precision::linear(&(motion * l.norm.weight.narrow(0, keep, m)), &w_in, None),
                    motion.square().sum_dim_intlist(-1, true, Kind::Float),
                )
            })
            .collect();
        MotionTerms::Precomputed { layers, keep }
    }

    /// The kept channels [B, L, keep] of [`forward_with_motion`](Self::forward_with_motion),
    /// without the work it throws away: per token, in_proj(RMSNorm([h; m])) =
    /// s (W_h (h w_h) + W_m (m w_m)) with s = (mean([h; m]^2) + eps)^-1/2, whose motion terms
    /// are given, and only the kept rows of out_proj.
    pub fn forward_kept(&self, x: &Tensor, terms: &MotionTerms) -> Tensor {
        let keep = terms.keep();
        self.layers
            .iter()
            .enumerate()
            .fold(x.narrow(-1, 0, keep), |h, (i, l)| {
                let xz = match terms {
                    MotionTerms::Concatenated { motion, .. } => InProj::whole(
                        l.mixer
                            .in_proj
                            .forward(&l.norm.forward(&Tensor::cat(&[&h, motion], -1))),
                    ),
                    MotionTerms::Precomputed { layers, .. } => {
                        let (w_m_m, m_sq) = &layers[i];
                        let width = l.norm.weight.size()[0] as f64;
                        let w_in = l.mixer.in_proj.ws.narrow(1, 0, keep);
                        let pre = precision::linear(
                            &(&h * l.norm.weight.narrow(0, 0, keep)),
                            &w_in,
                            None,
                        );
                        let mean_sq =
                            (h.square().sum_dim_intlist(-1, true, Kind::Float) + m_sq) / width;
                        InProj {
                            pre,
                            add: Some(w_m_m.shallow_clone()),
                            scale: Some((mean_sq + l.norm.eps).rsqrt()),
                        }
                    }
                };
                l.mixer.mix(&xz, keep) + h
            })
    }

    /// The egomotion-aware form of the public twin-diffusion code (MMTwin's "motion-driven
    /// selective scan"): before every layer the first `keep` channels of the running sequence are
    /// concatenated with the motion latents, so delta, B and C see [x; m]; the layers are
    /// `keep + motion` wide and only the first `keep` output channels carry on. Returns the full
    /// last-layer output.
    pub fn forward_with_motion(&self, x: &Tensor, motion: &Tensor, keep: i64) -> Tensor {
        self.layers.iter().fold(x.shallow_clone(), |h, l| {
            l.forward(&Tensor::cat(
                &[h.narrow(-1, 0, keep), motion.shallow_clone()],
                -1,
            ))
        })
    }
}

/// How the motion channels enter [`Mamba::forward_kept`], for the kept width `keep`.
#[derive(Debug)]
pub enum MotionTerms {
    /// Concatenated to the running sequence before every layer, as the reference does (one
    /// pass, as in training).
    Concatenated { motion: Tensor, keep: i64 },
    /// Per layer, the motion channels' in_proj term W_m (m w_m) [B, L, 2 ED] and their sum of
    /// squares [B, L, 1], computed once for every visit of a sampling run.
    Precomputed {
        layers: Vec<(Tensor, Tensor)>,
        keep: i64,
    },
}

impl MotionTerms {
    pub fn keep(&self) -> i64 {
        match self {
            MotionTerms::Concatenated { keep, .. } | MotionTerms::Precomputed { keep, .. } => *keep,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn::VarStore, Device};

    fn rel_diff(got: &Tensor, want: &Tensor) -> f64 {
        let d = f64::try_from((got - want).abs().max()).unwrap();
        d / f64::try_from(want.abs().max()).unwrap().max(1.0)
    }

    #[test]
    fn the_fused_mixer_equals_the_tensor_form_and_ignores_the_batch() {
        tch::manual_seed(11);
        // channels a multiple of 16 lanes and not; the reference's conv width and others
        for (d_model, d_conv, batch, l) in [(32, 4, 3, 14), (13, 2, 2, 5), (8, 1, 4, 3)] {
            let cfg = MambaConfig {
                d_conv,
                ..MambaConfig::new(d_model, 1)
            };
            let vs = VarStore::new(Device::Cpu);
            let m = MambaBlock::new(vs.root(), &cfg);
            let f = (Kind::Float, Device::Cpu);
            let width = 2 * cfg.d_inner() as i64;
            let xz = InProj {
                pre: Tensor::randn([batch, l, width], f),
                add: Some(Tensor::randn([batch, l, width], f)),
                scale: Some(Tensor::rand([batch, l, 1], f) + 0.5),
            };
            let plain = InProj::whole(Tensor::randn([batch, l, width], f));
            for xz in [&xz, &plain] {
                let (fused, want) = tch::no_grad(|| {
                    (
                        m.gated_fused(xz).expect("applies without a gradient"),
                        crate::scan::with_scan_form(crate::scan::ScanForm::Tensor, || {
                            m.gated(&xz.materialised())
                        }),
                    )
                });
                let d = rel_diff(&fused, &want);
                assert!(d <= 1e-5, "D {d_model}, K {d_conv}: differs by {d}");
                // the kernels give each window alone the same bits as in the batch (the
                // matmuls between them are libtorch's, whose blocking follows the batch size)
                let (ei, n) = (cfg.d_inner() as i64, cfg.d_state as i64);
                let (delta, xs) = (
                    Tensor::randn([batch, l, ei], f),
                    Tensor::randn([batch, l, ei], f),
                );
                let (b, c) = (
                    Tensor::randn([batch, l, n], f),
                    Tensor::randn([batch, l, n], f),
                );
                let a = -m.a_log.exp().detach();
                let (conv, gate) = tch::no_grad(|| {
                    (
                        mixer::conv_silu(xz, &m.conv_weight, &m.conv_bias),
                        mixer::scan_gate(&delta, &xs, &a, (&b, &c), &m.d, xz),
                    )
                });
                for row in 0..batch {
                    let one = InProj {
                        pre: xz.pre.narrow(0, row, 1),
                        add: xz.add.as_ref().map(|t| t.narrow(0, row, 1)),
                        scale: xz.scale.as_ref().map(|t| t.narrow(0, row, 1)),
                    };
                    let w = |t: &Tensor| t.narrow(0, row, 1);
                    let (conv_1, gate_1) = tch::no_grad(|| {
                        (
                            mixer::conv_silu(&one, &m.conv_weight, &m.conv_bias),
                            mixer::scan_gate(&w(&delta), &w(&xs), &a, (&w(&b), &w(&c)), &m.d, &one),
                        )
                    });
                    assert!(
                        conv_1.equal(&w(&conv)) && gate_1.equal(&w(&gate)),
                        "row {row}"
                    );
                }
            }
            // where a gradient is recorded, the sampling kernels do not run
            assert!(m.gated_fused(&plain).is_none());
        }
    }

    /// The conv node (and the scan's) against libtorch's ops, output and every gradient
    /// (in_proj's output and the mixer's parameters between in_proj and out_proj).
    #[test]
    fn the_trainable_fused_conv_has_the_tensor_forms_output_and_gradients() {
        use crate::scan::{with_scan_form, ScanForm};
        let _rng = common::rng::torch_rng();
        tch::manual_seed(12);
        for (d_model, d_conv, batch, l) in [(32, 4, 3, 14), (13, 2, 2, 5), (8, 1, 4, 3)] {
            let cfg = MambaConfig {
                d_conv,
                ..MambaConfig::new(d_model, 1)
            };
            let vs = VarStore::new(Device::Cpu);
            let m = MambaBlock::new(vs.root(), &cfg);
            let f = (Kind::Float, Device::Cpu);
            let ei = cfg.d_inner() as i64;
            let xz0 = Tensor::randn([batch, l, 2 * ei], f);
            let weight = Tensor::randn([batch, l, ei], f);
            let run = |form: ScanForm| {
                let xz = xz0.copy().set_requires_grad(true);
                let y = with_scan_form(form, || m.gated(&xz));
                let loss = (&y * &weight).sum(Kind::Float);
                let dt_bias = m.dt_proj.bs.as_ref().expect("dt_proj has a bias");
                let wrt = [
                    &xz,
                    &m.conv_weight,
                    &m.conv_bias,
                    &m.x_proj.ws,
                    &m.dt_proj.ws,
                    dt_bias,
                    &m.a_log,
                    &m.d,
                ];
                let mut out = vec![y.detach()];
                out.extend(Tensor::run_backward(&[loss], &wrt, false, false));
                out
            };
            let (got, want) = (run(ScanForm::Fused), run(ScanForm::Tensor));
            let names = [
                "y",
                "xz",
                "conv weight",
                "conv bias",
                "x_proj",
                "dt_proj",
                "dt bias",
                "A_log",
                "D",
            ];
            for (i, name) in names.iter().enumerate() {
                let d = rel_diff(&got[i], &want[i]);
                assert!(d <= 2e-5, "D {d_model}, K {d_conv}: {name} differs by {d}");
            }
        }
    }
}
