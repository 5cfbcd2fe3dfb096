//! Each universal part of Uni-Hand shown to do its job on a skill world built so that only that
//! part can solve it (tests/support/skill_worlds.rs, docs/universal.md). Every learned behaviour is judged
//! over several training seeds: a seed's gain is the mean paired difference over the validation
//! windows, and the verdict is the t interval of those gains over seeds (testkit::SeedGains), so
//! it does not rest on one training run, whose float32 kernels differ between CPUs. The numbers
//! and the seed-to-seed spread print with `cargo test -p hmf --test universal -- --nocapture`.

use hmf::contact::{median_timing, timing_errors, transition_step};
use hmf::eval::{mean_ci, per_window_errors, MeanCi};
use hmf::model::{Conditions, DiffusionBranch, UniHand, UniHandConfig, WindowBatch};
mod support;
use hmf::voxel::VoxelConfig;
use support::skill_worlds::{self, SkillWorldConfig};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};
use testkit::SeedGains;

/// A small Uni-Hand for the skill worlds (trained in seconds).
fn cfg(world: &SkillWorldConfig) -> UniHandConfig {
    UniHandConfig {
        latent: 32,
        emf_layers: 1,
        hmf_layers: 1,
        d_state: 4,
        decoder_hidden: vec![32, 16],
        hmf_gap: 333,
        dropout: 0.0,
        recipe: hmf::model::TrainingRecipe {
            lr: 3e-3,
            epochs: 24,
            batch_size: 64,
            max_windows_per_epoch: None,
            ..UniHandConfig::quick(world.feat_dim).recipe
        },
        ..UniHandConfig::quick(world.feat_dim)
    }
}

/// Initialisation, training and sampling draw from libtorch's global generator: one test of this
/// file at a time, so every number is the same whatever the test scheduler does (a concurrent
/// test's draws would shift the stream).
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn train(c: &UniHandConfig, data: &WindowBatch, seed: u64) -> (VarStore, UniHand) {
    tch::manual_seed(seed as i64);
    let vs = VarStore::new(Device::Cpu);
    let model = UniHand::new(&vs.root(), c);
    let losses = hmf::train::fit(&model, &vs, data, seed);
    assert!(losses.iter().all(|l| l.is_finite()), "losses {losses:?}");
    (vs, model)
}

/// Training seeds of every skill test; each seed also draws its own sampling noise.
const SEEDS: [u64; 3] = [11, 12, 13];

/// The joints world's seeds: one more, since the wrist's gain is the smallest of all criteria
/// (its motion is the closest to the joints' average, which a model without indicators learns).
const JOINT_SEEDS: [u64; 4] = [11, 12, 13, 14];

/// Samples forecasts of a batch with its conditions (noise from `seed`).
fn forecast(
    model: &UniHand,
    b: &WindowBatch,
    cond: &Conditions,
    seed: u64,
) -> hmf::model::Forecast {
    let np = model.cfg.window.n_past as i64;
    let (n, nf, d) = (
        b.past_waypoints.size()[0],
        model.cfg.window.n_future as i64,
        model.cfg.latent as i64,
    );
    model
        .check_conditions(cond, n)
        .expect("conditions fit the config");
    tch::manual_seed(seed as i64 + 1000);
    let draws: Vec<Vec<Tensor>> = [DiffusionBranch::Emf, DiffusionBranch::Hmf]
        .iter()
        .map(|&br| {
            (0..model.noise_draws(br))
                .map(|_| Tensor::randn([n, nf, d], (Kind::Float, Device::Cpu)))
                .collect()
        })
        .collect();
    let noise = |br: DiffusionBranch, k: usize| draws[br as usize][k].shallow_clone();
    tch::no_grad(|| {
        model.sample_with(
            &b.past_waypoints,
            &b.egomotion.narrow(1, 0, np),
            &b.visual.narrow(1, 0, np),
            cond,
            &noise,
        )
    })
}

fn ade(model: &UniHand, b: &WindowBatch, cond: &Conditions, seed: u64) -> Vec<f64> {
    per_window_errors(
        &forecast(model, b, cond, seed).waypoints,
        &b.future_waypoints,
    )
    .0
}

fn paired(worse: &[f64], better: &[f64]) -> MeanCi {
    mean_ci(
        &worse
            .iter()
            .zip(better)
            .map(|(w, b)| w - b)
            .collect::<Vec<_>>(),
    )
}

