//! `experiments run <task> --branch rgb|flow`: the main job as a chain of typed stages, each
//! owned by a library module: data root -> Uni-Hand (`unihand_job`) -> HM cache (`cache_job`) ->
//! added features (`fusion`) -> RU-LSTM arms (`arms`) -> paired statistics and report (`report`).

use super::data::{synth_world, SynthArgs};
use super::{open_root, RunPreset};
use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use common::device::ComputeDevice;
use common::precision::Precision;
use experiments::arms::{Arm, ArmResults, BranchData, RuLstmPreset};
use experiments::cross_fit::EvalSource;
use experiments::data_root::DataRoot;
use experiments::fusion::{AddedFeatures, Control, HmScaling, InjectionForm};
use experiments::report::run::RunReport;
use experiments::report::Steps;
use experiments::synth::{Family, Preset};
use experiments::unihand_job::RunUniHand;
use feature_cache::hm_cache::HmCache;
use feature_cache::merge::ShardSpec;
use rulstm::dataset::Task;
use std::path::{Path, PathBuf};

/// The evaluation protocol: a paper table.
#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum Protocol {
    Anticipation,
    EarlyRecognition,
    Recognition,
}

impl Protocol {
    /// The RU-LSTM task whose steps the protocol reads (recognition: early recognition's last).
    pub fn task(self) -> Task {
        match self {
            Protocol::Anticipation => Task::Anticipation,
            Protocol::EarlyRecognition | Protocol::Recognition => Task::EarlyRecognition,
        }
    }

    fn steps(self) -> Steps {
        match self {
            Protocol::Recognition => Steps::Last,
            _ => Steps::All,
        }
    }

    fn name(self) -> String {
        format!("{self:?}").to_lowercase()
    }
}

/// The RU-LSTM branch's input modality.
#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum Modality {
    Rgb,
    Flow,
}

impl Modality {
    pub fn name(self) -> &'static str {
        match self {
            Modality::Rgb => "rgb",
            Modality::Flow => "flow",
        }
    }
}

#[derive(Args, Clone)]
pub struct RunArgs {
    #[arg(value_enum, value_name = "TASK")]
    pub protocol: Protocol,
    #[arg(long, value_enum, default_value_t = Modality::Rgb)]
    pub branch: Modality,
    /// Data root; without it the built-in `small` world is generated once into .cache/worlds/.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Seeds per arm.
    #[arg(long, default_value_t = 5, value_parser = super::positive)]
    pub seeds: usize,
    /// Output folder (default runs/<date>-<task>-<branch>-<key>/, the key a digest of the data
    /// root's content and every setting that changes features or training).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = RunPreset::Quick)]
    pub preset: RunPreset,
    /// Hand signal of the built-in world (ignored with --data).
    #[arg(long, default_value_t = 1.0)]
    pub hand_signal: f64,
    /// Family of the built-in world (ignored with --data): layout (`small`, the default), gaze
    /// (the head centres the target) or buildup (the running action's evidence grows over the
    /// action: early recognition off the ceiling); see docs/synthetic_world.md.
    #[arg(long, value_enum, default_value_t = Family::Layout)]
    pub world: Family,
    /// Seed of the built-in world (ignored with --data).
    #[arg(long, default_value_t = 0)]
    pub world_seed: u64,
    /// Override the preset's RU-LSTM training epochs.
    #[arg(long, value_parser = super::positive)]
    pub epochs: Option<usize>,
    /// Override the preset's RU-LSTM hidden size.
    #[arg(long, value_parser = super::positive)]
    pub hidden: Option<usize>,
    /// Override the preset's batch size.
    #[arg(long, value_parser = super::positive)]
    pub batch_size: Option<usize>,
    /// Override the preset's learning rate.
    #[arg(long)]
    pub lr: Option<f64>,
    /// Override the preset's dropout.
    #[arg(long)]
    pub dropout: Option<f64>,
    /// Override the preset's early-stopping patience (epochs without a better selection
    /// score); 0 trains every epoch up to the cap and keeps the best.
    #[arg(long)]
    pub patience: Option<usize>,
    /// Override what epochs are selected on (`reference`: top-5 action at 1 s; `mean-over-steps`:
    /// its mean over the 8 anticipation steps).
    #[arg(long, value_enum)]
    pub selection_score: Option<SelectionScoreArg>,
    /// Also record each epoch's per-step selection accuracy on K folds of the selection videos
    /// (for `experiments tune-stopping`; changes no result).
    #[arg(long, value_name = "K", value_parser = super::positive)]
    pub selection_folds: Option<usize>,
    /// Opt-in: sample Uni-Hand's HMF with the posterior respaced over the visited timesteps
    /// (not the public code's rule; listed as a deviation).
    #[arg(long)]
    pub respaced_sampling: bool,
    /// How the HM features are scaled before the addition (default: the preset's; quick centres
    /// them, paper adds them raw as the paper does). See `HmScaling`.
    #[arg(long, value_enum)]
    pub hm_scaling: Option<HmScaling>,
    /// How the enhanced branch adds the HM features a to its input x, always additively: add
    /// (x + a), gain (x + s a, learned s), affine (x + W a + b, learned), matched (x + W a, W
    /// initialised to diag(sd(x) / sd(a)) on the fit part, learned), gated (x + W (s a), s =
    /// sd(x) / sd(a) fixed, W learned from 0), ridge (gated with (λ / 2) ||W||² in the loss,
    /// `--ridge-decay`), gate (x + g (s a), one scalar g learned from 0), gate-steps (one g per
    /// sequence step), gate-channels (one g per feature channel), gate-shared (a shared g plus
    /// per-channel deviations), add-gate (x + a + g (s a): the paper's sum plus gate's scalar),
    /// add-gate-steps (add-gate with one g per sequence step), add-probe-steps (the sum plus one
    /// fixed gain per step, chosen on the selection part by a linear probe), add-probe (the same
    /// with one gain for every step), add-probe-uniform (add-probe with one scalar scale),
    /// add-probe-subspace (add-probe with a fixed map writing the latents' 8 most discriminative
    /// directions into the features' 8 quietest), add-probe-subspace-matched (the same, each
    /// routed direction as loud as the features' average one), add-probe-rotated (every
    /// direction routed: add-probe-uniform's a rotated so that its most discriminative
    /// directions meet the features' quietest), add-probe-running (add-probe-uniform's scale,
    /// one gain per step chosen by a probe of the running mean of the input over steps 0..t,
    /// made non-increasing over the steps). Default: add, the paper's fusion. See docs/runs.md.
    #[arg(long, value_enum)]
    pub injection: Option<InjectionForm>,
    /// The ridge form's weight λ: (λ / 2) ||W||² joins the training loss.
    #[arg(long, default_value_t = experiments::fusion::RIDGE_DECAY)]
    pub ridge_decay: f64,
    /// A probe-chosen form's gain γ, given at every step instead of chosen by the probes: a
    /// candidate of a choice made on the arms' own selection scores (docs/runs.md).
    #[arg(long)]
    pub sum_gain: Option<f64>,
    /// HM dropout Q: each training clip of the adding arms loses its whole injected term with
    /// probability Q, so the recogniser also learns to answer from the features alone; every
    /// selection and validation clip keeps it. Needs a form whose branch injects (not `add`;
    /// `--injection add-probe-uniform --sum-gain 0` is x + a). Default 0: never.
    #[arg(long, value_name = "Q")]
    pub hm_dropout: Option<f64>,
    /// The same as `--injection affine` (kept for existing scripts).
    #[arg(long, hide = true)]
    pub hm_adapter: bool,
    /// Use this HM cache (from `cache build`) instead of training Uni-Hand and building one; it is
    /// checked (clips, width, steps) before any training.
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// A control run (see `reproduce`): shuffled-cache or hands-only.
    #[arg(long, value_enum, default_value_t = Control::None)]
    pub control: Control,
    /// Fraction of the training videos held out as the selection part (epochs and early
    /// stopping are decided on it; validation is only reported).
    #[arg(long, default_value_t = 0.15)]
    pub selection_fraction: f64,
    /// Seed of the draw of the selection videos.
    #[arg(long, default_value_t = 0)]
    pub selection_seed: u64,
    /// Name the selection videos instead of drawing them (comma-separated video ids).
    #[arg(long, value_delimiter = ',')]
    pub selection_videos: Option<Vec<String>>,
    /// The arms, paired over the same seeds: vanilla and enhanced (the main comparison, always
    /// run), past-tokens (Uni-Hand's past HM tokens only) and observed-track (the windows' past
    /// waypoints and egomotion, no Uni-Hand). See docs/runs.md.
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Arm::Vanilla, Arm::Enhanced])]
    pub arms: Vec<Arm>,
    /// Cross-fitting: the fit part's clips get HM features from K Uni-Hands, each trained
    /// without those clips' videos (selection and validation clips from the Uni-Hand trained on
    /// the whole fit part). Off by default; `--arms ...,in-sample` adds the enhanced arm without
    /// it. See docs/runs.md.
    #[arg(long, value_parser = super::positive)]
    pub cross_fit: Option<usize>,
    /// With --cross-fit: where the selection and validation clips' HM features come from: the
    /// Uni-Hand trained on the whole fit part with the fit clips' fold features mapped into its
    /// coordinates by a linear map per fold (aligned), one fold's Uni-Hand each (fold, videos
    /// dealt like the fit part's), or the whole-fit-part Uni-Hand unaligned (full).
    #[arg(long, value_enum, default_value_t = EvalSource::Aligned)]
    pub cross_fit_eval: EvalSource,
    /// Where the vanilla arm's checkpoints go when runs share them (`tune-injection`); its
    /// recorded inputs refuse a reuse on other inputs.
    #[arg(skip)]
    pub shared_vanilla: Option<PathBuf>,
    /// Train only task K of N's share of the (seed, arm) trainings (k mod N = K, in the order
    /// seed 0's vanilla, its other arms, seed 1's ...) and stop without a report; a run without
    /// it then evaluates every arm from its checkpoints and writes the report. For job arrays
    /// (scripts/slurm/run_arms.sbatch).
    #[arg(long, value_name = "K/N", conflicts_with = "workers")]
    pub arm_task: Option<ShardSpec>,
    /// One of `run`'s own workers: train the unfinished trainings first claimed in DIR (the
    /// vanilla ones at once, the rest when the parent has written DIR/prepared); no report.
    #[arg(long, value_name = "DIR", hide = true, conflicts_with_all = ["arm_task", "workers"])]
    pub arm_claims: Option<PathBuf>,
    /// Stop after the stages before the arms (Uni-Hand trained, caches built): the first job of
    /// a job array, so that its tasks reuse them instead of training them side by side.
    #[arg(long, conflicts_with_all = ["arm_task", "workers"])]
    pub prepare_only: bool,
    /// Train the arms in N child processes of one libtorch thread each, which take the
    /// trainings as they free up: up to N - 1 train the vanilla arms while this process trains
    /// Uni-Hand on the threads left, the cache is built in parts by the free processes, then the
    /// rest join; then evaluate and report. Without it: one per CPU core, at most one per
    /// (seed, arm) training still to train, on the CPU only (each holds the run's sequences in
    /// memory; `--workers 1` trains in this process).
    #[arg(long, value_name = "N", value_parser = super::positive)]
    pub workers: Option<usize>,
    /// Where Uni-Hand, the cache build, the RU-LSTM arms and the probes run: cpu, cuda or
    /// cuda:N (a CUDA libtorch is needed; README). Data is batched on the CPU either way.
    #[arg(long, default_value = "cpu")]
    pub device: ComputeDevice,
    /// Precision of the matrix products of Uni-Hand's training and sampling, the cache build and
    /// the RU-LSTM arms' training and evaluation: f32, or bf16 (bf16 operands, float32 results;
    /// everything else stays float32, docs/runs.md "Precision"). The linear probes stay f32. A
    /// bf16 run gets its own Uni-Hand, cache and run folder.
    #[arg(long, default_value = "f32")]
    pub precision: Precision,
}

