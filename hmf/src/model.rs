//! Uni-Hand (2D core): egomotion encoder, VL-fusion, EMF diffusion with a plain Mamba denoiser,
//! HMF diffusion with the egomotion-aware Mamba plus the Transformer stage, and the trajectory
//! decoder. Tokens are N_p past + N_f future; only future tokens are noised (partial noising)
//! and past tokens are re-anchored after every denoising step.

use crate::blocks::{mlp, mlp_zero_last, TokenInput, TransformerStage};
use crate::diffusion::Schedule;
use crate::losses::{total_loss, LossWeights};
use crate::mamba::{Mamba, MambaConfig, MotionTerms};
use crate::voxel::{VoxelConfig, VoxelEncoder};
use crate::windows::WindowConfig;
use common::precision;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

/// Uni-Hand's configuration, by concept: the architecture and its sampling (what the paper and
/// the public code define; every size of the model, none is a literal in the code), the training
/// recipe, and the ablation switches. The JSON written beside every checkpoint and cache is flat
/// (`serde(flatten)`), as it was before the split.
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
    /// Build the cross-attention of the Transformer stage (voxel patches / task text as
    /// key/value). Off while there is no context, so no parameter sits unused.
    #[serde(default)]
    pub cross_attention: bool,
    /// Waypoint coordinates: 2 (normalised image units on the canvas) or 3 (metres in
    /// the first past camera frame).
    #[serde(default = "default_coords")]
    pub coords: usize,
    /// Width of one egomotion row: 9 (a flattened homography) or 12 (a flattened 3x4
    /// camera motion, 3D).
    #[serde(default = "default_egomotion_dim")]
    pub egomotion_dim: usize,
    /// Prediction targets e of the target indicator (one-hot over joints, tiled into
    /// VL-fusion); 0: no indicator.
    #[serde(default)]
    pub targets: usize,
    /// Width of task-instruction embeddings (tiled into VL-fusion and the key/value of
    /// the task-aware Transformer); `None`: no text.
    #[serde(default)]
    pub text_dim: Option<usize>,
    /// Key/value tokens the task embedding is projected into for the task-aware
    /// Transformer (with one token the attention weights would be constant, 1).
    #[serde(default = "default_task_tokens")]
    pub task_tokens: usize,
    /// The voxel grid and encoder (key/value of the structure-aware Transformer);
    /// `None`: no voxel context.
    #[serde(default)]
    pub voxel: Option<VoxelConfig>,
    /// The interaction-state decoder (sigmoid per future step) and its BCE loss.
    #[serde(default)]
    pub contact: bool,
    #[serde(flatten)]
    pub recipe: TrainingRecipe,
    #[serde(flatten)]
    pub ablation: AblationSwitches,
}

/// How Uni-Hand is trained: loss weights, AdamW and the epochs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingRecipe {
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

/// The paper's ablation and control, and every departure from the public code, each off in the
/// public form (`paper`); `quick` turns on the ones its forecast needs (docs/unihand.md measures
/// each).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AblationSwitches {
    /// Without EMF (the paper's ablation) the last past egomotion latent is held as future egomotion.
    pub use_emf: bool,
    /// Hands-only control (false): VL-fusion sees no visual features, so the HM latents carry
    /// only hand and head motion and cannot hand the recogniser's own features back to it.
    #[serde(default = "default_visual_input")]
    pub visual_input: bool,
    /// Opt-in, not the public rule: sample both branches with the posterior respaced over the
    /// visited timesteps (each visit jumps to the next visited noise level) instead of the
    /// one-step posterior of each visited t.
    #[serde(default)]
    pub respaced_sampling: bool,
    /// Anchored waypoints: the waypoint encoder sees each waypoint relative to the last observed
    /// one plus that anchor itself, (x - a_x, y - a_y, valid, a_x, a_y), and the decoder returns
    /// the anchor plus a displacement whose last layer starts at zero. The latents still carry
    /// the absolute position (through the anchor channels); staying put is where training starts.
    #[serde(default)]
    pub anchored_waypoints: bool,
    /// Input scaling: `Some(s)` feeds the egomotion encoder (E - I) s, the egomotion row minus
    /// the identity motion, so head motion of ~0.1 normalised units reaches the encoder at unit
    /// scale instead of beside constant 1s; `None` (public form) feeds the flattened rows.
    #[serde(default)]
    pub egomotion_scale: Option<f64>,
    /// With anchored waypoints: `Some(s)` scales the displacements from the anchor by s on the
    /// way into the waypoint encoder and the decoded displacement by 1/s on the way out, so both
    /// networks work at unit scale; `None`: as they are.
    #[serde(default)]
    pub displacement_scale: Option<f64>,
    /// Forecast training: this fraction of every batch is trained at t = T - 1, the first
    /// sampling visit, where the future tokens are pure noise and the denoiser must forecast from
    /// the past and the egomotion alone. Under the sqrt schedule a uniformly drawn t almost
    /// always leaves future tokens that still show the clean future.
    #[serde(default)]
    pub forecast_fraction: f64,
    /// With a forecast fraction: those rows are trained at timesteps drawn uniformly from the HMF
    /// sampler's visits (with gap 999: t = 999 and t = 0) instead of t = T - 1 alone, so every
    /// visit the sampler makes is one the denoiser trained at.
    #[serde(default)]
    pub visit_training: bool,
    /// Sampled motion: in training, the HMF's future motion condition is the EMF's forecast
    /// sampled with the step rule (as at inference) instead of the EMF's x0 at the HMF's own
    /// timestep, which at a small t is almost the true future egomotion that inference never has.
    #[serde(default)]
    pub sampled_motion: bool,
    /// Rollout training: rows trained at the sampler's last visit (t = 0 when the HMF gap
    /// divides T - 1) see the sampler's own state there, every earlier visit run without
    /// gradient from noise, instead of the noised true latents; the last visit then learns to
    /// refine the denoiser's forecast rather than to map true latents to themselves.
    #[serde(default)]
    pub rollout_training: bool,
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
            cross_attention: false,
            coords: 2,
            egomotion_dim: 9,
            targets: 0,
            text_dim: None,
            task_tokens: 4,
            voxel: None,
            contact: false,
            recipe: TrainingRecipe {
                loss: LossWeights::default(),
                em_loss_weight: 5e-4,
                lr: 5e-5,
                weight_decay: 1e-2,
                batch_size: 64,
                epochs: 1000,
                max_windows_per_epoch: None,
            },
            ablation: AblationSwitches::public(),
        }
    }

    /// Small widths and two sampling visits, for the main job on the `small` world: the latent
    /// width equals the world's feature width so HM latents add directly; d_state 8; anchored
    /// waypoints with the trajectory terms weighted 30; HMF and EMF gap 999 (t = 999, then 0)
    /// with the respaced posterior; and forecast training (docs/unihand.md): egomotion and
    /// displacements at unit scale, every row trained at one of the sampler's visits, the HMF
    /// conditioned on EMF's sampled forecast, and the t = 0 visit trained on the sampler's own
    /// state. One epoch over every training window.
    pub fn quick(feat_dim: usize) -> Self {
        UniHandConfig {
            preset: "quick".into(),
            latent: feat_dim,
            emf_layers: 2,
            hmf_layers: 2,
            d_state: 8,
            decoder_hidden: vec![64, 32],
            hmf_gap: 999,
            recipe: TrainingRecipe {
                loss: LossWeights {
                    trajectory: 30.0,
                    ..LossWeights::default()
                },
                lr: 1e-3,
                batch_size: 128,
                epochs: 1,
                max_windows_per_epoch: None,
                ..Self::paper(feat_dim).recipe
            },
            ablation: AblationSwitches {
                respaced_sampling: true,
                anchored_waypoints: true,
                egomotion_scale: Some(10.0),
                displacement_scale: Some(10.0),
                forecast_fraction: 1.0,
                visit_training: true,
                sampled_motion: true,
                rollout_training: true,
                ..AblationSwitches::public()
            },
            ..Self::paper(feat_dim)
        }
    }

    /// Whether a checkpoint of `other` fits this model: everything but the sampling and
    /// training-schedule settings (gaps, epochs, windows per epoch) must agree.
    pub fn architecture_matches(&self, other: &UniHandConfig) -> bool {
        let norm = |c: &UniHandConfig| {
            let mut c = c.clone();
            (c.hmf_gap, c.emf_gap) = (0, 0);
            c.recipe.epochs = 0;
            c.recipe.max_windows_per_epoch = None;
            c.ablation.respaced_sampling = false;
            c
        };
        norm(self) == norm(other)
    }

    pub fn seq_len(&self) -> usize {
        self.window.len()
    }
    /// Width inside the egomotion-aware Mamba: HM latents concatenated with EM latents.
    pub fn eam_width(&self) -> usize {
        2 * self.latent
    }
    /// Input width of the waypoint encoder: (coords, valid), or anchored (coords - anchor,
    /// valid, anchor).
    pub fn waypoint_input(&self) -> usize {
        if self.ablation.anchored_waypoints {
            2 * self.coords + 1
        } else {
            self.coords + 1
        }
    }
    /// Input width of VL-fusion: visual + waypoint features, target indicator, task text.
    pub fn fusion_input(&self) -> usize {
        2 * self.latent + self.targets + self.text_dim.unwrap_or(0)
    }
    /// Whether the structure-aware Transformer has a cross-attention.
    pub fn structure_attention(&self) -> bool {
        self.cross_attention || self.voxel.is_some()
    }
}