/// The seed-level verdict of one comparison: prints it and fails unless it holds.
fn judge(what: &str, gains: Vec<f64>) {
    let g = SeedGains::new(gains);
    println!("  {what}: {g}");
    assert!(
        g.holds(),
        "{what}: the gain over {} training seeds is not above 0: {g}",
        g.gains.len()
    );
}

fn show(name: &str, m: &MeanCi) -> String {
    format!("{name} {:.4} [{:.4}, {:.4}]", m.mean, m.lo, m.hi)
}

#[test]
fn paper_voxel_patches_and_universal_layers() {
    let _one_at_a_time = serial();
    let v = VoxelConfig::paper();
    assert_eq!((v.grid, v.patch_side(), v.patches()), (20, 3, 27));
    let c = UniHandConfig {
        voxel: Some(v),
        text_dim: Some(512),
        targets: 3,
        contact: true,
        recipe: hmf::model::TrainingRecipe {
            batch_size: 2,
            ..UniHandConfig::paper(1024).recipe
        },
        ..UniHandConfig::paper(1024)
    };
    let vs = VarStore::new(Device::Cpu);
    let m = UniHand::new(&vs.root(), &c);
    let b = 2;
    let vars = vs.variables();
    let shape = |k: &str| {
        vars.get(k)
            .map(|t| t.size())
            .unwrap_or_else(|| panic!("no variable {k}"))
    };
    assert_eq!(shape("voxel_encoder.position"), vec![27, 1024]);
    assert_eq!(shape("vl_fusion.0.weight"), vec![1024, 2 * 1024 + 3 + 512]);
    assert_eq!(shape("task_projection.weight"), vec![4 * 1024, 512]);
    assert_eq!(shape("interaction_decoder.2.weight"), vec![1, 64]);
    let cond = Conditions {
        voxels: Some(Tensor::zeros(
            [b, 1, 20, 20, 20],
            (Kind::Float, Device::Cpu),
        )),
        ..Default::default()
    };
    assert!(m
        .check_conditions(&cond, b)
        .unwrap_err()
        .contains("conditions.target missing"));
    let bad = Conditions {
        target: Some(Tensor::zeros([b, 3], (Kind::Float, Device::Cpu))),
        voxels: Some(Tensor::zeros(
            [b, 1, 10, 10, 10],
            (Kind::Float, Device::Cpu),
        )),
        ..Default::default()
    };
    assert!(m
        .check_conditions(&bad, b)
        .unwrap_err()
        .contains("conditions.voxels has shape [2, 1, 10, 10, 10]"));
}

#[test]
fn every_universal_parameter_gets_a_gradient() {
    let _one_at_a_time = serial();
    let w = SkillWorldConfig::default();
    let vox = VoxelConfig::quick();
    let mut set = skill_worlds::obstacle(&w, &vox, 8, 0).batch;
    set.conditions.target = Some(Tensor::eye(8, (Kind::Float, Device::Cpu)).narrow(1, 0, 3));
    set.conditions.text = Some(Tensor::randn(
        [8, w.text_dim as i64],
        (Kind::Float, Device::Cpu),
    ));
    set.conditions.future_contact = Some(Tensor::ones(
        [8, w.n_future as i64],
        (Kind::Float, Device::Cpu),
    ));
    let c = UniHandConfig {
        coords: 3,
        egomotion_dim: 12,
        voxel: Some(vox),
        text_dim: Some(w.text_dim),
        targets: 3,
        contact: true,
        ..cfg(&w)
    };
    let vs = VarStore::new(Device::Cpu);
    let m = UniHand::new(&vs.root(), &c);
    m.check_conditions(&set.conditions, 8).unwrap();
    let t = Tensor::from_slice(&[10i64, 500, 999, 3, 700, 20, 1, 900]);
    let (loss, _) = m.training_loss(
        &set,
        &t,
        &Tensor::ones([8], (Kind::Float, Device::Cpu)),
        true,
    );
    loss.backward();
    let without: Vec<String> = vs
        .variables()
        .into_iter()
        .filter(|(_, v)| {
            !v.grad().defined() || v.grad().abs().sum(Kind::Float).double_value(&[]) == 0.0
        })
        .map(|(k, _)| k)
        .collect();
    assert!(
        without.is_empty(),
        "parameters without gradient: {without:?}"
    );
}