/// What a run leaves for `reproduce` and `tune-injection`.
pub struct RunOutcome {
    pub rows: Vec<experiments::report::ComparisonRow>,
    pub verdict: String,
    pub seconds: f64,
    pub arms: ArmResults,
    /// The forecast against the observed track, when that arm ran.
    pub forecast_vs_track: Option<String>,
    /// Every arm comparison (`report::arms::arm_comparisons`).
    pub arm_comparisons: Vec<experiments::report::arms::ArmComparison>,
}

/// `--selection-score`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SelectionScoreArg {
    Reference,
    MeanOverSteps,
}

impl From<SelectionScoreArg> for rulstm::train::SelectionScore {
    fn from(a: SelectionScoreArg) -> Self {
        match a {
            SelectionScoreArg::Reference => rulstm::train::SelectionScore::Reference,
            SelectionScoreArg::MeanOverSteps => rulstm::train::SelectionScore::MeanOverSteps,
        }
    }
}

impl RunArgs {
    /// The default arguments of a task and branch (what the CLI gives with no other flag).
    pub fn new(protocol: Protocol, branch: Modality, out: PathBuf) -> Self {
        RunArgs {
            protocol,
            branch,
            data: None,
            seeds: 5,
            out: Some(out),
            preset: RunPreset::Quick,
            hand_signal: 1.0,
            world: Family::Layout,
            world_seed: 0,
            epochs: None,
            hidden: None,
            batch_size: None,
            lr: None,
            dropout: None,
            patience: None,
            selection_score: None,
            selection_folds: None,
            respaced_sampling: false,
            hm_scaling: None,
            injection: None,
            ridge_decay: experiments::fusion::RIDGE_DECAY,
            sum_gain: None,
            hm_dropout: None,
            hm_adapter: false,
            cache: None,
            control: Control::None,
            selection_fraction: 0.15,
            selection_seed: 0,
            selection_videos: None,
            arms: vec![Arm::Vanilla, Arm::Enhanced],
            cross_fit: None,
            cross_fit_eval: Default::default(),
            shared_vanilla: None,
            arm_task: None,
            arm_claims: None,
            prepare_only: false,
            workers: None,
            device: ComputeDevice::CPU,
            precision: Precision::F32,
        }
    }

    pub(super) fn selection(&self) -> experiments::splits::SelectionSpec {
        experiments::splits::SelectionSpec {
            fraction: self.selection_fraction,
            seed: self.selection_seed,
            videos: self.selection_videos.clone(),
        }
    }

    /// The RU-LSTM settings: the preset's, with the flags' overrides.
    fn rulstm_preset(&self) -> RuLstmPreset {
        let task = self.protocol.task();
        let mut p = match self.preset {
            RunPreset::Quick => RuLstmPreset::quick(task),
            RunPreset::Paper => {
                eprintln!("note: --preset paper uses the reference's RU-LSTM settings (hidden 1024, 100 SCP + 100 epochs); on real EK55 with a CPU that is days to weeks");
                RuLstmPreset::paper(task)
            }
        };
        p.epochs = self.epochs.unwrap_or(p.epochs);
        p.hidden = self.hidden.unwrap_or(p.hidden);
        p.batch_size = self.batch_size.unwrap_or(p.batch_size);
        p.lr = self.lr.unwrap_or(p.lr);
        p.dropout = self.dropout.unwrap_or(p.dropout);
        p.hm_dropout = self.hm_dropout.unwrap_or(p.hm_dropout);
        if let Some(k) = self.patience {
            p.patience = (k > 0).then_some(k);
        }
        if let Some(score) = self.selection_score {
            p.selection = score.into();
        }
        p.selection_folds = self.selection_folds.or(p.selection_folds);
        p
    }

    /// The injection form: the flag's (`--hm-adapter` is `affine`), else x + a. `tune-injection`
    /// chose `affine` on the selection part, but x + W a + b gains in the `layout` world whose
    /// hands carry nothing (docs/runs.md), so it is not the default.
    pub fn injection(&self) -> InjectionForm {
        match (self.injection, self.hm_adapter) {
            (Some(form), _) => form,
            (None, true) => InjectionForm::Affine,
            (None, false) => InjectionForm::Add,
        }
    }

    /// The HM scaling: the flag's, else the preset's (quick centres, paper adds raw as the paper).
    fn scaling(&self) -> HmScaling {
        self.hm_scaling.unwrap_or(match self.preset {
            RunPreset::Quick => HmScaling::Centred,
            RunPreset::Paper => HmScaling::Raw,
        })
    }

