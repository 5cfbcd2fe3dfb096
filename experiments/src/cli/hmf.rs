//! `experiments train-hmf`: Uni-Hand on a data root's training split, ADE/FDE on validation.

use super::{open_root, RunPreset};
use anyhow::{Context, Result};
use clap::Args;
use experiments::unihand_job;
use hmf::dataset::WindowSet;
use hmf::eval::MlpBaseline;
use hmf::model::UniHandConfig;
use std::path::PathBuf;

#[derive(Args)]
pub struct TrainHmfArgs {
    #[arg(long)]
    pub data: PathBuf,
    /// Where the models run: cpu, cuda or cuda:N (a CUDA libtorch is needed; README).
    #[arg(long, default_value = "cpu")]
    pub device: common::device::ComputeDevice,
    /// Precision of Uni-Hand's matrix products in training and sampling: f32, or bf16 (bf16
    /// operands, float32 results; `common::precision`). The MLP baseline stays f32.
    #[arg(long, default_value = "f32")]
    pub precision: common::precision::Precision,

    /// Output folder for checkpoints and the evaluation.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value_t = RunPreset::Quick)]
    pub preset: RunPreset,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Seed of the evaluation's diffusion noise (default: --seed), to tell sampling noise from
    /// training noise.
    #[arg(long)]
    pub sampling_seed: Option<u64>,
    /// Override the preset's epochs.
    #[arg(long, value_parser = super::positive)]
    pub epochs: Option<usize>,
    /// Use at most this many validation windows for the evaluation.
    #[arg(long, default_value_t = 4000)]
    pub eval_windows: usize,
    /// Also train and evaluate the w/o-EMF ablation (last past egomotion held as future).
    #[arg(long)]
    pub ablation: bool,
    /// Continue from the checkpoints in --out.
    #[arg(long)]
    pub resume: bool,
    /// Override the preset's HMF sampling gap.
    #[arg(long)]
    pub hmf_gap: Option<usize>,
    /// Opt-in: sample HMF with the posterior respaced over the visited timesteps (not the public rule).
    #[arg(long)]
    pub respaced_sampling: bool,
    /// The hands-only control: Uni-Hand sees no visual features.
    #[arg(long)]
    pub hands_only: bool,
    /// Ablation knob: weight of the HM x0-MSE term (public code 1.0).
    #[arg(long)]
    pub x0_mse_weight: Option<f64>,
    /// Override the preset's weight of the trajectory terms (public code 1).
    #[arg(long)]
    pub trajectory_weight: Option<f64>,
    /// Override the preset's anchored waypoints (relative encoding, anchor + displacement decoding).
    #[arg(long)]
    pub anchored: Option<bool>,
    /// Override the preset's egomotion input scale ((E - I) s into the encoder; 0: the public
    /// form, the flattened rows as they are).
    #[arg(long)]
    pub egomotion_scale: Option<f64>,
    /// Override the preset's displacement scale of anchored waypoints (0: none).
    #[arg(long)]
    pub displacement_scale: Option<f64>,
    /// Override the preset's forecast fraction (share of each batch trained at t = T - 1).
    #[arg(long)]
    pub forecast_fraction: Option<f64>,
}

/// The trained variants: Uni-Hand, and with `--ablation` its w/o-EMF model.
fn variants_named(ablation: bool) -> Vec<(&'static str, bool)> {
    if ablation {
        vec![("unihand", true), ("without_emf", false)]
    } else {
        vec![("unihand", true)]
    }
}

impl TrainHmfArgs {
    /// The preset's config with the flags' overrides.
    fn config(&self, feat_dim: usize) -> UniHandConfig {
        let mut cfg = match self.preset {
            RunPreset::Quick => UniHandConfig::quick(feat_dim),
            RunPreset::Paper => UniHandConfig::paper(feat_dim),
        };
        cfg.recipe.epochs = self.epochs.unwrap_or(cfg.recipe.epochs);
        cfg.hmf_gap = self.hmf_gap.unwrap_or(cfg.hmf_gap);
        cfg.ablation.respaced_sampling |= self.respaced_sampling;
        cfg.ablation.visual_input = !self.hands_only;
        let c = &mut cfg;
        c.recipe.loss.trajectory = self.trajectory_weight.unwrap_or(c.recipe.loss.trajectory);
        c.ablation.anchored_waypoints = self.anchored.unwrap_or(c.ablation.anchored_waypoints);
        if let Some(s) = self.egomotion_scale {
            c.ablation.egomotion_scale = (s > 0.0).then_some(s);
        }
        if let Some(s) = self.displacement_scale {
            c.ablation.displacement_scale = (s > 0.0).then_some(s);
        }
        c.ablation.forecast_fraction = self
            .forecast_fraction
            .unwrap_or(c.ablation.forecast_fraction);
        c.recipe.loss.mse = self.x0_mse_weight.unwrap_or(c.recipe.loss.mse);
        cfg
    }
}

