//! `experiments train-hmf`: Uni-Hand on a data root's training split, ADE/FDE on validation.

use super::{open_root, RunPreset};
use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;

#[derive(Args)]
pub struct TrainHmfArgs {
    #[arg(long)]
    pub data: PathBuf,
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
    /// Override the preset's detached latent target (stop the x0-MSE gradient into the encoders).
    #[arg(long)]
    pub detach_latent_target: Option<bool>,
    /// Override the preset's weight of the trajectory terms (public code 1).
    #[arg(long)]
    pub trajectory_weight: Option<f64>,
    /// Override the preset's anchored waypoints (relative encoding, anchor + displacement decoding).
    #[arg(long)]
    pub anchored: Option<bool>,
    /// Override the preset's normalised latents (LayerNorm without affine on the encoders' outputs).
    #[arg(long)]
    pub normalised_latents: Option<bool>,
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

pub fn train_hmf(a: TrainHmfArgs) -> Result<()> {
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
    cfg.respaced_sampling |= a.respaced_sampling;
    cfg.visual_input = !a.hands_only;
    if let Some(v) = a.detach_latent_target {
        cfg.detach_latent_target = v;
    }
    if let Some(w) = a.trajectory_weight {
        cfg.loss.trajectory = w;
    }
    if let Some(v) = a.anchored {
        cfg.anchored_waypoints = v;
    }
    if let Some(v) = a.normalised_latents {
        cfg.normalised_latents = v;
    }
    if let Some(s) = a.egomotion_scale {
        cfg.egomotion_scale = (s > 0.0).then_some(s);
    }
    if let Some(s) = a.displacement_scale {
        cfg.displacement_scale = (s > 0.0).then_some(s);
    }
    if let Some(f) = a.forecast_fraction {
        cfg.forecast_fraction = f;
    }
    if let Some(w) = a.x0_mse_weight {
        cfg.loss.mse = w;
    }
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
    std::fs::create_dir_all(&a.out)?;
    // evaluation windows spread over the whole validation split
    let sup = val_set.supervised();
    let idx: Vec<i64> = sup
        .iter()
        .copied()
        .step_by((sup.len() / a.eval_windows.max(1)).max(1))
        .take(a.eval_windows)
        .collect();
    let train_idx = train_set.supervised();
    let mlp = hmf::eval::MlpBaseline::train(
        &train_set,
        &train_idx,
        cfg.window.n_past,
        cfg.window.n_future,
        256,
        10,
        a.seed as i64,
    );
    let sampling_seed = a.sampling_seed.unwrap_or(a.seed);
    let mut reports = serde_json::Map::new();
    let mut val_preds = Vec::new();
    for (name, use_emf) in variants_named(a.ablation) {
        let c = UniHandConfig {
            use_emf,
            ..cfg.clone()
        };
        let bar = indicatif::ProgressBar::new(
            (c.epochs * train_set.supervised().len().div_ceil(c.batch_size)) as u64,
        );
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{msg} [{bar:30}] {pos}/{len} steps, loss {prefix}, eta {eta}",
            )
            .expect("template"),
        );
        bar.set_message(name.to_string());
        let tr = unihand_job::train(
            &train_set,
            &c,
            a.seed,
            &a.out.join(name),
            a.resume,
            &mut |_, _, l| {
                bar.set_prefix(format!("{l:.3}"));
                bar.inc(1);
            },
        )?;
        bar.finish_and_clear();
        let rep = unihand_job::evaluate(&tr.model, &val_set, &idx, Some(&mlp), sampling_seed)
            .map_err(anyhow::Error::msg)?;
        // the same number of training windows, spread over the split: the train-vs-validation gap
        let step = (train_idx.len() / idx.len().max(1)).max(1);
        let tidx: Vec<i64> = train_idx
            .iter()
            .step_by(step)
            .take(idx.len())
            .copied()
            .collect();
        let trep = unihand_job::evaluate(&tr.model, &train_set, &tidx, Some(&mlp), sampling_seed)
            .map_err(anyhow::Error::msg)?;
        let f = |e: &hmf::eval::MeanCi| format!("{:.4} [{:.4}, {:.4}]", e.mean, e.lo, e.hi);
        println!(
            "{name}: epochs {}, final loss {:.4}; {} validation windows",
            tr.state.epochs_done,
            tr.state.losses.last().copied().unwrap_or(f64::NAN),
            rep.windows
        );
        println!(
            "  {name:12} ADE {}  FDE {}",
            f(&rep.unihand.ade),
            f(&rep.unihand.fde)
        );
        println!(
            "  {:12} ADE {}  FDE {}",
            "CVH",
            f(&rep.cvh.ade),
            f(&rep.cvh.fde)
        );
        println!(
            "  {:12} ADE {}  FDE {}",
            "stationary",
            f(&rep.stationary.ade),
            f(&rep.stationary.fde)
        );
        if let Some(m) = &rep.mlp {
            println!("  {:12} ADE {}  FDE {}", "MLP", f(&m.ade), f(&m.fde));
        }
        println!(
            "  on {} training windows (the train-vs-validation gap): {name} ADE {}, MLP ADE {}",
            trep.windows,
            f(&trep.unihand.ade),
            trep.mlp.as_ref().map(|m| f(&m.ade)).unwrap_or_default()
        );
        reports.insert(format!("{name}_on_training"), serde_json::to_value(&trep)?);
        reports.insert(name.into(), serde_json::to_value(&rep)?);
        val_preds.push(hmf::forecast::forecast(&tr.model, &val_set, &idx, sampling_seed).0);
    }
    // per-window errors on the evaluation windows (chosen without the seed), so runs of other
    // seeds or variants can be paired window by window
    let gt = val_set
        .batch
        .future_waypoints
        .index_select(0, &tch::Tensor::from_slice(&idx));
    let keys: Vec<&hmf::windows::WindowKey> =
        idx.iter().map(|&i| &val_set.keys[i as usize]).collect();
    let mut per_window = serde_json::Map::new();
    per_window.insert("windows".into(), serde_json::to_value(&keys)?);
    for ((name, _), pred) in variants_named(a.ablation).iter().zip(&val_preds) {
        let (ade, fde) = hmf::eval::per_window_errors(pred, &gt);
        per_window.insert((*name).into(), serde_json::json!({"ade": ade, "fde": fde}));
    }
    reports.insert("per_window".into(), serde_json::Value::Object(per_window));
    if let [with, without] = val_preds.as_slice() {
        // the EMF gain, paired over the same validation windows
        let (aw, fw) = hmf::eval::per_window_errors(with, &gt);
        let (ao, fo) = hmf::eval::per_window_errors(without, &gt);
        let dade: Vec<f64> = ao.iter().zip(&aw).map(|(o, w)| o - w).collect();
        let dfde: Vec<f64> = fo.iter().zip(&fw).map(|(o, w)| o - w).collect();
        let (ga, gf) = (hmf::eval::mean_ci(&dade), hmf::eval::mean_ci(&dfde));
        println!("EMF gain (w/o EMF minus Uni-Hand, paired over {} windows): ADE {:+.4} [{:+.4}, {:+.4}], FDE {:+.4} [{:+.4}, {:+.4}]", dade.len(), ga.mean, ga.lo, ga.hi, gf.mean, gf.lo, gf.hi);
        // where the gain comes from: terciles of how far the head truly moves over the future
        let head = hmf::eval::future_head_motion(&val_set, &idx, cfg.window.n_past);
        let strata = hmf::eval::gain_by_strata(&dade, &head, 3);
        for (name, s) in ["still", "middle", "moving"].iter().zip(&strata) {
            println!("  future head motion {:.4}-{:.4} ({name}, {} windows): EMF gain ADE {:+.4} [{:+.4}, {:+.4}]", s.score_lo, s.score_hi, s.gain.n, s.gain.mean, s.gain.lo, s.gain.hi);
        }
        reports.insert(
            "emf_gain".into(),
            serde_json::json!({"ade": ga, "fde": gf, "ade_by_future_head_motion": strata}),
        );
    }
    std::fs::write(
        a.out.join("trajectory_eval.json"),
        serde_json::to_string_pretty(
            &serde_json::json!({"config": cfg, "seed": a.seed, "sampling_seed": sampling_seed, "reports": reports, "seconds": t0.elapsed().as_secs_f64()}),
        )?,
    )?;
    eprintln!(
        "wrote {} ({:.1} s)",
        a.out.join("trajectory_eval.json").display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
