//! RU-LSTM trained on the tiny synthetic world through the real readers: resuming an interrupted
//! run is bit-identical to an uninterrupted one, an all-zero added feature changes nothing, and
//! bad inputs are refused with a clear error.

use experiments::synth::{generate, Preset, World, WorldConfig};
use rulstm::branch::Branch;
use rulstm::dataset::{SequenceSet, Task};
use rulstm::model::RuLstmConfig;
use rulstm::train::{evaluate_sets, fit, TrainConfig};
use rulstm::{Annotations, SamplerConfig};
use std::path::Path;
use tch::{nn, Device, Tensor};

fn tiny(dir: &Path) -> std::path::PathBuf {
    let out = dir.join("tiny");
    generate(
        &World::synthetic(WorldConfig::preset(Preset::Tiny, 3, 1.0)).unwrap(),
        &out,
        &|_| {},
    )
    .unwrap();
    out
}

struct Data {
    ann: Annotations,
    train: SequenceSet,
    val: SequenceSet,
}

fn data(root: &Path, task: Task) -> Data {
    let ann = Annotations::read(root).unwrap();
    let store = feature_cache::FeatureStore::open(root.join("rgb")).unwrap();
    let c = ann.actions.num_actions();
    let sc = SamplerConfig::default();
    let train = SequenceSet::load("training", &ann.training, &store, task, c, &sc).unwrap();
    let val = SequenceSet::load("validation", &ann.validation, &store, task, c, &sc).unwrap();
    Data { ann, train, val }
}

/// A plain branch for `d`'s features, initialised from torch seed `seed`.
fn plain_branch(d: &Data, hidden: usize, dropout: f64, seed: i64) -> (nn::VarStore, Branch) {
    let vs = nn::VarStore::new(Device::Cpu);
    let cfg = RuLstmConfig {
        feat_in: d.train.dim(),
        hidden,
        num_class: d.ann.actions.num_actions(),
        dropout,
    };
    let model = {
        let _rng = common::rng::torch_rng();
        tch::manual_seed(seed);
        Branch::new(&vs.root(), &cfg, None)
    };
    (vs, model)
}

fn run(
    d: &Data,
    epochs: usize,
    stop_after: Option<usize>,
    ckpt: Option<&Path>,
    resume: bool,
    added: Option<(&Tensor, &Tensor)>,
) -> (
    Vec<(String, Tensor)>,
    rulstm::metrics::Metrics,
    rulstm::train::RunState,
) {
    let (vs, model) = plain_branch(d, 24, 0.8, 11);
    let tc = TrainConfig {
        epochs,
        batch_size: 16,
        seed: 11,
        stop_after,
        ..Default::default()
    };
    let (mut tr, mut va) = (
        d.train.features.shallow_clone(),
        d.val.features.shallow_clone(),
    );
    if let Some((a, b)) = added {
        tr = &tr + a;
        va = &va + b;
    }
    let train = SequenceSet {
        features: tr,
        ..clone_set(&d.train)
    };
    let val = SequenceSet {
        features: va,
        ..clone_set(&d.val)
    };
    let state = fit(
        &model,
        &vs,
        &[&train],
        &[&val],
        (None, None),
        &d.ann.actions,
        &tc,
        ckpt,
        resume,
        &mut |_, _| {},
    )
    .unwrap();
    let m = evaluate_sets(&model, &[&val], None, &d.ann.actions, None, 64);
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    (vars, m, state)
}

fn clone_set(s: &SequenceSet) -> SequenceSet {
    SequenceSet {
        split: s.split.clone(),
        task: s.task,
        ids: s.ids.clone(),
        videos: s.videos.clone(),
        frames: s.frames.clone(),
        labels: s.labels.clone(),
        features: s.features.shallow_clone(),
    }
}

fn same(a: &[(String, Tensor)], b: &[(String, Tensor)]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|((n, x), (m, y))| n == m && x.equal(y))
}

