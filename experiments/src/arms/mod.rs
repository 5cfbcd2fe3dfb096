//! Training and evaluating RU-LSTM arms over seeds on a data root (the composition the main job
//! runs). A seed fixes RU-LSTM's initialisation, dropout and batch order, identically for every arm.

pub mod inputs;

use crate::data_root::DataRoot;
use crate::fusion::InjectionForm;
use common::precision::{scoped, Precision};
use rulstm::branch::{Branch, Injection};
use rulstm::dataset::{SequenceSet, Task};
use rulstm::metrics::Metrics;
use rulstm::model::{RuLstmConfig, Unroll};
use rulstm::train::{evaluate_sets, fit, RunState, SelectionScore, TrainConfig};
use rulstm::SamplerConfig;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tch::{nn, Device};

/// RU-LSTM settings of a run preset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RuLstmPreset {
    pub name: String,
    pub hidden: usize,
    pub dropout: f64,
    pub epochs: usize,
    pub scp_epochs: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub momentum: f64,
    /// Early stopping on the selection part: stop after this many epochs without a better
    /// selection score (`epochs` is then the cap). `None` trains every epoch (the reference).
    #[serde(default)]
    pub patience: Option<usize>,
    /// The selection score early stopping and the kept epoch read.
    #[serde(default, skip_serializing_if = "SelectionScore::is_reference")]
    pub selection: SelectionScore,
    /// Record the selection part's per-step accuracy on this many folds of its videos too
    /// (for `experiments tune-stopping`; changes no result).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selection_folds: Option<usize>,
    /// HM dropout of the adding arms: the probability that a training clip's whole injected
    /// term is left out (`Branch::with_hm_dropout`); 0 (the default) never. Needs a form whose
    /// branch injects the features itself; the vanilla arm has none to leave out.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub hm_dropout: f64,
}

fn is_zero(q: &f64) -> bool {
    *q == 0.0
}

impl RuLstmPreset {
    /// The reference's settings.
    pub fn paper(task: Task) -> Self {
        RuLstmPreset {
            name: "paper".into(),
            hidden: 1024,
            dropout: 0.8,
            epochs: if task == Task::EarlyRecognition {
                200
            } else {
                100
            },
            scp_epochs: 100,
            batch_size: 128,
            lr: 0.01,
            momentum: 0.9,
            patience: None,
            selection: SelectionScore::Reference,
            selection_folds: None,
            hm_dropout: 0.0,
        }
    }
    /// Minutes on 2 cores on the `small` world: a smaller model, more (smaller) batches, no SCP,
    /// and early stopping on the selection part (patience 5, at most 40 epochs): with 10 fixed
    /// epochs the vanilla arm still improved at its last epoch. Learning rate and dropout are
    /// `experiments tune-baseline`'s choice for the vanilla arm on the selection part (lr 0.01 /
    /// 0.03 / 0.1 x dropout 0.2 / 0.5, two seeds; docs/runs.md), used unchanged for every arm.
    /// Anticipation arms select on the mean top-5 over the 8 steps: `experiments tune-stopping`'s
    /// choice on the selection part (docs/runs.md, "When an arm stops"); early recognition keeps
    /// the reference's score (not studied).
    pub fn quick(task: Task) -> Self {
        RuLstmPreset {
            name: "quick".into(),
            hidden: 128,
            dropout: 0.2,
            epochs: 40,
            scp_epochs: 0,
            batch_size: 32,
            lr: 0.03,
            momentum: 0.9,
            patience: Some(5),
            selection: match task {
                Task::Anticipation => SelectionScore::MeanOverSteps,
                Task::EarlyRecognition => SelectionScore::Reference,
            },
            selection_folds: None,
            hm_dropout: 0.0,
        }
    }
    /// What the selection score is, in words.
    pub fn selection_description(&self, task: Task) -> &'static str {
        match (self.selection, task) {
            (SelectionScore::Reference, Task::Anticipation) => {
                "top-5 action accuracy on the selection part at 1 s"
            }
            (SelectionScore::Reference, Task::EarlyRecognition) => {
                "top-1 action accuracy on the selection part at 100 % observed"
            }
            (SelectionScore::MeanOverSteps, Task::Anticipation) => {
                "top-5 action accuracy on the selection part, mean over the 8 anticipation steps"
            }
            (SelectionScore::MeanOverSteps, Task::EarlyRecognition) => {
                "top-1 action accuracy on the selection part, mean over the 8 observed fractions"
            }
        }
    }

    /// Every difference from the paper's settings, for the report.
    pub fn deviations(&self, task: Task) -> Vec<String> {
        let p = Self::paper(task);
        let mut d = Vec::new();
        if self.hidden != p.hidden {
            d.push(format!(
                "RU-LSTM hidden size {} (paper {})",
                self.hidden, p.hidden
            ));
        }
        match self.patience {
            Some(k) => d.push(format!(
                "early stopping on the selection part: patience {k}, at most {} epochs (paper: {} epochs, best epoch kept)",
                self.epochs, p.epochs
            )),
            None if self.epochs != p.epochs => d.push(format!(
                "{} training epochs (paper {})",
                self.epochs, p.epochs
            )),
            None => {}
        }
        if self.selection == SelectionScore::MeanOverSteps {
            d.push(match task {
                Task::Anticipation => "epochs selected on the mean of top-5 action accuracy over the 8 anticipation steps (paper: top-5 action at 1 s)".to_string(),
                Task::EarlyRecognition => "epochs selected on the mean of top-1 action accuracy over the 8 observed fractions (paper: top-1 action at 100 %)".to_string(),
            });
        }
        if self.scp_epochs != p.scp_epochs {
            d.push(format!(
                "{} sequence-completion pre-training epochs (paper {})",
                self.scp_epochs, p.scp_epochs
            ));
        }
        if self.batch_size != p.batch_size {
            d.push(format!(
                "batch size {} (paper {})",
                self.batch_size, p.batch_size
            ));
        }
        if self.lr != p.lr {
            d.push(format!("learning rate {} (paper {})", self.lr, p.lr));
        }
        if self.dropout != p.dropout {
            d.push(format!("dropout {} (paper {})", self.dropout, p.dropout));
        }
        if self.hm_dropout > 0.0 {
            d.push(format!(
                "HM dropout {}: each training clip of an adding arm loses its whole injected term with this probability (not in the paper)",
                self.hm_dropout
            ));
        }
        d
    }
}