impl AblationSwitches {
    /// Every switch in the public form: EMF on, visual input on, nothing else.
    pub fn public() -> Self {
        AblationSwitches {
            use_emf: true,
            visual_input: true,
            respaced_sampling: false,
            anchored_waypoints: false,
            egomotion_scale: None,
            displacement_scale: None,
            forecast_fraction: 0.0,
            visit_training: false,
            sampled_motion: false,
            rollout_training: false,
        }
    }
}

// defaults of fields added after the first checkpoints (older config.json files lack them)
fn default_visual_input() -> bool {
    true
}
/// 2D waypoints on the canvas.
fn default_coords() -> usize {
    2
}
/// A flattened 3x3 homography.
fn default_egomotion_dim() -> usize {
    9
}
fn default_task_tokens() -> usize {
    4
}

/// EMF denoiser: plain Mamba over EM tokens, predicting x0.
#[derive(Debug)]
pub struct EmfDenoiser {
    input: TokenInput,
    mamba: Mamba,
    out: precision::Linear,
}

/// The egomotion row of no motion: the flattened 3x3 identity (9) or [I | 0] (12).
fn identity_motion(dim: usize, device: tch::Device) -> Tensor {
    let cols = if dim == 12 { 4 } else { 3 };
    let v: Vec<f32> = (0..dim)
        .map(|k| if k % cols == k / cols { 1.0 } else { 0.0 })
        .collect();
    Tensor::from_slice(&v).to_device(device)
}

/// HMF denoiser: egomotion-aware Mamba (EM latents concatenated before every layer), then the
/// structure-aware Transformer (cross-attention to voxel patches when there are any), then the
/// task-aware Transformer (cross-attention to the task text; only when an instruction is
/// given), predicting x0 of the HM tokens.
#[derive(Debug)]
pub struct HmfDenoiser {
    input: TokenInput,
    eam: Mamba,
    ln: nn::LayerNorm,
    stage: TransformerStage,
    task_stage: Option<TransformerStage>,
    out: precision::Linear,
    latent: i64,
}

/// The part-2 inputs of a batch; every field is optional and must match the config.
#[derive(Debug, Default)]
pub struct Conditions {
    /// [B, e] one-hot target indicator.
    pub target: Option<Tensor>,
    /// [B, text_dim] task-instruction embeddings.
    pub text: Option<Tensor>,
    /// [B, 1, G, G, G] voxel occupancy of the fused past point clouds.
    pub voxels: Option<Tensor>,
    /// [B, N_f] future interaction states (0 separated, 1 contact), training labels.
    pub future_contact: Option<Tensor>,
}

impl Conditions {
    /// Rows `idx` of every present tensor.
    pub fn select(&self, idx: &Tensor) -> Conditions {
        let f = |t: &Option<Tensor>| t.as_ref().map(|t| t.index_select(0, idx));
        Conditions {
            target: f(&self.target),
            text: f(&self.text),
            voxels: f(&self.voxels),
            future_contact: f(&self.future_contact),
        }
    }
    pub fn shallow_clone(&self) -> Conditions {
        self.to_device_of(None)
    }

