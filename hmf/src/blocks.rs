//! The building blocks of Uni-Hand's denoisers and heads: MLPs, the token input (timestep
//! embedding + learned positions + LayerNorm), multi-head attention and the Transformer stage
//! (self-attention, optional cross-attention to a context, MLP).

use crate::diffusion::timestep_embedding;
use common::precision;
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

pub fn mlp(p: nn::Path, sizes: &[usize]) -> nn::Sequential {
    mlp_with(p, sizes, false)
}

/// An MLP whose last layer starts near zero (weights N(0, 1e-3^2), bias 0), so it first
/// outputs almost 0 while every layer still receives a gradient.
pub fn mlp_zero_last(p: nn::Path, sizes: &[usize]) -> nn::Sequential {
    mlp_with(p, sizes, true)
}

fn mlp_with(p: nn::Path, sizes: &[usize], zero_last: bool) -> nn::Sequential {
    let mut s = nn::seq();
    for (k, w) in sizes.windows(2).enumerate() {
        let zero = zero_last && k + 2 == sizes.len();
        let c = if zero {
            nn::LinearConfig {
                ws_init: nn::Init::Randn {
                    mean: 0.0,
                    stdev: 1e-3,
                },
                bs_init: Some(nn::Init::Const(0.0)),
                bias: true,
            }
        } else {
            Default::default()
        };
        s = s.add(precision::linear_layer(&p / k, w[0] as i64, w[1] as i64, c));
        if k + 2 < sizes.len() {
            s = s.add_fn(|x| x.relu());
        }
    }
    s
}

/// Timestep embedding, learned positions and LayerNorm on the denoiser's input tokens:
/// h = LN(x + MLP(sinusoid(t)) + pos).
#[derive(Debug)]
pub struct TokenInput {
    time: nn::Sequential,
    pos: Tensor,
    ln: nn::LayerNorm,
    dim: usize,
}

impl TokenInput {
    pub fn new(p: nn::Path, d: usize, len: usize) -> Self {
        let time = nn::seq()
            .add(precision::linear_layer(
                &p / "time" / 0,
                d as i64,
                2 * d as i64,
                Default::default(),
            ))
            .add_fn(|x| x.silu())
            .add(precision::linear_layer(
                &p / "time" / 2,
                2 * d as i64,
                d as i64,
                Default::default(),
            ));
        TokenInput {
            time,
            pos: p.var(
                "position",
                &[len as i64, d as i64],
                nn::Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            ),
            ln: nn::layer_norm(&p / "ln", vec![d as i64], Default::default()),
            dim: d,
        }
    }
    pub fn forward(&self, x: &Tensor, ts: &Tensor) -> Tensor {
        let temb = self
            .time
            .forward(&timestep_embedding(ts, self.dim, 10000.0))
            .unsqueeze(1);
        self.ln.forward(&(x + temb + &self.pos))
    }
}

/// Multi-head attention (query from x, key/value from `ctx`).
#[derive(Debug)]
pub struct Attention {
    q: precision::Linear,
    k: precision::Linear,
    v: precision::Linear,
    o: precision::Linear,
    heads: i64,
}

impl Attention {
    pub fn new(p: nn::Path, d: usize, heads: usize) -> Self {
        let l = |n: &str| precision::linear_layer(&p / n, d as i64, d as i64, Default::default());
        Attention {
            q: l("q"),
            k: l("k"),
            v: l("v"),
            o: l("o"),
            heads: heads as i64,
        }
    }
    pub fn forward(&self, x: &Tensor, ctx: &Tensor, train: bool, dropout: f64) -> Tensor {
        let (b, lq, d) = x.size3().expect("[B, L, D]");
        let lk = ctx.size()[1];
        let dh = d / self.heads;
        let split = |t: Tensor, l: i64| t.view([b, l, self.heads, dh]).transpose(1, 2);
        let (q, k, v) = (
            split(self.q.forward(x), lq),
            split(self.k.forward(ctx), lk),
            split(self.v.forward(ctx), lk),
        );
        let att = (precision::matmul(&q, &k.transpose(-2, -1)) / (dh as f64).sqrt())
            .softmax(-1, Kind::Float)
            .dropout(dropout, train);
        self.o.forward(
            &precision::matmul(&att, &v)
                .transpose(1, 2)
                .reshape([b, lq, d]),
        )
    }
}

/// The Transformer stage after the egomotion-aware Mamba: self-attention, cross-attention to a
/// context (voxel patches / task text; skipped while there is none), MLP.
#[derive(Debug)]
pub struct TransformerStage {
    ln1: nn::LayerNorm,
    self_attn: Attention,
    cross: Option<(nn::LayerNorm, Attention)>,
    ln3: nn::LayerNorm,
    mlp: nn::Sequential,
    dropout: f64,
}

impl TransformerStage {
    pub fn new(
        p: nn::Path,
        d: usize,
        heads: usize,
        ratio: usize,
        dropout: f64,
        cross: bool,
    ) -> Self {
        let ln = |n: &str| nn::layer_norm(&p / n, vec![d as i64], Default::default());
        TransformerStage {
            ln1: ln("ln1"),
            self_attn: Attention::new(&p / "self_attn", d, heads),
            cross: cross.then(|| (ln("ln2"), Attention::new(&p / "cross_attn", d, heads))),
            ln3: ln("ln3"),
            mlp: mlp(&p / "mlp", &[d, ratio * d, d]),
            dropout,
        }
    }
    pub fn forward(&self, h: &Tensor, context: Option<&Tensor>, train: bool) -> Tensor {
        self.forward_queries(h, 0, context, train)
    }

    /// The stage's output for tokens `from..` only [B, L - from, D]: every token is a key and
    /// value of the self-attention, only those are queries (LayerNorms, MLP and residuals act
    /// per token), so this is the same as `forward(..).narrow(1, from, ..)` at less cost.
    pub fn forward_queries(
        &self,
        h: &Tensor,
        from: i64,
        context: Option<&Tensor>,
        train: bool,
    ) -> Tensor {
        let len = h.size()[1] - from;
        let x = self.ln1.forward(h);
        let mut h = h.narrow(1, from, len)
            + self
                .self_attn
                .forward(&x.narrow(1, from, len), &x, train, self.dropout)
                .dropout(self.dropout, train);
        if let (Some((ln2, cross)), Some(ctx)) = (&self.cross, context) {
            h = &h
                + cross
                    .forward(&ln2.forward(&h), ctx, train, self.dropout)
                    .dropout(self.dropout, train);
        }
        &h + self
            .mlp
            .forward(&self.ln3.forward(&h))
            .dropout(self.dropout, train)
    }
}
