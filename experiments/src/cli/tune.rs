//! `experiments tune-baseline`: the documented search behind the RU-LSTM preset. The vanilla
//! arm alone, trained on the fit part with early stopping, for every combination of the given
//! learning rates and dropouts; the combination with the best mean selection score (top-5 action
//! on the selection part, at the task's selection step) wins. The validation split decides
//! nothing: it is neither printed nor written.

use super::run::{given_or_builtin_root, BuiltinWorld, Modality, Protocol, RunArgs};
use anyhow::{Context, Result};
use clap::Args;
use experiments::arms::{load_branch, train_arm, RuLstmPreset};
use experiments::splits::Splits;
use std::path::PathBuf;

#[derive(Args)]
pub struct TuneArgs {
    #[arg(value_enum, value_name = "TASK", default_value = "anticipation")]
    pub protocol: Protocol,
    #[arg(long, value_enum, default_value_t = Modality::Rgb)]
    pub branch: Modality,
    /// Data root; without it the built-in `small` world.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Learning rates to try.
    #[arg(long, value_delimiter = ',', default_value = "0.03,0.1,0.3")]
    pub lr: Vec<f64>,
    /// Dropouts to try.
    #[arg(long, value_delimiter = ',', default_value = "0.5")]
    pub dropout: Vec<f64>,
    /// Seeds per combination (their selection scores are averaged).
    #[arg(long, default_value_t = 1, value_parser = super::positive)]
    pub seeds: usize,
    /// Cap on the epochs (early stopping usually ends sooner).
    #[arg(long, default_value_t = 40, value_parser = super::positive)]
    pub epochs: usize,
    /// Epochs without a better selection score before training stops.
    #[arg(long, default_value_t = 5, value_parser = super::positive)]
    pub patience: usize,
    /// Output folder (checkpoints per combination; a rerun resumes).
    #[arg(long, default_value = "runs/tune-baseline")]
    pub out: PathBuf,
    /// Where the models run: cpu, cuda or cuda:N (a CUDA libtorch is needed; README).
    #[arg(long, default_value = "cpu")]
    pub device: common::device::ComputeDevice,
}

/// One combination's result on the selection part.
#[derive(Debug, serde::Serialize)]
struct Trial {
    lr: f64,
    dropout: f64,
    selection_scores: Vec<f64>,
    mean_selection_score: f64,
    epochs_run: Vec<usize>,
    best_epochs: Vec<usize>,
    seconds: f64,
}

pub fn tune(args: TuneArgs) -> Result<()> {
    let t0 = std::time::Instant::now();
    let (data, root) = given_or_builtin_root(args.data.as_deref(), &BuiltinWorld::layout(1.0))?;
    let defaults = RunArgs::new(args.protocol, args.branch, args.out.clone());
    let splits = Splits::carve(
        &root.annotations.training,
        &root.annotations.validation,
        &defaults.selection(),
    )?;
    eprintln!("splits: {}", splits.describe());
    let task = args.protocol.task();
    let sequences = load_branch(&root, &splits, args.branch.name(), task)?;
    let mut trials = Vec::new();
    for &lr in &args.lr {
        for &dropout in &args.dropout {
            trials.push(trial(&args, &root, &sequences, lr, dropout)?);
        }
    }
    let best = trials
        .iter()
        .max_by(|a, b| a.mean_selection_score.total_cmp(&b.mean_selection_score))
        .context("no combination to try")?;
    let mut table = format!(
        "Vanilla {} branch, {:?}, data {}; {}; epochs cap {}, patience {}, {} seed(s); selection score = {}\n\n| lr | dropout | selection score | epochs run | best epoch | seconds |\n|---|---|---|---|---|---|\n",
        args.branch.name(),
        args.protocol,
        data.display(),
        splits.describe(),
        args.epochs,
        args.patience,
        args.seeds,
        RuLstmPreset::quick(args.protocol.task()).selection_description(args.protocol.task())
    );
    for t in &trials {
        table += &format!(
            "| {} | {} | {:.4} | {:?} | {:?} | {:.0} |\n",
            t.lr, t.dropout, t.mean_selection_score, t.epochs_run, t.best_epochs, t.seconds
        );
    }
    table += &format!(
        "\nChosen: lr {}, dropout {} (best mean selection score). Wall time {:.0} s.\n",
        best.lr,
        best.dropout,
        t0.elapsed().as_secs_f64()
    );
    std::fs::create_dir_all(&args.out)?;
    std::fs::write(args.out.join("tune.md"), &table)?;
    let json = serde_json::json!({"trials": trials, "chosen": {"lr": best.lr, "dropout": best.dropout},
        "epochs": args.epochs, "patience": args.patience, "seeds": args.seeds, "data": data,
        "selection": splits.selection_videos,
        "provenance": experiments::report::provenance(serde_json::Value::Null)});
    std::fs::write(
        args.out.join("tune.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    println!("{table}");
    Ok(())
}

/// The vanilla arm at one learning rate and dropout over the seeds, scored on the selection part.
fn trial(
    args: &TuneArgs,
    root: &experiments::data_root::DataRoot,
    sequences: &experiments::arms::BranchData,
    lr: f64,
    dropout: f64,
) -> Result<Trial> {
    let preset = RuLstmPreset {
        name: "tune".into(),
        lr,
        dropout,
        epochs: args.epochs,
        patience: Some(args.patience),
        ..RuLstmPreset::quick(args.protocol.task())
    };
    let mut trial = Trial {
        lr,
        dropout,
        selection_scores: Vec::new(),
        mean_selection_score: 0.0,
        epochs_run: Vec::new(),
        best_epochs: Vec::new(),
        seconds: 0.0,
    };
    for seed in 0..args.seeds as u64 {
        let ckpt = args
            .out
            .join(format!("lr{lr}-dropout{dropout}"))
            .join(format!("vanilla-seed{seed}"));
        let device = args.device.tch();
        let r = train_arm(
            root,
            sequences,
            "vanilla",
            &preset,
            seed,
            &ckpt,
            None,
            device,
            common::precision::Precision::F32,
        )
        .with_context(|| format!("lr {lr}, dropout {dropout}, seed {seed}"))?;
        trial.selection_scores.push(r.state.best_score);
        trial.epochs_run.push(r.state.epochs_done);
        trial.best_epochs.push(r.state.best_epoch);
        trial.seconds += r.seconds;
    }
    trial.mean_selection_score = trial.selection_scores.iter().sum::<f64>() / args.seeds as f64;
    eprintln!(
        "lr {lr}, dropout {dropout}: selection score {:.4} (epochs run {:?}, best {:?}), {:.0} s",
        trial.mean_selection_score, trial.epochs_run, trial.best_epochs, trial.seconds
    );
    Ok(trial)
}