    /// Every present tensor on `device`.
    pub fn to_device(&self, device: Device) -> Conditions {
        self.to_device_of(Some(device))
    }

    fn to_device_of(&self, device: Option<Device>) -> Conditions {
        let f = |t: &Option<Tensor>| {
            t.as_ref().map(|t| match device {
                Some(d) => t.to_device(d),
                None => t.shallow_clone(),
            })
        };
        Conditions {
            target: f(&self.target),
            text: f(&self.text),
            voxels: f(&self.voxels),
            future_contact: f(&self.future_contact),
        }
    }
}

/// The cross-attention contexts of one batch.
struct Contexts {
    voxel_patches: Option<Tensor>,
    task: Option<Tensor>,
}

/// Uni-Hand.
#[derive(Debug)]
pub struct UniHand {
    pub cfg: UniHandConfig,
    pub schedule: Schedule,
    egomotion_encoder: nn::Sequential,
    visual_adapter: precision::Linear,
    waypoint_encoder: nn::Sequential,
    fusion: nn::Sequential,
    emf: EmfDenoiser,
    hmf: HmfDenoiser,
    decoder: nn::Sequential,
    voxel_encoder: Option<VoxelEncoder>,
    task_projection: Option<precision::Linear>,
    contact_decoder: Option<nn::Sequential>,
    device: Device,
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
    /// The universal inputs: target indicator, task text, voxels, contact labels.
    pub conditions: Conditions,
}

impl WindowBatch {
    /// Rows `idx` of every tensor.
    pub fn select(&self, idx: &Tensor) -> WindowBatch {
        WindowBatch {
            past_waypoints: self.past_waypoints.index_select(0, idx),
            egomotion: self.egomotion.index_select(0, idx),
            visual: self.visual.index_select(0, idx),
            future_waypoints: self.future_waypoints.index_select(0, idx),
            future_valid: self.future_valid.index_select(0, idx),
            conditions: self.conditions.select(idx),
        }
    }

    /// Every tensor on `device` (a batch goes to the model's device where it meets the model).
    pub fn to_device(&self, device: Device) -> WindowBatch {
        WindowBatch {
            past_waypoints: self.past_waypoints.to_device(device),
            egomotion: self.egomotion.to_device(device),
            visual: self.visual.to_device(device),
            future_waypoints: self.future_waypoints.to_device(device),
            future_valid: self.future_valid.to_device(device),
            conditions: self.conditions.to_device(device),
        }
    }
}

/// What sampling returns.
#[derive(Debug)]
pub struct Forecast {
    /// [B, N_f, 2] future waypoints on the canvas.
    pub waypoints: Tensor,
    /// [B, L, f] denoised HM latents (past + future tokens).
    pub hm_latents: Tensor,
    /// [B, N_f] predicted contact probabilities (with the interaction-state decoder).
    pub contact: Option<Tensor>,
}

impl UniHand {
    pub fn new(p: &nn::Path, cfg: &UniHandConfig) -> Self {
        let d = cfg.latent;
        let l = cfg.seq_len();
        let mut dec = vec![d];
        dec.extend(&cfg.decoder_hidden);
        let mut contact = dec.clone();
        dec.push(cfg.coords);
        contact.push(1);
        let mc = |width: usize, layers: usize| MambaConfig {
            d_state: cfg.d_state,
            ..MambaConfig::new(width, layers)
        };
        UniHand {
            cfg: cfg.clone(),
            schedule: Schedule::sqrt_spaced(cfg.diffusion_steps),
            egomotion_encoder: mlp(p / "egomotion_encoder", &[cfg.egomotion_dim, d, d]),
            visual_adapter: precision::linear_layer(
                p / "visual_adapter",
                cfg.feat_dim as i64,
                d as i64,
                Default::default(),
            ),
            waypoint_encoder: mlp(p / "waypoint_encoder", &[cfg.waypoint_input(), d, d]),
            fusion: mlp(p / "vl_fusion", &[cfg.fusion_input(), d, d]),
            emf: EmfDenoiser {
                input: TokenInput::new(p / "emf" / "input", d, l),
                mamba: Mamba::new(&(p / "emf" / "mamba"), &mc(d, cfg.emf_layers)),
                out: precision::linear_layer(
                    p / "emf" / "out",
                    d as i64,
                    d as i64,
                    Default::default(),
                ),
            },
            hmf: HmfDenoiser {
                input: TokenInput::new(p / "hmf" / "input", d, l),
                eam: Mamba::new(&(p / "hmf" / "eam"), &mc(cfg.eam_width(), cfg.hmf_layers)),
                ln: nn::layer_norm(p / "hmf" / "ln", vec![d as i64], Default::default()),
                stage: TransformerStage::new(
                    p / "hmf" / "stage",
                    d,
                    cfg.heads,
                    cfg.mlp_ratio,
                    cfg.dropout,
                    cfg.structure_attention(),
                ),
                task_stage: cfg.text_dim.map(|_| {
                    TransformerStage::new(
                        p / "hmf" / "task_stage",
                        d,
                        cfg.heads,
                        cfg.mlp_ratio,
                        cfg.dropout,
                        true,
                    )
                }),
                out: precision::linear_layer(
                    p / "hmf" / "out",
                    d as i64,
                    d as i64,
                    Default::default(),
                ),
                latent: d as i64,
            },
            // anchored: the displacement head starts near zero, so an untrained model holds the
            // last position instead of starting metres away from it
            decoder: if cfg.ablation.anchored_waypoints {
                mlp_zero_last(p / "trajectory_decoder", &dec)
            } else {
                mlp(p / "trajectory_decoder", &dec)
            },
            voxel_encoder: cfg
                .voxel
                .as_ref()
                .map(|v| VoxelEncoder::new(p / "voxel_encoder", v, d)),
            task_projection: cfg.text_dim.map(|t| {
                precision::linear_layer(
                    p / "task_projection",
                    t as i64,
                    (cfg.task_tokens * d) as i64,
                    Default::default(),
                )
            }),
            contact_decoder: cfg
                .contact
                .then(|| mlp(p / "interaction_decoder", &contact)),
            device: p.device(),
        }
    }