/// At most `n` supervised windows of a set, spread over the whole split.
fn spread(set: &WindowSet, n: usize) -> Vec<i64> {
    let sup = set.supervised();
    sup.iter()
        .copied()
        .step_by((sup.len() / n.max(1)).max(1))
        .take(n)
        .collect()
}

pub fn train_hmf(args: TrainHmfArgs) -> Result<()> {
    common::precision::with_precision(args.precision, || train_hmf_at(args))
}

fn train_hmf_at(args: TrainHmfArgs) -> Result<()> {
    let t0 = std::time::Instant::now();
    let root = open_root(&args.data)?;
    let cfg = args.config(root.rgb.dim());
    let train_set = unihand_job::windows(&root, &root.annotations.training, &cfg)
        .context("building training windows")?;
    let val_set = unihand_job::windows(&root, &root.annotations.validation, &cfg)
        .context("building validation windows")?;
    eprintln!(
        "windows: {} training ({} supervised), {} validation; {:?}; {:.1} s",
        train_set.len(),
        train_set.supervised().len(),
        val_set.len(),
        train_set.stats,
        t0.elapsed().as_secs_f64()
    );
    std::fs::create_dir_all(&args.out)?;
    let idx = spread(&val_set, args.eval_windows);
    let train_idx = train_set.supervised();
    let mlp = MlpBaseline::train(
        &train_set,
        &train_idx,
        cfg.window.n_past,
        cfg.window.n_future,
        256,
        10,
        args.seed as i64,
    );
    let sets = Sets {
        train: &train_set,
        val: &val_set,
        idx: &idx,
        mlp: &mlp,
        sampling_seed: args.sampling_seed.unwrap_or(args.seed),
    };
    let mut reports = serde_json::Map::new();
    let mut val_preds = Vec::new();
    for (name, use_emf) in variants_named(args.ablation) {
        let c = UniHandConfig {
            ablation: hmf::model::AblationSwitches {
                use_emf,
                ..cfg.ablation.clone()
            },
            ..cfg.clone()
        };
        val_preds.push(variant(&args, name, &c, &sets, &mut reports)?);
    }
    let gt = val_set
        .batch
        .future_waypoints
        .index_select(0, &tch::Tensor::from_slice(&idx));
    per_window(&args, &sets, &val_preds, &gt, &mut reports)?;
    if let [with, without] = val_preds.as_slice() {
        reports.insert("emf_gain".into(), emf_gain(&sets, with, without, &gt, &cfg));
    }
    let file = args.out.join("trajectory_eval.json");
    let json = serde_json::json!({"config": cfg, "seed": args.seed, "sampling_seed": sets.sampling_seed, "reports": reports, "seconds": t0.elapsed().as_secs_f64()});
    std::fs::write(&file, serde_json::to_string_pretty(&json)?)
        .with_context(|| format!("writing {}", file.display()))?;
    eprintln!(
        "wrote {} ({:.1} s)",
        file.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// The windows every variant is evaluated on.
struct Sets<'a> {
    train: &'a WindowSet,
    val: &'a WindowSet,
    /// The validation windows evaluated (chosen without the seed).
    idx: &'a [i64],
    mlp: &'a MlpBaseline,
    sampling_seed: u64,
}

/// Trains one variant, prints and records its validation and training-window errors, and
/// returns its validation forecast.
fn variant(
    args: &TrainHmfArgs,
    name: &str,
    c: &UniHandConfig,
    sets: &Sets,
    reports: &mut serde_json::Map<String, serde_json::Value>,
) -> Result<tch::Tensor> {
    let bar = indicatif::ProgressBar::new(unihand_job::training_steps(c, sets.train) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg} [{bar:30}] {pos}/{len} steps, loss {prefix}, eta {eta}",
        )
        .expect("template"),
    );
    bar.set_message(name.to_string());
    let progress = &mut |_, _, l: f64| {
        bar.set_prefix(format!("{l:.3}"));
        bar.inc(1);
    };
    let tr = unihand_job::train(
        sets.train,
        c,
        args.seed,
        &args.out.join(name),
        args.resume,
        args.device.tch(),
        progress,
    )?;
    bar.finish_and_clear();
    let seed = sets.sampling_seed;
    let rep = unihand_job::evaluate(&tr.model, sets.val, sets.idx, Some(sets.mlp), seed)
        .map_err(anyhow::Error::msg)?;
    // as many training windows, spread over the split: the train-vs-validation gap
    let tidx = spread(sets.train, sets.idx.len());
    let trep = unihand_job::evaluate(&tr.model, sets.train, &tidx, Some(sets.mlp), seed)
        .map_err(anyhow::Error::msg)?;
    print_errors(name, &tr, &rep, &trep);
    reports.insert(format!("{name}_on_training"), serde_json::to_value(&trep)?);
    reports.insert(name.into(), serde_json::to_value(&rep)?);
    Ok(hmf::forecast::forecast(&tr.model, sets.val, sets.idx, seed).0)
}