#[test]
fn voxels_see_the_obstacle() {
    let _one_at_a_time = serial();
    let w = SkillWorldConfig::default();
    let vox = VoxelConfig::quick();
    let (train_set, val) = (
        skill_worlds::obstacle(&w, &vox, 1536, 1).batch,
        skill_worlds::obstacle(&w, &vox, 400, 2).batch,
    );
    let c = UniHandConfig {
        coords: 3,
        egomotion_dim: 12,
        voxel: Some(vox),
        ..cfg(&w)
    };
    // the same model trained with no voxel context: what the waypoints and egomotion alone allow
    let blind_set = WindowBatch {
        conditions: Conditions::default(),
        ..train_set.select(&Tensor::arange(
            train_set.past_waypoints.size()[0],
            (Kind::Int64, Device::Cpu),
        ))
    };
    let blind_cfg = UniHandConfig {
        voxel: None,
        ..c.clone()
    };
    let zeroed = Conditions {
        voxels: val.conditions.voxels.as_ref().map(|v| v.zeros_like()),
        ..Default::default()
    };
    let (mut rise, mut over_blind) = (Vec::new(), Vec::new());
    println!(
        "obstacle world (3D, metres, {} validation windows):",
        val.past_waypoints.size()[0]
    );
    for seed in SEEDS {
        let (_vs, m) = train(&c, &train_set, seed);
        let with = ade(&m, &val, &val.conditions, seed);
        let without = ade(&m, &val, &zeroed, seed);
        let (_vs2, blind) = train(&blind_cfg, &blind_set, seed);
        let blind_ade = ade(&blind, &val, &Conditions::default(), seed);
        let (g_zero, g_blind) = (paired(&without, &with), paired(&blind_ade, &with));
        println!(
            "  seed {seed}: {}, voxel context zeroed {}, trained without voxels {}",
            show("ADE", &mean_ci(&with)),
            show("ADE", &mean_ci(&without)),
            show("ADE", &mean_ci(&blind_ade))
        );
        rise.push(g_zero.mean);
        over_blind.push(g_blind.mean);
    }
    judge("ADE rise when the voxels are zeroed", rise);
    judge(
        "gain of the voxel context over a model trained without it",
        over_blind,
    );
}

#[test]
fn the_instruction_decides_the_target() {
    let _one_at_a_time = serial();
    let w = SkillWorldConfig::default();
    let (train_set, val) = (
        skill_worlds::instruction(&w, 1536, 1),
        skill_worlds::instruction(&w, 400, 2),
    );
    let c = UniHandConfig {
        text_dim: Some(w.text_dim),
        ..cfg(&w)
    };
    let swapped = Conditions {
        text: Some(skill_worlds::swapped_text(&w, &val)),
        ..Default::default()
    };
    let mut rise = Vec::new();
    println!(
        "instruction world (2D, {} validation windows):",
        val.batch.past_waypoints.size()[0]
    );
    for seed in SEEDS {
        let (_vs, m) = train(&c, &train_set.batch, seed);
        let with = ade(&m, &val.batch, &val.batch.conditions, seed);
        let other = ade(&m, &val.batch, &swapped, seed);
        println!(
            "  seed {seed}: {}, instruction swapped {}",
            show("ADE", &mean_ci(&with)),
            show("ADE", &mean_ci(&other))
        );
        rise.push(paired(&other, &with).mean);
    }
    judge("ADE rise when the instruction is swapped", rise);
}