    /// Where the parameters live; batches are moved here where they meet the model.
    pub fn device(&self) -> Device {
        self.device
    }

    /// Whether a variable belongs to a denoiser (no weight decay, as the public code).
    pub fn is_denoiser_param(name: &str) -> bool {
        name.starts_with("emf.") || name.starts_with("hmf.")
    }

    /// EM latents of egomotion rows [B, L, 9 | 12].
    pub fn encode_egomotion(&self, h: &Tensor) -> Tensor {
        let x = match self.cfg.ablation.egomotion_scale {
            None => h.shallow_clone(),
            Some(s) => (h - identity_motion(self.cfg.egomotion_dim, h.device())) * s,
        };
        self.egomotion_encoder.forward(&x)
    }

    /// The anchor of a window: its last past waypoint [B, 2] (after the backward fill: the
    /// latest observed position at or before the window's end).
    pub fn anchor(&self, past_waypoints: &Tensor) -> Tensor {
        past_waypoints
            .select(1, self.cfg.window.n_past as i64 - 1)
            .narrow(-1, 0, self.cfg.coords as i64)
    }

    /// Checks the part-2 inputs against the config, naming the field.
    pub fn check_conditions(&self, c: &Conditions, batch: i64) -> Result<(), String> {
        let want = |name: &str,
                    t: &Option<Tensor>,
                    shape: Option<Vec<i64>>|
         -> Result<(), String> {
            match (t, shape) {
                (None, None) => Ok(()),
                (Some(_), None) => Err(format!("conditions.{name} given but the config has none")),
                (None, Some(s)) => Err(format!(
                    "conditions.{name} missing: the config expects shape {s:?}"
                )),
                (Some(t), Some(s)) if t.size() != s => Err(format!(
                    "conditions.{name} has shape {:?}, the config expects {s:?}",
                    t.size()
                )),
                _ => Ok(()),
            }
        };
        want(
            "target",
            &c.target,
            (self.cfg.targets > 0).then(|| vec![batch, self.cfg.targets as i64]),
        )?;
        if let (Some(t), Some(d)) = (&c.text, self.cfg.text_dim) {
            if t.size() != vec![batch, d as i64] {
                return Err(format!(
                    "conditions.text has shape {:?}, the config expects {:?}",
                    t.size(),
                    [batch, d as i64]
                ));
            }
        } else if c.text.is_some() {
            return Err("conditions.text given but the config has no text_dim".into());
        }
        let g = self.cfg.voxel.as_ref().map(|v| v.grid as i64);
        want("voxels", &c.voxels, g.map(|g| vec![batch, 1, g, g, g]))
    }

    fn contexts(&self, c: &Conditions) -> Contexts {
        Contexts {
            voxel_patches: self
                .voxel_encoder
                .as_ref()
                .zip(c.voxels.as_ref())
                .map(|(e, v)| e.forward(v)),
            task: self
                .task_projection
                .as_ref()
                .zip(c.text.as_ref())
                .map(|(p, t)| {
                    p.forward(t).view([
                        t.size()[0],
                        self.cfg.task_tokens as i64,
                        self.cfg.latent as i64,
                    ])
                }),
        }
    }

    /// VL-fusion: HM latents of (visual features, waypoints with validity, target indicator,
    /// task text) tokens; indicator and text are tiled over time.
    pub fn encode_hand(
        &self,
        visual: &Tensor,
        waypoints: &Tensor,
        anchor: &Tensor,
        cond: &Conditions,
    ) -> Tensor {
        let (c, len) = (self.cfg.coords as i64, waypoints.size()[1]);
        let wp = if self.cfg.ablation.anchored_waypoints {
            let a = anchor.unsqueeze(1).expand([-1, len, c], false);
            let d = (waypoints.narrow(-1, 0, c) - &a)
                * self.cfg.ablation.displacement_scale.unwrap_or(1.0);
            Tensor::cat(&[d, waypoints.narrow(-1, c, 1), a], -1)
        } else {
            waypoints.shallow_clone()
        };
        let w = self.waypoint_encoder.forward(&wp);
        let v = if self.cfg.ablation.visual_input {
            self.visual_adapter.forward(visual)
        } else {
            w.zeros_like()
        };
        let mut parts = vec![v, w];
        let tile = |t: &Tensor| t.unsqueeze(1).expand([-1, len, -1], false);
        if self.cfg.targets > 0 {
            parts.push(cond.target.as_ref().map(tile).unwrap_or_else(|| {
                Tensor::zeros(
                    [visual.size()[0], len, self.cfg.targets as i64],
                    (Kind::Float, visual.device()),
                )
            }));
        }
        if let Some(td) = self.cfg.text_dim {
            // no instruction: zeros (and the task-aware Transformer is skipped)
            parts.push(cond.text.as_ref().map(tile).unwrap_or_else(|| {
                Tensor::zeros(
                    [visual.size()[0], len, td as i64],
                    (Kind::Float, visual.device()),
                )
            }));
        }
        self.fusion.forward(&Tensor::cat(&parts, -1))
    }

    /// Interaction states of future HM latents [B, N_f, f] -> [B, N_f] probabilities.
    pub fn interaction_states(&self, hm_future: &Tensor) -> Option<Tensor> {
        self.contact_decoder
            .as_ref()
            .map(|d| d.forward(hm_future).squeeze_dim(-1).sigmoid())
    }

    /// Waypoints of HM latents [B, T, f] -> [B, T, 2] (plus the anchor when anchored).
    pub fn decode(&self, hm: &Tensor, anchor: &Tensor) -> Tensor {
        let out = self.decoder.forward(hm);
        if self.cfg.ablation.anchored_waypoints {
            out / self.cfg.ablation.displacement_scale.unwrap_or(1.0) + anchor.unsqueeze(1)
        } else {
            out
        }
    }

    /// The EMF denoiser's x0 prediction of EM tokens `x` at scaled timesteps `ts`.
    fn emf_x0(&self, x: &Tensor, ts: &Tensor) -> Tensor {
        self.emf
            .out
            .forward(&self.emf.mamba.forward(&self.emf.input.forward(x, ts)))
    }

