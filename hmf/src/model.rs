//! Uni-Hand (2D core): egomotion encoder, VL-fusion, EMF diffusion with a plain Mamba denoiser,
//! HMF diffusion with the egomotion-aware Mamba plus the Transformer stage, and the trajectory
//! decoder. Tokens are N_p past + N_f future; only future tokens are noised (partial noising)
//! and past tokens are re-anchored after every denoising step.

use crate::diffusion::{timestep_embedding, Schedule};
use crate::losses::{total_loss, LossWeights};
use crate::mamba::{Mamba, MambaConfig};
use crate::windows::WindowConfig;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// Every size of the model; none is a literal in the code.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UniHandConfig {
    pub preset: String,
    pub window: WindowConfig,
    /// Width of the visual features entering the channel adapter.
    pub feat_dim: usize,
    /// Width of EM and HM latents (f).
    pub latent: usize,
    pub emf_layers: usize,
    pub hmf_layers: usize,
    pub d_state: usize,
    pub heads: usize,
    pub mlp_ratio: usize,
    pub dropout: f64,
    pub decoder_hidden: Vec<usize>,
    pub diffusion_steps: usize,
    /// Sampling gaps: HMF 9 (112 visits, the public setting behind "100 steps"), EMF 999 (1 step).
    pub hmf_gap: usize,
    pub emf_gap: usize,
    /// Without EMF (the paper's ablation) the last past egomotion latent is held as future egomotion.
    pub use_emf: bool,
    /// Opt-in, not the public rule: sample HMF with the posterior respaced over the visited
    /// timesteps (each visit jumps to the next visited noise level) instead of the one-step
    /// posterior of each visited t.
    #[serde(default)]
    pub respaced_sampling: bool,
    /// Build the cross-attention of the Transformer stage (part 2: voxel patches / task text as
    /// key/value). Off while there is no context, so no parameter sits unused.
    #[serde(default)]
    pub cross_attention: bool,
    /// Hands-only control (false): VL-fusion sees no visual features, so the HM latents carry
    /// only hand and head motion and cannot hand the recogniser's own features back to it.
    #[serde(default = "yes")]
    pub visual_input: bool,
    /// Stop the x0-MSE gradient into the encoders (the clean latents as a fixed target), so the
    /// encoders cannot make latents easy to denoise at the trajectory's expense. Not in the
    /// public code.
    #[serde(default)]
    pub detach_latent_target: bool,
    /// Anchored waypoints (not in the public code): the waypoint encoder sees each waypoint
    /// relative to the last observed one plus that anchor itself, (x - a_x, y - a_y, valid, a_x,
    /// a_y), and the decoder returns the anchor plus a displacement. The latents still carry the
    /// absolute position (through the anchor channels); staying put becomes the easy default.
    #[serde(default)]
    pub anchored_waypoints: bool,
    pub loss: LossWeights,
    pub em_loss_weight: f64,
    pub lr: f64,
    pub weight_decay: f64,
    pub batch_size: usize,
    pub epochs: usize,
    /// Train on a fresh random subset of this many supervised windows each epoch (`None`: all).
    #[serde(default)]
    pub max_windows_per_epoch: Option<usize>,
}

impl UniHandConfig {
    /// The paper's configuration: width 1024 everywhere, EMF 6 Mamba layers, HMF 2 EAM layers + 1
    /// Transformer block, 1000 diffusion steps sampled with gaps 9 (HMF) and 999 (EMF).
    pub fn paper(feat_dim: usize) -> Self {
        UniHandConfig {
            preset: "paper".into(),
            window: WindowConfig::default(),
            feat_dim,
            latent: 1024,
            emf_layers: 6,
            hmf_layers: 2,
            d_state: 16,
            heads: 4,
            mlp_ratio: 4,
            dropout: 0.1,
            decoder_hidden: vec![256, 64],
            diffusion_steps: 1000,
            hmf_gap: 9,
            emf_gap: 999,
            use_emf: true,
            respaced_sampling: false,
            cross_attention: false,
            visual_input: true,
            detach_latent_target: false,
            anchored_waypoints: false,
            loss: LossWeights::default(),
            em_loss_weight: 5e-4,
            lr: 5e-5,
            weight_decay: 1e-2,
            batch_size: 64,
            epochs: 1000,
            max_windows_per_epoch: None,
        }
    }

