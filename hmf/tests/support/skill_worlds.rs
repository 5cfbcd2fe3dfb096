//! Skill worlds: small synthetic window sets, each built so that only one part of
//! Uni-Hand can solve it (docs/universal.md gives the equations). Every parameter is a field of
//! [`SkillWorldConfig`], fixed before any model was trained; the draws come from ChaCha8 seeded
//! by (world, seed), so a set is identical on every machine.
//!
//! - `obstacle` (3D): the hand rests, then moves straight ahead and bends around a box on one
//!   side of its path; the side is visible only in the voxelised point clouds.
//! - `instruction` (2D): the hand rests, then moves to the goal of the task instruction; nothing
//!   but the instruction tells the goal.
//! - `joints` (2D): wrist, thumb and index tip rest, then the grasp closes in a joint-specific
//!   way; only the target indicator tells which joint a window is.
//!
//! The pasts are at rest: at these training sizes the small model does not learn to extrapolate
//! a past velocity (measured while building these worlds), and each world is meant to test one
//! part, not that.
//! - `contact` (2D): the hand approaches an object (touching it when within `contact_radius`)
//!   or carries it to a release point; the distance, the speed and whether the hand holds are in
//!   the visual features, so the timing of contact and separation follows from the inputs.

// included by the skill tests and by examples/skill_diag.rs, each using a part of it
#![allow(dead_code)]
use hmf::model::{Conditions, WindowBatch};
use hmf::text::{BagOfWords, TextEncoder};
use hmf::voxel::{voxelise, Rigid, VoxelConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};
use tch::Tensor;

/// Every parameter of the skill worlds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SkillWorldConfig {
    pub n_past: usize,
    pub n_future: usize,
    /// Width of the (uninformative unless stated) visual features.
    pub feat_dim: usize,
    /// Detection noise (normalised units in 2D, metres in 3D: the same number).
    pub detection_noise: f64,
    /// Obstacle world: forward speed per step (m), box side (m), box centre ahead / to the side
    /// of the anchor (m), lateral detour at the last future step (m), past clouds fused, points
    /// per box, clutter points per cloud, camera drift per step (m).
    pub speed_m: f64,
    pub box_side_m: f64,
    pub box_ahead_m: f64,
    pub box_side_offset_m: f64,
    pub detour_m: f64,
    pub fused_clouds: usize,
    pub box_points: usize,
    pub clutter_points: usize,
    pub camera_drift_m: f64,
    /// Instruction world: the instructions and their goals; the share of the way covered per
    /// future step; the text embedding width.
    pub instructions: Vec<(String, [f64; 2])>,
    pub approach_per_step: f64,
    pub text_dim: usize,
    /// Joints world: joint names, their offsets from the hand centre, the closing direction of
    /// each joint, closing speed per step.
    pub joints: Vec<(String, [f64; 2], [f64; 2])>,
    pub closing_per_step: f64,
    /// Contact world: contact radius, approach distance range, speed range.
    pub contact_radius: f64,
    pub approach_distance: [f64; 2],
    pub contact_speed: [f64; 2],
}

impl Default for SkillWorldConfig {
    fn default() -> Self {
        let s = |x: &str| x.to_string();
        SkillWorldConfig {
            n_past: 10,
            n_future: 4,
            feat_dim: 8,
            detection_noise: 0.003,
            speed_m: 0.04,
            box_side_m: 0.1,
            box_ahead_m: 0.2,
            box_side_offset_m: 0.12,
            detour_m: 0.15,
            fused_clouds: 3,
            box_points: 150,
            clutter_points: 40,
            camera_drift_m: 0.005,
            instructions: vec![
                (s("pick up the cup"), [0.2, 0.3]),
                (s("open the left drawer"), [0.8, 0.3]),
                (s("turn on the tap"), [0.2, 0.75]),
                (s("put the plate in the rack"), [0.8, 0.75]),
            ],
            approach_per_step: 0.15,
            text_dim: 16,
            joints: vec![
                (s("wrist"), [0.0, 0.05], [0.0, 0.5]),
                (s("thumb"), [-0.03, -0.02], [1.0, -0.3]),
                (s("index"), [0.03, -0.04], [-1.0, 0.3]),
            ],
            closing_per_step: 0.03,
            contact_radius: 0.02,
            approach_distance: [0.04, 0.2],
            contact_speed: [0.03, 0.06],
        }
    }
}

