//! `experiments run <task> --branch rgb|flow`: Uni-Hand, the HM cache, vanilla and enhanced
//! RU-LSTM arms over seeds, paired statistics, the report.

use super::data::{synth_world, SynthArgs};
use super::{open_root, RunPreset};
use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use experiments::synth::Preset;
use std::path::PathBuf;

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum Task {
    Anticipation,
    EarlyRecognition,
    Recognition,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum Branch {
    Rgb,
    Flow,
}

/// How the HM features enter the addition x + a.
#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum HmScaling {
    /// As cached (the paper's fusion).
    Raw,
    /// Minus the training split's per-channel mean, scale kept. The latents' mean is a constant
    /// offset that the branch's input dropout turns into training-only noise (variance
    /// mean^2 p / (1 - p) per channel); measured on `small`: raw features made the enhanced arm
    /// significantly worse where the hands carry nothing, centred ones do not (docs/runs.md).
    Centred,
    /// Centred and divided by the training split's per-channel standard deviation.
    Standardised,
}

/// Controls: runs where a real gain must vanish or survive (the negative control world is
/// `--hand-signal 0`).
#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Control {
    /// The plain comparison.
    None,
    /// HM features permuted across clips (within each split): a gain must vanish.
    ShuffledCache,
    /// Uni-Hand sees no visual features: a gain from hands and head must survive.
    HandsOnly,
}

#[derive(Args)]
pub struct RunArgs {
    #[arg(value_enum)]
    pub task: Task,
    #[arg(long, value_enum, default_value_t = Branch::Rgb)]
    pub branch: Branch,
    /// Data root; without it the built-in `small` world is generated once into .cache/worlds/.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Seeds per arm.
    #[arg(long, default_value_t = 5, value_parser = super::positive)]
    pub seeds: usize,
    /// Output folder (default runs/<date>-<task>-<branch>/).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = RunPreset::Quick)]
    pub preset: RunPreset,
    /// Hand signal of the built-in world (ignored with --data).
    #[arg(long, default_value_t = 1.0)]
    pub hand_signal: f64,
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
    /// Opt-in: sample Uni-Hand's HMF with the posterior respaced over the visited timesteps
    /// (not the public code's rule; listed as a deviation).
    #[arg(long)]
    pub respaced_sampling: bool,
    /// How the HM features are scaled before the addition (default: the preset's; quick centres
    /// them, paper adds them raw as the paper does). See `HmScaling`.
    #[arg(long, value_enum)]
    pub hm_scaling: Option<HmScaling>,
    /// Opt-in: Uni-Hand's encoders end in a LayerNorm without affine (normalised latents; not in
    /// the public code; a listed deviation).
    #[arg(long)]
    pub normalised_latents: bool,
    /// Opt-in: the enhanced branch adds the HM features through a learned linear adapter,
    /// x + W a + b (trained with the branch), instead of x + a (a listed deviation). Measured: a
    /// linear probe reads the HM features when concatenated but not once added (docs/runs.md).
    #[arg(long)]
    pub hm_adapter: bool,
    /// Use this HM cache (from `cache build`) instead of training Uni-Hand and building one; it is
    /// checked (clips, width, steps) before any training.
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// A control run (see `reproduce`): shuffled-cache or hands-only.
    #[arg(long, value_enum, default_value_t = Control::None)]
    pub control: Control,
}

/// What a run leaves for `reproduce`.
pub struct RunOutcome {
    pub rows: Vec<experiments::report::ComparisonRow>,
    pub verdict: String,
    pub seconds: f64,
}

impl RunArgs {
    /// The default arguments of a task and branch (what the CLI gives with no other flag).
    pub fn new(task: Task, branch: Branch, out: PathBuf) -> Self {
        RunArgs {
            task,
            branch,
            data: None,
            seeds: 5,
            out: Some(out),
            preset: RunPreset::Quick,
            hand_signal: 1.0,
            epochs: None,
            hidden: None,
            batch_size: None,
            lr: None,
            dropout: None,
            respaced_sampling: false,
            hm_scaling: None,
            normalised_latents: false,
            hm_adapter: false,
            cache: None,
            control: Control::None,
        }
    }
}

