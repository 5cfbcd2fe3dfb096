//! `experiments bench`: the suite's benchmarks (the same code as `cargo bench`), with the result
//! lines written to `--out` as well as printed.

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use std::path::{Path, PathBuf};

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum Which {
    /// RU-LSTM training and evaluation at the reference configuration.
    Rulstm,
    /// Uni-Hand training step and sampling (see --preset).
    Unihand,
    /// HM-cache build speed and peak memory over 1x, 2x, 4x clips.
    Cache,
    /// EPIC-KITCHENS hand-detection import (`data import-hands`) on a generated full-length file.
    Import,
    /// Homographies on real RGB frames (see --frames).
    Homographies,
    /// All five above.
    All,
    /// ADE / FDE and extraction cost against the number of HMF visits (2 to 112) for the
    /// Uni-Hand in --checkpoint on --data's validation windows. Not part of `all`.
    Visits,
    /// The Uni-Hand in --checkpoint sampled at f32 and at bf16 on --data's validation windows
    /// with the same noise (ADE / FDE paired, HM latents' difference, cost a clip at its width
    /// and at the paper's) over --precision-seeds sampling seeds. Not part of `all`.
    Precision,
    /// The EMF ablation on the world where the head leads and on its two control worlds
    /// (`train-hmf --ablation`, resumable under --out; about 20 min per world at 6 epochs here).
    /// Not part of `all`.
    Emf,
}

#[derive(Args)]
pub struct BenchArgs {
    #[arg(value_enum, default_value_t = Which::All)]
    pub which: Which,
    /// Timed repetitions (after one warm-up) for rulstm and unihand.
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    /// Uni-Hand preset for `unihand`.
    #[arg(long, value_enum, default_value_t = super::RunPreset::Paper)]
    pub preset: super::RunPreset,
    /// HMF gap of `unihand`'s full sampling run (default: the preset's; 9 at `paper`, 112
    /// visits). A larger gap times fewer visits; the per-visit time is what scales.
    #[arg(long)]
    pub hmf_gap: Option<usize>,
    /// Precisions of matrix products for `rulstm`, `unihand` and `cache`, each benchmarked in turn
    /// (`f32,bf16`; bf16 pays only where the CPU has bf16 matrix instructions).
    #[arg(long, value_delimiter = ',', default_value = "f32")]
    pub precision: Vec<common::precision::Precision>,
    /// Selective-scan forms for `unihand`, each benchmarked in turn: `fused` (the kernels with
    /// their own backward, the default everywhere) and `tensor` (the [B, L, ED, N] tensor form,
    /// for the side-by-side ratio).
    #[arg(long, value_delimiter = ',', default_value = "fused")]
    pub scan: Vec<hmf::scan::ScanForm>,
    /// LSTM cell forms for `rulstm`, each benchmarked in turn: `fused` (one autograd node, the
    /// default everywhere) and `ops` (libtorch's nine ops, for the side-by-side ratio).
    #[arg(long, value_delimiter = ',', default_value = "fused")]
    pub lstm_cell: Vec<rulstm::cell::CellForm>,
    /// Clips of the smallest cache build (1x).
    #[arg(long, default_value_t = 64)]
    pub cache_clips: usize,
    /// Also build paper-preset caches of these clip counts (about 1 minute a clip on 2 cores; 32 clips a shard).
    #[arg(long, value_delimiter = ',')]
    pub cache_paper: Option<Vec<usize>>,
    /// Epochs of both models in `emf`.
    #[arg(long, default_value_t = 6)]
    pub emf_epochs: usize,
    /// Training seeds of both models in `emf` (seed 0's runs in `<world>/`, others in `<world>-seed<S>/`).
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub emf_seeds: Vec<u64>,
    /// Only these worlds in `emf` (head-leads, no-head-lead, independent-head); all by default.
    #[arg(long, value_delimiter = ',')]
    pub emf_worlds: Option<Vec<String>>,
    /// Native frames of the generated detections file for `import`.
    #[arg(long, default_value_t = 100_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub import_frames: u64,
    /// Frames for `homographies`: a folder of <video>/frame_%010d.jpg (default: the fixtures'
    /// real EPIC-KITCHENS frames).
    #[arg(long, default_value = "tests/fixtures/data/ek_frames")]
    pub frames: PathBuf,
    /// The video folder of --frames to use.
    #[arg(long, default_value = "P01_01")]
    pub frames_video: String,
    /// Data root of `visits` and `precision` (its validation split).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Trained Uni-Hand checkpoint folder of `visits` and `precision` (e.g. a run's
    /// `.cache/unihand/quick-*`).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Validation windows `visits` and `precision` evaluate.
    #[arg(long, default_value_t = 1500)]
    pub visit_windows: usize,
    /// Sampling seeds of `precision` (0, 1, ...).
    #[arg(long, default_value_t = 3)]
    pub precision_seeds: u64,
    /// The reference RU-LSTM's times for `rulstm`'s ratios, measured beside this run by
    /// `scripts/peers/rulstm_reference.py --json FILE` (default: the quoted times, labelled so).
    #[arg(long)]
    pub rulstm_peer: Option<PathBuf>,
    /// MMTwin's times for `unihand`'s ratios, measured beside this run by
    /// `scripts/peers/mmtwin_step.py --json FILE` with the same batch, window and HMF gap.
    #[arg(long)]
    pub unihand_peer: Option<PathBuf>,
    /// Where `rulstm`, `unihand` and `cache` run: cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: common::device::ComputeDevice,
    /// Where the result lines go (`bench-<which>.txt`).
    #[arg(long, default_value = "runs/bench")]
    pub out: PathBuf,
}