fn print_errors(
    name: &str,
    tr: &unihand_job::Trained,
    rep: &unihand_job::TrajectoryReport,
    trep: &unihand_job::TrajectoryReport,
) {
    let f = |e: &hmf::eval::MeanCi| format!("{:.4} [{:.4}, {:.4}]", e.mean, e.lo, e.hi);
    println!(
        "{name}: epochs {}, final loss {:.4}; {} validation windows",
        tr.state.epochs_done,
        tr.state.losses.last().copied().unwrap_or(f64::NAN),
        rep.windows
    );
    let mut rows = vec![
        (name, &rep.unihand),
        ("CVH", &rep.cvh),
        ("stationary", &rep.stationary),
    ];
    rows.extend(rep.mlp.as_ref().map(|m| ("MLP", m)));
    for (method, e) in rows {
        println!("  {method:12} ADE {}  FDE {}", f(&e.ade), f(&e.fde));
    }
    println!(
        "  on {} training windows (the train-vs-validation gap): {name} ADE {}, MLP ADE {}",
        trep.windows,
        f(&trep.unihand.ade),
        trep.mlp.as_ref().map(|m| f(&m.ade)).unwrap_or_default()
    );
}

/// Per-window errors on the evaluation windows, so runs of other seeds or variants can be paired
/// window by window.
fn per_window(
    args: &TrainHmfArgs,
    sets: &Sets,
    val_preds: &[tch::Tensor],
    gt: &tch::Tensor,
    reports: &mut serde_json::Map<String, serde_json::Value>,
) -> Result<()> {
    let keys: Vec<&hmf::windows::WindowKey> = sets
        .idx
        .iter()
        .map(|&i| &sets.val.keys[i as usize])
        .collect();
    let mut per_window = serde_json::Map::new();
    per_window.insert("windows".into(), serde_json::to_value(&keys)?);
    for ((name, _), pred) in variants_named(args.ablation).iter().zip(val_preds) {
        let (ade, fde) = hmf::eval::per_window_errors(pred, gt);
        per_window.insert((*name).into(), serde_json::json!({"ade": ade, "fde": fde}));
    }
    reports.insert("per_window".into(), serde_json::Value::Object(per_window));
    Ok(())
}

/// The EMF gain (w/o EMF minus Uni-Hand), paired over the same validation windows, overall and
/// by terciles of how far the head truly moves over the future.
fn emf_gain(
    sets: &Sets,
    with: &tch::Tensor,
    without: &tch::Tensor,
    gt: &tch::Tensor,
    cfg: &UniHandConfig,
) -> serde_json::Value {
    let (aw, fw) = hmf::eval::per_window_errors(with, gt);
    let (ao, fo) = hmf::eval::per_window_errors(without, gt);
    let dade: Vec<f64> = ao.iter().zip(&aw).map(|(o, w)| o - w).collect();
    let dfde: Vec<f64> = fo.iter().zip(&fw).map(|(o, w)| o - w).collect();
    let (ga, gf) = (hmf::eval::mean_ci(&dade), hmf::eval::mean_ci(&dfde));
    println!("EMF gain (w/o EMF minus Uni-Hand, paired over {} windows): ADE {:+.4} [{:+.4}, {:+.4}], FDE {:+.4} [{:+.4}, {:+.4}]", dade.len(), ga.mean, ga.lo, ga.hi, gf.mean, gf.lo, gf.hi);
    let head = hmf::eval::future_head_motion(sets.val, sets.idx, cfg.window.n_past);
    let strata = hmf::eval::gain_by_strata(&dade, &head, 3);
    for (name, s) in ["still", "middle", "moving"].iter().zip(&strata) {
        println!("  future head motion {:.4}-{:.4} ({name}, {} windows): EMF gain ADE {:+.4} [{:+.4}, {:+.4}]", s.score_lo, s.score_hi, s.gain.n, s.gain.mean, s.gain.lo, s.gain.hi);
    }
    serde_json::json!({"ade": ga, "fde": gf, "ade_by_future_head_motion": strata})
}
