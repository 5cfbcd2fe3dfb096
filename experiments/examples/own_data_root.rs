//! The main job's stages on a data root of your own, from Rust: what `experiments run
//! anticipation --branch rgb --data DATA_ROOT` does, one typed stage per line, for a recogniser
//! or a fusion of your own to replace a stage.
//!
//!     cargo run --release -p experiments --example own_data_root -- DATA_ROOT OUT_DIR [SEEDS]
//!
//! DATA_ROOT is laid out as docs/data_root.md says (RU-LSTM's CSVs and LMDB stores, hands.csv,
//! optionally homographies.csv); `experiments data check --data DATA_ROOT` validates it first.

use common::precision::Precision;
use experiments::arms::{load_branch, train_arms, RuLstmPreset};
use experiments::cache_job::{RunCache, StepSet};
use experiments::data_root::DataRoot;
use experiments::fusion::{AddedFeatures, Control, HmScaling, InjectionForm};
use experiments::report::{paired_table, Steps};
use experiments::splits::{SelectionSpec, Splits};
use experiments::unihand_job::{train_for_run, unihand_dir};
use hmf::model::UniHandConfig;
use rulstm::dataset::Task;
use std::path::PathBuf;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let usage = "usage: own_data_root DATA_ROOT OUT_DIR [SEEDS]";
    let data = PathBuf::from(args.next().ok_or(anyhow::anyhow!(usage))?);
    let out = PathBuf::from(args.next().ok_or(anyhow::anyhow!(usage))?);
    let seeds: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(3);

    // data root: every CSV row, store and track read and checked
    let root = DataRoot::open(&data)?;
    root.check_sampler_frames()?;
    // splits: 15 % of the training videos held out for selection, validation only reported
    let ann = &root.annotations;
    let splits = Splits::carve(&ann.training, &ann.validation, &SelectionSpec::default())?;
    println!("splits: {}", splits.describe());
    // Uni-Hand, trained on the fit part (reused from .cache/unihand/ when trained before)
    let cfg = UniHandConfig::quick(root.rgb.dim());
    let device = tch::Device::Cpu; // or tch::Device::Cuda(0) with a CUDA libtorch
    let precision = Precision::F32; // or Precision::Bf16: bf16 products, float32 results
    let dir = unihand_dir(&root, &splits, &cfg, device, precision)?;
    let unihand = train_for_run(
        &root,
        &splits,
        &cfg,
        &dir,
        device,
        precision,
        &mut |_, _, _| {},
    )?;
    println!(
        "Uni-Hand validation ADE {:.4}",
        unihand.trajectories.validation.unihand.ade.mean
    );
    // the HM cache of the anticipation steps, every clip (reused when built)
    let model = &unihand.trained.model;
    let (cache, _) = RunCache {
        root: &root,
        model,
        unihand_dir: &unihand.dir,
        steps: StepSet::Anticipation,
        pooling: Default::default(),
        precision,
    }
    .build(None, &mut |_, _| {})?;
    // the features the enhanced arm adds: x + a, a centred with the fit part's mean
    let rgb = load_branch(&root, &splits, "rgb", Task::Anticipation)?;
    let added = AddedFeatures::prepare(
        &cache,
        [&rgb.train, &rgb.selection, &rgb.val],
        Task::Anticipation,
        HmScaling::Centred,
        Control::None,
    )?;
    // vanilla and enhanced RU-LSTM over the same seeds, then the paired table
    let preset = RuLstmPreset::quick(Task::Anticipation);
    let form = InjectionForm::Add;
    let arms = train_arms(
        &root,
        &rgb,
        &added,
        &[],
        form,
        experiments::fusion::RIDGE_DECAY,
        &[],
        &preset,
        seeds,
        &out,
        None,
        experiments::arms::ArmWork {
            device,
            precision,
            share: experiments::arms::Share::All,
        },
        &mut |r| {
            println!(
                "{} seed {}: best epoch {}",
                r.arm, r.seed, r.state.best_epoch
            )
        },
    )?;
    let header = "anticipation time (s)";
    let comparison = paired_table(&arms.vanilla, &arms.enhanced, header, Steps::All);
    println!("{}\n{}", comparison.table, comparison.verdict);
    Ok(())
}