pub fn bench(args: BenchArgs) -> Result<()> {
    let mut lines = vec![format!(
        "# experiments bench {:?} ({} threads, git {})",
        args.which,
        tch::get_num_threads(),
        experiments::report::git_commit()
    )];
    if matches!(args.which, Which::Rulstm | Which::All) {
        let peer = args
            .rulstm_peer
            .as_deref()
            .map(common::peer::PeerFile::read)
            .transpose()?;
        for &form in &args.lstm_cell {
            for &p in &args.precision {
                lines.push(format!("## rulstm ({p}, LSTM cell {form})"));
                lines.extend(rulstm::cell::with_cell_form(form, || {
                    rulstm::bench::throughput(args.reps, args.device.tch(), p, peer.as_ref())
                })?);
            }
        }
    }
    if matches!(args.which, Which::Unihand | Which::All) {
        let mut cfg = match args.preset {
            super::RunPreset::Quick => hmf::model::UniHandConfig::quick(64),
            super::RunPreset::Paper => hmf::model::UniHandConfig::paper(1024),
        };
        if let Some(gap) = args.hmf_gap {
            cfg.hmf_gap = gap;
        }
        let peer = args
            .unihand_peer
            .as_deref()
            .map(common::peer::PeerFile::read)
            .transpose()?;
        for &form in &args.scan {
            for &p in &args.precision {
                lines.push(format!("## unihand ({p}, {form} scan)"));
                lines.extend(hmf::bench::unihand_with_scan(
                    cfg.clone(),
                    args.reps,
                    args.device.tch(),
                    p,
                    form,
                    peer.as_ref(),
                )?);
            }
        }
    }
    if matches!(args.which, Which::Cache | Which::All) {
        let exe = std::env::current_exe().context("locating the experiments binary")?;
        lines.push("## cache".into());
        lines.extend(experiments::bench::cache(
            &exe,
            &std::env::current_dir()?,
            args.cache_clips,
            args.cache_paper.clone(),
            args.device,
            &args.precision,
        ));
    }
    if matches!(args.which, Which::Import | Which::All) {
        let exe = std::env::current_exe().context("locating the experiments binary")?;
        lines.push("## import".into());
        lines.extend(experiments::ek_bench::import(
            &exe,
            &std::env::current_dir()?,
            args.import_frames as usize,
        ));
    }
    if matches!(args.which, Which::Homographies | Which::All) {
        lines.push("## homographies".into());
        lines.extend(experiments::ek_bench::homographies(
            &args.frames,
            &args.frames_video,
            args.reps,
        ));
    }
    if args.which == Which::Visits {
        lines.push("## visits".into());
        lines.extend(visits(&args)?);
    }
    if args.which == Which::Precision {
        lines.push("## precision".into());
        lines.extend(precision(&args)?);
    }
    if args.which == Which::Emf {
        lines.push("## emf".into());
        lines.extend(emf_controls(
            &args.out.join("emf"),
            args.emf_epochs,
            &args.emf_seeds,
            args.emf_worlds.as_deref(),
        )?);
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let file = args
        .out
        .join(format!("bench-{:?}.txt", args.which).to_lowercase());
    let tmp = file.with_extension("tmp");
    std::fs::write(&tmp, lines.join("\n") + "\n")
        .and_then(|_| std::fs::rename(&tmp, &file))
        .with_context(|| format!("writing {}", file.display()))?;
    eprintln!("wrote {}", file.display());
    Ok(())
}

/// The EMF criterion: the paired EMF gain (w/o EMF minus Uni-Hand) must exclude 0 where the head
/// leads the hand and contain 0 on a control world; split by terciles of future head motion. With
/// several `seeds`, each seed trains both models again, and the seed-to-seed difference of each
/// model (paired over the same windows) shows how much of a gain one training run can fake.
fn emf_controls(
    out: &Path,
    epochs: usize,
    seeds: &[u64],
    only: Option<&[String]>,
) -> Result<Vec<String>> {
    use clap::Parser;
    // each step parsed as a user would type it, so the CLI's defaults apply
    #[derive(Parser)]
    struct Synth {
        #[command(flatten)]
        args: super::data::SynthArgs,
    }
    // (label, world folder, the synthetic world's flag)
    let worlds = [
        ("head leads", "small-seed0-hs1", None),
        (
            "no head lead",
            "small-seed0-hs1-nohead",
            Some("--no-head-lead"),
        ),
        (
            "independent head",
            "small-seed0-hs1-indephead",
            Some("--independent-head"),
        ),
    ];
    let flag_name = |label: &str| label.replace(' ', "-");
    if let Some(w) = only.and_then(|o| {
        o.iter()
            .find(|w| !worlds.iter().any(|(l, _, _)| flag_name(l) == **w))
    }) {
        anyhow::bail!(
            "--emf-worlds: unknown world {w:?} (head-leads, no-head-lead, independent-head)"
        );
    }
    let mut lines = vec![
        format!("EMF gain = w/o EMF minus Uni-Hand, paired over the same validation windows (quick, {epochs} epochs each; 95 % intervals over windows)"),
        "| world | training seed | Uni-Hand ADE | w/o EMF ADE | EMF gain ADE | EMF gain FDE | gain ADE by future head motion (still / middle / moving) | criterion |".into(),
        "|---|---|---|---|---|---|---|---|".into(),
    ];
    let mut noise = Vec::new();
    for (label, dir, flag) in worlds
        .into_iter()
        .filter(|(l, _, _)| only.is_none_or(|o| o.contains(&flag_name(l))))
    {
        let data = Path::new(".cache/worlds").join(dir);
        let mut synth = vec!["experiments", "--out", data.to_str().context("world path")?];
        synth.extend(flag);
        super::data::synth_world(&Synth::try_parse_from(synth)?.args)?;
        let mut first: Option<EmfEval> = None;
        for &seed in seeds {
            // seed 0 keeps the plain folder name, so its finished runs resume under any --emf-seeds
            let run = match seed {
                0 => out.join(dir),
                _ => out.join(format!("{dir}-seed{seed}")),
            };
            let eval = train_with_ablation(&data, &run, epochs, seed)?;
            lines.push(eval.row(label, dir, flag.is_some(), seed)?);
            match &first {
                None => first = Some(eval),
                Some(e0) => noise.extend(e0.seed_noise(&eval, label, seeds[0], seed)?),
            }
        }
    }
    if !noise.is_empty() {
        lines.push(String::new());
        lines.push("Training-seed noise: the same model trained with another seed, ADE difference paired over the same windows".into());
        lines.push("| world | model | seeds | ADE difference |".into());
        lines.push("|---|---|---|---|".into());
        lines.extend(noise);
    }
    Ok(lines)
}

/// One `train-hmf --ablation` evaluation, as written to `trajectory_eval.json`.
struct EmfEval {
    file: PathBuf,
    reports: serde_json::Value,
}

fn ci_text(c: &hmf::eval::MeanCi) -> String {
    format!("{:+.4} [{:+.4}, {:+.4}]", c.mean, c.lo, c.hi)
}

/// Trains Uni-Hand and its w/o-EMF ablation on `data` into `run` (resumed when there).
fn train_with_ablation(data: &Path, run: &Path, epochs: usize, seed: u64) -> Result<EmfEval> {
    use clap::Parser;
    #[derive(Parser)]
    struct TrainHmf {
        #[command(flatten)]
        args: super::hmf::TrainHmfArgs,
    }
    let (epochs, seed) = (epochs.to_string(), seed.to_string());
    let t = TrainHmf::try_parse_from([
        "train-hmf",
        "--data",
        data.to_str().context("world path")?,
        "--out",
        run.to_str().context("output path")?,
        "--epochs",
        &epochs,
        "--seed",
        &seed,
        "--ablation",
        "--resume",
    ])?;
    super::hmf::train_hmf(t.args)?;
    let file = run.join("trajectory_eval.json");
    let j: serde_json::Value = serde_json::from_slice(
        &std::fs::read(&file).with_context(|| format!("reading {}", file.display()))?,
    )
    .with_context(|| format!("parsing {}", file.display()))?;
    Ok(EmfEval {
        reports: j["reports"].clone(),
        file,
    })
}

impl EmfEval {
    fn field<T: serde::de::DeserializeOwned>(
        &self,
        value: &serde_json::Value,
        what: &str,
    ) -> Result<T> {
        serde_json::from_value(value.clone())
            .with_context(|| format!("{}: {what}", self.file.display()))
    }

    /// The table row of one world and seed, with the criterion's verdict (`control`: the gain
    /// must vanish).
    fn row(&self, label: &str, dir: &str, control: bool, seed: u64) -> Result<String> {
        use hmf::eval::{MeanCi, Stratum};
        let r = &self.reports;
        let with: MeanCi = self.field(&r["unihand"]["unihand"]["ade"], "unihand ADE")?;
        let without: MeanCi = self.field(&r["without_emf"]["unihand"]["ade"], "without_emf ADE")?;
        let ga: MeanCi = self.field(&r["emf_gain"]["ade"], "emf_gain.ade")?;
        let gf: MeanCi = self.field(&r["emf_gain"]["fde"], "emf_gain.fde")?;
        let strata: Vec<Stratum> = self.field(
            &r["emf_gain"]["ade_by_future_head_motion"],
            "emf_gain.ade_by_future_head_motion",
        )?;
        let by: Vec<String> = strata.iter().map(|s| ci_text(&s.gain)).collect();
        let verdict = match control {
            false if ga.lo > 0.0 => "met: EMF helps",
            false => "not met: no gain",
            true if ga.lo <= 0.0 && ga.hi >= 0.0 => "met: the gain vanishes",
            true => "not met: the interval excludes 0",
        };
        Ok(format!(
            "| {label} (`{dir}`) | {seed} | {:.4} | {:.4} | {} | {} | {} | {verdict} |",
            with.mean,
            without.mean,
            ci_text(&ga),
            ci_text(&gf),
            by.join(" / ")
        ))
    }

    /// Each model's ADE difference between this seed's run and `other`'s, paired over windows.
    fn seed_noise(
        &self,
        other: &EmfEval,
        label: &str,
        seed: u64,
        other_seed: u64,
    ) -> Result<Vec<String>> {
        let (r0, r) = (&self.reports, &other.reports);
        if r0["per_window"]["windows"] != r["per_window"]["windows"] {
            anyhow::bail!(
                "{}: evaluated on other windows than seed {seed}",
                other.file.display()
            );
        }
        let mut rows = Vec::new();
        for model in ["unihand", "without_emf"] {
            let what = format!("per_window.{model}.ade (re-run the evaluation with this version)");
            let a0: Vec<f64> = self.field(&r0["per_window"][model]["ade"], &what)?;
            let a1: Vec<f64> = other.field(&r["per_window"][model]["ade"], &what)?;
            let d: Vec<f64> = a0.iter().zip(&a1).map(|(x, y)| x - y).collect();
            rows.push(format!(
                "| {label} | {model} | {seed} - {other_seed} | {} |",
                ci_text(&hmf::eval::mean_ci(&d))
            ));
        }
        Ok(rows)
    }
}

fn precision(args: &BenchArgs) -> Result<Vec<String>> {
    let (Some(data), Some(ck)) = (&args.data, &args.checkpoint) else {
        anyhow::bail!("`bench precision` needs --data (a data root) and --checkpoint (a trained Uni-Hand folder)");
    };
    let root = experiments::data_root::DataRoot::open(data)
        .with_context(|| format!("opening the data root {}", data.display()))?;
    let c = experiments::precision_bench::compare(
        &root,
        ck,
        args.visit_windows,
        args.precision_seeds,
        true,
    )
    .map_err(anyhow::Error::msg)
    .with_context(|| format!("the precision comparison of {}", ck.display()))?;
    let table = experiments::precision_bench::markdown(&c);
    print!("{table}");
    std::fs::create_dir_all(&args.out)?;
    let json = args.out.join("bench-precision.json");
    std::fs::write(
        &json,
        serde_json::to_string_pretty(
            &serde_json::json!({"data": data, "checkpoint": ck, "comparison": c}),
        )?,
    )
    .with_context(|| format!("writing {}", json.display()))?;
    Ok(table.lines().map(String::from).collect())
}

fn visits(args: &BenchArgs) -> Result<Vec<String>> {
    let (Some(data), Some(ck)) = (&args.data, &args.checkpoint) else {
        anyhow::bail!("`bench visits` needs --data (a data root) and --checkpoint (a trained Uni-Hand folder)");
    };
    let root = experiments::data_root::DataRoot::open(data)
        .with_context(|| format!("opening the data root {}", data.display()))?;
    let rows = experiments::visits_bench::visits(&root, ck, args.visit_windows)
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("the visits table of {}", ck.display()))?;
    let peak = common::machine::matmul_peak_gflops(tch::Device::Cpu);
    let width = hmf::train::open_checkpoint(ck, tch::Device::Cpu, |_| {})?
        .1
        .cfg
        .latent;
    let table = experiments::visits_bench::markdown(&rows, width, peak);
    print!("{table}");
    std::fs::create_dir_all(&args.out)?;
    let json = args.out.join("bench-visits.json");
    std::fs::write(&json, serde_json::to_string_pretty(&serde_json::json!({"data": data, "checkpoint": ck, "windows": args.visit_windows, "rows": rows}))?)
        .with_context(|| format!("writing {}", json.display()))?;
    Ok(table.lines().map(String::from).collect())
}