    /// Small widths and few sampling visits, for the main job on the `small` world: the latent
    /// width equals the world's feature width so HM latents add directly; d_state 8; HMF gap 333
    /// (t = 999, 666, 333, 0: 4 visits) and EMF gap 999 (2 visits); anchored waypoints.
    pub fn quick(feat_dim: usize) -> Self {
        UniHandConfig {
            preset: "quick".into(),
            latent: feat_dim,
            emf_layers: 2,
            hmf_layers: 2,
            d_state: 8,
            decoder_hidden: vec![64, 32],
            hmf_gap: 333,
            anchored_waypoints: true,
            lr: 1e-3,
            batch_size: 128,
            epochs: 3,
            max_windows_per_epoch: Some(24_000),
            ..Self::paper(feat_dim)
        }
    }

    /// Whether a checkpoint of `other` fits this model: everything but the sampling and
    /// training-schedule settings (gaps, epochs, windows per epoch) must agree.
    pub fn architecture_matches(&self, other: &UniHandConfig) -> bool {
        let norm = |c: &UniHandConfig| UniHandConfig { hmf_gap: 0, emf_gap: 0, epochs: 0, max_windows_per_epoch: None, respaced_sampling: false, ..c.clone() };
        norm(self) == norm(other)
    }

    pub fn seq_len(&self) -> usize {
        self.window.len()
    }
    /// Width inside the egomotion-aware Mamba: HM latents concatenated with EM latents.
    pub fn eam_width(&self) -> usize {
        2 * self.latent
    }
}

fn yes() -> bool {
    true
}