pub fn run(a: RunArgs) -> Result<RunOutcome> {
    use experiments::arms::{load_branch, train_arm, RuLstmPreset};
    use rulstm::dataset::Task as RTask;
    let t0 = std::time::Instant::now();
    let task = match a.task {
        Task::Anticipation => RTask::Anticipation,
        Task::EarlyRecognition | Task::Recognition => RTask::EarlyRecognition,
    };
    let preset = match a.preset {
        RunPreset::Quick => RuLstmPreset::quick(task),
        RunPreset::Paper => {
            eprintln!("note: --preset paper uses the reference's RU-LSTM settings (hidden 1024, 100 SCP + 100 epochs); on real EK55 with a CPU that is days to weeks");
            RuLstmPreset::paper(task)
        }
    };
    let mut preset = preset;
    if let Some(v) = a.epochs {
        preset.epochs = v;
    }
    if let Some(v) = a.hidden {
        preset.hidden = v;
    }
    if let Some(v) = a.batch_size {
        preset.batch_size = v;
    }
    if let Some(v) = a.lr {
        preset.lr = v;
    }
    if let Some(v) = a.dropout {
        preset.dropout = v;
    }
    let data = match &a.data {
        Some(d) => d.clone(),
        None => {
            let d = PathBuf::from(format!(".cache/worlds/small-seed0-hs{}", a.hand_signal));
            std::fs::create_dir_all(".cache/worlds").context("creating .cache/worlds")?;
            synth_world(&SynthArgs {
                out: d.clone(),
                preset: Preset::Small,
                seed: 0,
                hand_signal: a.hand_signal,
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
        "{}: valid data root ({} sampler frames present)",
        data.display(),
        frames
    );
    if a.preset == RunPreset::Paper {
        eprintln!("{}", paper_estimate(&root, &preset, a.seeds));
    }
    let branch = format!("{:?}", a.branch).to_lowercase();
    let out = a.out.clone().unwrap_or_else(|| {
        let date = experiments::report::utc_date();
        PathBuf::from(format!(
            "runs/{}-{}-{}",
            date.trim(),
            format!("{:?}", a.task).to_lowercase(),
            branch
        ))
    });
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let bd = load_branch(&root, &branch, task)
        .with_context(|| format!("loading the {branch} sequences"))?;
    eprintln!(
        "{branch}: {} training / {} validation sequences of {} x {}",
        bd.train.len(),
        bd.val.len(),
        bd.train.features.size()[1],
        bd.train.dim()
    );

    // The HM features: an existing cache (--cache), or Uni-Hand (trained on the training split
    // only, reused when already trained) and the cache it builds.
    let (cache, own) = match &a.cache {
        Some(dir) => {
            let cache = feature_cache::hm_cache::HmCache::open(dir)
                .with_context(|| format!("opening the HM cache {}", dir.display()))?;
            eprintln!(
                "HM cache: {} clips from {} (given with --cache; no Uni-Hand is trained)",
                cache.len(),
                dir.display()
            );
            (cache, None)
        }
        None => {
            let (cache, own) = own_cache(&a, &root, task)?;
            (cache, Some(own))
        }
    };
    let cache_dir = cache.dir.clone();
    let (mut add_train, mut add_val) = (
        experiments::cache_job::added_features(&cache, &bd.train, task)?,
        experiments::cache_job::added_features(&cache, &bd.val, task)?,
    );
    let scaling = a.hm_scaling.unwrap_or(match a.preset {
        RunPreset::Quick => HmScaling::Centred,
        RunPreset::Paper => HmScaling::Raw,
    });
    match scaling {
        HmScaling::Raw => {}
        HmScaling::Centred => {
            let (t, v, mean, _) = experiments::cache_job::centred(&add_train, &add_val);
            eprintln!(
                "HM features centred per channel (training split): norm of the removed mean {:.4}",
                mean.iter().map(|m| m * m).sum::<f32>().sqrt()
            );
            (add_train, add_val) = (t, v);
        }
        HmScaling::Standardised => {
            let (t, v, _, std) = experiments::cache_job::standardised(&add_train, &add_val);
            eprintln!("HM features standardised per channel (training split): mean channel std before {:.4}", std.iter().sum::<f32>() / std.len().max(1) as f32);
            (add_train, add_val) = (t, v);
        }
    }
    if a.control == Control::ShuffledCache {
        add_train = experiments::cache_job::shuffled(&add_train, 11);
        add_val = experiments::cache_job::shuffled(&add_val, 12);
    }
    // with the adapter the branch adds W a itself; otherwise the sequences hold x + a
    let enhanced = if a.hm_adapter {
        None
    } else {
        Some(experiments::arms::BranchData {
            train: bd.train.with_added(&add_train)?,
            val: bd.val.with_added(&add_val)?,
        })
    };

    let bar = indicatif::ProgressBar::new(2 * a.seeds as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("RU-LSTM arms [{bar:30}] {pos}/{len}, eta {eta}")
            .expect("template"),
    );
    let (mut vanilla, mut enh) = (Vec::new(), Vec::new());
    for seed in 0..a.seeds as u64 {
        for (arm, data, adapted, out_vec) in [
            ("vanilla", &bd, None, &mut vanilla),
            (
                "enhanced",
                enhanced.as_ref().unwrap_or(&bd),
                a.hm_adapter.then_some((&add_train, &add_val)),
                &mut enh,
            ),
        ] {
            let r = train_arm(
                &root,
                data,
                arm,
                &preset,
                seed,
                &out.join("checkpoints").join(format!("{arm}-seed{seed}")),
                adapted,
            )?;
            eprintln!(
                "{arm} seed {seed}: best epoch {}, selection score {:.4}, {:.1} s",
                r.state.best_epoch, r.state.best_score, r.seconds
            );
            out_vec.push(r);
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    let results: Vec<experiments::arms::ArmResult> = vanilla.iter().chain(&enh).cloned().collect();

    let step_header = if task == RTask::Anticipation {
        "anticipation time (s)"
    } else {
        "observed fraction"
    };
    let which = if a.task == Task::Recognition {
        experiments::report::Steps::Last
    } else {
        experiments::report::Steps::All
    };
    let comparison = experiments::report::paired_table(&vanilla, &enh, step_header, which);
    let mut lines = vec![
        format!("# {:?}, {} branch", a.task, branch),
        String::new(),
        format!("Data root: `{}`{}.", data.display(), if a.data.is_none() { " (built-in synthetic `small` world: every number here is synthetic)" } else { "" }),
        format!("Seeds: {}. Preset: {}. Control: {}. Wall time: {:.1} s.", a.seeds, preset.name, match a.control {
            Control::None => "none",
            Control::ShuffledCache => "shuffled cache (HM features permuted across clips; a real gain must vanish)",
            Control::HandsOnly => "hands-only Uni-Hand (no visual input; a gain from hands and head must survive)",
        }, t0.elapsed().as_secs_f64()),
        String::new(),
        "## Top-5 action accuracy, vanilla vs enhanced (validation split)".to_string(),
        String::new(),
        comparison.table.clone(),
        comparison.verdict.clone(),
        String::new(),
        "## Vanilla RU-LSTM, verb / noun / action".to_string(),
        String::new(),
        experiments::report::top5_table(&vanilla, step_header, which),
        "## Enhanced RU-LSTM (HM latents added to the branch input), verb / noun / action".to_string(),
        String::new(),
        experiments::report::top5_table(&enh, step_header, which),
        "## Hand trajectories: Uni-Hand vs baselines (ADE / FDE, normalised canvas units, 95 % CI over windows)".to_string(),
        String::new(),
        own.as_ref().map(|o| o.trajectories.markdown()).unwrap_or_else(|| "Not evaluated: the HM features came from a given cache (--cache).\n".into()),
        "## Deviations from the paper's settings".to_string(),
        String::new(),
    ];
    for d in preset.deviations(task) {
        lines.push(format!("- {d}"));
    }
    match scaling {
        HmScaling::Raw => {}
        HmScaling::Centred => lines.push("- HM features centred per channel (training-split mean removed, scale kept) before the addition (the paper adds them raw)".into()),
        HmScaling::Standardised => lines.push("- HM features standardised per channel with training-split statistics before the addition (the paper adds them raw)".into()),
    }
    if a.hm_adapter {
        lines.push("- HM features enter the enhanced branch through a learned linear adapter (x + W a + b), not added raw".into());
    }
    if own.as_ref().is_some_and(|o| o.hm_cfg.normalised_latents) {
        lines.push("- Uni-Hand's EM and HM latents normalised (LayerNorm without affine after the encoders), not in the public code".into());
    }
    if own.as_ref().is_some_and(|o| o.hm_cfg.respaced_sampling) {
        lines.push("- Uni-Hand sampled (both branches) with the posterior respaced over the visited timesteps, not the public code's one-step posterior".into());
    }
    match own.as_ref().map(|o| &o.hm_cfg) {
        Some(c) => lines.push(format!("- Uni-Hand preset `{}` (latent {}, EMF {} layers, HMF {} EAM layers, d_state {}, HMF gap {}, {} epochs x {:?} windows, lr {}, anchored waypoints {}, x0 target detached {}, trajectory terms x {}; egomotion scale {:?}, displacement scale {:?}, forecast fraction {} at {}, HMF conditioned on {}, rollout training {}); visual input: the data root's rgb features instead of GLIP", c.preset, c.latent, c.emf_layers, c.hmf_layers, c.d_state, c.hmf_gap, c.epochs, c.max_windows_per_epoch, c.lr, c.anchored_waypoints, c.detach_latent_target, c.loss.trajectory, c.egomotion_scale, c.displacement_scale, c.forecast_fraction, if c.visit_training { "the sampler's visits" } else { "t = T - 1" }, if c.sampled_motion { "EMF's sampled forecast" } else { "EMF's x0 at its own t (public form)" }, c.rollout_training)),
        None => lines.push(format!("- HM features from the given cache {} (its meta: {})", cache_dir.display(), serde_json::to_string(&cache.meta.unihand_config).unwrap_or_default())),
    }
    lines.push("- model selection and reporting on the validation split (the reference's EK55 protocol; the test split has no labels)".into());
    std::fs::write(out.join("report.md"), lines.join("\n") + "\n")
        .with_context(|| format!("writing {}", out.join("report.md").display()))?;
    let json = serde_json::json!({
        "task": format!("{:?}", a.task), "branch": branch, "control": a.control, "hm_scaling": scaling, "data": data, "seeds": a.seeds, "preset": preset,
        "deviations": preset.deviations(task), "results": results, "comparison": comparison.rows, "unihand": own.as_ref().map(|o| &o.hm_cfg), "trajectories": own.as_ref().map(|o| &o.trajectories), "cache": cache_dir,
        "provenance": experiments::report::provenance(serde_json::json!({"world": std::fs::read_to_string(data.join("world.json")).ok()})),
    });
    std::fs::write(
        out.join("results.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    std::fs::write(
        out.join("results.csv"),
        experiments::report::results_csv(&results),
    )?;
    // plots: accuracy per step with CI bands, and a few forecasts on the canvas
    let (title, xl, png) = match task {
        RTask::Anticipation => (
            "Top-5 action accuracy vs anticipation time",
            "anticipation time (s)",
            "accuracy_vs_anticipation_time.png",
        ),
        RTask::EarlyRecognition => (
            "Top-5 action accuracy vs observation rate",
            "observed fraction of the action",
            "accuracy_vs_observation_rate.png",
        ),
    };
    experiments::plots::accuracy_plot(
        &out.join(png),
        &format!("{title} ({branch}, {} seeds, 95 % CI)", a.seeds),
        xl,
        &vanilla,
        &enh,
        task == RTask::Anticipation,
    )?;
    let panels = match &own {
        Some(o) => experiments::unihand_job::trajectory_panels(
            &root,
            &o.trained.model,
            &root.annotations.validation,
            6,
            0,
        )
        .map_err(anyhow::Error::msg)?,
        None => Vec::new(),
    };
    if !panels.is_empty() {
        experiments::plots::trajectory_plot(&out.join("forecast_trajectories.png"), &panels)?;
    }
    println!("{}\n{}", comparison.table, comparison.verdict);
    eprintln!(
        "wrote {}/report.md, results.json, results.csv and plots ({:.1} s)",
        out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(RunOutcome {
        rows: comparison.rows,
        verdict: comparison.verdict,
        seconds: t0.elapsed().as_secs_f64(),
    })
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

/// What a run's own Uni-Hand leaves for the report.
struct OwnUniHand {
    hm_cfg: hmf::model::UniHandConfig,
    trained: experiments::unihand_job::Trained,
    trajectories: experiments::unihand_job::TrajectoryTable,
}

/// Trains (or reuses) the run's Uni-Hand, evaluates its trajectories and builds (or reuses) the
/// cache of the task's steps.
fn own_cache(
    a: &RunArgs,
    root: &experiments::data_root::DataRoot,
    task: rulstm::dataset::Task,
) -> Result<(feature_cache::hm_cache::HmCache, OwnUniHand)> {
    use rulstm::dataset::Task as RTask;
    let mut hm_cfg = match a.preset {
        RunPreset::Quick => hmf::model::UniHandConfig::quick(root.rgb.dim()),
        RunPreset::Paper => hmf::model::UniHandConfig::paper(root.rgb.dim()),
    };
    hm_cfg.respaced_sampling |= a.respaced_sampling;
    hm_cfg.normalised_latents = a.normalised_latents;
    hm_cfg.visual_input = a.control != Control::HandsOnly;
    let fp = experiments::cache_job::data_fingerprint(root);
    // one trained model per (preset, data, training config); sampling settings do not retrain
    // (respaced sampling stays in: with sampled motion and rollout training it shapes training)
    let arch = hmf::model::UniHandConfig {
        hmf_gap: 0,
        emf_gap: 0,
        ..hm_cfg.clone()
    };
    let cfg_hash = experiments::cache_job::fingerprint(&[serde_json::to_string(&arch)?.as_bytes()]);
    let hm_dir =
        PathBuf::from(".cache/unihand").join(format!("{}-{fp}-{}", hm_cfg.preset, &cfg_hash[..8]));
    let t_hm = std::time::Instant::now();
    let train_windows =
        experiments::unihand_job::windows(root, &root.annotations.training, &hm_cfg)
            .context("building Uni-Hand training windows")?;
    let steps = hm_cfg.epochs
        * hm_cfg
            .max_windows_per_epoch
            .unwrap_or(usize::MAX)
            .min(train_windows.supervised().len())
            .div_ceil(hm_cfg.batch_size);
    let bar = indicatif::ProgressBar::new(steps as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "Uni-Hand [{bar:30}] {pos}/{len} steps, loss {prefix}, eta {eta}",
        )
        .expect("template"),
    );
    let trained = experiments::unihand_job::train(
        &train_windows,
        &hm_cfg,
        0,
        &hm_dir,
        true,
        &mut |_, _, l| {
            bar.set_prefix(format!("{l:.3}"));
            bar.inc(1);
        },
    )?;
    bar.finish_and_clear();
    // the hand-trajectory table: validation windows, and as many training windows (the gap)
    let t_traj = std::time::Instant::now();
    let val_windows =
        experiments::unihand_job::windows(root, &root.annotations.validation, &hm_cfg)
            .context("building Uni-Hand validation windows")?;
    let trajectories = experiments::unihand_job::trajectory_table(
        &trained.model,
        &train_windows,
        &val_windows,
        1500,
        0,
    )
    .map_err(anyhow::Error::msg)?;
    drop((train_windows, val_windows));
    eprintln!(
        "Uni-Hand trajectories: ADE {:.4} (CVH {:.4}, stationary {:.4}), {:.1} s",
        trajectories.validation.unihand.ade.mean,
        trajectories.validation.cvh.ade.mean,
        trajectories.validation.stationary.ade.mean,
        t_traj.elapsed().as_secs_f64()
    );
    eprintln!(
        "Uni-Hand: {} epochs, final loss {:.4}, {:.1} s ({})",
        trained.state.epochs_done,
        trained.state.losses.last().copied().unwrap_or(f64::NAN),
        t_hm.elapsed().as_secs_f64(),
        hm_dir.display()
    );
    // the cache holds the task's steps only (a run of the other task builds its own)
    let steps = if task == RTask::Anticipation {
        experiments::cache_job::StepSet::Anticipation
    } else {
        experiments::cache_job::StepSet::EarlyRecognition
    };
    let meta = experiments::cache_job::requested_meta(
        root,
        &trained.model,
        &hm_dir,
        0,
        feature_cache::pooling::Pooling::default(),
        steps,
    );
    // keyed by the Uni-Hand folder (preset, data, config) and the weights: two configs that
    // train identical weights (a new field at its default) still get their own caches
    let hm_name = hm_dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let cache_dir = PathBuf::from(".cache/hm")
        .join(format!("{hm_name}-{}-{:?}", meta.checkpoint_hash, steps).to_lowercase());
    let t_cache = std::time::Instant::now();
    let all: Vec<rulstm::Segment> = root
        .annotations
        .training
        .iter()
        .chain(&root.annotations.validation)
        .cloned()
        .collect();
    let bar = indicatif::ProgressBar::new(all.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("HM cache [{bar:30}] {pos}/{len} clips, eta {eta}")
            .expect("template"),
    );
    let built = experiments::cache_job::build(
        root,
        &trained.model,
        meta.clone(),
        &all,
        &cache_dir,
        &experiments::cache_job::BuildOptions::default(),
        &mut |done, _| bar.set_position(done as u64),
    )?
    .computed;
    bar.finish_and_clear();
    let cache = feature_cache::hm_cache::HmCache::open(&cache_dir)?;
    cache.check(&meta)?;
    eprintln!(
        "HM cache: {} clips ({built} computed now) in {}, {:.1} s",
        cache.len(),
        cache_dir.display(),
        t_cache.elapsed().as_secs_f64()
    );
    Ok((
        cache,
        OwnUniHand {
            hm_cfg,
            trained,
            trajectories,
        },
    ))
}