    fn unihand_config(&self, feat_dim: usize) -> hmf::model::UniHandConfig {
        let mut cfg = match self.preset {
            RunPreset::Quick => hmf::model::UniHandConfig::quick(feat_dim),
            RunPreset::Paper => hmf::model::UniHandConfig::paper(feat_dim),
        };
        cfg.ablation.respaced_sampling |= self.respaced_sampling;
        cfg.ablation.visual_input = self.control != Control::HandsOnly;
        cfg
    }

    /// The run's key: the data root's content fingerprint and every setting that changes the
    /// features or the training (so a same-day rerun with another control, scaling, cache or
    /// data root gets its own default folder).
    fn run_key(&self, root: &DataRoot) -> Result<String> {
        let mut settings = serde_json::json!({
            "data": root.fingerprint()?,
            "protocol": self.protocol.name(),
            "branch": self.branch.name(),
            "rulstm": self.rulstm_preset(),
            "unihand": self.unihand_config(root.rgb.dim()),
            "hm_scaling": self.scaling(),
            "injection": self.injection(),
            "control": self.control,
            "cache": self.cache,
            "selection": self.selection(),
        });
        // more arms give another folder; the main comparison alone keeps its old key
        if !self.extra_arms().is_empty() {
            settings["arms"] = serde_json::to_value(self.extra_arms())?;
        }
        if let Some(k) = self.cross_fit {
            settings["cross_fit"] = k.into();
            if self.cross_fit_eval != Default::default() {
                settings["cross_fit_eval"] = serde_json::to_value(self.cross_fit_eval)?;
            }
        }
        if self.injection() == InjectionForm::Ridge {
            settings["ridge_decay"] = self.ridge_decay.into();
        }
        // a GPU run (other kernels and generator) gets its own folder; CPU keeps the old key
        if self.device.is_cuda() {
            settings["device"] = "cuda".into();
        }
        // bf16 products give other numbers; f32 keeps the old key
        if self.precision != Precision::F32 {
            settings["precision"] = self.precision.name().into();
        }
        let text = serde_json::to_string(&settings)?;
        Ok(experiments::data_root::fingerprint(&[text.as_bytes()])[..8].to_string())
    }

    /// The main comparison must be asked for, and the past-tokens arm needs the run's Uni-Hand.
    fn check_arms(&self) -> Result<()> {
        if !(self.arms.contains(&Arm::Vanilla) && self.arms.contains(&Arm::Enhanced)) {
            anyhow::bail!("--arms: vanilla and enhanced are the main comparison and always run; name them too (e.g. --arms vanilla,enhanced,observed-track)");
        }
        if self.cache.is_some() && self.extra_arms().contains(&Arm::PastTokens) {
            anyhow::bail!("--arms past-tokens needs the run's own Uni-Hand (its past tokens are cached from it); it cannot be used with --cache");
        }
        if self.cache.is_some() && self.cross_fit.is_some() {
            anyhow::bail!(
                "--cross-fit trains the run's own Uni-Hands; it cannot be used with --cache"
            );
        }
        if self.cross_fit.is_none() && self.extra_arms().contains(&Arm::InSample) {
            anyhow::bail!("--arms in-sample is the enhanced arm without cross-fitting: it needs --cross-fit K");
        }
        match self.sum_gain {
            Some(_) if !self.injection().probe_chosen() => anyhow::bail!(
                "--sum-gain gives a probe-chosen form's gain (--injection add-probe, add-probe-uniform, ...); --injection {} has none",
                serde_json::to_value(self.injection())?.as_str().unwrap_or("?")
            ),
            Some(g) if !(g.is_finite() && g >= 0.0) => {
                anyhow::bail!("--sum-gain {g}: a gain is a finite number of at least 0")
            }
            _ => {}
        }
        match self.hm_dropout {
            Some(q) if !(0.0..1.0).contains(&q) => {
                anyhow::bail!("--hm-dropout {q}: a probability of at least 0 and below 1")
            }
            Some(q) if q > 0.0 && self.injection() == InjectionForm::Add => anyhow::bail!(
                "--hm-dropout leaves out the injected term, but with --injection add the arms' sequences already hold x + a; use a form whose branch injects (--injection add-probe-uniform --sum-gain 0 is x + a)"
            ),
            _ => {}
        }
        Ok(())
    }

    /// Every arm of the run, in training order.
    fn arms_list(&self) -> Vec<Arm> {
        [Arm::Vanilla, Arm::Enhanced]
            .into_iter()
            .chain(self.extra_arms())
            .collect()
    }

    /// The arms beyond vanilla and enhanced, in `Arm` order, each once.
    pub fn extra_arms(&self) -> Vec<Arm> {
        let mut v: Vec<Arm> = self
            .arms
            .iter()
            .copied()
            .filter(|a| Arm::EXTRA.contains(a))
            .collect();
        v.sort();
        v.dedup();
        v
    }

    fn out_dir(&self, root: &DataRoot) -> Result<PathBuf> {
        if let Some(out) = &self.out {
            return Ok(out.clone());
        }
        Ok(PathBuf::from(format!(
            "runs/{}-{}-{}-{}",
            experiments::report::utc_date().trim(),
            self.protocol.name(),
            self.branch.name(),
            self.run_key(root)?
        )))
    }
}

/// Everything a run computes before its RU-LSTM arms.
struct Prepared {
    data: PathBuf,
    root: DataRoot,
    splits: experiments::splits::Splits,
    out: PathBuf,
    preset: RuLstmPreset,
    sequences: BranchData,
    cache: HmCache,
    unihand: Option<RunUniHand>,
    cross: Option<super::run_cross_fit::CrossFit>,
    /// The enhanced arm's features, and each extra arm's.
    added: AddedFeatures,
    extra: Vec<(Arm, AddedFeatures)>,
    observed_track: Option<String>,
    /// `add-probe-steps`, `add-probe`: each adding arm's gains, as chosen on the selection part.
    sum_gains: Vec<(Arm, experiments::probe::sum_gains::SumGains)>,
}

/// The stages before the arms: data root, splits, sequences, Uni-Hand and its cache (trained and
/// built, or reused), cross-fitting, and the features every adding arm adds.
fn prepare(args: &RunArgs) -> Result<Prepared> {
    prepare_rest(args, base_stage(args)?, &mut |_, _| Ok(()))
}

/// What every process of a run loads first, none of it trained: the data root, the splits, the
/// run folder and the branch's sequences.
pub(super) struct Base {
    data: PathBuf,
    root: DataRoot,
    splits: experiments::splits::Splits,
    pub(super) out: PathBuf,
    preset: RuLstmPreset,
    sequences: BranchData,
}

fn base_stage(args: &RunArgs) -> Result<Base> {
    let preset = args.rulstm_preset();
    args.check_arms()?;
    let (data, root) = data_root(args)?;
    let (splits, out, sequences) = sequences_stage(args, &root, &preset)?;
    Ok(Base {
        data,
        root,
        splits,
        out,
        preset,
        sequences,
    })
}

/// [`prepare`] after [`base_stage`]; `after_unihand` runs once Uni-Hand is trained, before its
/// cache is built or reused (the parent of workers builds the cache in parts there).
fn prepare_rest(
    args: &RunArgs,
    base: Base,
    after_unihand: &mut dyn FnMut(&DataRoot, &RunUniHand) -> Result<()>,
) -> Result<Prepared> {
    let task = args.protocol.task();
    let Base {
        data,
        root,
        splits,
        out,
        preset,
        sequences,
    } = base;
    let (cache, unihand) = match &args.cache {
        Some(dir) => (given_cache(dir, &root)?, None),
        None => {
            let unihand = unihand_stage(args, &root, &splits)?;
            after_unihand(&root, &unihand)?;
            let cache = cache_stage(&unihand, &root, task, Default::default())?;
            (cache, Some(unihand))
        }
    };
    let cross = match (args.cross_fit, &unihand) {
        (Some(k), Some(u)) => Some(super::run_cross_fit::cross_fit_stage(
            &root,
            &splits,
            u,
            (k, args.cross_fit_eval),
            task,
            (&cache, &sequences.selection),
        )?),
        _ => None,
    };
    let added = hm_features(
        args,
        &root,
        &cache,
        cross.as_ref(),
        &sequences,
        Default::default(),
    )?;
    let (extra, observed_track) = extra_arms_stage(
        args,
        &root,
        &splits,
        &sequences,
        &cache,
        unihand.as_ref(),
        cross.as_ref(),
        &added,
    )?;
    let sum_gains = sum_gains_stage(args, &root, &out, &sequences, &added, &extra)?;
    Ok(Prepared {
        data,
        root,
        splits,
        out,
        preset,
        sequences,
        cache,
        unihand,
        cross,
        added,
        extra,
        observed_track,
        sum_gains,
    })
}