/// One skill world's windows, with what its evaluation needs.
pub struct SkillSet {
    pub batch: WindowBatch,
    /// Instruction world: each window's instruction index.
    pub instruction: Vec<usize>,
    /// Joints world: each window's joint index.
    pub joint: Vec<usize>,
    /// Contact world: whether the hand holds the object at the window's end.
    pub holding: Vec<bool>,
}

/// Rows accumulated before they become tensors.
#[derive(Default)]
struct Rows {
    n: usize,
    past: Vec<f32>,
    ego: Vec<f32>,
    visual: Vec<f32>,
    future: Vec<f32>,
    target: Vec<f32>,
    text: Vec<f32>,
    voxels: Vec<f32>,
    contact: Vec<f32>,
}

impl Rows {
    fn finish(self, cfg: &SkillWorldConfig, coords: usize, ego_dim: usize) -> WindowBatch {
        let n = self.n as i64;
        let (np, nf, l) = (
            cfg.n_past as i64,
            cfg.n_future as i64,
            (cfg.n_past + cfg.n_future) as i64,
        );
        let opt = |v: Vec<f32>, shape: Vec<i64>| {
            (!v.is_empty()).then(|| Tensor::from_slice(&v).view(shape.as_slice()))
        };
        let per_row = |v: &Vec<f32>| v.len() as i64 / n.max(1);
        let g = (per_row(&self.voxels) as f64).cbrt().round() as i64;
        WindowBatch {
            past_waypoints: Tensor::from_slice(&self.past).view([n, np, coords as i64 + 1]),
            egomotion: Tensor::from_slice(&self.ego).view([n, l, ego_dim as i64]),
            visual: Tensor::from_slice(&self.visual).view([n, l, cfg.feat_dim as i64]),
            future_waypoints: Tensor::from_slice(&self.future).view([n, nf, coords as i64]),
            future_valid: Tensor::ones([n, nf], (tch::Kind::Float, tch::Device::Cpu)),
            conditions: Conditions {
                target: opt(self.target.clone(), vec![n, per_row(&self.target)]),
                text: opt(self.text.clone(), vec![n, per_row(&self.text)]),
                voxels: opt(self.voxels, vec![n, 1, g, g, g]),
                future_contact: opt(self.contact, vec![n, nf]),
            },
        }
    }
}

fn rng(world: &str, seed: u64) -> ChaCha8Rng {
    let h = common::hash::fnv1a(world.as_bytes());
    ChaCha8Rng::seed_from_u64(h ^ seed.wrapping_mul(0x9e37_79b9_7f4a_7c15))
}