fn mlp(p: nn::Path, sizes: &[usize]) -> nn::Sequential {
    let mut s = nn::seq();
    for (k, w) in sizes.windows(2).enumerate() {
        s = s.add(nn::linear(&p / k, w[0] as i64, w[1] as i64, Default::default()));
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
    fn new(p: nn::Path, d: usize, len: usize) -> Self {
        let time = nn::seq().add(nn::linear(&p / "time" / 0, d as i64, 2 * d as i64, Default::default())).add_fn(|x| x.silu()).add(nn::linear(&p / "time" / 2, 2 * d as i64, d as i64, Default::default()));
        TokenInput { time, pos: p.var("position", &[len as i64, d as i64], nn::Init::Randn { mean: 0.0, stdev: 0.02 }), ln: nn::layer_norm(&p / "ln", vec![d as i64], Default::default()), dim: d }
    }
    fn forward(&self, x: &Tensor, ts: &Tensor) -> Tensor {
        let temb = self.time.forward(&timestep_embedding(ts, self.dim, 10000.0)).unsqueeze(1);
        self.ln.forward(&(x + temb + &self.pos))
    }
}

/// Multi-head attention (query from x, key/value from `ctx`).
#[derive(Debug)]
pub struct Attention {
    q: nn::Linear,
    k: nn::Linear,
    v: nn::Linear,
    o: nn::Linear,
    heads: i64,
}

impl Attention {
    fn new(p: nn::Path, d: usize, heads: usize) -> Self {
        let l = |n: &str| nn::linear(&p / n, d as i64, d as i64, Default::default());
        Attention { q: l("q"), k: l("k"), v: l("v"), o: l("o"), heads: heads as i64 }
    }
    fn forward(&self, x: &Tensor, ctx: &Tensor, train: bool, dropout: f64) -> Tensor {
        let (b, lq, d) = x.size3().expect("[B, L, D]");
        let lk = ctx.size()[1];
        let dh = d / self.heads;
        let split = |t: Tensor, l: i64| t.view([b, l, self.heads, dh]).transpose(1, 2);
        let (q, k, v) = (split(self.q.forward(x), lq), split(self.k.forward(ctx), lk), split(self.v.forward(ctx), lk));
        let att = (q.matmul(&k.transpose(-2, -1)) / (dh as f64).sqrt()).softmax(-1, Kind::Float).dropout(dropout, train);
        self.o.forward(&att.matmul(&v).transpose(1, 2).reshape([b, lq, d]))
    }
}

/// The Transformer stage after the egomotion-aware Mamba: self-attention, cross-attention to a
/// context (voxel patches / task text in part 2; skipped while there is none), MLP.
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
    fn new(p: nn::Path, d: usize, heads: usize, ratio: usize, dropout: f64, cross: bool) -> Self {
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
    fn forward(&self, h: &Tensor, context: Option<&Tensor>, train: bool) -> Tensor {
        let x = self.ln1.forward(h);
        let mut h = h + self.self_attn.forward(&x, &x, train, self.dropout).dropout(self.dropout, train);
        if let (Some((ln2, cross)), Some(ctx)) = (&self.cross, context) {
            h = &h + cross.forward(&ln2.forward(&h), ctx, train, self.dropout).dropout(self.dropout, train);
        }
        &h + self.mlp.forward(&self.ln3.forward(&h)).dropout(self.dropout, train)
    }
}

/// EMF denoiser: plain Mamba over EM tokens, predicting x0.
#[derive(Debug)]
pub struct EmfDenoiser {
    input: TokenInput,
    mamba: Mamba,
    out: nn::Linear,
}

/// HMF denoiser: egomotion-aware Mamba (EM latents concatenated before every layer), then the
/// Transformer stage, predicting x0 of the HM tokens.
#[derive(Debug)]
pub struct HmfDenoiser {
    input: TokenInput,
    eam: Mamba,
    ln: nn::LayerNorm,
    stage: TransformerStage,
    out: nn::Linear,
    latent: i64,
}

/// Uni-Hand.
#[derive(Debug)]
pub struct UniHand {
    pub cfg: UniHandConfig,
    pub schedule: Schedule,
    egomotion_encoder: nn::Sequential,
    visual_adapter: nn::Linear,
    waypoint_encoder: nn::Sequential,
    fusion: nn::Sequential,
    emf: EmfDenoiser,
    hmf: HmfDenoiser,
    decoder: nn::Sequential,
}

/// A batch of windows as tensors.
#[derive(Debug)]
pub struct WindowBatch {
    /// [B, N_p, 3]
    pub past_waypoints: Tensor,
    /// [B, L, 9] (future rows: true future egomotion, training only)
    pub egomotion: Tensor,
    /// [B, L, F]
    pub visual: Tensor,
    /// [B, N_f, 2], [B, N_f]
    pub future_waypoints: Tensor,
    pub future_valid: Tensor,
}

/// What sampling returns.
#[derive(Debug)]
pub struct Forecast {
    /// [B, N_f, 2] future waypoints on the canvas.
    pub waypoints: Tensor,
    /// [B, L, f] denoised HM latents (past + future tokens).
    pub hm_latents: Tensor,
}

impl UniHand {
    pub fn new(p: &nn::Path, cfg: &UniHandConfig) -> Self {
        let d = cfg.latent;
        let l = cfg.seq_len();
        let mut dec = vec![d];
        dec.extend(&cfg.decoder_hidden);
        dec.push(2);
        let mc = |width: usize, layers: usize| MambaConfig { d_state: cfg.d_state, ..MambaConfig::new(width, layers) };
        UniHand {
            cfg: cfg.clone(),
            schedule: Schedule::sqrt_spaced(cfg.diffusion_steps),
            egomotion_encoder: mlp(p / "egomotion_encoder", &[9, d, d]),
            visual_adapter: nn::linear(p / "visual_adapter", cfg.feat_dim as i64, d as i64, Default::default()),
            waypoint_encoder: mlp(p / "waypoint_encoder", &[if cfg.anchored_waypoints { 5 } else { 3 }, d, d]),
            fusion: mlp(p / "vl_fusion", &[2 * d, d, d]),
            emf: EmfDenoiser { input: TokenInput::new(p / "emf" / "input", d, l), mamba: Mamba::new(&(p / "emf" / "mamba"), &mc(d, cfg.emf_layers)), out: nn::linear(p / "emf" / "out", d as i64, d as i64, Default::default()) },
            hmf: HmfDenoiser {
                input: TokenInput::new(p / "hmf" / "input", d, l),
                eam: Mamba::new(&(p / "hmf" / "eam"), &mc(cfg.eam_width(), cfg.hmf_layers)),
                ln: nn::layer_norm(p / "hmf" / "ln", vec![d as i64], Default::default()),
                stage: TransformerStage::new(p / "hmf" / "stage", d, cfg.heads, cfg.mlp_ratio, cfg.dropout, cfg.cross_attention),
                out: nn::linear(p / "hmf" / "out", d as i64, d as i64, Default::default()),
                latent: d as i64,
            },
            decoder: mlp(p / "trajectory_decoder", &dec),
        }
    }

    /// Whether a variable belongs to a denoiser (no weight decay, as the public code).
    pub fn is_denoiser_param(name: &str) -> bool {
        name.starts_with("emf.") || name.starts_with("hmf.")
    }

    /// EM latents of homographies [B, L, 9].
    pub fn encode_egomotion(&self, h: &Tensor) -> Tensor {
        self.egomotion_encoder.forward(h)
    }

    /// The anchor of a window: its last past waypoint [B, 2] (after the backward fill: the
    /// latest observed position at or before the window's end).
    pub fn anchor(&self, past_waypoints: &Tensor) -> Tensor {
        past_waypoints.select(1, self.cfg.window.n_past as i64 - 1).narrow(-1, 0, 2)
    }

    /// VL-fusion: HM latents of (visual features, waypoints with validity) tokens.
    pub fn encode_hand(&self, visual: &Tensor, waypoints3: &Tensor, anchor: &Tensor) -> Tensor {
        let wp = if self.cfg.anchored_waypoints {
            let a = anchor.unsqueeze(1).expand([-1, waypoints3.size()[1], 2], false);
            Tensor::cat(&[waypoints3.narrow(-1, 0, 2) - &a, waypoints3.narrow(-1, 2, 1), a], -1)
        } else {
            waypoints3.shallow_clone()
        };
        let w = self.waypoint_encoder.forward(&wp);
        let v = if self.cfg.visual_input { self.visual_adapter.forward(visual) } else { w.zeros_like() };
        self.fusion.forward(&Tensor::cat(&[v, w], -1))
    }

    /// Waypoints of HM latents [B, T, f] -> [B, T, 2] (plus the anchor when anchored).
    pub fn decode(&self, hm: &Tensor, anchor: &Tensor) -> Tensor {
        let out = self.decoder.forward(hm);
        if self.cfg.anchored_waypoints {
            out + anchor.unsqueeze(1)
        } else {
            out
        }
    }

    fn emf_x0(&self, x: &Tensor, ts: &Tensor) -> Tensor {
        self.emf.out.forward(&self.emf.mamba.forward(&self.emf.input.forward(x, ts)))
    }

    fn hmf_x0(&self, x: &Tensor, ts: &Tensor, motion: &Tensor, context: Option<&Tensor>, train: bool) -> Tensor {
        let h = self.hmf.input.forward(x, ts);
        let h = self.hmf.eam.forward_with_motion(&h, motion, self.hmf.latent).narrow(-1, 0, self.hmf.latent);
        let h = self.hmf.stage.forward(&self.hmf.ln.forward(&h), context, train);
        self.hmf.out.forward(&h)
    }

    fn masks(&self, b: i64, device: tch::Device) -> (Tensor, Tensor) {
        let (np, nf) = (self.cfg.window.n_past as i64, self.cfg.window.n_future as i64);
        let future = Tensor::cat(&[Tensor::zeros([b, np], (Kind::Float, device)), Tensor::ones([b, nf], (Kind::Float, device))], 1);
        (future.ones_like() - &future, future)
    }

    /// Future motion condition: EMF's prediction, or (ablation) the last past EM latent held.
    fn motion_condition(&self, em_past_clean: &Tensor, em_pred: &Tensor) -> Tensor {
        let np = self.cfg.window.n_past as i64;
        let nf = self.cfg.window.n_future as i64;
        let future = if self.cfg.use_emf { em_pred.narrow(1, np, nf) } else { em_past_clean.narrow(1, np - 1, 1).expand([-1, nf, -1], false) };
        Tensor::cat(&[em_past_clean.narrow(1, 0, np), future], 1)
    }

    /// One training step's loss (Eq. of the public code): HM x0 MSE + tT + trajectory SSE +
    /// 0.2 regularisation on decoded clean latents + 0.01 angle, plus 5e-4 of the EM terms.
    /// `t` are the sampled timesteps, `weights` their importance weights. Returns (total loss,
    /// per-sample HM loss for the loss-aware sampler).
    pub fn training_loss(&self, b: &WindowBatch, t: &Tensor, weights: &Tensor, train: bool) -> (Tensor, Tensor) {
        let bs = b.visual.size()[0];
        let dev = b.visual.device();
        let s = &self.schedule;
        let sigma0 = s.sqrt_one_minus_alphas_cumprod[0] as f32 as f64;
        let ts = s.scale_timesteps(t);
        let (_, future_mask) = self.masks(bs, dev);
        // EMF branch
        let em0 = self.encode_egomotion(&b.egomotion);
        let em_p = &em0 + em0.randn_like() * sigma0;
        let em_t = s.q_sample(&em_p, t, &em_p.randn_like(), Some(&future_mask));
        let em_hat = self.emf_x0(&em_t, &ts);
        let ones = future_mask.ones_like();
        let em_loss = (s.x0_mse(&em0, &em_p, &em_hat, t, &ones) + s.t_t_loss(&em_p)).mean(Kind::Float);
        // HMF branch
        let fut3 = Tensor::cat(&[b.future_waypoints.shallow_clone(), b.future_valid.unsqueeze(-1)], -1);
        let wp3 = Tensor::cat(&[b.past_waypoints.shallow_clone(), fut3], 1);
        let anchor = self.anchor(&b.past_waypoints);
        let hm0 = self.encode_hand(&b.visual, &wp3, &anchor);
        let hm_p = &hm0 + hm0.randn_like() * sigma0;
        // the regulariser (decoder on clean latents) always trains the encoders
        let hm_clean = hm0.shallow_clone();
        let (hm0, hm_p) = if self.cfg.detach_latent_target { (hm0.detach(), hm_p.detach()) } else { (hm0, hm_p) };
        let hm_t = s.q_sample(&hm_p, t, &hm_p.randn_like(), Some(&future_mask));
        let motion = self.motion_condition(&em0, &em_hat);
        let hm_hat = self.hmf_x0(&hm_t, &ts, &motion, None, train);
        let mask_valid = Tensor::cat(&[b.past_waypoints.select(-1, 2), b.future_valid.shallow_clone()], 1);
        let mask_unobserved = &mask_valid * &future_mask;
        let mse = s.x0_mse(&hm0, &hm_p, &hm_hat, t, &mask_valid);
        let tt = s.t_t_loss(&hm_p);
        let gt = Tensor::cat(&[b.past_waypoints.narrow(-1, 0, 2), b.future_waypoints.shallow_clone()], 1);
        let terms = total_loss(&self.decode(&hm_hat, &anchor), &self.decode(&hm_clean, &anchor), &gt, &mask_valid, &mask_unobserved, &mse, &tt, weights, None, &self.cfg.loss);
        (terms.total + em_loss * self.cfg.em_loss_weight, terms.per_sample.detach())
    }

    /// Samples future waypoints and denoised HM latents. `noise(branch, visit)` returns the
    /// [B, N_f, f] noise of a visit (visit 0 = the initial future tokens), so a window's output
    /// does not depend on batching. Only frames <= the window end enter: past homographies,
    /// past waypoints, past visual features.
    pub fn sample(&self, past_waypoints: &Tensor, past_egomotion: &Tensor, past_visual: &Tensor, noise: &dyn Fn(Branch, usize) -> Tensor) -> Forecast {
        let bs = past_waypoints.size()[0];
        let dev = past_waypoints.device();
        let (np, nf) = (self.cfg.window.n_past as i64, self.cfg.window.n_future as i64);
        let s = &self.schedule;
        let (observed, _) = self.masks(bs, dev);
        let d = self.cfg.latent as i64;
        let zeros_f = Tensor::zeros([bs, nf, d], (Kind::Float, dev));
        // EMF: past EM latents anchored, future from noise.
        let em_past = self.encode_egomotion(past_egomotion);
        let em_anchor = Tensor::cat(&[em_past.shallow_clone(), zeros_f.shallow_clone()], 1);
        let mut em = Tensor::cat(&[em_past.shallow_clone(), noise(Branch::Emf, 0)], 1);
        if self.cfg.use_emf {
            for (k, &ti) in s.gap_indices(self.cfg.emf_gap).iter().enumerate() {
                let t = Tensor::full([bs], ti, (Kind::Int64, dev));
                let x0 = self.emf_x0(&em, &s.scale_timesteps(&t));
                let eps = Tensor::cat(&[Tensor::zeros([bs, np, d], (Kind::Float, dev)), noise(Branch::Emf, k + 1)], 1);
                em = s.p_sample(&x0, &em, &t, &eps, &em_anchor, &observed);
            }
        }
        let motion = self.motion_condition(&em_anchor, &em);
        // HMF: past HM latents anchored.
        let anchor = self.anchor(past_waypoints);
        let hm_past = self.encode_hand(past_visual, past_waypoints, &anchor);
        let hm_anchor = Tensor::cat(&[hm_past.shallow_clone(), zeros_f], 1);
        let mut hm = Tensor::cat(&[hm_past, noise(Branch::Hmf, 0)], 1);
        let visits = s.gap_indices(self.cfg.hmf_gap);
        let (rs, map) = if self.cfg.respaced_sampling { s.respaced(&visits) } else { (s.clone(), (0..s.num_timesteps() as i64).collect()) };
        for (k, &ti) in visits.iter().enumerate() {
            let t = Tensor::full([bs], ti, (Kind::Int64, dev));
            let x0 = self.hmf_x0(&hm, &s.scale_timesteps(&t), &motion, None, false);
            let eps = Tensor::cat(&[Tensor::zeros([bs, np, d], (Kind::Float, dev)), noise(Branch::Hmf, k + 1)], 1);
            // the posterior of the visited level (its index in the respaced schedule, or t itself)
            let pk = map.iter().position(|&m| m == ti).expect("visited timestep in the map") as i64;
            hm = rs.p_sample(&x0, &hm, &Tensor::full([bs], pk, (Kind::Int64, dev)), &eps, &hm_anchor, &observed);
        }
        let waypoints = self.decode(&hm.narrow(1, np, nf), &anchor);
        Forecast { waypoints, hm_latents: hm }
    }

    /// Number of noise tensors a sampling run draws per branch (initial + one per visit).
    pub fn noise_draws(&self, branch: Branch) -> usize {
        match branch {
            Branch::Emf => 1 + self.schedule.gap_indices(self.cfg.emf_gap).len(),
            Branch::Hmf => 1 + self.schedule.gap_indices(self.cfg.hmf_gap).len(),
        }
    }
}

/// The two diffusion branches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Branch {
    Emf,
    Hmf,
}