    /// The HMF denoiser's x0 prediction of HM tokens `x` at scaled timesteps `ts`, for tokens
    /// `from..` [B, L - from, f] (every token still conditions them), with the EM latents
    /// (past clean + future predicted) in every egomotion-aware layer given as their
    /// [`motion_terms`](Self::motion_terms).
    fn hmf_x0(
        &self,
        x: &Tensor,
        ts: &Tensor,
        motion: &MotionTerms,
        ctx: &Contexts,
        train: bool,
        from: i64,
    ) -> Tensor {
        let h = self.hmf.input.forward(x, ts);
        let h = self.hmf.ln.forward(&self.hmf.eam.forward_kept(&h, motion));
        let voxels = ctx.voxel_patches.as_ref();
        let h = match (&self.hmf.task_stage, &ctx.task) {
            (Some(tat), Some(task)) => {
                let h = self.hmf.stage.forward(&h, voxels, train);
                tat.forward_queries(&h, from, Some(task), train)
            }
            _ => self.hmf.stage.forward_queries(&h, from, voxels, train),
        };
        self.hmf.out.forward(&h)
    }

    /// The EM latents' share of the HMF's egomotion-aware layers, once per batch.
    fn motion_terms(&self, motion: &Tensor) -> MotionTerms {
        self.hmf.eam.motion_terms(motion, self.hmf.latent)
    }

    fn masks(&self, b: i64, device: tch::Device) -> (Tensor, Tensor) {
        let (np, nf) = (
            self.cfg.window.n_past as i64,
            self.cfg.window.n_future as i64,
        );
        let future = Tensor::cat(
            &[
                Tensor::zeros([b, np], (Kind::Float, device)),
                Tensor::ones([b, nf], (Kind::Float, device)),
            ],
            1,
        );
        (future.ones_like() - &future, future)
    }

    /// Future motion condition: EMF's prediction, or (ablation) the last past EM latent held.
    fn motion_condition(&self, em_past_clean: &Tensor, em_pred: &Tensor) -> Tensor {
        let np = self.cfg.window.n_past as i64;
        let nf = self.cfg.window.n_future as i64;
        let future = if self.cfg.ablation.use_emf {
            em_pred.narrow(1, np, nf)
        } else {
            em_past_clean
                .narrow(1, np - 1, 1)
                .expand([-1, nf, -1], false)
        };
        Tensor::cat(&[em_past_clean.narrow(1, 0, np), future], 1)
    }

    /// One training step's loss (Eq. of the public code): HM x0 MSE + tT + trajectory SSE +
    /// 0.2 regularisation on decoded clean latents + 0.01 angle, plus 5e-4 of the EM terms.
    /// `t` are the sampled timesteps, `weights` their importance weights. Returns (total loss,
    /// per-sample HM loss for the loss-aware sampler).
    pub fn training_loss(
        &self,
        b: &WindowBatch,
        t: &Tensor,
        weights: &Tensor,
        train: bool,
    ) -> (Tensor, Tensor) {
        let bs = b.visual.size()[0];
        let dev = b.visual.device();
        let s = &self.schedule;
        let sigma0 = s.sqrt_one_minus_alphas_cumprod[0] as f32 as f64;
        let ts = s.scale_timesteps(t);
        let (_, future_mask) = self.masks(bs, dev);
        let np = self.cfg.window.n_past as i64;
        // EMF branch
        let em0 = self.encode_egomotion(&b.egomotion);
        let em_p = &em0 + em0.randn_like() * sigma0;
        let em_t = s.q_sample(&em_p, t, &em_p.randn_like(), Some(&future_mask));
        let em_hat = self.emf_x0(&em_t, &ts);
        let ones = future_mask.ones_like();
        let em_loss =
            (s.x0_mse(&em0, &em_p, &em_hat, t, &ones) + s.t_t_loss(&em_p)).mean(Kind::Float);
        // HMF branch
        let fut3 = Tensor::cat(
            &[
                b.future_waypoints.shallow_clone(),
                b.future_valid.unsqueeze(-1),
            ],
            -1,
        );
        let wp3 = Tensor::cat(&[b.past_waypoints.shallow_clone(), fut3], 1);
        let anchor = self.anchor(&b.past_waypoints);
        let hm0 = self.encode_hand(&b.visual, &wp3, &anchor, &b.conditions);
        let ctx = self.contexts(&b.conditions);
        let hm_p = &hm0 + hm0.randn_like() * sigma0;
        // the regulariser (decoder on clean latents) always trains the encoders
        let hm_clean = hm0.shallow_clone();
        let hm_t = s.q_sample(&hm_p, t, &hm_p.randn_like(), Some(&future_mask));
        let motion = if self.cfg.ablation.sampled_motion {
            // the future motion the HMF will see at inference: EMF's own sampled forecast
            let nf = self.cfg.window.n_future as i64;
            let em_sampled = self.sample_emf(&em0.narrow(1, 0, np), &|_| {
                Tensor::randn([bs, nf, self.cfg.latent as i64], (Kind::Float, dev))
            });
            self.motion_condition(&em0, &em_sampled)
        } else {
            self.motion_condition(&em0, &em_hat)
        };
        let hm_t = if self.cfg.ablation.rollout_training {
            // rows at the sampler's last visit (t = 0 when the gap divides T - 1) start from the
            // sampler's own state there: every earlier visit run (no gradient) from noise, as at
            // inference, instead of the noised true latents
            let visits = s.gap_indices(self.cfg.hmf_gap);
            let last = *visits.last().expect("at least one visit");
            let nf = self.cfg.window.n_future as i64;
            let anchor_tokens = Tensor::cat(
                &[
                    hm0.narrow(1, 0, np),
                    Tensor::zeros([bs, nf, self.cfg.latent as i64], (Kind::Float, dev)),
                ],
                1,
            );
            let chain = tch::no_grad(|| {
                let start = Tensor::cat(
                    &[
                        hm0.narrow(1, 0, np),
                        Tensor::randn([bs, nf, self.cfg.latent as i64], (Kind::Float, dev)),
                    ],
                    1,
                );
                self.hmf_visits(
                    start,
                    &anchor_tokens,
                    &motion,
                    &ctx,
                    &visits[..visits.len() - 1],
                    &|_| Tensor::randn([bs, nf, self.cfg.latent as i64], (Kind::Float, dev)),
                )
            });
            chain.where_self(&t.eq(last).view([-1, 1, 1]), &hm_t)
        } else {
            hm_t
        };
        let once = MotionTerms::Concatenated {
            motion: motion.shallow_clone(),
            keep: self.hmf.latent,
        };
        let hm_hat = self.hmf_x0(&hm_t, &ts, &once, &ctx, train, 0);
        let mask_valid = Tensor::cat(
            &[
                b.past_waypoints.select(-1, self.cfg.coords as i64),
                b.future_valid.shallow_clone(),
            ],
            1,
        );
        let mask_unobserved = &mask_valid * &future_mask;
        let mse = s.x0_mse(&hm0, &hm_p, &hm_hat, t, &mask_valid);
        let tt = s.t_t_loss(&hm_p);
        let gt = Tensor::cat(
            &[
                b.past_waypoints.narrow(-1, 0, self.cfg.coords as i64),
                b.future_waypoints.shallow_clone(),
            ],
            1,
        );
        // interaction BCE on the future tokens (labels masked by validity, as the public code)
        let contact = match (
            self.interaction_states(&hm_hat.narrow(1, np, self.cfg.window.n_future as i64)),
            &b.conditions.future_contact,
        ) {
            (Some(p), Some(y)) => Some(crate::losses::contact_bce(
                &(p * &b.future_valid),
                &(y * &b.future_valid),
            )),
            _ => None,
        };
        let terms = total_loss(
            &self.decode(&hm_hat, &anchor),
            &self.decode(&hm_clean, &anchor),
            &gt,
            &mask_valid,
            &mask_unobserved,
            &mse,
            &tt,
            weights,
            contact.as_ref(),
            &self.cfg.recipe.loss,
        );
        (
            terms.total + em_loss * self.cfg.recipe.em_loss_weight,
            terms.per_sample.detach(),
        )
    }

