//! `experiments`: the suite's command line. It only composes the library crates; each
//! subcommand lives in `cli/`.

mod cli;

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "experiments",
    version,
    about = "Uni-Hand hand-motion features for RU-LSTM: data, training, caches, runs and reports"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Data roots: write the synthetic world, validate a data root, import EPIC-KITCHENS hand detections.
    #[command(subcommand)]
    Data(cli::data::DataCommand),
    /// Linear probes at one anticipation time (or observed fraction): features alone vs features
    /// plus hand tracks and egomotion.
    Probe {
        /// Data root (RU-LSTM layout plus hands.csv).
        #[arg(long)]
        data: PathBuf,
        /// Anticipation time in seconds (one of 2.0, 1.75, ..., 0.25).
        #[arg(long, default_value_t = 1.0, value_parser = cli::anticipation_time)]
        time: f64,
        /// Probe at this observed fraction of the action instead (early recognition: 0.125,
        /// 0.25, ..., 1); the HM cache must then hold early-recognition steps.
        #[arg(long, value_parser = cli::observed_fraction, conflicts_with = "time")]
        observed: Option<usize>,
        /// Also probe with this HM cache's features of the same step: concatenated (what they
        /// carry beyond the features) and added (as the enhanced arm sees them).
        #[arg(long)]
        hm_cache: Option<PathBuf>,
    },
    /// The main job: vanilla vs HM-enhanced RU-LSTM on a task and branch.
    Run(cli::run::RunArgs),
    /// The documented search behind the RU-LSTM preset: the vanilla arm for each learning rate
    /// and dropout, with early stopping, scored on the selection part only.
    TuneBaseline(cli::tune::TuneArgs),
    /// The documented choice of the default injection form: each form's enhanced-minus-vanilla
    /// selection score on each built-in world family, the best mean over families wins.
    TuneInjection(cli::tune_injection::TuneInjectionArgs),
    /// A probe-chosen form's gain chosen on the arms' selection scores: the x + a run and runs
    /// with `--sum-gain γ` of the same world and vanilla arms, read from their folders.
    ChooseGain(cli::choose_gain::ChooseGainArgs),
    /// The documented choice of the arms' early-stopping rule: candidate rules replayed on arms
    /// that trained every epoch, stopping on one fold of the selection videos, judged on the other.
    TuneStopping(cli::tune_stopping::TuneStoppingArgs),
    /// Train Uni-Hand on the training split of a data root and evaluate ADE/FDE on validation
    /// windows against constant velocity, an MLP, and (with --ablation) Uni-Hand w/o EMF.
    TrainHmf(cli::hmf::TrainHmfArgs),
    /// Every table of the report: anticipation, early recognition and recognition for RGB and
    /// flow, the controls, and Uni-Hand's trajectory table, each with its statistics.
    Reproduce(cli::reproduce::ReproduceArgs),
    /// Two run folders' arms paired by seed (e.g. `--precision bf16` against f32): top-5 action
    /// accuracy per step, B minus A with its interval against A's seed-to-seed spread.
    CompareRuns(cli::compare::CompareArgs),
    /// The HM-latent cache: build it from a trained Uni-Hand, inspect it, export it to LMDB.
    #[command(subcommand)]
    Cache(cli::cache::CacheCommand),
    /// Benchmarks: RU-LSTM and Uni-Hand speed with GFLOP/s against the measured matmul peak,
    /// HM-cache build speed and memory; results written to --out.
    Bench(cli::bench::BenchArgs),
}

fn main() -> Result<()> {
    common::machine::keep_freed_memory();
    match Cli::parse().command {
        Command::Data(c) => cli::data::data(c),
        Command::Probe {
            data,
            time,
            observed,
            hm_cache,
        } => {
            let at = match observed {
                Some(j) => experiments::probe::ProbeAt::Observed(j),
                None => experiments::probe::ProbeAt::Anticipation(
                    experiments::probe::step_of(time, &rulstm::SamplerConfig::default())
                        .expect("checked by the parser"),
                ),
            };
            cli::data::probe(&data, at, hm_cache.as_deref())
        }
        Command::Run(a) => cli::run::run_command(a),
        Command::Reproduce(a) => cli::reproduce::reproduce(a),
        Command::TuneBaseline(a) => cli::tune::tune(a),
        Command::TuneInjection(a) => cli::tune_injection::tune_injection(a),
        Command::ChooseGain(a) => cli::choose_gain::choose_gain(a),
        Command::TuneStopping(a) => cli::tune_stopping::tune_stopping(a),
        Command::TrainHmf(a) => cli::hmf::train_hmf(a),
        Command::CompareRuns(a) => cli::compare::compare_runs(a),
        Command::Cache(c) => cli::cache::cache(c),
        Command::Bench(a) => cli::bench::bench(a),
    }
}