#[test]
fn resume_is_bit_identical_and_zero_added_features_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let d = data(&tiny(dir.path()), Task::Anticipation);
    let (w_full, m_full, s_full) = run(&d, 4, None, Some(&dir.path().join("full")), false, None);
    let ck = dir.path().join("interrupted");
    let (_, _, s_half) = run(&d, 4, Some(2), Some(&ck), false, None);
    assert_eq!(s_half.epochs_done, 2);
    let (w_res, m_res, s_res) = run(&d, 4, None, Some(&ck), true, None);
    assert_eq!(s_res.history, s_full.history);
    assert!(same(&w_full, &w_res), "resumed weights differ");
    assert_eq!(m_full, m_res);
    // without checkpoints the same run gives the same result as well
    let (w_mem, _, _) = run(&d, 4, None, None, false, None);
    assert!(same(&w_full, &w_mem));
    // all-zero added features: exactly the vanilla result
    let (za, zb) = (d.train.features.zeros_like(), d.val.features.zeros_like());
    let (w_zero, m_zero, _) = run(&d, 4, None, None, false, Some((&za, &zb)));
    assert!(same(&w_full, &w_zero));
    assert_eq!(m_full, m_zero);
    assert_eq!(m_full.top5.action.len(), 8);
}

#[test]
fn early_recognition_sequences_have_eight_steps() {
    let dir = tempfile::tempdir().unwrap();
    let d = data(&tiny(dir.path()), Task::EarlyRecognition);
    assert_eq!(d.train.features.size()[1], 8);
    let (_, m, _) = run(&d, 1, None, None, false, None);
    assert_eq!(
        m.step_labels,
        vec![0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875, 1.0]
    );
    assert!(m.tta5.is_none());
}

#[test]
fn bad_inputs_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let root = tiny(dir.path());
    let mut d = data(&root, Task::Anticipation);
    let wrong = Tensor::zeros(
        [d.train.len() as i64, 14, 5],
        (tch::Kind::Float, Device::Cpu),
    );
    let e = d.train.add(&wrong).unwrap_err().to_string();
    assert!(e.contains("width 5 vs 16") && e.contains("adapter"), "{e}");
    let nan = d.train.features.full_like(f64::NAN);
    assert!(d
        .train
        .add(&nan)
        .unwrap_err()
        .to_string()
        .contains("non-finite"));
    let store = feature_cache::FeatureStore::open(root.join("rgb")).unwrap();
    let sc = SamplerConfig::default();
    let e = SequenceSet::load(
        "training",
        &d.ann.training,
        &store,
        Task::Anticipation,
        3,
        &sc,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("outside the 3 classes"), "{e}");
    let mut early = d.ann.training.clone();
    for s in early.iter_mut() {
        s.start_frame = 2;
    }
    let e = SequenceSet::load("training", &early, &store, Task::Anticipation, 1000, &sc)
        .unwrap_err()
        .to_string();
    assert!(e.contains("every one of its"), "{e}");
    let mut moved = d.ann.validation.clone();
    moved[0].start_frame += 1;
    let e = SequenceSet::load("validation", &moved, &store, Task::Anticipation, 1000, &sc)
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing key"), "{e}");
}