/// Where the arms train, and which of their (seed, arm) trainings this process runs.
#[derive(Debug, Clone)]
pub struct ArmWork {
    pub device: Device,
    /// The precision of the branches' matrix products in training and evaluation.
    pub precision: common::precision::Precision,
    /// The trainings of this process. A partial share's results are for its checkpoints only:
    /// a run over all of them evaluates every arm and writes the report.
    pub share: Share,
}

/// Which of a run's (seed, arm) trainings a process runs.
#[derive(Debug, Clone, Default)]
pub enum Share {
    #[default]
    All,
    /// Task K of N: the trainings k with k mod N = K, in the order seed 0's vanilla, its adding
    /// arms, seed 1's vanilla, ... (`run --arm-task`, job arrays).
    Task(feature_cache::merge::ShardSpec),
    /// The unfinished trainings this process claims first in the folder ([`claim`]): workers
    /// on one machine take the next training as they free up (`run`'s workers).
    Claimed(PathBuf),
}

impl Share {
    /// Whether the training `k` (in [`Share::Task`]'s order), checkpointed in `ckpt`, is this
    /// process's.
    fn takes(&self, k: usize, ckpt: &Path) -> Result<bool, ArmsError> {
        match self {
            Share::All => Ok(true),
            Share::Task(t) => Ok(k % t.of == t.shard),
            Share::Claimed(dir) => Ok(!training_finished(ckpt) && claim(dir, ckpt)?),
        }
    }
}

/// Claims the training checkpointed in `ckpt` for this process: creates `dir/<its folder
/// name>` exclusively, so of the workers sharing `dir` exactly one gets `true`. A new `dir` per
/// invocation leaves the claims of an interrupted one behind.
pub fn claim(dir: &Path, ckpt: &Path) -> Result<bool, ArmsError> {
    let name = ckpt.file_name().unwrap_or(ckpt.as_os_str());
    let path = dir.join(name);
    match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&path)
    {
        Ok(_) => Ok(true),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(false),
        Err(e) => Err(ArmsError::Claim {
            path,
            message: e.to_string(),
        }),
    }
}