    /// Samples future waypoints and denoised HM latents. `noise(branch, visit)` returns the
    /// [B, N_f, f] noise of a visit (visit 0 = the initial future tokens), so a window's output
    /// does not depend on batching. Only frames <= the window end enter: past homographies,
    /// past waypoints, past visual features.
    pub fn sample(
        &self,
        past_waypoints: &Tensor,
        past_egomotion: &Tensor,
        past_visual: &Tensor,
        noise: &dyn Fn(DiffusionBranch, usize) -> Tensor,
    ) -> Forecast {
        self.sample_with(
            past_waypoints,
            past_egomotion,
            past_visual,
            &Conditions::default(),
            noise,
        )
    }

    /// [`sample`](Self::sample) with part-2 inputs (target indicator, task text, voxels).
    pub fn sample_with(
        &self,
        past_waypoints: &Tensor,
        past_egomotion: &Tensor,
        past_visual: &Tensor,
        cond: &Conditions,
        noise: &dyn Fn(DiffusionBranch, usize) -> Tensor,
    ) -> Forecast {
        // every visit meets the same parameters: at bf16, cast each weight once
        common::precision::with_frozen_weights(|| {
            self.sample_frozen(past_waypoints, past_egomotion, past_visual, cond, noise)
        })
    }

    fn sample_frozen(
        &self,
        past_waypoints: &Tensor,
        past_egomotion: &Tensor,
        past_visual: &Tensor,
        cond: &Conditions,
        noise: &dyn Fn(DiffusionBranch, usize) -> Tensor,
    ) -> Forecast {
        let bs = past_waypoints.size()[0];
        let dev = past_waypoints.device();
        let (np, nf) = (
            self.cfg.window.n_past as i64,
            self.cfg.window.n_future as i64,
        );
        let d = self.cfg.latent as i64;
        let zeros_f = Tensor::zeros([bs, nf, d], (Kind::Float, dev));
        // EMF: past EM latents anchored, future from noise.
        let em_past = self.encode_egomotion(past_egomotion);
        let em = self.sample_emf(&em_past, &|k| noise(DiffusionBranch::Emf, k));
        let em_anchor = Tensor::cat(&[em_past, zeros_f.shallow_clone()], 1);
        let motion = self.motion_condition(&em_anchor, &em);
        // HMF: past HM latents anchored.
        let anchor = self.anchor(past_waypoints);
        let hm_past = self.encode_hand(past_visual, past_waypoints, &anchor, cond);
        let ctx = self.contexts(cond);
        let hm_anchor = Tensor::cat(&[hm_past.shallow_clone(), zeros_f], 1);
        let hm = Tensor::cat(&[hm_past, noise(DiffusionBranch::Hmf, 0)], 1);
        let visits = self.schedule.gap_indices(self.cfg.hmf_gap);
        let hm = self.hmf_visits(hm, &hm_anchor, &motion, &ctx, &visits, &|k| {
            noise(DiffusionBranch::Hmf, k + 1)
        });
        let waypoints = self.decode(&hm.narrow(1, np, nf), &anchor);
        let contact = self.interaction_states(&hm.narrow(1, np, nf));
        Forecast {
            waypoints,
            hm_latents: hm,
            contact,
        }
    }

    /// EMF sampling with the step rule: past EM latents [B, N_p, f] anchored, future tokens from
    /// `noise(0)`, one visit per sampled timestep (`noise(k + 1)` its posterior noise). Returns
    /// all L tokens. Without EMF (the ablation) the future tokens are the initial noise, which
    /// [`motion_condition`](Self::motion_condition) then ignores.
    fn sample_emf(&self, em_past: &Tensor, noise: &dyn Fn(usize) -> Tensor) -> Tensor {
        let (bs, dev) = (em_past.size()[0], em_past.device());
        let (np, nf, d) = (
            self.cfg.window.n_past as i64,
            self.cfg.window.n_future as i64,
            self.cfg.latent as i64,
        );
        let s = &self.schedule;
        let (observed, _) = self.masks(bs, dev);
        let em_anchor = Tensor::cat(
            &[
                em_past.shallow_clone(),
                Tensor::zeros([bs, nf, d], (Kind::Float, dev)),
            ],
            1,
        );
        let mut em = Tensor::cat(&[em_past.shallow_clone(), noise(0)], 1);
        if self.cfg.ablation.use_emf {
            let visits = s.gap_indices(self.cfg.emf_gap);
            let (rs, map) = self.posterior_schedule(&visits);
            for (k, &ti) in visits.iter().enumerate() {
                let t = Tensor::full([bs], ti, (Kind::Int64, dev));
                let x0 = self.emf_x0(&em, &s.scale_timesteps(&t));
                let eps = Tensor::cat(
                    &[Tensor::zeros([bs, np, d], (Kind::Float, dev)), noise(k + 1)],
                    1,
                );
                em = rs.p_sample(
                    &x0,
                    &em,
                    &Self::level(&map, ti, bs, dev),
                    &eps,
                    &em_anchor,
                    &observed,
                );
            }
        }
        em
    }