const IDENTITY_H: [f32; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

/// Uninformative visual features and identity homographies for a 2D row.
fn still_scene(r: &mut Rows, cfg: &SkillWorldConfig, g: &mut ChaCha8Rng) {
    let l = cfg.n_past + cfg.n_future;
    for _ in 0..l {
        r.ego.extend(IDENTITY_H);
        r.visual
            .extend((0..cfg.feat_dim).map(|_| g.gen_range(-1.0f32..1.0)));
    }
}

/// The obstacle world (3D, egomotion rows are 3x4 camera motions to the canvas).
pub fn obstacle(cfg: &SkillWorldConfig, voxel: &VoxelConfig, n: usize, seed: u64) -> SkillSet {
    let mut g = rng("obstacle", seed);
    let noise = Normal::new(0.0, cfg.detection_noise).expect("sd > 0");
    let (np, nf) = (cfg.n_past, cfg.n_future);
    let mut r = Rows::default();
    for _ in 0..n {
        let a = [
            g.gen_range(-0.1..0.1),
            g.gen_range(-0.1..0.1),
            g.gen_range(0.4..0.6),
        ];
        let side = if g.gen_bool(0.5) { 1.0 } else { -1.0 };
        let drift = [
            g.gen_range(-1.0..1.0) * cfg.camera_drift_m,
            g.gen_range(-1.0..1.0) * cfg.camera_drift_m,
            0.0,
        ];
        // camera position of past frame j relative to the canvas (frame 0)
        let cam = |j: usize| [drift[0] * j as f64, drift[1] * j as f64, 0.0];
        for _ in 0..np {
            r.past
                .extend(a.iter().map(|&x| (x + noise.sample(&mut g)) as f32));
            r.past.push(1.0);
        }
        for j in 0..np + nf {
            let c = cam(j.min(np - 1));
            r.ego.extend([
                1.0,
                0.0,
                0.0,
                c[0] as f32,
                0.0,
                1.0,
                0.0,
                c[1] as f32,
                0.0,
                0.0,
                1.0,
                c[2] as f32,
            ]);
            r.visual
                .extend((0..cfg.feat_dim).map(|_| g.gen_range(-1.0f32..1.0)));
        }
        for k in 1..=nf {
            let u = k as f64 / nf as f64;
            r.future.extend(
                [
                    a[0] + cfg.speed_m * k as f64,
                    a[1] - side * cfg.detour_m * u,
                    a[2],
                ]
                .map(|x| x as f32),
            );
        }
        // the box in canvas coordinates, seen by the last past frames in their camera coordinates
        let centre = [
            a[0] + cfg.box_ahead_m,
            a[1] + side * cfg.box_side_offset_m,
            a[2],
        ];
        let h = cfg.box_side_m / 2.0;
        let half = voxel.extent_m() / 2.0;
        let mut clouds: Vec<(Rigid, Vec<[f64; 3]>)> = Vec::new();
        for j in np - cfg.fused_clouds..np {
            let c = cam(j);
            let mut pts = Vec::new();
            for _ in 0..cfg.box_points {
                // a point on a random face of the box
                let face = g.gen_range(0..6);
                let mut q = [g.gen_range(-h..h), g.gen_range(-h..h), g.gen_range(-h..h)];
                q[face / 2] = if face % 2 == 0 { -h } else { h };
                pts.push([
                    centre[0] + q[0] - c[0],
                    centre[1] + q[1] - c[1],
                    centre[2] + q[2] - c[2],
                ]);
            }
            for _ in 0..cfg.clutter_points {
                pts.push([
                    a[0] + g.gen_range(-half..half) - c[0],
                    a[1] + g.gen_range(-half..half) - c[1],
                    a[2] + g.gen_range(-half..half) - c[2],
                ]);
            }
            clouds.push((
                Rigid {
                    t: c,
                    ..Rigid::IDENTITY
                },
                pts,
            ));
        }
        let refs: Vec<(Rigid, &[[f64; 3]])> =
            clouds.iter().map(|(p, v)| (*p, v.as_slice())).collect();
        r.voxels.extend(voxelise(&refs, a, voxel));
        r.n += 1;
    }
    SkillSet {
        batch: r.finish(cfg, 3, 12),
        instruction: vec![],
        joint: vec![],
        holding: vec![],
    }
}

/// The instruction world (2D, task text from the built-in encoder).
pub fn instruction(cfg: &SkillWorldConfig, n: usize, seed: u64) -> SkillSet {
    let mut g = rng("instruction", seed);
    let noise = Normal::new(0.0, cfg.detection_noise).expect("sd > 0");
    let enc = BagOfWords { dim: cfg.text_dim };
    let mut r = Rows::default();
    let mut which = Vec::new();
    for _ in 0..n {
        let i = g.gen_range(0..cfg.instructions.len());
        let (text, goal) = &cfg.instructions[i];
        let s = [g.gen_range(0.35..0.65), g.gen_range(0.35..0.65)];
        for _ in 0..cfg.n_past {
            r.past.extend([
                (s[0] + noise.sample(&mut g)) as f32,
                (s[1] + noise.sample(&mut g)) as f32,
                1.0,
            ]);
        }
        for k in 1..=cfg.n_future {
            let u = cfg.approach_per_step * k as f64;
            r.future.extend([
                (s[0] + (goal[0] - s[0]) * u) as f32,
                (s[1] + (goal[1] - s[1]) * u) as f32,
            ]);
        }
        still_scene(&mut r, cfg, &mut g);
        r.text.extend(
            enc.embed(text)
                .expect("built-in instructions are non-empty"),
        );
        which.push(i);
        r.n += 1;
    }
    SkillSet {
        batch: r.finish(cfg, 2, 9),
        instruction: which,
        joint: vec![],
        holding: vec![],
    }
}

/// Task embeddings of the instruction world's windows with every instruction replaced by the
/// next one (the swap of the text test).
pub fn swapped_text(cfg: &SkillWorldConfig, set: &SkillSet) -> Tensor {
    let enc = BagOfWords { dim: cfg.text_dim };
    let k = cfg.instructions.len();
    let v: Vec<f32> = set
        .instruction
        .iter()
        .flat_map(|&i| {
            enc.embed(&cfg.instructions[(i + 1) % k].0)
                .expect("non-empty")
        })
        .collect();
    Tensor::from_slice(&v).view([set.instruction.len() as i64, cfg.text_dim as i64])
}

/// The joints world (2D): each sample gives one window per joint, next to each other; with
/// `indicators` the one-hot target indicator is filled in.
pub fn joints(cfg: &SkillWorldConfig, n_samples: usize, seed: u64, indicators: bool) -> SkillSet {
    let mut g = rng("joints", seed);
    let noise = Normal::new(0.0, cfg.detection_noise).expect("sd > 0");
    let e = cfg.joints.len();
    let mut r = Rows::default();
    let mut which = Vec::new();
    for _ in 0..n_samples {
        let c0 = [g.gen_range(0.3..0.7), g.gen_range(0.3..0.7)];
        let v = [0.0, 0.0];
        for (j, (_, off, dir)) in cfg.joints.iter().enumerate() {
            for t in 0..cfg.n_past {
                let back = (cfg.n_past - 1 - t) as f64;
                r.past.extend([
                    (c0[0] + off[0] - v[0] * back + noise.sample(&mut g)) as f32,
                    (c0[1] + off[1] - v[1] * back + noise.sample(&mut g)) as f32,
                    1.0,
                ]);
            }
            for k in 1..=cfg.n_future {
                let kf = k as f64;
                r.future.extend([
                    (c0[0] + off[0] + v[0] * kf + dir[0] * cfg.closing_per_step * kf) as f32,
                    (c0[1] + off[1] + v[1] * kf + dir[1] * cfg.closing_per_step * kf) as f32,
                ]);
            }
            still_scene(&mut r, cfg, &mut g);
            if indicators {
                r.target
                    .extend((0..e).map(|k| if k == j { 1.0 } else { 0.0 }));
            }
            which.push(j);
            r.n += 1;
        }
    }
    SkillSet {
        batch: r.finish(cfg, 2, 9),
        instruction: vec![],
        joint: which,
        holding: vec![],
    }
}

/// The contact world (2D, interaction states as labels). The hand rests in the past at distance
/// d to the right of a point, then moves left to it at speed w. The scene shows d and w
/// (visual channels 0 and 1, over their maxima) and whether the hand holds the object (channel
/// 2): the point is the object (contact when within the radius) or, while holding, the release
/// point (separation on arrival).
pub fn contact(cfg: &SkillWorldConfig, n: usize, seed: u64) -> SkillSet {
    let mut g = rng("contact", seed);
    let noise = Normal::new(0.0, cfg.detection_noise).expect("sd > 0");
    let (np, nf) = (cfg.n_past, cfg.n_future);
    let mut r = Rows::default();
    let mut holding = Vec::new();
    for _ in 0..n {
        let hold = g.gen_bool(0.5);
        let o = [g.gen_range(0.2..0.8), g.gen_range(0.2..0.8)];
        // the hand reaches along -x: it rests at o + (d, 0)
        let dir = [1.0, 0.0];
        let d = g.gen_range(cfg.approach_distance[0]..cfg.approach_distance[1]);
        let w = g.gen_range(cfg.contact_speed[0]..cfg.contact_speed[1]);
        // distance to the point (object or release point) at step k from the window's end
        let dist = |k: f64| (d - w * k).max(0.0);
        for _ in 0..np {
            r.past.extend([
                (o[0] + dir[0] * d + noise.sample(&mut g)) as f32,
                (o[1] + dir[1] * d + noise.sample(&mut g)) as f32,
                1.0,
            ]);
        }
        for k in 1..=nf {
            let q = dist(k as f64);
            r.future
                .extend([(o[0] + dir[0] * q) as f32, (o[1] + dir[1] * q) as f32]);
            // approaching: contact once within the radius; holding: released on arrival
            let reached = q <= cfg.contact_radius;
            r.contact.push(if reached != hold { 1.0 } else { 0.0 });
        }
        for _ in 0..np + nf {
            r.ego.extend(IDENTITY_H);
            r.visual.extend([
                (d / cfg.approach_distance[1]) as f32,
                (w / cfg.contact_speed[1]) as f32,
                if hold { 1.0 } else { 0.0 },
            ]);
            r.visual
                .extend((3..cfg.feat_dim).map(|_| g.gen_range(-1.0f32..1.0)));
        }
        holding.push(hold);
        r.n += 1;
    }
    SkillSet {
        batch: r.finish(cfg, 2, 9),
        instruction: vec![],
        joint: vec![],
        holding,
    }
}