/// Where seed `seed`'s training of `arm` is checkpointed: `out/checkpoints/<arm>-seed<k>`, or
/// for vanilla under `shared_vanilla` when runs share it.
pub fn checkpoint_dir(out: &Path, shared_vanilla: Option<&Path>, arm: Arm, seed: u64) -> PathBuf {
    let dir = match (arm, shared_vanilla) {
        (Arm::Vanilla, Some(shared)) => shared.to_path_buf(),
        _ => out.join("checkpoints"),
    };
    dir.join(format!("{}-seed{seed}", arm.name()))
}

/// One arm's result for one seed.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ArmResult {
    pub arm: String,
    pub seed: u64,
    pub metrics: Metrics,
    pub state: RunState,
    pub seconds: f64,
    /// The learned scalar of an `x + s a` (gain) or `x + g (s a)` (gate) injection; for the
    /// per-step and per-channel gates, the mean of their entries.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub injection_gain: Option<f64>,
    /// ||W||_F of a learned map W (`adapter.weight`): how much of the added features the branch
    /// took in (a ridge prior keeps it small where they carry nothing).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub injection_weight_norm: Option<f64>,
}

/// Sequences of one branch for the three splits.
pub struct BranchData {
    /// The fit part of the training split (trained on).
    pub train: SequenceSet,
    /// The selection part (the best epoch and early stopping are decided on it).
    pub selection: SequenceSet,
    /// Reported only.
    pub val: SequenceSet,
}

pub fn load_branch(
    root: &DataRoot,
    splits: &crate::splits::Splits,
    branch: &str,
    task: Task,
) -> Result<BranchData, rulstm::dataset::DatasetError> {
    let store = match branch {
        "flow" => &root.flow,
        _ => &root.rgb,
    };
    let c = root.annotations.actions.num_actions();
    let sc = SamplerConfig::default();
    let load = |name: &str, segments: &[rulstm::Segment]| {
        SequenceSet::load(name, segments, store, task, c, &sc)
    };
    Ok(BranchData {
        train: load("fit", &splits.fit)?,
        selection: load("selection", &splits.selection)?,
        val: load("validation", &splits.validation)?,
    })
}