/// `--injection add-probe-steps | add-probe`: each adding arm's gains, chosen on the selection
/// part before any arm trains and saved in `OUT/injection/sum-gains-<arm>.json`, which every
/// later process of the run (workers, arm tasks) reads instead of choosing again.
fn sum_gains_stage(
    args: &RunArgs,
    root: &DataRoot,
    out: &Path,
    sequences: &BranchData,
    added: &AddedFeatures,
    extra: &[(Arm, AddedFeatures)],
) -> Result<Vec<(Arm, experiments::probe::sum_gains::SumGains)>> {
    use experiments::probe::sum_gains::{Amplification, Probed};
    if !args.injection().probe_chosen() {
        return Ok(Vec::new());
    }
    let t0 = std::time::Instant::now();
    let classes = root.annotations.actions.num_actions();
    let scored = scored_steps(args, sequences.train.features.size()[1] as usize);
    let arms = std::iter::once((Arm::Enhanced, added)).chain(extra.iter().map(|(a, f)| (*a, f)));
    let chosen = arms
        .map(|(arm, a)| {
            let path = out
                .join("injection")
                .join(format!("sum-gains-{}.json", arm.name()));
            let form = args.injection();
            let scale = form.fixed_scale(&sequences.train.features, &a.train);
            let k = form.routed_directions(&sequences.train.features, &a.train);
            let loudness = form.routed_loudness();
            let tag = match loudness {
                Some(experiments::fusion::subspace::Loudness::Total) | None => {
                    format!("subspace k={k}")
                }
                Some(l) => format!("subspace k={k} {l:?}"),
            };
            let map = || {
                experiments::fusion::subspace::subspace_map(
                    &sequences.train.features,
                    &a.train,
                    &sequences.train.labels,
                    classes,
                    &scored,
                    k,
                    loudness.unwrap_or(experiments::fusion::subspace::Loudness::Total),
                )
            };
            let amplify = match loudness {
                Some(_) => Amplification::Map {
                    tag: &tag,
                    compute: &map,
                },
                None => Amplification::Channels(&scale),
            };
            let steps = match args.sum_gain {
                Some(g) => experiments::probe::sum_gains::write_given_sum_gain(
                    &path,
                    g,
                    sequences.train.features.size()[1] as usize,
                    &scored,
                    amplify,
                ),
                None => experiments::probe::sum_gains::load_or_choose_sum_gains(
                    &path,
                    sequences,
                    a,
                    amplify,
                    classes,
                    &scored,
                    Probed::of(args.injection()),
                    args.device.tch(),
                ),
            }
            .with_context(|| format!("{}: the per-step gains", path.display()))?;
            Ok((arm, steps))
        })
        .collect::<Result<Vec<_>>>()?;
    eprintln!(
        "sum gains chosen on the selection part in {:.1} s: {}",
        t0.elapsed().as_secs_f64(),
        describe_sum_gains(args.injection(), &chosen)
    );
    Ok(chosen)
}

/// The sequence steps of the arms' selection score (the task's reported steps), of `t`.
fn scored_steps(args: &RunArgs, t: usize) -> Vec<usize> {
    let labels = args
        .protocol
        .task()
        .step_labels(&rulstm::SamplerConfig::default());
    (0..labels.len())
        .filter(|&s| args.protocol.steps().keep(s, labels.len()))
        .map(|s| s + t - labels.len())
        .collect()
}

/// "enhanced [0, 0, ..., 0.5, 1]" (per sequence step) or "enhanced 0.5" (shared) per arm.
fn describe_sum_gains(
    form: InjectionForm,
    chosen: &[(Arm, experiments::probe::sum_gains::SumGains)],
) -> String {
    chosen
        .iter()
        .map(|(arm, g)| {
            use experiments::probe::sum_gains::Probed;
            let probed = Probed::of(form);
            if let Some(given) = g.given {
                return format!("{} γ = {given} at every step (given)", arm.name());
            }
            match probed {
                Probed::ScoredSteps => {
                    format!("{} γ = {} at every step", arm.name(), g.shared.gain)
                }
                Probed::EveryStep | Probed::Running => {
                    let g: Vec<String> = g.gains(probed).iter().map(|v| format!("{v}")).collect();
                    format!(
                        "{} γ_t = [{}] (sequence steps 0-{})",
                        arm.name(),
                        g.join(", "),
                        g.len() - 1
                    )
                }
            }
        })
        .collect::<Vec<_>>()
        .join("; ")
}

