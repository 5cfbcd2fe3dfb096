//! Part 2: each universal part of Uni-Hand shown to do its job on a skill world built so that
//! only that part can solve it (hmf::skill_worlds, docs/universal.md). The numbers print with
//! `cargo test -p hmf --test universal -- --nocapture`.

use hmf::contact::{median_timing, timing_errors, transition_step};
use hmf::eval::{mean_ci, per_window_errors, MeanCi};
use hmf::model::{Branch, Conditions, UniHand, UniHandConfig, WindowBatch};
use hmf::skill_worlds::{self, SkillWorldConfig};
use hmf::voxel::VoxelConfig;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

/// A small Uni-Hand for the skill worlds (trained in seconds).
fn cfg(world: &SkillWorldConfig) -> UniHandConfig {
    UniHandConfig { latent: 32, emf_layers: 1, hmf_layers: 1, d_state: 4, decoder_hidden: vec![32, 16], hmf_gap: 333, lr: 3e-3, epochs: 24, batch_size: 64, dropout: 0.0, max_windows_per_epoch: None, ..UniHandConfig::quick(world.feat_dim) }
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

/// Samples forecasts of a batch with its conditions (noise from a fixed seed).
fn forecast(model: &UniHand, b: &WindowBatch, cond: &Conditions) -> hmf::model::Forecast {
    let np = model.cfg.window.n_past as i64;
    let (n, nf, d) = (b.past_waypoints.size()[0], model.cfg.window.n_future as i64, model.cfg.latent as i64);
    model.check_conditions(cond, n).expect("conditions fit the config");
    tch::manual_seed(7);
    let draws: Vec<Vec<Tensor>> = [Branch::Emf, Branch::Hmf].iter().map(|&br| (0..model.noise_draws(br)).map(|_| Tensor::randn([n, nf, d], (Kind::Float, Device::Cpu))).collect()).collect();
    let noise = |br: Branch, k: usize| draws[br as usize][k].shallow_clone();
    tch::no_grad(|| model.sample_with(&b.past_waypoints, &b.egomotion.narrow(1, 0, np), &b.visual.narrow(1, 0, np), cond, &noise))
}

fn ade(model: &UniHand, b: &WindowBatch, cond: &Conditions) -> Vec<f64> {
    per_window_errors(&forecast(model, b, cond).waypoints, &b.future_waypoints).0
}

fn paired(worse: &[f64], better: &[f64]) -> MeanCi {
    mean_ci(&worse.iter().zip(better).map(|(w, b)| w - b).collect::<Vec<_>>())
}

fn show(name: &str, m: &MeanCi) -> String {
    format!("{name} {:.4} [{:.4}, {:.4}]", m.mean, m.lo, m.hi)
}

#[test]
fn paper_voxel_patches_and_part2_layers() {
    let _one_at_a_time = serial();
    let v = VoxelConfig::paper();
    assert_eq!((v.grid, v.patch_side(), v.patches()), (20, 3, 27));
    let c = UniHandConfig { voxel: Some(v), text_dim: Some(512), targets: 3, contact: true, batch_size: 2, ..UniHandConfig::paper(1024) };
    let vs = VarStore::new(Device::Cpu);
    let m = UniHand::new(&vs.root(), &c);
    let b = 2;
    let vars = vs.variables();
    let shape = |k: &str| vars.get(k).map(|t| t.size()).unwrap_or_else(|| panic!("no variable {k}"));
    assert_eq!(shape("voxel_encoder.position"), vec![27, 1024]);
    assert_eq!(shape("vl_fusion.0.weight"), vec![1024, 2 * 1024 + 3 + 512]);
    assert_eq!(shape("task_projection.weight"), vec![4 * 1024, 512]);
    assert_eq!(shape("interaction_decoder.2.weight"), vec![1, 64]);
    let cond = Conditions { voxels: Some(Tensor::zeros([b, 1, 20, 20, 20], (Kind::Float, Device::Cpu))), ..Default::default() };
    assert!(m.check_conditions(&cond, b).unwrap_err().contains("conditions.target missing"));
    let bad = Conditions { target: Some(Tensor::zeros([b, 3], (Kind::Float, Device::Cpu))), voxels: Some(Tensor::zeros([b, 1, 10, 10, 10], (Kind::Float, Device::Cpu))), ..Default::default() };
    assert!(m.check_conditions(&bad, b).unwrap_err().contains("conditions.voxels has shape [2, 1, 10, 10, 10]"));
}

#[test]
fn every_part2_parameter_gets_a_gradient() {
    let _one_at_a_time = serial();
    let w = SkillWorldConfig::default();
    let vox = VoxelConfig::quick();
    let mut set = skill_worlds::obstacle(&w, &vox, 8, 0).batch;
    set.conditions.target = Some(Tensor::eye(8, (Kind::Float, Device::Cpu)).narrow(1, 0, 3));
    set.conditions.text = Some(Tensor::randn([8, w.text_dim as i64], (Kind::Float, Device::Cpu)));
    set.conditions.future_contact = Some(Tensor::ones([8, w.n_future as i64], (Kind::Float, Device::Cpu)));
    let c = UniHandConfig { coords: 3, egomotion_dim: 12, voxel: Some(vox), text_dim: Some(w.text_dim), targets: 3, contact: true, ..cfg(&w) };
    let vs = VarStore::new(Device::Cpu);
    let m = UniHand::new(&vs.root(), &c);
    m.check_conditions(&set.conditions, 8).unwrap();
    let t = Tensor::from_slice(&[10i64, 500, 999, 3, 700, 20, 1, 900]);
    let (loss, _) = m.training_loss(&set, &t, &Tensor::ones([8], (Kind::Float, Device::Cpu)), true);
    loss.backward();
    let without: Vec<String> = vs.variables().into_iter().filter(|(_, v)| !v.grad().defined() || v.grad().abs().sum(Kind::Float).double_value(&[]) == 0.0).map(|(k, _)| k).collect();
    assert!(without.is_empty(), "parameters without gradient: {without:?}");
}

#[test]
fn voxels_see_the_obstacle() {
    let _one_at_a_time = serial();
    let w = SkillWorldConfig::default();
    let vox = VoxelConfig::quick();
    let (train_set, val) = (skill_worlds::obstacle(&w, &vox, 1536, 1).batch, skill_worlds::obstacle(&w, &vox, 400, 2).batch);
    let c = UniHandConfig { coords: 3, egomotion_dim: 12, voxel: Some(vox), ..cfg(&w) };
    let (_vs, m) = train(&c, &train_set, 11);
    let with = ade(&m, &val, &val.conditions);
    let zeroed = Conditions { voxels: val.conditions.voxels.as_ref().map(|v| v.zeros_like()), ..Default::default() };
    let without = ade(&m, &val, &zeroed);
    let gain = paired(&without, &with);
    // the same model trained with no voxel context: what the waypoints and egomotion alone allow
    let (_vs2, blind) = train(&UniHandConfig { voxel: None, ..c.clone() }, &WindowBatch { conditions: Conditions::default(), ..hmf::train::select(&train_set, &Tensor::arange(train_set.past_waypoints.size()[0], (Kind::Int64, Device::Cpu))) }, 11);
    let blind_ade = ade(&blind, &val, &Conditions::default());
    let over_blind = paired(&blind_ade, &with);
    println!("obstacle world (3D, metres, {} validation windows): {}, voxel context zeroed {}, ADE rise {}", with.len(), show("ADE", &mean_ci(&with)), show("ADE", &mean_ci(&without)), show("", &gain));
    println!("  trained without voxels {}, gain of the voxel context {}", show("ADE", &mean_ci(&blind_ade)), show("", &over_blind));
    assert!(gain.lo > 0.0, "zeroing the voxels must raise ADE: {gain:?}");
    assert!(over_blind.lo > 0.0, "the voxel context must beat a model trained without it: {over_blind:?}");
}

#[test]
fn the_instruction_decides_the_target() {
    let _one_at_a_time = serial();
    let w = SkillWorldConfig::default();
    let (train_set, val) = (skill_worlds::instruction(&w, 1536, 1), skill_worlds::instruction(&w, 400, 2));
    let c = UniHandConfig { text_dim: Some(w.text_dim), ..cfg(&w) };
    let (_vs, m) = train(&c, &train_set.batch, 12);
    let with = ade(&m, &val.batch, &val.batch.conditions);
    let swapped = Conditions { text: Some(skill_worlds::swapped_text(&w, &val)), ..Default::default() };
    let other = ade(&m, &val.batch, &swapped);
    let rise = paired(&other, &with);
    println!("instruction world (2D, {} validation windows): {}, instruction swapped {}, ADE rise {}", with.len(), show("ADE", &mean_ci(&with)), show("ADE", &mean_ci(&other)), show("", &rise));
    assert!(rise.lo > 0.0, "swapping the instruction must raise ADE: {rise:?}");
}

#[test]
fn target_indicators_tell_the_joint() {
    let _one_at_a_time = serial();
    let w = SkillWorldConfig::default();
    let with_ind = (skill_worlds::joints(&w, 512, 1, true), skill_worlds::joints(&w, 150, 2, true));
    let without_ind = (skill_worlds::joints(&w, 512, 1, false), skill_worlds::joints(&w, 150, 2, false));
    let (_v1, m_with) = train(&UniHandConfig { targets: w.joints.len(), ..cfg(&w) }, &with_ind.0.batch, 13);
    let (_v2, m_without) = train(&cfg(&w), &without_ind.0.batch, 13);
    let a_with = ade(&m_with, &with_ind.1.batch, &with_ind.1.batch.conditions);
    let a_without = ade(&m_without, &without_ind.1.batch, &without_ind.1.batch.conditions);
    let mut gains = Vec::new();
    for (j, (name, _, _)) in w.joints.iter().enumerate() {
        let pick = |v: &[f64]| -> Vec<f64> { v.iter().zip(&with_ind.1.joint).filter(|(_, &k)| k == j).map(|(x, _)| *x).collect() };
        let gain = paired(&pick(&a_without), &pick(&a_with));
        println!("joints world, {name}: {}, without indicators {}, gain {}", show("ADE", &mean_ci(&pick(&a_with))), show("ADE", &mean_ci(&pick(&a_without))), show("", &gain));
        gains.push((name.clone(), gain));
    }
    for (name, gain) in gains {
        assert!(gain.lo > 0.0, "{name}: indicators must lower ADE: {gain:?}");
    }
}

#[test]
fn contact_timing_beats_the_median() {
    let _one_at_a_time = serial();
    let w = SkillWorldConfig::default();
    let (train_set, val) = (skill_worlds::contact(&w, 1536, 1), skill_worlds::contact(&w, 400, 2));
    let c = UniHandConfig { contact: true, ..cfg(&w) };
    let (_vs, m) = train(&c, &train_set.batch, 14);
    let labels = |s: &skill_worlds::SkillSet| -> Vec<usize> {
        let y = Vec::<f32>::try_from(s.batch.conditions.future_contact.as_ref().expect("labels").flatten(0, -1)).expect("f32");
        y.chunks(w.n_future).zip(&s.holding).map(|(r, &h)| transition_step(r, h)).collect()
    };
    let (truth, train_truth) = (labels(&val), labels(&train_set));
    let fc = forecast(&m, &val.batch, &val.batch.conditions);
    let stationary = m.anchor(&val.batch.past_waypoints).unsqueeze(1).expand([-1, w.n_future as i64, -1], false);
    println!("contact world trajectories: {}, stationary {}", show("ADE", &mean_ci(&per_window_errors(&fc.waypoints, &val.batch.future_waypoints).0)), show("ADE", &mean_ci(&per_window_errors(&stationary, &val.batch.future_waypoints).0)));
    let p = fc.contact.expect("interaction states");
    let p = Vec::<f32>::try_from(p.flatten(0, -1)).expect("f32");
    let pred: Vec<usize> = p.chunks(w.n_future).zip(&val.holding).map(|(r, &h)| transition_step(r, h)).collect();
    for (name, hold) in [("contact onset", false), ("separation", true)] {
        let pick = |v: &[usize], holding: &[bool]| -> Vec<usize> { v.iter().zip(holding).filter(|(_, &h)| h == hold).map(|(x, _)| *x).collect() };
        let median = median_timing(&pick(&train_truth, &train_set.holding));
        let t = pick(&truth, &val.holding);
        let model_err = timing_errors(&pick(&pred, &val.holding), &t);
        let base_err = timing_errors(&vec![median; t.len()], &t);
        let gain = paired(&base_err, &model_err);
        println!("contact world, {name} ({} windows, steps of 0.25 s): {}, median-timing baseline ({median}) {}, gain {}", t.len(), show("MAE", &mean_ci(&model_err)), show("MAE", &mean_ci(&base_err)), show("", &gain));
        assert!(gain.lo > 0.0, "{name}: the interaction-state decoder must beat the median: {gain:?}");
    }
}