#[test]
fn fusion_of_three_branches_trains_end_to_end() {
    use rulstm::model::RuLstmFusion;
    let dir = tempfile::tempdir().unwrap();
    let root = tiny(dir.path());
    let ann = Annotations::read(&root).unwrap();
    let c = ann.actions.num_actions();
    let sc = SamplerConfig::default();
    let mut train = Vec::new();
    let mut val = Vec::new();
    for m in ["rgb", "flow", "obj"] {
        let store = feature_cache::FeatureStore::open(root.join(m)).unwrap();
        train.push(
            SequenceSet::load(
                "training",
                &ann.training,
                &store,
                Task::Anticipation,
                c,
                &sc,
            )
            .unwrap(),
        );
        val.push(
            SequenceSet::load(
                "validation",
                &ann.validation,
                &store,
                Task::Anticipation,
                c,
                &sc,
            )
            .unwrap(),
        );
    }
    let vs = nn::VarStore::new(Device::Cpu);
    let cfgs: Vec<RuLstmConfig> = train
        .iter()
        .map(|s| RuLstmConfig {
            feat_in: s.dim(),
            hidden: 16,
            num_class: c,
            dropout: 0.5,
        })
        .collect();
    let fusion = {
        let _rng = common::rng::torch_rng();
        tch::manual_seed(5);
        RuLstmFusion::new(&vs.root(), &cfgs, 0.5)
    };
    let before: Vec<Tensor> = fusion.matt.iter().map(|l| l.ws.detach().copy()).collect();
    let tc = TrainConfig {
        epochs: 2,
        batch_size: 8,
        seed: 5,
        ..Default::default()
    };
    let tr: Vec<&SequenceSet> = train.iter().collect();
    let va: Vec<&SequenceSet> = val.iter().collect();
    let state = fit(
        &fusion,
        &vs,
        &tr,
        &va,
        (None, None),
        &ann.actions,
        &tc,
        None,
        false,
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(state.history.len(), 2);
    assert!(state.history.iter().all(|r| r.train_loss.is_finite()));
    // MATT and every branch were updated by the joint training
    assert!(fusion.matt.iter().zip(&before).all(|(l, b)| !l.ws.equal(b)));
    let m = evaluate_sets(&fusion, &va, None, &ann.actions, None, 64);
    assert_eq!(m.top5.action.len(), 8);
}

/// Early stopping: with a learning rate of 0 the selection score never improves after the first
/// epoch, so `patience` 2 ends training after 3 of 20 epochs, leaves the best (first) epoch's
/// weights, and a resumed run stays stopped.
#[test]
fn training_stops_after_patience_epochs_without_improvement_and_stays_stopped() {
    let dir = tempfile::tempdir().unwrap();
    let d = data(&tiny(dir.path()), Task::Anticipation);
    let tc = TrainConfig {
        epochs: 20,
        batch_size: 16,
        lr: 0.0,
        seed: 2,
        patience: Some(2),
        ..Default::default()
    };
    let ck = dir.path().join("stopped");
    let fit_once = || {
        let (vs, model) = plain_branch(&d, 8, 0.5, 2);
        fit(
            &model,
            &vs,
            &[&d.train],
            &[&d.val],
            (None, None),
            &d.ann.actions,
            &tc,
            Some(&ck),
            true,
            &mut |_, _| {},
        )
        .unwrap()
    };
    let s = fit_once();
    assert_eq!((s.epochs_done, s.best_epoch, s.history.len()), (3, 0, 3));
    assert!(rulstm::train::stopped_early(&s, &tc));
    let again = fit_once();
    assert_eq!(
        again.epochs_done, 3,
        "a resumed run that stopped early stays stopped"
    );
}

/// `SelectionScore::MeanOverSteps`: each epoch's selection score is the mean of its per-step
/// top-5 accuracies, the kept epoch is the first with the largest one, and with
/// `selection_folds` each fold's per-step accuracies are recorded and average (by clip count)
/// to the whole selection part's.
#[test]
fn the_mean_over_steps_score_selects_and_folds_partition_the_selection_part() {
    let dir = tempfile::tempdir().unwrap();
    let d = data(&tiny(dir.path()), Task::Anticipation);
    let tc = TrainConfig {
        epochs: 4,
        batch_size: 16,
        seed: 3,
        selection: rulstm::train::SelectionScore::MeanOverSteps,
        selection_folds: Some(2),
        ..Default::default()
    };
    let (vs, model) = plain_branch(&d, 8, 0.5, 3);
    let s = fit(
        &model,
        &vs,
        &[&d.train],
        &[&d.val],
        (None, None),
        &d.ann.actions,
        &tc,
        None,
        false,
        &mut |_, _| {},
    )
    .unwrap();
    let mut videos: Vec<&String> = d.val.videos.iter().collect();
    videos.sort();
    videos.dedup();
    let in_fold0 = d
        .val
        .videos
        .iter()
        .filter(|v| videos.binary_search(v).unwrap() % 2 == 0)
        .count() as f64;
    let n = d.val.len() as f64;
    for rec in &s.history {
        let steps = rec.selection_top5.len();
        assert_eq!(steps, 8);
        let mean = rec.selection_top5.iter().sum::<f64>() / steps as f64;
        assert!((rec.selection_score - mean).abs() < 1e-12);
        assert_eq!(rec.selection_folds_top5.len(), 2);
        for st in 0..steps {
            let joined = (rec.selection_folds_top5[0][st] * in_fold0
                + rec.selection_folds_top5[1][st] * (n - in_fold0))
                / n;
            assert!((joined - rec.selection_top5[st]).abs() < 1e-9);
        }
    }
    let best = s
        .history
        .iter()
        .map(|r| r.selection_score)
        .fold(f64::NEG_INFINITY, f64::max);
    let first_best = s
        .history
        .iter()
        .position(|r| r.selection_score == best)
        .unwrap();
    assert_eq!((s.best_epoch, s.best_score), (first_best, best));
}