/// `run --arm-task K/N`: the stages before the arms (Uni-Hand and its caches reused when built),
/// then only task K's share of the (seed, arm) trainings into the run folder's checkpoints, and
/// no report. A run without `--arm-task` afterwards evaluates every arm from its checkpoints and
/// writes the report (`run --workers N`, scripts/slurm/run_arms.sbatch).
pub fn run_arm_task(args: RunArgs, task: ShardSpec) -> Result<()> {
    let t0 = std::time::Instant::now();
    let p = prepare(&args)?;
    let extra_refs: Vec<(Arm, &AddedFeatures)> = p.extra.iter().map(|(a, f)| (*a, f)).collect();
    let arms = arms_stage(&args, &p, &extra_refs, experiments::arms::Share::Task(task))?;
    eprintln!(
        "arm task {}/{}: {} (seed, arm) trainings done in {} ({:.1} s); run without --arm-task to evaluate every arm and write the report",
        task.shard,
        task.of,
        arms.all().len(),
        p.out.join("checkpoints").display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

pub fn run(args: RunArgs) -> Result<RunOutcome> {
    let t0 = std::time::Instant::now();
    let p = prepare(&args)?;
    finish(args, p, t0)
}

/// `experiments run`: [`run`], or with `--arm-task` a share of the arms ([`run_arm_task`]);
/// unless `--workers 1` (or one core, a GPU, one training left), the arms are trained by child
/// processes ([`super::run_workers`], [`auto_workers`]), the vanilla ones from the start.
pub fn run_command(args: RunArgs) -> Result<()> {
    if let Some(task) = args.arm_task {
        return run_arm_task(args, task);
    }
    if let Some(claims) = args.arm_claims.clone() {
        return run_claiming_worker(args, &claims);
    }
    if args.prepare_only {
        let p = prepare(&args)?;
        eprintln!(
            "prepared {} (Uni-Hand and caches in .cache/); the arms are next",
            p.out.display()
        );
        return Ok(());
    }
    let t0 = std::time::Instant::now();
    let base = base_stage(&args)?;
    let n = args
        .workers
        .unwrap_or_else(|| auto_workers(&args, &base.out));
    if n == 1 {
        return finish(
            args.clone(),
            prepare_rest(&args, base, &mut |_, _| Ok(()))?,
            t0,
        )
        .map(|_| ());
    }
    // The vanilla arms need no Uni-Hand: up to n - 1 workers train them while this process
    // trains Uni-Hand on the threads left; the cache is then built in parts by this process and
    // the workers free by then, one thread each; the other workers start when it is ready.
    let vanilla_left = experiments::arms::trainings_left(&base.out, &[Arm::Vanilla], args.seeds);
    let early = (n - 1).min(vanilla_left);
    let mut workers = super::run_workers::Workers::new(&base.out)?;
    workers.start(early)?;
    let threads = tch::get_num_threads();
    if early > 0 {
        tch::set_num_threads((threads - early as i32).max(1));
        eprintln!(
            "Uni-Hand on {} libtorch thread(s) beside {early} vanilla worker(s)",
            tch::get_num_threads()
        );
    }
    let p = prepare_rest(&args, base, &mut |root, unihand| {
        if early == 0 {
            return Ok(());
        }
        tch::set_num_threads(1);
        let cache = run_cache(root, unihand, args.protocol.task());
        if cache.finished()? {
            return workers.unihand_trained(0);
        }
        // several parts a process: this process (done with Uni-Hand) and the workers (done with
        // their vanilla arms) reach the cache at different times, and small parts let the
        // first to arrive build more of it (the merged cache is the same for any count)
        let parts = ((early + 1) * CACHE_PARTS_PER_PROCESS).min(cache.max_parts());
        workers.unihand_trained(parts)?;
        cache_in_parts(&cache, parts, workers.claims())?;
        workers.wait_for_parts(|| cache_parts_finished(&cache, parts))?;
        let t_merge = std::time::Instant::now();
        let merged = cache.merge()?;
        eprintln!(
            "HM cache: {} clips merged from {} parts into {}, {:.1} s",
            merged.clips,
            merged.parts,
            cache.dir()?.display(),
            t_merge.elapsed().as_secs_f64()
        );
        Ok(())
    });
    tch::set_num_threads(threads);
    let p = match p {
        Ok(p) => p,
        Err(e) => {
            workers.stop();
            return Err(e);
        }
    };
    workers.prepared()?;
    // this process takes a worker's share itself: a worker started now would first spend its
    // start-up (data root, sequences, Uni-Hand, cache: about 20 s) loading what is loaded here
    workers.start((n - early).saturating_sub(1))?;
    tch::set_num_threads(1);
    let own = claimed_after_prepare(&args, &p, workers.claims());
    tch::set_num_threads(threads);
    if let Err(e) = own {
        workers.stop();
        return Err(e);
    }
    workers.wait()?;
    finish(args, p, t0).map(|_| ())
}

/// How many parts of the run's HM cache each process builds on average ([`run_command`]).
const CACHE_PARTS_PER_PROCESS: usize = 4;

/// `run --arm-claims DIR` (one of `run`'s workers): the vanilla trainings it claims first, then,
/// once the parent has prepared Uni-Hand and the caches ([`super::run_workers`]), every other
/// training it claims; no report.
fn run_claiming_worker(args: RunArgs, claims: &Path) -> Result<()> {
    let t0 = std::time::Instant::now();
    let base = base_stage(&args)?;
    let work = experiments::arms::ArmWork {
        device: args.device.tch(),
        precision: args.precision,
        share: experiments::arms::Share::Claimed(claims.to_path_buf()),
    };
    let mut report = |r: &experiments::arms::ArmResult| {
        eprintln!(
            "{} seed {}: best epoch {}, selection score {:.4}, {:.1} s",
            r.arm, r.seed, r.state.best_epoch, r.state.best_score, r.seconds
        )
    };
    let vanilla = experiments::arms::train_vanilla(
        &base.root,
        &base.sequences,
        &base.preset,
        args.seeds,
        &base.out,
        &work,
        &mut report,
    )?;
    eprintln!(
        "{vanilla} vanilla training(s) in {:.1} s; waiting for Uni-Hand",
        t0.elapsed().as_secs_f64()
    );
    if let Some(parts) = super::run_workers::wait_for_unihand(claims)? {
        // the parent builds the cache in parts: take those still unclaimed
        let unihand = unihand_stage(&args, &base.root, &base.splits)?;
        let cache = run_cache(&base.root, &unihand, args.protocol.task());
        cache_in_parts(&cache, parts, claims)?;
    }
    super::run_workers::wait_until_prepared(claims)?;
    let p = prepare_rest(&args, base, &mut |_, _| Ok(()))?;
    let trained = claimed_after_prepare(&args, &p, claims)?;
    eprintln!(
        "worker: {trained} more (seed, arm) trainings in {} ({:.1} s in all)",
        p.out.join("checkpoints").display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// What a worker, or the parent beside its workers, does once Uni-Hand and the caches are
/// prepared: the probes if no one has claimed them yet, then every (seed, arm) training still
/// unclaimed in `claims`. Returns how many trainings it ran.
fn claimed_after_prepare(args: &RunArgs, p: &Prepared, claims: &Path) -> Result<usize> {
    // the probes are the longest single job: the first free process fits them for the report
    if experiments::arms::claim(claims, Path::new("probes"))? {
        probe_stage(args, p)?;
    }
    let extra_refs: Vec<(Arm, &AddedFeatures)> = p.extra.iter().map(|(a, f)| (*a, f)).collect();
    let share = experiments::arms::Share::Claimed(claims.to_path_buf());
    Ok(arms_stage(args, p, &extra_refs, share)?.all().len())
}

/// The report's line on the products' precision: what ran, and on a CPU with bf16 matrix
/// instructions at f32, that bf16 is there to ask for.
fn describe_precision(p: Precision, device: tch::Device) -> String {
    let on_bf16_cpu = device == tch::Device::Cpu && common::machine::cpu_has_bf16();
    match (p, on_bf16_cpu) {
        (Precision::F32, true) => "f32 (this CPU has bf16 matrix instructions: `--precision bf16` multiplies in bf16)".into(),
        (Precision::F32, false) => "f32".into(),
        (Precision::Bf16, _) => "bf16 operands with float32 results in every matrix product of Uni-Hand, the cache and the RU-LSTM arms; the probes at f32".into(),
    }
}

/// `run` without `--workers`: one worker per core, at most one per unfinished (seed, arm)
/// training; none (this process trains) on a GPU, on one core, or with one training left. One
/// process of two threads trains the quick arms 1.35 times slower than two of one (docs/runs.md).
fn auto_workers(args: &RunArgs, out: &Path) -> usize {
    worker_count(
        matches!(args.device.tch(), tch::Device::Cpu),
        std::thread::available_parallelism().map_or(1, |n| n.get()),
        experiments::arms::trainings_left(out, &args.arms_list(), args.seeds),
    )
}

/// [`auto_workers`]' rule (1: no children).
fn worker_count(on_cpu: bool, cores: usize, trainings_left: usize) -> usize {
    if on_cpu {
        cores.min(trainings_left).max(1)
    } else {
        1
    }
}

/// Probes, the arms (resumed where trained), the comparisons and the report.
fn finish(args: RunArgs, p: Prepared, t0: std::time::Instant) -> Result<RunOutcome> {
    let task = args.protocol.task();
    let branch = args.branch.name();
    let probes = probe_stage(&args, &p)?;
    let extra_refs: Vec<(Arm, &AddedFeatures)> = p.extra.iter().map(|(a, f)| (*a, f)).collect();
    let arms = arms_stage(&args, &p, &extra_refs, experiments::arms::Share::All)?;
    let comparison = experiments::report::paired_table(
        &arms.vanilla,
        &arms.enhanced,
        step_header(task),
        args.protocol.steps(),
    );
    let arm_comparisons =
        experiments::report::arms::arm_comparisons(&arms, step_header(task), args.protocol.steps());
    let (arms_section, forecast_vs_track) =
        experiments::report::arms::arms_section(&arms, &arm_comparisons, step_header(task));
    let report = RunReport {
        title: format!("{:?}, {branch} branch", args.protocol),
        data: &p.data,
        synthetic: args.data.is_none().then(|| {
            format!(
                "`small`, {} family, seed {}, hand signal {}",
                args.world.name(),
                args.world_seed,
                args.hand_signal
            )
        }),
        seeds: args.seeds,
        preset: &p.preset,
        control: args.control,
        device: args.device.to_string(),
        precision: describe_precision(args.precision, args.device.tch()),
        seconds: t0.elapsed().as_secs_f64(),
        comparison: &comparison,
        arms: &arms,
        step_header: step_header(task),
        steps: args.protocol.steps(),
        trajectories: p.unihand.as_ref().map(|u| &u.trajectories),
        unihand_training: p.unihand.as_ref().map(|u| {
            let st = &u.trained.state;
            format!(
                "{} epoch{} on {} (its floats depend on the thread count), final loss {:.4}, in `{}`",
                st.epochs_done,
                if st.epochs_done == 1 { "" } else { "s" },
                st.threads_described(),
                st.losses.last().copied().unwrap_or(f64::NAN),
                u.dir.display()
            )
        }),
        deviations: {
            let mut d = experiments::report::run::deviations(
                &p.preset,
                task,
                p.added.scaling,
                args.injection(),
                args.ridge_decay,
                p.unihand.as_ref().map(|u| &u.cfg),
                &p.cache,
            );
            if !p.sum_gains.is_empty() {
                d.push(format!(
                    "gains chosen on the selection part (`injection/sum-gains-<arm>.json` has each candidate's probe score): {}",
                    describe_sum_gains(args.injection(), &p.sum_gains)
                ));
            }
            d
        },
        splits: p.splits.describe(),
        probes: &probes,
        class_prior: experiments::probe::class_prior_top5(&p.sequences.train, &p.sequences.val),
        injection: args.injection(),
        arms_section,
        observed_track: p.observed_track.clone(),
        cross_fit: p.cross.as_ref().map(|c| &c.record),
    };
    write_outputs(
        &args,
        &p.out,
        &report,
        &arm_comparisons,
        &p.cache,
        p.unihand.as_ref(),
    )?;
    println!("{}\n{}", comparison.table, comparison.verdict);
    eprintln!(
        "wrote {}/report.md, results.json, results.csv and plots ({:.1} s)",
        p.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(RunOutcome {
        rows: comparison.rows,
        verdict: comparison.verdict,
        seconds: t0.elapsed().as_secs_f64(),
        arms,
        forecast_vs_track,
        arm_comparisons,
    })
}

/// The splits, the run folder and the branch's sequences of the three parts.
fn sequences_stage(
    args: &RunArgs,
    root: &DataRoot,
    preset: &RuLstmPreset,
) -> Result<(experiments::splits::Splits, PathBuf, BranchData)> {
    let splits = experiments::splits::Splits::carve(
        &root.annotations.training,
        &root.annotations.validation,
        &args.selection(),
    )
    .context("carving the selection part from the training split")?;
    eprintln!("splits: {}", splits.describe());
    if args.preset == RunPreset::Paper {
        eprintln!("{}", paper_estimate(root, preset, args.seeds));
    }
    let out = args.out_dir(root)?;
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    eprintln!("run folder: {}", out.display());
    let branch = args.branch.name();
    let sequences = experiments::arms::load_branch(root, &splits, branch, args.protocol.task())
        .with_context(|| format!("loading the {branch} sequences"))?;
    eprintln!(
        "{branch}: {} fit / {} selection / {} validation sequences of {} x {}",
        sequences.train.len(),
        sequences.selection.len(),
        sequences.val.len(),
        sequences.train.features.size()[1],
        sequences.train.dim()
    );
    Ok((splits, out, sequences))
}

fn step_header(task: Task) -> &'static str {
    match task {
        Task::Anticipation => "anticipation time (s)",
        Task::EarlyRecognition => "observed fraction",
    }
}

fn data_root(args: &RunArgs) -> Result<(PathBuf, DataRoot)> {
    given_or_builtin_root(
        args.data.as_deref(),
        &BuiltinWorld {
            family: args.world,
            seed: args.world_seed,
            hand_signal: args.hand_signal,
        },
    )
}

/// Which built-in `small`-sized world a run without `--data` generates.
pub(super) struct BuiltinWorld {
    pub family: Family,
    pub seed: u64,
    pub hand_signal: f64,
}

impl BuiltinWorld {
    pub fn layout(hand_signal: f64) -> Self {
        BuiltinWorld {
            family: Family::Layout,
            seed: 0,
            hand_signal,
        }
    }

    /// `.cache/worlds/<family->small-seed<N>-hs<S>` (`layout` has no prefix).
    fn dir(&self) -> PathBuf {
        let prefix = match self.family {
            Family::Layout => String::new(),
            f => format!("{}-", f.name()),
        };
        PathBuf::from(format!(
            ".cache/worlds/{prefix}small-seed{}-hs{}",
            self.seed, self.hand_signal
        ))
    }
}

/// The data root: `data`, or the built-in world generated once into .cache/worlds/.
pub(super) fn given_or_builtin_root(
    data: Option<&Path>,
    world: &BuiltinWorld,
) -> Result<(PathBuf, DataRoot)> {
    let data = match data {
        Some(d) => d.to_path_buf(),
        None => {
            let d = world.dir();
            std::fs::create_dir_all(".cache/worlds").context("creating .cache/worlds")?;
            synth_world(&SynthArgs {
                out: d.clone(),
                preset: Preset::Small,
                family: world.family,
                seed: world.seed,
                hand_signal: world.hand_signal,
                ek55_csvs: None,
                max_videos: None,
                no_head_lead: false,
                independent_head: false,
                first_start_s: None,
            })?;
            d
        }
    };
    let root = open_root(&data)?;
    let frames = root.check_sampler_frames()?;
    eprintln!(
        "{}: valid data root ({frames} sampler frames present)",
        data.display()
    );
    Ok((data, root))
}

fn given_cache(dir: &Path, root: &DataRoot) -> Result<HmCache> {
    let cache =
        HmCache::open(dir).with_context(|| format!("opening the HM cache {}", dir.display()))?;
    experiments::cache_job::check_built_from(&cache, root)?;
    eprintln!(
        "HM cache: {} clips from {} (given with --cache; no Uni-Hand is trained)",
        cache.len(),
        dir.display()
    );
    Ok(cache)
}

/// Uni-Hand trained on the fit part of the training split only (reused when already trained),
/// with its trajectory table.
fn unihand_stage(
    args: &RunArgs,
    root: &DataRoot,
    splits: &experiments::splits::Splits,
) -> Result<RunUniHand> {
    let cfg = args.unihand_config(root.rgb.dim());
    let device = args.device.tch();
    let dir = experiments::unihand_job::unihand_dir(root, splits, &cfg, device, args.precision)?;
    if args.precision == Precision::Bf16 && !dir.join("model.safetensors").exists() {
        eprintln!("note: Uni-Hand trains with bf16 products; in two measured training seeds the quick Uni-Hand trained so forecast no better than holding still (docs/runs.md, \"Precision\")");
    }
    let reused = dir.join("state.json").exists();
    let t0 = std::time::Instant::now();
    let bar = progress_bar("Uni-Hand [{bar:30}] {pos}/{len} steps, loss {prefix}, eta {eta}");
    let unihand = experiments::unihand_job::train_for_run(
        root,
        splits,
        &cfg,
        &dir,
        device,
        args.precision,
        &mut |s, n, l| {
            bar.set_length(n as u64);
            bar.set_position(s as u64);
            bar.set_prefix(format!("{l:.3}"));
        },
    )?;
    bar.finish_and_clear();
    let (t, state) = (&unihand.trajectories.validation, &unihand.trained.state);
    eprintln!(
        "Uni-Hand: {} epochs on {}, final loss {:.4}; trajectories: ADE {:.4} (CVH {:.4}, stationary {:.4}); {:.1} s ({})",
        state.epochs_done,
        state.threads_described(),
        state.losses.last().copied().unwrap_or(f64::NAN),
        t.unihand.ade.mean,
        t.cvh.ade.mean,
        t.stationary.ade.mean,
        t0.elapsed().as_secs_f64(),
        dir.display()
    );
    // a worker or job-array task never trains Uni-Hand: only the run's own process says this
    let trains_here = args.arm_claims.is_none() && args.arm_task.is_none();
    let now = tch::get_num_threads();
    if trains_here && reused && state.threads.iter().any(|&t| t != now) {
        eprintln!(
            "note: reused a Uni-Hand trained on {}; this run would train it on {now} (its floats depend on the thread count, its folder key does not hold it: docs/runs.md)",
            state.threads_described()
        );
    }
    Ok(unihand)
}

/// The cache of the task's steps (a run of the other task builds its own) by the run's
/// Uni-Hand at the precision it trained at, reused when built.
fn cache_stage(
    unihand: &experiments::unihand_job::RunUniHand,
    root: &DataRoot,
    task: Task,
    pooling: feature_cache::pooling::Pooling,
) -> Result<HmCache> {
    let model = (
        &unihand.trained.model,
        unihand.dir.as_path(),
        unihand.precision,
    );
    cache_of_clips(root, model, task, pooling, None)
}

fn task_steps(task: Task) -> experiments::cache_job::StepSet {
    match task {
        Task::Anticipation => experiments::cache_job::StepSet::Anticipation,
        Task::EarlyRecognition => experiments::cache_job::StepSet::EarlyRecognition,
    }
}

/// [`cache_stage`]'s cache, to be built in parts.
fn run_cache<'a>(
    root: &'a DataRoot,
    unihand: &'a RunUniHand,
    task: Task,
) -> experiments::cache_job::RunCache<'a> {
    experiments::cache_job::RunCache {
        root,
        model: &unihand.trained.model,
        unihand_dir: &unihand.dir,
        steps: task_steps(task),
        pooling: Default::default(),
        precision: unihand.precision,
    }
}

/// The parts of `cache` (of `parts`) that this process claims first in `claims`, each built on
/// this process's threads.
fn cache_in_parts(
    cache: &experiments::cache_job::RunCache,
    parts: usize,
    claims: &Path,
) -> Result<()> {
    for k in 0..parts {
        if !experiments::arms::claim(claims, Path::new(&format!("cache-part-{k}")))? {
            continue;
        }
        let t0 = std::time::Instant::now();
        let bar = progress_bar("HM cache part [{bar:30}] {pos}/{len} clips, eta {eta}");
        let dir = cache.build_part(
            ShardSpec {
                shard: k,
                of: parts,
            },
            &mut |d, n| {
                bar.set_length(n as u64);
                bar.set_position(d as u64);
            },
        )?;
        bar.finish_and_clear();
        eprintln!(
            "HM cache part {k} of {parts} in {}, {:.1} s",
            dir.display(),
            t0.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

/// Whether every one of the `parts` parts of `cache` is finished.
fn cache_parts_finished(cache: &experiments::cache_job::RunCache, parts: usize) -> Result<bool> {
    for k in 0..parts {
        if !cache.part_finished(ShardSpec {
            shard: k,
            of: parts,
        })? {
            return Ok(false);
        }
    }
    Ok(true)
}

/// [`cache_stage`] for some clips only (`None`: every clip of both splits), by a Uni-Hand (its
/// model, its folder, the precision of the products).
pub(super) fn cache_of_clips(
    root: &DataRoot,
    (model, unihand_dir, precision): (&hmf::model::UniHand, &Path, Precision),
    task: Task,
    pooling: feature_cache::pooling::Pooling,
    clips: Option<&[rulstm::Segment]>,
) -> Result<HmCache> {
    let t0 = std::time::Instant::now();
    let bar = progress_bar("HM cache [{bar:30}] {pos}/{len} clips, eta {eta}");
    let mut shown = |d: usize, n: usize| {
        bar.set_length(n as u64);
        bar.set_position(d as u64);
    };
    let (cache, summary) = experiments::cache_job::RunCache {
        root,
        model,
        unihand_dir,
        steps: task_steps(task),
        pooling,
        precision,
    }
    .build(clips, &mut shown)?;
    bar.finish_and_clear();
    eprintln!(
        "HM cache: {} clips ({} computed now) in {}, {:.1} s",
        cache.len(),
        summary.computed,
        cache.dir.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(cache)
}

/// A cache's features for the three parts, scaled and controlled as the run asks; with
/// cross-fitting the fit part's from each clip's fold (caches of `pooling` built on demand).
fn hm_features(
    args: &RunArgs,
    root: &DataRoot,
    cache: &HmCache,
    cross: Option<&super::run_cross_fit::CrossFit>,
    sequences: &BranchData,
    pooling: feature_cache::pooling::Pooling,
) -> Result<AddedFeatures> {
    let task = args.protocol.task();
    let sets = [&sequences.train, &sequences.selection, &sequences.val];
    let Some(cross) = cross else {
        return Ok(AddedFeatures::prepare(
            cache,
            sets,
            task,
            args.scaling(),
            args.control,
        )?);
    };
    let caches = match pooling == Default::default() {
        true => None,
        false => Some(
            cross
                .models
                .iter()
                .zip(&cross.clips)
                .map(|(m, clips)| {
                    let model = (&m.trained.model, m.dir.as_path(), args.precision);
                    cache_of_clips(root, model, task, pooling, Some(clips))
                })
                .collect::<Result<Vec<_>>>()?,
        ),
    };
    let caches = caches.as_deref().unwrap_or(&cross.caches);
    // `aligned`: each fold's map into the full Uni-Hand's coordinates, fitted on the selection
    // part for this pooling
    let alignments = match cross.eval {
        EvalSource::Aligned => {
            let reference = experiments::fusion::added_features(cache, &sequences.selection, task)?;
            let mut maps = Vec::new();
            for c in caches {
                let own = experiments::fusion::added_features(c, &sequences.selection, task)?;
                maps.push(experiments::cross_fit::Alignment::fit(&reference, &own));
            }
            Some(maps)
        }
        EvalSource::Fold | EvalSource::Full => None,
    };
    let align = alignments.map(|maps| move |f: usize, rows: &tch::Tensor| maps[f].apply(rows));
    Ok(AddedFeatures::prepare_cross_fitted(
        cache,
        caches,
        &|v| cross.fold_of.get(v).copied(),
        (
            cross.eval == EvalSource::Fold,
            align.as_ref().map(|a| a as _),
        ),
        sets,
        task,
        args.scaling(),
        args.control,
    )?)
}

/// The extra arms' added features (`--arms`): Uni-Hand's past tokens (a cache of the same
/// Uni-Hand pooled over its past tokens) and the observed track (no Uni-Hand), each prepared
/// like the HM features; with the observed track's description.
#[allow(clippy::too_many_arguments)]
fn extra_arms_stage(
    args: &RunArgs,
    root: &DataRoot,
    splits: &experiments::splits::Splits,
    sequences: &BranchData,
    cache: &HmCache,
    unihand: Option<&RunUniHand>,
    cross: Option<&super::run_cross_fit::CrossFit>,
    hm: &AddedFeatures,
) -> Result<(Vec<(Arm, AddedFeatures)>, Option<String>)> {
    let task = args.protocol.task();
    let sets = [&sequences.train, &sequences.selection, &sequences.val];
    let mut out = Vec::new();
    let mut described = None;
    for arm in args.extra_arms() {
        match arm {
            Arm::PastTokens => {
                let unihand = unihand.context("the past-tokens arm needs the run's Uni-Hand")?;
                let pooling = feature_cache::pooling::Pooling {
                    tokens: feature_cache::pooling::TokenPooling::PastMean,
                    ..Default::default()
                };
                let past = cache_stage(unihand, root, task, pooling)?;
                out.push((
                    arm,
                    hm_features(args, root, &past, cross, sequences, pooling)?,
                ));
            }
            Arm::InSample => {
                let f = AddedFeatures::prepare(cache, sets, task, args.scaling(), args.control)?;
                out.push((arm, f));
            }
            Arm::ObservedTrack => {
                let t0 = std::time::Instant::now();
                let cfg: hmf::model::UniHandConfig = serde_json::from_value(
                    cache.meta.unihand_config.clone(),
                )
                .with_context(|| {
                    format!(
                        "{}: reading the cache's Uni-Hand window",
                        cache.dir.display()
                    )
                })?;
                let track = experiments::observed_track::observed_track_features(
                    root,
                    [&splits.fit, &splits.selection, &splits.validation],
                    sets,
                    task,
                    &cfg.window,
                    hm,
                    args.control,
                )?;
                eprintln!(
                    "observed track: {} ({:.1} s)",
                    track.describe(),
                    t0.elapsed().as_secs_f64()
                );
                described = Some(track.describe());
                out.push((arm, track.features));
            }
            Arm::Vanilla | Arm::Enhanced => {}
        }
    }
    Ok((out, described))
}

/// The RU-LSTM arms over the seeds (with `task`, only its share of the (seed, arm) trainings).
fn arms_stage(
    args: &RunArgs,
    p: &Prepared,
    extra: &[(Arm, &AddedFeatures)],
    share: experiments::arms::Share,
) -> Result<ArmResults> {
    let bar = progress_bar("RU-LSTM arms [{bar:30}] {pos}/{len}, eta {eta}");
    let jobs = (2 + extra.len()) * args.seeds;
    let mine = match &share {
        experiments::arms::Share::All => jobs,
        experiments::arms::Share::Task(t) => (t.shard..jobs).step_by(t.of).count(),
        // at most the ones left; other workers take some
        experiments::arms::Share::Claimed(_) => {
            experiments::arms::trainings_left(&p.out, &args.arms_list(), args.seeds)
        }
    };
    bar.set_length(mine as u64);
    let arms = experiments::arms::train_arms(
        &p.root,
        &p.sequences,
        &p.added,
        extra,
        args.injection(),
        args.ridge_decay,
        &p.sum_gains
            .iter()
            .map(|(arm, g)| {
                let probed = experiments::probe::sum_gains::Probed::of(args.injection());
                (*arm, g.fixed(probed))
            })
            .collect::<Vec<_>>(),
        &p.preset,
        args.seeds,
        &p.out,
        args.shared_vanilla.as_deref(),
        experiments::arms::ArmWork {
            device: args.device.tch(),
            precision: args.precision,
            share,
        },
        &mut |r| {
            // suspend, not println: a hidden bar (stderr not a terminal) drops println's lines
            bar.suspend(|| {
                eprintln!(
                    "{} seed {}: best epoch {}, selection score {:.4}, {:.1} s",
                    r.arm, r.seed, r.state.best_epoch, r.state.best_score, r.seconds
                )
            });
            bar.inc(1);
        },
    )?;
    bar.finish_and_clear();
    Ok(arms)
}

/// The linear probes on the run's own tensors at each reported step: the features alone (the
/// baseline row), with the HM features concatenated, and with them added as the enhanced arm;
/// saved in `OUT/probes.json` with their inputs' digest and reused by a rerun or the report
/// after a worker fitted them.
fn probe_stage(args: &RunArgs, p: &Prepared) -> Result<Vec<experiments::probe::ProbeStep>> {
    use experiments::probe::on_run::{load_probes, probe_inputs_digest, save_probes};
    let t0 = std::time::Instant::now();
    let labels = args
        .protocol
        .task()
        .step_labels(&rulstm::SamplerConfig::default());
    let t = p.sequences.train.features.size()[1] as usize;
    let steps: Vec<(usize, f64)> = labels
        .iter()
        .enumerate()
        .filter(|(s, _)| args.protocol.steps().keep(*s, labels.len()))
        .map(|(s, &l)| (t - labels.len() + s, l))
        .collect();
    let classes = p.root.annotations.actions.num_actions();
    let inputs = probe_inputs_digest(&p.sequences, &p.added, classes, &steps, 0);
    let path = p.out.join("probes.json");
    if let Some(probes) = load_probes(&path, &inputs) {
        eprintln!(
            "linear probes at {} steps: reused from {}",
            probes.len(),
            path.display()
        );
        return Ok(probes);
    }
    let probes = experiments::probe::probe_steps(
        &p.sequences,
        &p.added,
        classes,
        &steps,
        0,
        args.device.tch(),
    );
    save_probes(&path, &inputs, &probes).with_context(|| format!("writing {}", path.display()))?;
    eprintln!(
        "linear probes (features; + HM concatenated; + HM added) at {} steps: {:.1} s",
        probes.len(),
        t0.elapsed().as_secs_f64()
    );
    Ok(probes)
}

pub(super) fn progress_bar(template: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(indicatif::ProgressStyle::with_template(template).expect("template"));
    bar
}

/// report.md, results.json (every number with provenance), results.csv and the two plots.
fn write_outputs(
    args: &RunArgs,
    out: &Path,
    report: &RunReport,
    arm_comparisons: &[experiments::report::arms::ArmComparison],
    cache: &HmCache,
    unihand: Option<&RunUniHand>,
) -> Result<()> {
    let write = |name: &str, text: String| {
        std::fs::write(out.join(name), text)
            .with_context(|| format!("writing {}", out.join(name).display()))
    };
    write("report.md", report.markdown())?;
    let results = report.arms.all();
    let world = std::fs::read_to_string(report.data.join("world.json")).ok();
    let json = serde_json::json!({
        "task": format!("{:?}", args.protocol), "branch": args.branch.name(), "control": args.control,
        "hm_scaling": args.scaling(), "injection": args.injection(),
        "ridge_decay": (args.injection() == InjectionForm::Ridge).then_some(args.ridge_decay), "data": report.data, "seeds": args.seeds, "preset": report.preset,
        "deviations": report.preset.deviations(args.protocol.task()), "results": results,
        "comparison": report.comparison.rows, "arms": args.arms_list(), "arm_comparisons": arm_comparisons,
        "unihand": unihand.map(|u| &u.cfg),
        "unihand_training_threads": unihand.map(|u| &u.trained.state.threads),
        "splits": report.splits, "probe": report.probes, "class_prior_top5": report.class_prior,
        "trajectories": unihand.map(|u| &u.trajectories), "cache": cache.dir, "cross_fit": report.cross_fit,
        "device": report.device, "precision": args.precision.name(),
        "provenance": experiments::report::provenance(serde_json::json!({"world": world})),
    });
    write("results.json", serde_json::to_string_pretty(&json)?)?;
    write("results.csv", experiments::report::results_csv(&results))?;
    plots(args, out, report.arms, unihand)
}

/// Accuracy per step with CI bands, and a few of Uni-Hand's forecasts on the canvas.
fn plots(
    args: &RunArgs,
    out: &Path,
    arms: &ArmResults,
    unihand: Option<&RunUniHand>,
) -> Result<()> {
    let anticipation = args.protocol.task() == Task::Anticipation;
    let (title, x_label, png) = if anticipation {
        (
            "Top-5 action accuracy vs anticipation time",
            "anticipation time (s)",
            "accuracy_vs_anticipation_time.png",
        )
    } else {
        (
            "Top-5 action accuracy vs observation rate",
            "observed fraction of the action",
            "accuracy_vs_observation_rate.png",
        )
    };
    experiments::plots::accuracy_plot(
        &out.join(png),
        &format!(
            "{title} ({}, {} seeds, 95 % CI)",
            args.branch.name(),
            args.seeds
        ),
        x_label,
        &arms.vanilla,
        &arms.enhanced,
        anticipation,
    )?;
    if let Some(u) = unihand.filter(|u| !u.panels.is_empty()) {
        experiments::plots::trajectory_plot(&out.join("forecast_trajectories.png"), &u.panels)?;
    }
    Ok(())
}

/// A run-time estimate of `--preset paper` on this machine class, from the benchmarks measured
/// here (2 cores): RU-LSTM 2.38 s per training batch of 128 (hidden 1024), Uni-Hand 13.6 s per
/// training step of 64 windows and 128 s per 64 sampled windows (measured 2026-12-13).
fn paper_estimate(
    root: &experiments::data_root::DataRoot,
    p: &experiments::arms::RuLstmPreset,
    seeds: usize,
) -> String {
    let (tr, va) = (
        root.annotations.training.len() as f64,
        root.annotations.validation.len() as f64,
    );
    let windows = 44.0 * tr; // 22 steps x 2 hands per clip
    let rulstm = 2.0
        * seeds as f64
        * (p.epochs + p.scp_epochs) as f64
        * (tr / p.batch_size as f64).ceil()
        * 2.38;
    let unihand = 1000.0 * (windows / 64.0).ceil() * 13.6;
    let cache = 44.0 * (tr + va) / 64.0 * 128.0;
    let days = |s: f64| s / 86400.0;
    format!(
        "estimate for --preset paper on this machine class (from the benchmarks, 2 cores): Uni-Hand training {:.0} days, HM cache {:.1} days, RU-LSTM {} arms x {seeds} seeds {:.1} days; total about {:.0} days. On real EK55 with a CPU that is weeks: use a GPU, or --preset quick.",
        days(unihand),
        days(cache),
        2,
        days(rulstm),
        days(unihand + cache + rulstm)
    )
}

#[cfg(test)]
mod tests {
    use super::worker_count;

    #[test]
    fn a_run_uses_a_worker_per_core_up_to_the_trainings_left_on_the_cpu_only() {
        assert_eq!(worker_count(true, 2, 10), 2);
        assert_eq!(worker_count(true, 16, 10), 10);
        // the report job of a job array: every arm trained, nothing to spread
        assert_eq!(worker_count(true, 2, 0), 1);
        assert_eq!(worker_count(true, 2, 1), 1);
        assert_eq!(worker_count(true, 1, 10), 1);
        assert_eq!(worker_count(false, 16, 10), 1);
    }
}
