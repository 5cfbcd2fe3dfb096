//! `experiments`: the suite's command line. It only composes the library crates.

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use experiments::data_root::DataRoot;
use experiments::probe::{run_probe, ProbeInputs};
use experiments::stats::{mcnemar_exact, paired_t};
use experiments::synth::{self, Preset, World, WorldConfig};
use std::path::{Path, PathBuf};

#[derive(Parser)]
#[command(name = "experiments", version, about = "Uni-Hand hand-motion features for RU-LSTM: data, training, caches, runs and reports")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Data roots: write the synthetic world, or validate a data root.
    #[command(subcommand)]
    Data(DataCommand),
    /// Linear probes at one anticipation time: features alone vs features plus hand tracks and egomotion.
    Probe {
        /// Data root (RU-LSTM layout plus hands.csv).
        #[arg(long)]
        data: PathBuf,
        /// Anticipation time in seconds (one of 2.0, 1.75, ..., 0.25).
        #[arg(long, default_value_t = 1.0)]
        time: f64,
    },
    /// The main job: vanilla vs HM-enhanced RU-LSTM on a task and branch.
    Run(RunArgs),
    /// Train Uni-Hand on the training split of a data root and evaluate ADE/FDE on validation
    /// windows against constant velocity, an MLP, and (with --ablation) Uni-Hand w/o EMF.
    TrainHmf(TrainHmfArgs),
}

#[derive(Args)]
struct TrainHmfArgs {
    #[arg(long)]
    data: PathBuf,
    /// Output folder for checkpoints and the evaluation.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, value_enum, default_value_t = RunPreset::Quick)]
    preset: RunPreset,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Override the preset's epochs.
    #[arg(long)]
    epochs: Option<usize>,
    /// Use at most this many validation windows for the evaluation.
    #[arg(long, default_value_t = 4000)]
    eval_windows: usize,
    /// Also train and evaluate the w/o-EMF ablation (last past egomotion held as future).
    #[arg(long)]
    ablation: bool,
    /// Continue from the checkpoints in --out.
    #[arg(long)]
    resume: bool,
    /// Override the preset's HMF sampling gap.
    #[arg(long)]
    hmf_gap: Option<usize>,
    /// Opt-in: sample HMF with the posterior respaced over the visited timesteps (not the public rule).
    #[arg(long)]
    respaced_sampling: bool,
}

#[derive(Subcommand)]
enum DataCommand {
    /// Write the built-in synthetic Epic-Kitchens world (real file formats) into --out.
    Synth(SynthArgs),
    /// Open and validate a data root: every CSV row, store, track and homography, and every frame the samplers read.
    Check {
        #[arg(long)]
        data: PathBuf,
    },
}