#[test]
fn target_indicators_tell_the_joint() {
    let _one_at_a_time = serial();
    let w = SkillWorldConfig::default();
    let with_ind = (
        skill_worlds::joints(&w, 512, 1, true),
        skill_worlds::joints(&w, 150, 2, true),
    );
    let without_ind = (
        skill_worlds::joints(&w, 512, 1, false),
        skill_worlds::joints(&w, 150, 2, false),
    );
    let mut gains = vec![Vec::new(); w.joints.len()];
    // lr 1e-3: at the skill worlds' 3e-3, one seed in three (13) stalled for all 24 epochs on the
    // plateau where the indicators are ignored (loss 0.70 against 0.03; ADE that of the model
    // without indicators); at 1e-3 six seeds of six learned them
    let base = UniHandConfig {
        recipe: hmf::model::TrainingRecipe {
            lr: 1e-3,
            ..cfg(&w).recipe
        },
        ..cfg(&w)
    };
    println!(
        "joints world (2D, {} validation windows per joint):",
        with_ind.1.joint.iter().filter(|&&k| k == 0).count()
    );
    for seed in JOINT_SEEDS {
        let (_v1, m_with) = train(
            &UniHandConfig {
                targets: w.joints.len(),
                ..base.clone()
            },
            &with_ind.0.batch,
            seed,
        );
        let (_v2, m_without) = train(&base, &without_ind.0.batch, seed);
        let a_with = ade(
            &m_with,
            &with_ind.1.batch,
            &with_ind.1.batch.conditions,
            seed,
        );
        let a_without = ade(
            &m_without,
            &without_ind.1.batch,
            &without_ind.1.batch.conditions,
            seed,
        );
        for (j, (name, _, _)) in w.joints.iter().enumerate() {
            let pick = |v: &[f64]| -> Vec<f64> {
                v.iter()
                    .zip(&with_ind.1.joint)
                    .filter(|(_, &k)| k == j)
                    .map(|(x, _)| *x)
                    .collect()
            };
            println!(
                "  seed {seed}, {name}: {}, without indicators {}",
                show("ADE", &mean_ci(&pick(&a_with))),
                show("ADE", &mean_ci(&pick(&a_without)))
            );
            gains[j].push(paired(&pick(&a_without), &pick(&a_with)).mean);
        }
    }
    for ((name, _, _), g) in w.joints.iter().zip(gains) {
        judge(&format!("{name}: ADE gain of the target indicators"), g);
    }
}

#[test]
fn contact_timing_beats_the_median() {
    let _one_at_a_time = serial();
    let w = SkillWorldConfig::default();
    let (train_set, val) = (
        skill_worlds::contact(&w, 1536, 1),
        skill_worlds::contact(&w, 400, 2),
    );
    let c = UniHandConfig {
        contact: true,
        ..cfg(&w)
    };
    let labels = |s: &skill_worlds::SkillSet| -> Vec<usize> {
        let y = Vec::<f32>::try_from(
            s.batch
                .conditions
                .future_contact
                .as_ref()
                .expect("labels")
                .flatten(0, -1),
        )
        .expect("f32");
        y.chunks(w.n_future)
            .zip(&s.holding)
            .map(|(r, &h)| transition_step(r, h))
            .collect()
    };
    let (truth, train_truth) = (labels(&val), labels(&train_set));
    let kinds = [("contact onset", false), ("separation", true)];
    let pick = |v: &[usize], holding: &[bool], hold: bool| -> Vec<usize> {
        v.iter()
            .zip(holding)
            .filter(|(_, &h)| h == hold)
            .map(|(x, _)| *x)
            .collect()
    };
    let mut gains = vec![Vec::new(); kinds.len()];
    println!(
        "contact world (2D, {} validation windows, steps of 0.25 s):",
        truth.len()
    );
    for seed in SEEDS {
        let (_vs, m) = train(&c, &train_set.batch, seed);
        let fc = forecast(&m, &val.batch, &val.batch.conditions, seed);
        let stationary = m
            .anchor(&val.batch.past_waypoints)
            .unsqueeze(1)
            .expand([-1, w.n_future as i64, -1], false);
        println!(
            "  seed {seed}: trajectories {}, stationary {}",
            show(
                "ADE",
                &mean_ci(&per_window_errors(&fc.waypoints, &val.batch.future_waypoints).0)
            ),
            show(
                "ADE",
                &mean_ci(&per_window_errors(&stationary, &val.batch.future_waypoints).0)
            )
        );
        let p = Vec::<f32>::try_from(fc.contact.expect("interaction states").flatten(0, -1))
            .expect("f32");
        let pred: Vec<usize> = p
            .chunks(w.n_future)
            .zip(&val.holding)
            .map(|(r, &h)| transition_step(r, h))
            .collect();
        for (k, &(name, hold)) in kinds.iter().enumerate() {
            let median = median_timing(&pick(&train_truth, &train_set.holding, hold));
            let t = pick(&truth, &val.holding, hold);
            let model_err = timing_errors(&pick(&pred, &val.holding, hold), &t);
            let base_err = timing_errors(&vec![median; t.len()], &t);
            println!(
                "  seed {seed}, {name} ({} windows): {}, median-timing baseline ({median}) {}",
                t.len(),
                show("MAE", &mean_ci(&model_err)),
                show("MAE", &mean_ci(&base_err))
            );
            gains[k].push(paired(&base_err, &model_err).mean);
        }
    }
    for ((name, _), g) in kinds.iter().zip(gains) {
        judge(
            &format!("{name}: timing MAE gain of the interaction-state decoder over the median"),
            g,
        );
    }
}