/// Trains one arm with one seed (SCP first when the preset asks for it) on the fit part, picks
/// its epoch on the selection part (stopping early when the preset has a patience), and
/// evaluates it on validation. Checkpoints go to `ckpt/` so an interrupted run resumes; what they were trained on
/// is recorded there first and a resume on other inputs is refused (`inputs::ArmInputs`). With `adapted` (the
/// fit, selection and validation HM features and a learned injection), the branch adds them
/// itself (x + s a, x + W a + b, ...); the learned parameters are written to
/// `ckpt/injection.safetensors`. Every product of training and evaluation is at `precision`.
pub fn train_arm(
    root: &DataRoot,
    data: &BranchData,
    arm: &str,
    preset: &RuLstmPreset,
    seed: u64,
    ckpt: &Path,
    adapted: Option<([&tch::Tensor; 3], &Injection)>,
    device: Device,
    precision: Precision,
) -> Result<ArmResult, ArmsError> {
    let _precision = scoped(precision);
    let t0 = std::time::Instant::now();
    let vs = nn::VarStore::new(device);
    let cfg = RuLstmConfig {
        feat_in: data.train.dim(),
        hidden: preset.hidden,
        num_class: root.annotations.actions.num_actions(),
        dropout: preset.dropout,
    };
    inputs::ArmInputs {
        arm: arm.into(),
        seed,
        model: cfg.clone(),
        // a resume may train for more epochs (`fit` checks the rest of its configuration); an
        // arm without an injection has no HM dropout, so vanilla checkpoints stay shared
        preset: RuLstmPreset {
            epochs: 0,
            hm_dropout: if adapted.is_some() {
                preset.hm_dropout
            } else {
                0.0
            },
            ..preset.clone()
        },
        training_sequences: inputs::sequences_digest(&data.train),
        selection_sequences: inputs::sequences_digest(&data.selection),
        validation_sequences: inputs::sequences_digest(&data.val),
        adapter_features: adapted.map(|(a, _)| a.map(inputs::tensor_hex)),
        injection: adapted.map(|(_, i)| i.clone()),
        device: match device {
            Device::Cuda(n) => Some(format!("cuda:{n}")),
            _ => None,
        },
        precision: (precision != Precision::F32).then(|| precision.name().into()),
    }
    .record_or_check(ckpt)?;
    let model = {
        let _rng = common::rng::torch_rng();
        tch::manual_seed(seed as i64);
        let branch = Branch::new(&vs.root(), &cfg, adapted.map(|(_, i)| i));
        match adapted {
            Some(_) => branch.with_hm_dropout(preset.hm_dropout),
            None => branch,
        }
    };
    let added = (adapted.map(|(a, _)| a[0]), adapted.map(|(a, _)| a[1]));
    let base = TrainConfig {
        epochs: preset.epochs,
        batch_size: preset.batch_size,
        lr: preset.lr,
        momentum: preset.momentum,
        seed,
        unroll: Unroll::Repeat,
        patience: preset.patience,
        selection: preset.selection,
        selection_folds: preset.selection_folds,
        stop_after: None,
    };
    // SCP pre-training (when the preset has it), then the anticipation objective, each resumable
    let stage = |tc: &TrainConfig, dir: &str| {
        fit(
            &model,
            &vs,
            &[&data.train],
            &[&data.selection],
            added,
            &root.annotations.actions,
            tc,
            Some(&ckpt.join(dir)),
            true,
            &mut |_, _| {},
        )
    };
    if preset.scp_epochs > 0 {
        let scp = TrainConfig {
            epochs: preset.scp_epochs,
            unroll: Unroll::SequenceCompletion,
            ..base.clone()
        };
        stage(&scp, "scp")?;
    }
    let state = stage(&base, "fine")?;
    let injection = model.injection_parameters();
    if !injection.is_empty() {
        let path = ckpt.join("injection.safetensors");
        tch::Tensor::write_safetensors(&injection, &path).map_err(|e| ArmsError::Save {
            path,
            message: e.to_string(),
        })?;
    }
    let metrics = evaluate_sets(
        &model,
        &[&data.val],
        adapted.map(|(a, _)| a[2]),
        &root.annotations.actions,
        root.annotations.many_shot.as_ref(),
        512,
    );
    Ok(ArmResult {
        arm: arm.into(),
        seed,
        metrics,
        state,
        seconds: t0.elapsed().as_secs_f64(),
        injection_gain: injection
            .iter()
            .find(|(n, _)| {
                ["adapter.gain", "adapter.gate", "adapter.sum_gate"].contains(&n.as_str())
            })
            .map(|(_, g)| g.mean(tch::Kind::Double).double_value(&[])),
        injection_weight_norm: injection
            .iter()
            .find(|(n, _)| n == "adapter.weight")
            .map(|(_, w)| w.norm().double_value(&[])),
    })
}