    /// HMF visits of the step rule from state `hm` [B, L, f]: at each visited t the denoiser's
    /// x0, the posterior step (`noise(k)` its noise for visit k), past tokens reset to `anchor`.
    fn hmf_visits(
        &self,
        mut hm: Tensor,
        anchor: &Tensor,
        motion: &Tensor,
        ctx: &Contexts,
        visits: &[i64],
        noise: &dyn Fn(usize) -> Tensor,
    ) -> Tensor {
        let (bs, dev) = (hm.size()[0], hm.device());
        let (np, d) = (self.cfg.window.n_past as i64, self.cfg.latent as i64);
        let s = &self.schedule;
        let (observed, _) = self.masks(bs, dev);
        let (rs, map) = self.posterior_schedule(&s.gap_indices(self.cfg.hmf_gap));
        let terms = self.motion_terms(motion);
        for (k, &ti) in visits.iter().enumerate() {
            let t = Tensor::full([bs], ti, (Kind::Int64, dev));
            // the past tokens' x0 is never read: the posterior step re-anchors them
            let future = self.hmf_x0(&hm, &s.scale_timesteps(&t), &terms, ctx, false, np);
            let x0 = Tensor::cat(&[hm.narrow(1, 0, np), future], 1);
            let eps = Tensor::cat(
                &[Tensor::zeros([bs, np, d], (Kind::Float, dev)), noise(k)],
                1,
            );
            hm = rs.p_sample(
                &x0,
                &hm,
                &Self::level(&map, ti, bs, dev),
                &eps,
                anchor,
                &observed,
            );
        }
        hm
    }

    /// One-shot forecast (a diagnostic, not the public step rule): both denoisers' x0 at
    /// t = T - 1 with the future tokens at the noise mean (zeros), no further visit. It shows
    /// what the denoiser forecasts from the past and the egomotion alone, without the t = 0
    /// visit a model trained only at t = T - 1 has never seen. Returns waypoints [B, N_f, 2],
    /// the future HM x0 [B, N_f, f] and the future EM latents it conditioned on [B, N_f, f].
    pub fn forecast_x0(
        &self,
        past_waypoints: &Tensor,
        past_egomotion: &Tensor,
        past_visual: &Tensor,
        cond: &Conditions,
    ) -> (Tensor, Tensor, Tensor) {
        let (bs, dev) = (past_waypoints.size()[0], past_waypoints.device());
        let (np, nf, d) = (
            self.cfg.window.n_past as i64,
            self.cfg.window.n_future as i64,
            self.cfg.latent as i64,
        );
        let zeros_f = Tensor::zeros([bs, nf, d], (Kind::Float, dev));
        let ts = self.schedule.scale_timesteps(&Tensor::full(
            [bs],
            self.cfg.diffusion_steps as i64 - 1,
            (Kind::Int64, dev),
        ));
        let em_in = Tensor::cat(
            &[
                self.encode_egomotion(past_egomotion),
                zeros_f.shallow_clone(),
            ],
            1,
        );
        let em = if self.cfg.ablation.use_emf {
            self.emf_x0(&em_in, &ts)
        } else {
            em_in.shallow_clone()
        };
        let em_future = self.motion_condition(&em_in, &em).narrow(1, np, nf);
        let (wp, hm) = self.denoise_future(
            past_waypoints,
            past_egomotion,
            past_visual,
            cond,
            &zeros_f,
            &em_future,
            self.cfg.diffusion_steps as i64 - 1,
        );
        (wp, hm, em_future)
    }

    /// A diagnostic: the HMF denoiser's x0 at timestep `t` for given future HM tokens and future
    /// EM latents (past tokens encoded from the inputs). Returns waypoints and the future HM x0.
    pub fn denoise_future(
        &self,
        past_waypoints: &Tensor,
        past_egomotion: &Tensor,
        past_visual: &Tensor,
        cond: &Conditions,
        hm_future: &Tensor,
        em_future: &Tensor,
        t: i64,
    ) -> (Tensor, Tensor) {
        let (bs, dev) = (past_waypoints.size()[0], past_waypoints.device());
        let np = self.cfg.window.n_past as i64;
        let ts = self
            .schedule
            .scale_timesteps(&Tensor::full([bs], t, (Kind::Int64, dev)));
        let motion = Tensor::cat(
            &[
                self.encode_egomotion(past_egomotion),
                em_future.shallow_clone(),
            ],
            1,
        );
        let anchor = self.anchor(past_waypoints);
        let hm_past = self.encode_hand(past_visual, past_waypoints, &anchor, cond);
        let x0 = self.hmf_x0(
            &Tensor::cat(&[hm_past, hm_future.shallow_clone()], 1),
            &ts,
            &self.motion_terms(&motion),
            &self.contexts(cond),
            false,
            np,
        );
        (self.decode(&x0, &anchor), x0)
    }

    /// The schedule whose posterior each visit takes, and the map from its levels to timesteps:
    /// the full schedule (public rule) or the one respaced over the visits.
    fn posterior_schedule(&self, visits: &[i64]) -> (Schedule, Vec<i64>) {
        let s = &self.schedule;
        if self.cfg.ablation.respaced_sampling {
            s.respaced(visits)
        } else {
            (s.clone(), (0..s.num_timesteps() as i64).collect())
        }
    }