#[derive(Args, Clone)]
struct SynthArgs {
    /// Output folder (written atomically; an existing identical world is reused).
    #[arg(long)]
    out: PathBuf,
    /// Size: tiny (tests), small (the main job's default), ek55 (real EK55 CSVs, 1024-d features).
    #[arg(long, value_enum, default_value_t = Preset::Small)]
    preset: Preset,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// How much hands and head reveal the upcoming action beyond the features, in [0, 1]; 0 is the negative control.
    #[arg(long, default_value_t = 1.0)]
    hand_signal: f64,
    /// Folder with the real EK55 CSVs (training.csv, validation.csv, actions.csv, many-shot lists); for --preset ek55.
    #[arg(long)]
    ek55_csvs: Option<PathBuf>,
    /// With --preset ek55: keep only the first N videos (by name), for a quick look.
    #[arg(long)]
    max_videos: Option<usize>,
    /// Control world: the head does not lead the hand (it turns only once the action starts),
    /// so future egomotion cannot be foreseen from the past.
    #[arg(long)]
    no_head_lead: bool,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
enum Task {
    Anticipation,
    EarlyRecognition,
    Recognition,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
enum Branch {
    Rgb,
    Flow,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
enum RunPreset {
    Quick,
    Paper,
}

#[derive(Args)]
struct RunArgs {
    #[arg(value_enum)]
    task: Task,
    #[arg(long, value_enum, default_value_t = Branch::Rgb)]
    branch: Branch,
    /// Data root; without it the built-in `small` world is generated once into .cache/worlds/.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Seeds per arm.
    #[arg(long, default_value_t = 5)]
    seeds: usize,
    /// Output folder (default runs/<date>-<task>-<branch>/).
    #[arg(long)]
    out: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = RunPreset::Quick)]
    preset: RunPreset,
    /// Hand signal of the built-in world (ignored with --data).
    #[arg(long, default_value_t = 1.0)]
    hand_signal: f64,
    /// Override the preset's RU-LSTM training epochs.
    #[arg(long)]
    epochs: Option<usize>,
    /// Override the preset's RU-LSTM hidden size.
    #[arg(long)]
    hidden: Option<usize>,
    /// Override the preset's batch size.
    #[arg(long)]
    batch_size: Option<usize>,
    /// Override the preset's learning rate.
    #[arg(long)]
    lr: Option<f64>,
    /// Override the preset's dropout.
    #[arg(long)]
    dropout: Option<f64>,
    /// Opt-in: sample Uni-Hand's HMF with the posterior respaced over the visited timesteps
    /// (not the public code's rule; listed as a deviation).
    #[arg(long)]
    respaced_sampling: bool,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Data(DataCommand::Synth(a)) => {
            synth_world(&a)?;
        }
        Command::Data(DataCommand::Check { data }) => {
            let root = open_root(&data)?;
            let n = root.check_sampler_frames().with_context(|| format!("checking sampler frames of {}", data.display()))?;
            println!("{}: valid data root; {} frames read by the samplers are present in rgb and flow", data.display(), n);
        }
        Command::Probe { data, time } => {
            let root = open_root(&data)?;
            let (a, b) = (run_probe(&root, time, ProbeInputs::Features, 0)?, run_probe(&root, time, ProbeInputs::FeaturesAndTracks, 0)?);
            print_probe_pair(time, &a, &b);
        }
        Command::Run(a) => run(a)?,
        Command::TrainHmf(a) => train_hmf(a)?,
    }
    Ok(())
}

fn synth_world(a: &SynthArgs) -> Result<synth::WorldSummary> {
    let mut cfg = WorldConfig::preset(a.preset, a.seed, a.hand_signal);
    cfg.max_videos = a.max_videos;
    if a.no_head_lead {
        cfg.story.head_lead_s = 0.0;
        cfg.story.head_settle_s = 0.0;
    }
    let world = match a.preset {
        Preset::Ek55 => {
            let dir = a.ek55_csvs.clone().context("--preset ek55 needs --ek55-csvs DIR (the real EK55 split CSVs of RU-LSTM)")?;
            World::ek55(cfg, &dir).with_context(|| format!("reading EK55 CSVs in {}", dir.display()))?
        }
        _ => World::synthetic(cfg)?,
    };
    let bar = indicatif::ProgressBar::new_spinner();
    let summary = synth::generate(&world, &a.out, &|m| bar.set_message(m.to_string()))?;
    bar.finish_and_clear();
    eprintln!(
        "{}: {:?} world, seed {}, hand signal {}: {} training / {} validation segments, {} videos, {} actions, {} stored frames, {} hand rows, {} homography rows, {:.1} MB, {:.1} s",
        a.out.display(),
        summary.config.preset,
        summary.config.seed,
        summary.config.hand_signal,
        summary.training_segments,
        summary.validation_segments,
        summary.videos,
        summary.actions,
        summary.stored_frames,
        summary.hand_rows,
        summary.homography_rows,
        summary.bytes_on_disk as f64 / 1e6,
        summary.seconds
    );
    Ok(summary)
}

fn open_root(data: &Path) -> Result<DataRoot> {
    let root = DataRoot::open(data).with_context(|| format!("opening data root {}", data.display()))?;
    if root.homographies.is_none() {
        eprintln!("note: {} has no homographies.csv; egomotion is the identity", data.display());
    }
    Ok(root)
}

fn print_probe_pair(time: f64, a: &experiments::probe::ProbeResult, b: &experiments::probe::ProbeResult) -> String {
    let d: Vec<f64> = a.top5_hits.iter().zip(&b.top5_hits).map(|(x, y)| *y as u8 as f64 - *x as u8 as f64).collect();
    let t = paired_t(&d);
    let (ob, oa, p) = mcnemar_exact(&a.top5_hits, &b.top5_hits);
    let s = format!(
        "probe at {time:.2} s, {} validation clips: top-5 action accuracy features {:.2} %, features+tracks {:.2} %; paired gain {:+.2} points (95 % CI {:+.2} .. {:+.2}); exact McNemar {ob} vs {oa} discordant, p = {p:.3e}",
        d.len(),
        100.0 * a.top5_accuracy,
        100.0 * b.top5_accuracy,
        100.0 * t.mean,
        100.0 * t.ci95.0,
        100.0 * t.ci95.1
    );
    println!("{s}");
    s
}