/// Whether the training in `ckpt` (a `<arm>-seed<k>` folder of [`train_arms`]) has finished:
/// its final stage's `state.json` ran all its epochs or stopped early. Missing or unreadable
/// state counts as unfinished (training it resumes or starts it).
pub fn training_finished(ckpt: &Path) -> bool {
    let state = std::fs::read_to_string(ckpt.join("fine").join("state.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<RunState>(&t).ok());
    state.is_some_and(|s| {
        s.epochs_done >= s.config.epochs || rulstm::train::stopped_early(&s, &s.config)
    })
}

/// How many of the (seed, arm) trainings of `arms` x seeds 0..`seeds` under `out/checkpoints/`
/// are not finished ([`training_finished`]).
pub fn trainings_left(out: &Path, arms: &[Arm], seeds: usize) -> usize {
    (0..seeds)
        .flat_map(|seed| arms.iter().map(move |a| (seed, *a)))
        .filter(|(seed, a)| {
            !training_finished(
                &out.join("checkpoints")
                    .join(format!("{}-seed{seed}", a.name())),
            )
        })
        .count()
}

/// Errors of the arms stage.
#[derive(Debug, thiserror::Error)]
pub enum ArmsError {
    #[error("adding the HM features to the branch's sequences: {0}")]
    Added(#[from] rulstm::dataset::DatasetError),
    #[error(transparent)]
    Train(#[from] rulstm::train::TrainError),
    #[error(transparent)]
    Inputs(#[from] inputs::InputsError),
    #[error("{path}: writing the learned injection: {message}")]
    Save {
        path: std::path::PathBuf,
        message: String,
    },
    #[error("the {arm} arm's probe-chosen injection needs what was chosen on the selection part before training (its gains, and for add-probe-subspace its map); none were given")]
    SumGains { arm: &'static str },
    #[error("HM dropout leaves out the {arm} arm's injected term, but with --injection add its sequences already hold x + a (use a form whose branch injects, e.g. --injection add-probe-uniform --sum-gain 0 for x + a)")]
    HmDropoutNeedsInjection { arm: &'static str },
    #[error("{path}: claiming the training for this worker: {message}")]
    Claim {
        path: std::path::PathBuf,
        message: String,
    },
}

/// An arm of the comparison: what its branch adds to its input. All arms share the seeds, the
/// RU-LSTM settings and the injection form.
#[derive(
    Clone,
    Copy,
    PartialEq,
    Eq,
    Debug,
    Hash,
    PartialOrd,
    Ord,
    Serialize,
    Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Arm {
    /// Nothing: RU-LSTM as the reference trains it.
    Vanilla,
    /// Uni-Hand's denoised future HM tokens (the paper's enhanced branch).
    Enhanced,
    /// Uni-Hand's past HM tokens only: what its encoders know without forecasting.
    PastTokens,
    /// The observed track (past waypoints and egomotion of the same windows), no Uni-Hand.
    ObservedTrack,
    /// With `--cross-fit`: the enhanced arm without it (the fit clips' HM features from the
    /// Uni-Hand trained on those very clips).
    InSample,
}

impl Arm {
    /// The arm's name in results, folders and tables.
    pub fn name(self) -> &'static str {
        match self {
            Arm::Vanilla => "vanilla",
            Arm::Enhanced => "enhanced",
            Arm::PastTokens => "past-tokens",
            Arm::ObservedTrack => "observed-track",
            Arm::InSample => "in-sample",
        }
    }

    pub fn describe(self) -> &'static str {
        match self {
            Arm::Vanilla => "vanilla RU-LSTM",
            Arm::Enhanced => "+ Uni-Hand future tokens (the denoised forecast)",
            Arm::PastTokens => "+ Uni-Hand past tokens only (its encoders, no forecasting)",
            Arm::ObservedTrack => "+ observed-track features (no Uni-Hand)",
            Arm::InSample => {
                "+ Uni-Hand future tokens, the fit clips' from the Uni-Hand trained on them (no cross-fitting)"
            }
        }
    }

    /// The arms beyond the main comparison that `--arms` may add.
    pub const EXTRA: [Arm; 3] = [Arm::PastTokens, Arm::ObservedTrack, Arm::InSample];
}

/// Every arm's results, seed by seed (`vanilla[i]`, `enhanced[i]` and each other arm's `[i]`
/// share seed i).
pub struct ArmResults {
    pub vanilla: Vec<ArmResult>,
    pub enhanced: Vec<ArmResult>,
    /// The arms beyond vanilla and enhanced (`--arms`), in the order asked.
    pub others: Vec<(Arm, Vec<ArmResult>)>,
}

impl ArmResults {
    pub fn all(&self) -> Vec<ArmResult> {
        self.vanilla
            .iter()
            .chain(&self.enhanced)
            .chain(self.others.iter().flat_map(|(_, r)| r))
            .cloned()
            .collect()
    }

    /// One arm's results over the seeds.
    pub fn of(&self, arm: Arm) -> Option<&[ArmResult]> {
        match arm {
            Arm::Vanilla => Some(&self.vanilla),
            Arm::Enhanced => Some(&self.enhanced),
            a => self
                .others
                .iter()
                .find(|(o, _)| *o == a)
                .map(|(_, r)| r.as_slice()),
        }
    }
}

/// The vanilla arm's trainings of `work.share` alone, which need no Uni-Hand: `run`'s first
/// worker trains them while Uni-Hand trains. Returns how many it trained.
pub fn train_vanilla(
    root: &DataRoot,
    data: &BranchData,
    preset: &RuLstmPreset,
    seeds: usize,
    out: &Path,
    work: &ArmWork,
    progress: &mut dyn FnMut(&ArmResult),
) -> Result<usize, ArmsError> {
    let mut trained = 0;
    for seed in 0..seeds as u64 {
        let ckpt = checkpoint_dir(out, None, Arm::Vanilla, seed);
        // Task shares count every arm of a seed: only claims work without the full list
        if matches!(work.share, Share::Claimed(_)) && work.share.takes(0, &ckpt)? {
            let r = train_arm(
                root,
                data,
                Arm::Vanilla.name(),
                preset,
                seed,
                &ckpt,
                None,
                work.device,
                work.precision,
            )?;
            progress(&r);
            trained += 1;
        }
    }
    Ok(trained)
}

/// The arms stage of a run: vanilla, enhanced and the `extra` arms (each with its added
/// features) for seeds 0..`seeds`, checkpoints under `out/checkpoints/<arm>-seed<k>/` (an
/// interrupted run resumes); with `shared_vanilla` the vanilla arm's go to
/// `shared_vanilla/vanilla-seed<k>/`, so runs that differ only in the other arms train it once
/// (its recorded inputs still guard the reuse). With `InjectionForm::Add` an arm's sequences hold
/// x + a; with a learned form the branch adds its features itself. `progress` after each arm and
/// seed.
#[allow(clippy::too_many_arguments)]
pub fn train_arms(
    root: &DataRoot,
    data: &BranchData,
    added: &crate::fusion::AddedFeatures,
    extra: &[(Arm, &crate::fusion::AddedFeatures)],
    form: InjectionForm,
    ridge_decay: f64,
    sum_gains: &[(Arm, crate::fusion::FixedSum)],
    preset: &RuLstmPreset,
    seeds: usize,
    out: &Path,
    shared_vanilla: Option<&Path>,
    work: ArmWork,
    progress: &mut dyn FnMut(&ArmResult),
) -> Result<ArmResults, ArmsError> {
    let device = work.device;
    // the (seed, arm) trainings in order: seed 0's vanilla, its adding arms, seed 1's vanilla, ...
    let mut job = 0usize;
    let mut mine = |ckpt: &Path| {
        job += 1;
        work.share.takes(job - 1, ckpt)
    };
    /// What one adding arm trains on: x + a sequences, or x with the branch's injection of a.
    struct Adding<'a> {
        arm: Arm,
        added: &'a crate::fusion::AddedFeatures,
        injection: Option<Injection>,
        summed: Option<BranchData>,
    }
    let mut adding = Vec::new();
    for (arm, a) in std::iter::once((Arm::Enhanced, added)).chain(extra.iter().copied()) {
        let gains = sum_gains.iter().find(|(g, _)| *g == arm).map(|(_, g)| g);
        if form.probe_chosen() && gains.is_none() {
            return Err(ArmsError::SumGains { arm: arm.name() });
        }
        let injection = form.branch_injection(&data.train.features, &a.train, ridge_decay, gains);
        if form.probe_chosen() && injection.is_none() {
            // a chosen sum without its map (`add-probe-subspace`)
            return Err(ArmsError::SumGains { arm: arm.name() });
        }
        if preset.hm_dropout > 0.0 && injection.is_none() {
            return Err(ArmsError::HmDropoutNeedsInjection { arm: arm.name() });
        }
        let summed = match injection {
            Some(_) => None,
            None => Some(BranchData {
                train: data.train.with_added(&a.train)?,
                selection: data.selection.with_added(&a.selection)?,
                val: data.val.with_added(&a.val)?,
            }),
        };
        adding.push(Adding {
            arm,
            added: a,
            injection,
            summed,
        });
    }
    let mut results = ArmResults {
        vanilla: Vec::new(),
        enhanced: Vec::new(),
        others: extra.iter().map(|(a, _)| (*a, Vec::new())).collect(),
    };
    for seed in 0..seeds as u64 {
        let ckpt = |arm: Arm| checkpoint_dir(out, shared_vanilla, arm, seed);
        if mine(&ckpt(Arm::Vanilla))? {
            let r = train_arm(
                root,
                data,
                "vanilla",
                preset,
                seed,
                &ckpt(Arm::Vanilla),
                None,
                device,
                work.precision,
            )?;
            progress(&r);
            results.vanilla.push(r);
        }
        for a in &adding {
            if !mine(&ckpt(a.arm))? {
                continue;
            }
            let adapted = a
                .injection
                .as_ref()
                .map(|i| ([&a.added.train, &a.added.selection, &a.added.val], i));
            let arm_data = a.summed.as_ref().unwrap_or(data);
            let r = train_arm(
                root,
                arm_data,
                a.arm.name(),
                preset,
                seed,
                &ckpt(a.arm),
                adapted,
                device,
                work.precision,
            )?;
            progress(&r);
            match a.arm {
                Arm::Enhanced => results.enhanced.push(r),
                arm => results
                    .others
                    .iter_mut()
                    .find(|(o, _)| *o == arm)
                    .expect("an asked arm")
                    .1
                    .push(r),
            }
        }
    }
    Ok(results)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_state(out: &Path, name: &str, epochs_done: usize, best_epoch: usize) {
        let dir = out.join("checkpoints").join(name).join("fine");
        std::fs::create_dir_all(&dir).unwrap();
        let state = RunState {
            config: TrainConfig {
                epochs: 40,
                patience: Some(5),
                ..TrainConfig::default()
            },
            epochs_done,
            best_epoch,
            best_score: 0.5,
            history: Vec::new(),
        };
        std::fs::write(
            dir.join("state.json"),
            serde_json::to_string(&state).unwrap(),
        )
        .unwrap();
    }

    #[test]
    fn a_claimed_training_goes_to_one_worker_and_a_finished_one_to_none() {
        let out = tempfile::tempdir().unwrap();
        let out = out.path();
        let claims = out.join("claims");
        std::fs::create_dir_all(&claims).unwrap();
        let share = Share::Claimed(claims.clone());
        let seed0 = checkpoint_dir(out, None, Arm::Vanilla, 0);
        assert!(share.takes(0, &seed0).unwrap());
        assert!(!share.takes(0, &seed0).unwrap(), "claimed once only");
        write_state(out, "enhanced-seed0", 40, 39);
        let done = checkpoint_dir(out, None, Arm::Enhanced, 0);
        assert!(
            !share.takes(1, &done).unwrap(),
            "finished: nobody trains it"
        );
        assert!(!claims.join("enhanced-seed0").exists());
        // a claims folder that cannot be written is an error naming it
        let e = Share::Claimed(out.join("missing"))
            .takes(2, &checkpoint_dir(out, None, Arm::Vanilla, 1))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing") && e.contains("vanilla-seed1"), "{e}");
        // the shared vanilla folder of tune-injection
        let shared = out.join("shared");
        assert_eq!(
            checkpoint_dir(out, Some(&shared), Arm::Vanilla, 2),
            shared.join("vanilla-seed2")
        );
    }

    #[test]
    fn a_training_is_finished_when_it_ran_its_epochs_or_stopped_early() {
        let out = tempfile::tempdir().unwrap();
        let out = out.path();
        write_state(out, "vanilla-seed0", 40, 39); // every epoch
        write_state(out, "enhanced-seed0", 12, 6); // 5 epochs past its best: stopped
        write_state(out, "vanilla-seed1", 10, 6); // interrupted
        std::fs::create_dir_all(out.join("checkpoints/enhanced-seed1/fine")).unwrap();
        std::fs::write(out.join("checkpoints/enhanced-seed1/fine/state.json"), "{").unwrap();
        let arms = [Arm::Vanilla, Arm::Enhanced];
        assert!(training_finished(&out.join("checkpoints/vanilla-seed0")));
        assert!(training_finished(&out.join("checkpoints/enhanced-seed0")));
        assert!(!training_finished(&out.join("checkpoints/vanilla-seed1")));
        // unreadable or missing state: to be trained
        assert_eq!(trainings_left(out, &arms, 2), 2);
        assert_eq!(trainings_left(out, &arms, 3), 4);
        assert_eq!(trainings_left(out, &[Arm::ObservedTrack], 1), 1);
    }
}
