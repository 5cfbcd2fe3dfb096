//! Uni-Hand on the tiny synthetic world through the real readers: windows, a training step that
//! reaches every parameter, sampling that does not depend on batching, checkpoints that refuse
//! another config, and clear errors for bad input.

use experiments::synth::{generate, Preset, World, WorldConfig};
use hmf::dataset::{build_windows, Moment};
use hmf::forecast::forecast;
use hmf::model::{UniHand, UniHandConfig};
use hmf::{HandTracks, Homographies};
use std::path::Path;
use tch::{nn, Device, Kind, Tensor};

mod support;
use support::tiny_cfg;

fn tiny(dir: &Path) -> std::path::PathBuf {
    let out = dir.join("tiny");
    generate(
        &World::synthetic(WorldConfig::preset(Preset::Tiny, 4, 1.0)).unwrap(),
        &out,
        &|_| {},
    )
    .unwrap();
    out
}

fn moments() -> Vec<Moment> {
    (0..14)
        .map(Moment::Anticipation)
        .chain((0..8).map(Moment::EarlyRecognition))
        .collect()
}

#[test]
fn windows_train_step_sampling_and_checkpoints() {
    let dir = tempfile::tempdir().unwrap();
    let root = tiny(dir.path());
    let ann = rulstm::Annotations::read(&root).unwrap();
    let tracks = HandTracks::read(
        root.join("hands.csv"),
        Some(&root.join("hands_coverage.csv")),
    )
    .unwrap();
    let homs = Homographies::read(root.join("homographies.csv")).unwrap();
    let rgb = feature_cache::FeatureStore::open(root.join("rgb")).unwrap();
    let cfg = tiny_cfg(rgb.dim());
    let set = build_windows(
        &tracks,
        Some(&homs),
        &rgb,
        &ann.training,
        &moments(),
        &cfg.window,
    )
    .unwrap();
    assert_eq!(set.len(), ann.training.len() * 22 * 2);
    // the world's contact column reaches the windows as interaction-state labels (0/1)
    let contact = set
        .batch
        .conditions
        .future_contact
        .as_ref()
        .expect("contact labels from hands.csv");
    assert_eq!(
        contact.size(),
        vec![set.len() as i64, cfg.window.n_future as i64]
    );
    let ones = contact.sum(tch::Kind::Float).double_value(&[]);
    assert!(
        ones > 0.0 && ones < (set.len() * cfg.window.n_future) as f64,
        "{ones}"
    );
    let idx = set.supervised();
    assert!(
        idx.len() > set.len() / 2,
        "{} of {} windows supervised",
        idx.len(),
        set.len()
    );

    // every trainable parameter receives a non-zero gradient in one training step
    tch::manual_seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let model = UniHand::new(&vs.root(), &cfg);
    let b = set.select(&Tensor::from_slice(&idx[..32]));
    let t = Tensor::from_slice(&(0..32).map(|k| (k * 31 % 1000) as i64).collect::<Vec<_>>());
    let (loss, _) = model.training_loss(
        &b,
        &t,
        &Tensor::ones([32], (Kind::Float, Device::Cpu)),
        true,
    );
    loss.backward();
    let mut without = Vec::new();
    for (name, v) in vs.variables() {
        let g = v.grad();
        if !g.defined() || g.abs().sum(Kind::Float).double_value(&[]) == 0.0 {
            without.push(name);
        }
    }
    assert!(
        without.is_empty(),
        "parameters without gradient: {without:?}"
    );

    // training runs, checkpoints, and a checkpoint of another config is refused
    let ck = dir.path().join("hmf");
    let state = hmf::train::train(&model, &vs, &set, 0, &ck, false, &mut |_, _, _| {}).unwrap();
    assert_eq!(state.epochs_done, 1);
    assert!(state.losses[0].is_finite());
    // a finished training loads without its windows, with the trained weights and state
    let vs_loaded = nn::VarStore::new(Device::Cpu);
    let loaded = UniHand::new(&vs_loaded.root(), &cfg);
    let back = hmf::train::load_finished(&loaded, &vs_loaded, &ck)
        .unwrap()
        .expect("a finished training");
    assert_eq!(back.losses, state.losses);
    let by_name = vs.variables();
    for (name, v) in vs_loaded.variables() {
        assert!(v.equal(&by_name[&name]), "{name}");
    }
    // one that asks for more epochs is not finished: `train` resumes it
    let longer = UniHandConfig {
        recipe: hmf::model::TrainingRecipe {
            epochs: cfg.recipe.epochs + 1,
            ..cfg.recipe.clone()
        },
        ..cfg.clone()
    };
    let vs_longer = nn::VarStore::new(Device::Cpu);
    let unfinished = UniHand::new(&vs_longer.root(), &longer);
    assert!(hmf::train::load_finished(&unfinished, &vs_longer, &ck)
        .unwrap()
        .is_none());
    let other = UniHandConfig {
        latent: 24,
        ..cfg.clone()
    };
    let vs2 = nn::VarStore::new(Device::Cpu);
    let _m2 = UniHand::new(&vs2.root(), &other);
    let e = hmf::train::load_checkpoint(&vs2, &ck, &other)
        .unwrap_err()
        .to_string();
    assert!(e.contains("does not match"), "{e}");

    // sampling: a window's output does not depend on the batch it is in
    let val = build_windows(
        &tracks,
        Some(&homs),
        &rgb,
        &ann.validation,
        &moments(),
        &cfg.window,
    )
    .unwrap();
    let some: Vec<i64> = (0..12).collect();
    let (w1, l1) = forecast(&model, &val, &some, 7);
    let (w2, l2) = forecast(&model, &val, &some[5..], 7);
    assert!(w1.narrow(0, 5, 7).equal(&w2) && l1.narrow(0, 5, 7).equal(&l2));
    // the past tokens alone are sampling's anchored past tokens, bit for bit
    let np = cfg.window.n_past as i64;
    let past = hmf::forecast::past_tokens(&model, &val, &some[5..]);
    assert!(past.equal(&l2.narrow(1, 0, np)));
    let (w3, _) = forecast(&model, &val, &some, 8);
    assert!(!w1.equal(&w3), "another seed gives the same forecast");
    assert_eq!(l1.size(), vec![12, 14, 16]);
    // bf16 products: float32 outputs near the f32 ones, not equal to them; the f32 run after is
    // unchanged (the setting and the frozen weights are scoped)
    use common::precision::{with_precision, Precision};
    let (w16, l16) = with_precision(Precision::Bf16, || forecast(&model, &val, &some, 7));
    assert_eq!((w16.kind(), l16.kind()), (Kind::Float, Kind::Float));
    let rel = |a: &Tensor, b: &Tensor| {
        f64::try_from((a - b).norm()).unwrap() / f64::try_from(b.norm()).unwrap()
    };
    let (dw, dl) = (rel(&w16, &w1), rel(&l16, &l1));
    assert!(
        dl > 0.0 && dl < 0.05 && dw < 0.05,
        "bf16 against f32: waypoints {dw}, latents {dl}"
    );
    let (w1b, _) = forecast(&model, &val, &some, 7);
    assert!(w1b.equal(&w1));

    // bad input: features of another width, a joint no row provides
    let wide = UniHandConfig {
        feat_dim: cfg.feat_dim + 1,
        ..cfg.clone()
    };
    let vs3 = nn::VarStore::new(Device::Cpu);
    let m3 = UniHand::new(&vs3.root(), &wide);
    let e = hmf::train::train(
        &m3,
        &vs3,
        &set,
        0,
        &dir.path().join("wide"),
        false,
        &mut |_, _, _| {},
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("do not fit") && e.contains(&format!("feat_dim {}", cfg.feat_dim + 1)),
        "{e}"
    );
    assert!(hmf::forecast::check_width(&m3, &val).is_err());
    let e = build_windows(
        &tracks,
        Some(&homs),
        &rgb,
        &ann.training,
        &moments(),
        &hmf::windows::WindowConfig {
            joint: "wrist".into(),
            ..cfg.window.clone()
        },
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("joint `wrist`"), "{e}");
}