    /// The posterior level of visited timestep `ti` (its index in the map), for a batch.
    fn level(map: &[i64], ti: i64, bs: i64, dev: tch::Device) -> Tensor {
        let pk = map
            .iter()
            .position(|&m| m == ti)
            .expect("visited timestep in the map") as i64;
        Tensor::full([bs], pk, (Kind::Int64, dev))
    }

    /// Number of noise tensors a sampling run draws per branch (initial + one per visit).
    pub fn noise_draws(&self, branch: DiffusionBranch) -> usize {
        match branch {
            DiffusionBranch::Emf => 1 + self.schedule.gap_indices(self.cfg.emf_gap).len(),
            DiffusionBranch::Hmf => 1 + self.schedule.gap_indices(self.cfg.hmf_gap).len(),
        }
    }
}

/// The two diffusion branches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DiffusionBranch {
    Emf,
    Hmf,
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::VarStore;

    #[test]
    fn identity_motion_rows() {
        let v = |d| Vec::<f32>::try_from(identity_motion(d, tch::Device::Cpu)).unwrap();
        assert_eq!(v(9), vec![1., 0., 0., 0., 1., 0., 0., 0., 1.]);
        assert_eq!(v(12), vec![1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0.]);
    }

    #[test]
    fn input_scales_default_to_the_public_form_and_act_as_documented() {
        // a config written before the fields existed loads with the public form
        let mut j = serde_json::to_value(UniHandConfig::quick(8)).unwrap();
        for k in [
            "egomotion_scale",
            "displacement_scale",
            "forecast_fraction",
            "visit_training",
            "sampled_motion",
            "rollout_training",
        ] {
            j.as_object_mut().unwrap().remove(k);
        }
        let old: UniHandConfig = serde_json::from_value(j).unwrap();
        assert_eq!(
            (
                old.ablation.egomotion_scale,
                old.ablation.displacement_scale,
                old.ablation.forecast_fraction
            ),
            (None, None, 0.0)
        );
        assert!(
            !old.ablation.visit_training
                && !old.ablation.sampled_motion
                && !old.ablation.rollout_training
        );
        let vs = VarStore::new(tch::Device::Cpu);
        let cfg = UniHandConfig {
            ablation: crate::model::AblationSwitches {
                egomotion_scale: Some(10.0),
                displacement_scale: Some(4.0),
                ..UniHandConfig::quick(8).ablation
            },
            ..UniHandConfig::quick(8)
        };
        let m = UniHand::new(&vs.root(), &cfg);
        // the egomotion encoder sees (E - I) s: the identity motion encodes like zeros would
        let id = identity_motion(9, tch::Device::Cpu).view([1, 1, 9]);
        let enc_id = m.encode_egomotion(&id);
        let raw = m.egomotion_encoder.forward(&id.zeros_like());
        assert!(f64::try_from((enc_id - raw).abs().max()).unwrap() < 1e-6);
        // decode returns anchor + displacement / s
        let hm = Tensor::randn([2, 3, 8], (Kind::Float, tch::Device::Cpu));
        let anchor = Tensor::from_slice(&[0.2f32, 0.4, 0.6, 0.8]).view([2, 2]);
        let want = m.decoder.forward(&hm) / 4.0 + anchor.unsqueeze(1);
        assert!(f64::try_from((m.decode(&hm, &anchor) - want).abs().max()).unwrap() < 1e-6);
    }

    /// The HMF's x0 in the reference form: every channel of the egomotion-aware Mamba and
    /// every token through the Transformer stages, narrowed at the end.
    fn reference_hmf_x0(
        m: &UniHand,
        x: &Tensor,
        ts: &Tensor,
        motion: &Tensor,
        ctx: &Contexts,
    ) -> Tensor {
        let h = m.hmf.input.forward(x, ts);
        let h = m
            .hmf
            .eam
            .forward_with_motion(&h, motion, m.hmf.latent)
            .narrow(-1, 0, m.hmf.latent);
        let mut h = m
            .hmf
            .stage
            .forward(&m.hmf.ln.forward(&h), ctx.voxel_patches.as_ref(), false);
        if let (Some(tat), Some(task)) = (&m.hmf.task_stage, &ctx.task) {
            h = tat.forward(&h, Some(task), false);
        }
        m.hmf.out.forward(&h)
    }

    #[test]
    fn the_sampling_form_of_the_hmf_equals_the_reference_form() {
        tch::manual_seed(3);
        let dev = tch::Device::Cpu;
        for text in [None, Some(6)] {
            let vs = VarStore::new(dev);
            let cfg = UniHandConfig {
                text_dim: text,
                ..UniHandConfig::quick(16)
            };
            let m = UniHand::new(&vs.root(), &cfg);
            let (b, l, np) = (5, cfg.seq_len() as i64, cfg.window.n_past as i64);
            let x = Tensor::randn([b, l, 16], (Kind::Float, dev));
            let motion = Tensor::randn([b, l, 16], (Kind::Float, dev));
            let ts = Tensor::from_slice(&[0i64, 3, 500, 999, 7]).to_kind(Kind::Float);
            let cond = Conditions {
                text: text.map(|t| Tensor::randn([b, t as i64], (Kind::Float, dev))),
                ..Default::default()
            };
            let ctx = m.contexts(&cond);
            let want = tch::no_grad(|| reference_hmf_x0(&m, &x, &ts, &motion, &ctx));
            let terms = [
                m.motion_terms(&motion),
                MotionTerms::Concatenated {
                    motion: motion.shallow_clone(),
                    keep: 16,
                },
            ];
            for (from, terms) in [0, np]
                .into_iter()
                .flat_map(|f| terms.iter().map(move |t| (f, t)))
            {
                let got = tch::no_grad(|| m.hmf_x0(&x, &ts, terms, &ctx, false, from));
                let want = want.narrow(1, from, l - from);
                let d = f64::try_from((got - &want).abs().max()).unwrap();
                let scale = f64::try_from(want.abs().max()).unwrap();
                // float32 sums in another order: relative differences of a few 1e-6
                assert!(
                    d <= 1e-5 * scale.max(1.0),
                    "text {text:?}, tokens {from}..: differs by {d} (largest value {scale})"
                );
            }
        }
    }
}