fn run(a: RunArgs) -> Result<()> {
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
    if let Some(v) = a.epochs { preset.epochs = v; }
    if let Some(v) = a.hidden { preset.hidden = v; }
    if let Some(v) = a.batch_size { preset.batch_size = v; }
    if let Some(v) = a.lr { preset.lr = v; }
    if let Some(v) = a.dropout { preset.dropout = v; }
    let data = match &a.data {
        Some(d) => d.clone(),
        None => {
            let d = PathBuf::from(format!(".cache/worlds/small-seed0-hs{}", a.hand_signal));
            std::fs::create_dir_all(".cache/worlds").context("creating .cache/worlds")?;
            synth_world(&SynthArgs { out: d.clone(), preset: Preset::Small, seed: 0, hand_signal: a.hand_signal, ek55_csvs: None, max_videos: None, no_head_lead: false })?;
            d
        }
    };
    let root = open_root(&data)?;
    let frames = root.check_sampler_frames()?;
    eprintln!("{}: valid data root ({} sampler frames present)", data.display(), frames);
    let branch = format!("{:?}", a.branch).to_lowercase();
    let out = a.out.clone().unwrap_or_else(|| {
        let date = std::process::Command::new("date").arg("+%Y-%m-%d").output().ok().and_then(|o| String::from_utf8(o.stdout).ok()).unwrap_or_default();
        PathBuf::from(format!("runs/{}-{}-{}", date.trim(), format!("{:?}", a.task).to_lowercase(), branch))
    });
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let bd = load_branch(&root, &branch, task).with_context(|| format!("loading the {branch} sequences"))?;
    eprintln!("{branch}: {} training / {} validation sequences of {} x {}", bd.train.len(), bd.val.len(), bd.train.features.size()[1], bd.train.dim());

    // Uni-Hand (trained on the training split only, reused when already trained), then the cache.
    let mut hm_cfg = match a.preset {
        RunPreset::Quick => hmf::model::UniHandConfig::quick(root.rgb.dim()),
        RunPreset::Paper => hmf::model::UniHandConfig::paper(root.rgb.dim()),
    };
    hm_cfg.respaced_sampling = a.respaced_sampling;
    let fp = experiments::cache_job::data_fingerprint(&root);
    let hm_dir = PathBuf::from(".cache/unihand").join(format!("{}-{fp}", hm_cfg.preset));
    let t_hm = std::time::Instant::now();
    let train_windows = experiments::unihand_job::windows(&root, &root.annotations.training, &hm_cfg).context("building Uni-Hand training windows")?;
    let steps = hm_cfg.epochs * hm_cfg.max_windows_per_epoch.unwrap_or(usize::MAX).min(train_windows.supervised().len()).div_ceil(hm_cfg.batch_size);
    let bar = indicatif::ProgressBar::new(steps as u64);
    bar.set_style(indicatif::ProgressStyle::with_template("Uni-Hand [{bar:30}] {pos}/{len} steps, loss {prefix}, eta {eta}").expect("template"));
    let trained = experiments::unihand_job::train(&train_windows, &hm_cfg, 0, &hm_dir, true, &mut |_, _, l| {
        bar.set_prefix(format!("{l:.3}"));
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    drop(train_windows);
    eprintln!("Uni-Hand: {} epochs, final loss {:.4}, {:.1} s ({})", trained.state.epochs_done, trained.state.losses.last().copied().unwrap_or(f64::NAN), t_hm.elapsed().as_secs_f64(), hm_dir.display());
    let meta = experiments::cache_job::requested_meta(&root, &trained.model, &hm_dir, 0);
    let cache_dir = PathBuf::from(".cache/hm").join(format!("{}-{fp}-{}", hm_cfg.preset, meta.checkpoint_hash));
    let t_cache = std::time::Instant::now();
    let all: Vec<rulstm::Segment> = root.annotations.training.iter().chain(&root.annotations.validation).cloned().collect();
    let bar = indicatif::ProgressBar::new(all.len() as u64);
    bar.set_style(indicatif::ProgressStyle::with_template("HM cache [{bar:30}] {pos}/{len} clips, eta {eta}").expect("template"));
    let built = experiments::cache_job::build(&root, &trained.model, meta.clone(), &all, &cache_dir, 256, false, None, &mut |done, _| bar.set_position(done as u64))?;
    bar.finish_and_clear();
    let cache = feature_cache::hm_cache::HmCache::open(&cache_dir)?;
    cache.check(&meta)?;
    eprintln!("HM cache: {} clips ({built} computed now) in {}, {:.1} s", cache.len(), cache_dir.display(), t_cache.elapsed().as_secs_f64());
    let enhanced = experiments::arms::BranchData {
        train: bd.train.with_added(&experiments::cache_job::added_features(&cache, &bd.train, task)?)?,
        val: bd.val.with_added(&experiments::cache_job::added_features(&cache, &bd.val, task)?)?,
    };

    let bar = indicatif::ProgressBar::new(2 * a.seeds as u64);
    bar.set_style(indicatif::ProgressStyle::with_template("RU-LSTM arms [{bar:30}] {pos}/{len}, eta {eta}").expect("template"));
    let (mut vanilla, mut enh) = (Vec::new(), Vec::new());
    for seed in 0..a.seeds as u64 {
        for (arm, data, out_vec) in [("vanilla", &bd, &mut vanilla), ("enhanced", &enhanced, &mut enh)] {
            let r = train_arm(&root, data, arm, &preset, seed, &out.join("checkpoints").join(format!("{arm}-seed{seed}")))?;
            eprintln!("{arm} seed {seed}: best epoch {}, selection score {:.4}, {:.1} s", r.state.best_epoch, r.state.best_score, r.seconds);
            out_vec.push(r);
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    let results: Vec<experiments::arms::ArmResult> = vanilla.iter().chain(&enh).cloned().collect();

    let step_header = if task == RTask::Anticipation { "anticipation time (s)" } else { "observed fraction" };
    let comparison = experiments::report::paired_table(&vanilla, &enh, step_header);
    let mut lines = vec![
        format!("# {:?}, {} branch", a.task, branch),
        String::new(),
        format!("Data root: `{}`{}.", data.display(), if a.data.is_none() { " (built-in synthetic `small` world: every number here is synthetic)" } else { "" }),
        format!("Seeds: {}. Preset: {}. Wall time: {:.1} s.", a.seeds, preset.name, t0.elapsed().as_secs_f64()),
        String::new(),
        "## Top-5 action accuracy, vanilla vs enhanced (validation split)".to_string(),
        String::new(),
        comparison.table.clone(),
        comparison.verdict.clone(),
        String::new(),
        "## Vanilla RU-LSTM, verb / noun / action".to_string(),
        String::new(),
        experiments::report::top5_table(&vanilla, step_header),
        "## Enhanced RU-LSTM (HM latents added to the branch input), verb / noun / action".to_string(),
        String::new(),
        experiments::report::top5_table(&enh, step_header),
        "## Deviations from the paper's settings".to_string(),
        String::new(),
    ];
    for d in preset.deviations(task) {
        lines.push(format!("- {d}"));
    }
    if hm_cfg.respaced_sampling {
        lines.push("- Uni-Hand HMF sampled with the posterior respaced over the visited timesteps, not the public code's one-step posterior".into());
    }
    lines.push(format!("- Uni-Hand preset `{}` (latent {}, EMF {} layers, HMF {} EAM layers, d_state {}, HMF gap {}, {} epochs x {:?} windows, lr {}); visual input: the data root's rgb features instead of GLIP", hm_cfg.preset, hm_cfg.latent, hm_cfg.emf_layers, hm_cfg.hmf_layers, hm_cfg.d_state, hm_cfg.hmf_gap, hm_cfg.epochs, hm_cfg.max_windows_per_epoch, hm_cfg.lr));
    lines.push("- model selection and reporting on the validation split (the reference's EK55 protocol; the test split has no labels)".into());
    std::fs::write(out.join("report.md"), lines.join("\n") + "\n").with_context(|| format!("writing {}", out.join("report.md").display()))?;
    let json = serde_json::json!({
        "task": format!("{:?}", a.task), "branch": branch, "data": data, "seeds": a.seeds, "preset": preset,
        "deviations": preset.deviations(task), "results": results, "comparison": comparison.rows, "unihand": hm_cfg, "cache": cache_dir,
        "provenance": experiments::report::provenance(serde_json::json!({"world": std::fs::read_to_string(data.join("world.json")).ok()})),
    });
    std::fs::write(out.join("results.json"), serde_json::to_string_pretty(&json)?)?;
    std::fs::write(out.join("results.csv"), experiments::report::results_csv(&results))?;
    println!("{}\n{}", comparison.table, comparison.verdict);
    eprintln!("wrote {}/report.md, results.json, results.csv ({:.1} s)", out.display(), t0.elapsed().as_secs_f64());
    Ok(())
}

fn train_hmf(a: TrainHmfArgs) -> Result<()> {
    use experiments::unihand_job;
    use hmf::model::UniHandConfig;
    let t0 = std::time::Instant::now();
    let root = open_root(&a.data)?;
    let mut cfg = match a.preset {
        RunPreset::Quick => UniHandConfig::quick(root.rgb.dim()),
        RunPreset::Paper => UniHandConfig::paper(root.rgb.dim()),
    };
    if let Some(e) = a.epochs {
        cfg.epochs = e;
    }
    if let Some(g) = a.hmf_gap {
        cfg.hmf_gap = g;
    }
    cfg.respaced_sampling = a.respaced_sampling;
    let train_set = unihand_job::windows(&root, &root.annotations.training, &cfg).context("building training windows")?;
    let val_set = unihand_job::windows(&root, &root.annotations.validation, &cfg).context("building validation windows")?;
    eprintln!("windows: {} training ({} supervised), {} validation; {:?}; {:.1} s", train_set.len(), train_set.supervised().len(), val_set.len(), train_set.stats, t0.elapsed().as_secs_f64());
    std::fs::create_dir_all(&a.out)?;
    let mut idx = val_set.supervised();
    idx.truncate(a.eval_windows);
    let train_idx = train_set.supervised();
    let mlp = hmf::eval::MlpBaseline::train(&train_set, &train_idx, cfg.window.n_past, cfg.window.n_future, 256, 10, a.seed as i64);
    let mut reports = serde_json::Map::new();
    let variants: Vec<(&str, bool)> = if a.ablation { vec![("unihand", true), ("without_emf", false)] } else { vec![("unihand", true)] };
    for (name, use_emf) in variants {
        let c = UniHandConfig { use_emf, ..cfg.clone() };
        let bar = indicatif::ProgressBar::new((c.epochs * train_set.supervised().len().div_ceil(c.batch_size)) as u64);
        bar.set_style(indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} steps, loss {prefix}, eta {eta}").expect("template"));
        bar.set_message(name.to_string());
        let tr = unihand_job::train(&train_set, &c, a.seed, &a.out.join(name), a.resume, &mut |_, _, l| {
            bar.set_prefix(format!("{l:.3}"));
            bar.inc(1);
        })?;
        bar.finish_and_clear();
        let rep = unihand_job::evaluate(&tr.model, &val_set, &idx, Some(&mlp), a.seed).map_err(anyhow::Error::msg)?;
        let f = |e: &hmf::eval::MeanCi| format!("{:.4} [{:.4}, {:.4}]", e.mean, e.lo, e.hi);
        println!("{name}: epochs {}, final loss {:.4}; {} validation windows", tr.state.epochs_done, tr.state.losses.last().copied().unwrap_or(f64::NAN), rep.windows);
        println!("  {name:12} ADE {}  FDE {}", f(&rep.unihand.ade), f(&rep.unihand.fde));
        println!("  {:12} ADE {}  FDE {}", "CVH", f(&rep.cvh.ade), f(&rep.cvh.fde));
        if let Some(m) = &rep.mlp {
            println!("  {:12} ADE {}  FDE {}", "MLP", f(&m.ade), f(&m.fde));
        }
        reports.insert(name.into(), serde_json::to_value(&rep)?);
    }
    std::fs::write(a.out.join("trajectory_eval.json"), serde_json::to_string_pretty(&serde_json::json!({"config": cfg, "seed": a.seed, "reports": reports, "seconds": t0.elapsed().as_secs_f64()}))?)?;
    eprintln!("wrote {} ({:.1} s)", a.out.join("trajectory_eval.json").display(), t0.elapsed().as_secs_f64());
    Ok(())
}
