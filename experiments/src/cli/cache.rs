//! `experiments cache build|inspect|export`: the HM-latent cache as a product of its own.

use super::open_root;
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use experiments::cache_job::{build, requested_meta, BuildOptions};
use feature_cache::hm_cache::HmCache;
use feature_cache::pooling::{HandPooling, Pooling, TokenPooling};
use std::path::{Path, PathBuf};

#[derive(Subcommand)]
pub enum CacheCommand {
    /// Compute the HM feature of every step of every clip of a split with a trained Uni-Hand
    /// (resumes an interrupted build; refuses a cache made with another model, data or pooling).
    Build(BuildArgs),
    /// Merge the parts of a sharded build (`cache build --shard K/N`, one per cluster task) into
    /// the cache folder itself: the unsharded build's clips, order and shards. Refuses a missing,
    /// unfinished or overlapping part, naming the task to rerun; an interrupted merge resumes.
    Merge {
        /// The cache folder holding part-K-of-N/ folders (the builds' --out).
        #[arg(long)]
        cache: PathBuf,
        /// Clips per merged shard (the build's default gives the unsharded build's shards).
        #[arg(long, default_value_t = 256, value_parser = super::positive)]
        clips_per_shard: usize,
    },
    /// Print a cache's meta, its shards and (with --clip) one clip's steps; --verify reads everything.
    Inspect {
        #[arg(long)]
        cache: PathBuf,
        /// Print this clip's steps (frame, validity, feature norm).
        #[arg(long)]
        clip: Option<String>,
        /// Read every shard whole: hashes, shapes, finite values.
        #[arg(long)]
        verify: bool,
    },
    /// Write the cache as an RU-LSTM-style LMDB modality (one vector per frame key the samplers
    /// read, zeros where a step has no feature), with validity.csv and export.json beside it.
    Export {
        #[arg(long)]
        cache: PathBuf,
        /// The LMDB folder to create (must not exist).
        #[arg(long)]
        out: PathBuf,
        /// Which steps to export.
        #[arg(long, value_enum, default_value_t = StepSet::All)]
        steps: StepSet,
        /// RU-LSTM's training.csv: adds training_mean.json, the per-task mean of the training
        /// clips' valid steps (the quick preset subtracts it before the addition).
        #[arg(long)]
        training: Option<PathBuf>,
        /// A run's learned injection (`checkpoints/enhanced-seed<k>/injection.safetensors`):
        /// copied beside the export with `injection.json`, which says how to apply it.
        #[arg(long)]
        injection: Option<PathBuf>,
    },
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum Split {
    Training,
    Validation,
    Both,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum StepSet {
    All,
    Anticipation,
    EarlyRecognition,
}

#[derive(Args)]
pub struct BuildArgs {
    /// Data root (RU-LSTM layout plus hands.csv, hands_coverage.csv, homographies.csv).
    #[arg(long)]
    pub data: PathBuf,

    /// A Uni-Hand checkpoint folder (config.json + model.safetensors), e.g. from `train-hmf`.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The cache folder.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value_t = Split::Both)]
    pub split: Split,
    /// Instead of --split, the clips of this RU-LSTM CSV (7 columns, or the 4 of a test split
    /// such as EK55's test_seen.csv: id, video, start, end).
    #[arg(long, conflicts_with = "split")]
    pub segments: Option<PathBuf>,
    /// Clips per shard (also the extraction batch; does not change any value).
    #[arg(long, default_value_t = 256)]
    pub clips_per_shard: usize,
    /// Seed of the sampling noise (per window: video, frame, hand, seed).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Which latent tokens a window's feature averages.
    #[arg(long, value_enum, default_value_t = Tokens::FutureMean)]
    pub tokens: Tokens,
    /// Which hands a step's feature comes from.
    #[arg(long, value_enum, default_value_t = Hands::Mean)]
    pub hands: Hands,
    /// Samples per window (their mean is cached).
    #[arg(long, default_value_t = 1)]
    pub samples: usize,
    /// Also store every window's full latent sequence.
    #[arg(long)]
    pub sequences: bool,
    /// Which RU-LSTM steps to cache.
    #[arg(long, value_enum, default_value_t = StepSet::All)]
    pub steps: StepSet,
    /// Only the first N clips of the split (for a quick look or a benchmark).
    #[arg(long)]
    pub max_clips: Option<usize>,
    /// Sample with the posterior respaced over the visited timesteps (not the public rule).
    #[arg(long)]
    pub respaced_sampling: bool,
    /// Delete and rebuild a cache made with another model, data or pooling.
    #[arg(long)]
    pub force: bool,
    /// Build only part K of N (0 <= K < N; a Slurm array task's id and the array's size) into
    /// OUT/part-K-of-N/: the clips of every N-th video in sorted order. `cache merge --cache OUT`
    /// joins the parts. See docs/hm_cache.md and scripts/slurm/.
    #[arg(long, value_name = "K/N")]
    pub shard: Option<feature_cache::merge::ShardSpec>,
    /// Test hook: fail while writing this shard, as a crash would.
    #[arg(long, hide = true)]
    pub fail_at_shard: Option<usize>,
    /// Where the models run: cpu, cuda or cuda:N (a CUDA libtorch is needed; README).
    #[arg(long, default_value = "cpu")]
    pub device: common::device::ComputeDevice,
    /// Uni-Hand's matrix products: f32, or bf16 operands with float32 everywhere else (recorded
    /// in the cache's meta; pays where the CPU has bf16 matrix instructions; docs/hm_cache.md).
    #[arg(long, default_value = "f32")]
    pub precision: common::precision::Precision,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum Tokens {
    FutureMean,
    LastPast,
    AllMean,
    PastMean,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum Hands {
    Mean,
    Right,
    Left,
}

pub fn cache(cmd: CacheCommand) -> Result<()> {
    match cmd {
        CacheCommand::Build(args) => build_cmd(args),
        CacheCommand::Merge {
            cache,
            clips_per_shard,
        } => {
            let s = feature_cache::merge::merge(&cache, clips_per_shard)
                .with_context(|| format!("merging the parts of {}", cache.display()))?;
            println!(
                "{}: {} clips in {} shards from {} parts ({} written now)",
                cache.display(),
                s.clips,
                s.shards,
                s.parts,
                s.written
            );
            Ok(())
        }
        CacheCommand::Inspect {
            cache,
            clip,
            verify,
        } => inspect(&cache, clip.as_deref(), verify),
        CacheCommand::Export {
            cache,
            out,
            steps,
            training,
            injection,
        } => export_cmd(&cache, &out, steps, training.as_deref(), injection),
    }
}

/// `cache export`: the cache's steps as an LMDB store in RU-LSTM's layout, with the training mean
/// and a run's learned injection beside it when given.
fn export_cmd(
    cache: &Path,
    out: &Path,
    steps: StepSet,
    training: Option<&Path>,
    injection: Option<PathBuf>,
) -> Result<()> {
    let c = HmCache::open(cache)?;
    // read before the export, so a bad file fails before any writing
    let injection = injection
        .map(|p| -> Result<_> {
            let named = tch::Tensor::read_safetensors(&p)
                .with_context(|| format!("reading the injection {}", p.display()))?;
            Ok((p, named))
        })
        .transpose()?;
    let training: Option<std::collections::BTreeSet<String>> = match training {
        Some(p) => Some(
            rulstm::annotations::read_split(p)?
                .into_iter()
                .map(|s| s.id)
                .collect(),
        ),
        None => None,
    };
    let s_count = c.meta.steps.len();
    let steps: Vec<usize> = (0..s_count)
        .filter(|&k| match steps {
            StepSet::All => true,
            StepSet::Anticipation => c.meta.steps[k].starts_with("anticipation"),
            StepSet::EarlyRecognition => c.meta.steps[k].starts_with("early recognition"),
        })
        .collect();
    let s = feature_cache::export::export_lmdb(&c, out, &steps, training.as_ref())?;
    if let Some((from, named)) = &injection {
        write_injection(from, named, out)?;
    }
    let reasons: Vec<String> = s
        .zero_frames_by_reason
        .iter()
        .map(|(r, n)| format!("{n} {r}"))
        .collect();
    println!(
        "{}: {} frames of width {} ({} written as zeros: {}); {} frames shared by several steps, {} of them with differing values (max |diff| {:.3e}; the first clip in id order wins); per-key validity in validity.csv",
        s.store.display(),
        s.frames,
        c.meta.dim,
        s.zero_frames,
        if reasons.is_empty() { "none".to_string() } else { reasons.join(", ") },
        s.shared_frames,
        s.differing_frames,
        s.max_difference
    );
    match &s.training_mean {
        Some(m) => println!(
            "training mean per task in training_mean.json: {}",
            m.iter()
                .map(|(t, m)| format!("{t} over {} valid steps", m.rows))
                .collect::<Vec<_>>()
                .join(", ")
        ),
        None => println!("no training mean written (pass --training training.csv to include it)"),
    }
    Ok(())
}

impl BuildArgs {
    fn pooling(&self) -> Pooling {
        Pooling {
            tokens: match self.tokens {
                Tokens::FutureMean => TokenPooling::FutureMean,
                Tokens::LastPast => TokenPooling::LastPast,
                Tokens::AllMean => TokenPooling::AllMean,
                Tokens::PastMean => TokenPooling::PastMean,
            },
            hands: match self.hands {
                Hands::Mean => HandPooling::Mean,
                Hands::Right => HandPooling::Right,
                Hands::Left => HandPooling::Left,
            },
            samples: self.samples,
            sequences: self.sequences,
        }
    }

    fn steps(&self) -> experiments::cache_job::StepSet {
        match self.steps {
            StepSet::All => experiments::cache_job::StepSet::All,
            StepSet::Anticipation => experiments::cache_job::StepSet::Anticipation,
            StepSet::EarlyRecognition => experiments::cache_job::StepSet::EarlyRecognition,
        }
    }

    /// The clips to cache: `--segments`, else the split's, at most `--max-clips`.
    fn segments(&self, root: &experiments::data_root::DataRoot) -> Result<Vec<rulstm::Segment>> {
        let ann = &root.annotations;
        let mut segments: Vec<rulstm::Segment> = match (&self.segments, self.split) {
            (Some(csv), _) => rulstm::read_split(csv)?,
            (None, Split::Training) => ann.training.clone(),
            (None, Split::Validation) => ann.validation.clone(),
            (None, Split::Both) => ann
                .training
                .iter()
                .chain(&ann.validation)
                .cloned()
                .collect(),
        };
        if let Some(n) = self.max_clips {
            segments.truncate(n);
        }
        Ok(segments)
    }
}

fn build_cmd(args: BuildArgs) -> Result<()> {
    if args.samples == 0 {
        bail!("--samples must be at least 1");
    }
    let root = open_root(&args.data)?;
    let respaced = args.respaced_sampling;
    let (_vs, model) = hmf::train::open_checkpoint(&args.checkpoint, args.device.tch(), |c| {
        c.ablation.respaced_sampling |= respaced
    })
    .with_context(|| {
        format!(
            "opening the Uni-Hand checkpoint {}",
            args.checkpoint.display()
        )
    })?;
    if model.cfg.feat_dim != root.rgb.dim() {
        bail!("{}: the checkpoint's channel adapter takes {}-d visual features, but {} holds {}-d features", args.checkpoint.display(), model.cfg.feat_dim, root.rgb.path().display(), root.rgb.dim());
    }
    let meta = requested_meta(
        &root,
        &model,
        &args.checkpoint,
        args.seed,
        args.pooling(),
        args.steps(),
        args.precision,
    )?;
    let segments = args.segments(&root)?;
    let bar = indicatif::ProgressBar::new(segments.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("HM cache [{bar:30}] {pos}/{len} clips, eta {eta}")
            .expect("template"),
    );
    let opts = BuildOptions {
        clips_per_shard: args.clips_per_shard,
        force: args.force,
        fail_at_shard: args.fail_at_shard,
        shard: args.shard,
    };
    let result = build(
        &root,
        &model,
        meta,
        &segments,
        &args.out,
        &opts,
        &mut |done, total| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        },
    );
    bar.finish_and_clear();
    let s = result.with_context(|| {
        format!(
            "building the HM cache in {} (finished shards are kept; rerun to resume)",
            args.out.display()
        )
    })?;
    write_build_summary(&args, &s)
}

/// build.json beside the cache, and the summary line.
fn write_build_summary(args: &BuildArgs, s: &experiments::cache_job::BuildSummary) -> Result<()> {
    let peak = common::machine::peak_rss_gb();
    let json = serde_json::json!({"summary": s, "peak_rss_gb": peak, "clips_per_s": s.computed as f64 / s.seconds.max(1e-9), "checkpoint": args.checkpoint, "data": args.data, "clips_per_shard": args.clips_per_shard, "provenance": experiments::report::provenance(serde_json::Value::Null)});
    let dir = args.shard.map_or(args.out.clone(), |s| s.dir(&args.out));
    let p = dir.join("build.json");
    std::fs::write(&p, serde_json::to_string_pretty(&json)?)
        .with_context(|| format!("writing {}", p.display()))?;
    if !s.recomputed_shards.is_empty() {
        eprintln!(
            "note: recomputed the clips of missing or damaged shards {}",
            s.recomputed_shards.join(", ")
        );
    }
    println!(
        "{}: {} clips ({} computed now, {} dropped by RU-LSTM's sampler); {} windows, {} usable, {} visual fallbacks, {} windows not built (a frame before the video's first stored visual feature); {:.1} s ({:.2} clips/s), peak memory {:.2} GB",
        dir.display(),
        s.clips,
        s.computed,
        s.dropped_by_sampler,
        s.windows,
        s.usable_windows,
        s.visual_fallbacks,
        s.no_visual_history,
        s.seconds,
        s.computed as f64 / s.seconds.max(1e-9),
        peak
    );
    Ok(())
}

fn inspect(dir: &std::path::Path, clip: Option<&str>, verify: bool) -> Result<()> {
    let c = HmCache::open(dir)?;
    let m = &c.meta;
    println!(
        "{}: schema {}, {} clips in {} shards, width {}, {} steps",
        dir.display(),
        m.schema_version,
        c.len(),
        c.shard_count(),
        m.dim,
        m.steps.len()
    );
    println!("pooling: {}", m.pooling.describe());
    println!(
        "checkpoint {}, data {}, seed {}",
        m.checkpoint_hash, m.data_fingerprint, m.seed
    );
    if verify {
        let r = c.verify()?;
        println!(
            "verified: {} shards, {} clips, {} of {} steps valid ({:.1} %), {:.1} MB",
            r.shards,
            r.clips,
            r.valid_steps,
            r.steps,
            100.0 * r.valid_steps as f64 / r.steps.max(1) as f64,
            r.bytes as f64 / 1e6
        );
    }
    if let Some(id) = clip {
        let f = c.get(id)?;
        println!("clip {id} (video {}):", f.video);
        let d = m.dim;
        for (k, name) in m.steps.iter().enumerate() {
            let norm = f.features[k * d..(k + 1) * d]
                .iter()
                .map(|v| v * v)
                .sum::<f32>()
                .sqrt();
            println!(
                "  {name:28} frame {:>8}  {:18}  |feature| {norm:.4}",
                f.frames[k],
                f.status[k].name()
            );
        }
    }
    Ok(())
}

/// Copies a run's learned injection beside an export, with `injection.json` naming its form and
/// how the branch applies it to the exported features a (after the run's scaling).
fn write_injection(from: &Path, named: &[(String, tch::Tensor)], out: &Path) -> Result<()> {
    // sorted: a safetensors file does not keep the order its tensors were written in
    let mut names: Vec<&str> = named.iter().map(|(n, _)| n.as_str()).collect();
    names.sort_unstable();
    let form = match names.as_slice() {
        ["adapter.gain"] => "x + s a, s = adapter.gain (a scalar)",
        ["adapter.scale", "adapter.sum_gate"] => {
            "x + a + g ⊙ (s ⊙ a), g = adapter.sum_gate ([1]: one scalar; [T, 1]: one per step; broadcast over [T, F]), s = adapter.scale [A]"
        }
        ["adapter.map", "adapter.sum_gate"] => {
            "x + a + g ⊙ (a M), g = adapter.sum_gate ([T, 1]: one per step; broadcast over [T, F]), M = adapter.map [A, F] (a row vector times M)"
        }
        n if n.contains(&"adapter.gate") && n.contains(&"adapter.scale") => {
            "x + g ⊙ (s ⊙ a), g = adapter.gate ([1]: one scalar; [T, 1]: one per step; [F]: one per channel; broadcast over [T, F]), s = adapter.scale [A]"
        }
        n if n.contains(&"adapter.weight") && n.contains(&"adapter.bias") => {
            "x + W a + b, W = adapter.weight [F, A], b = adapter.bias [F]"
        }
        n if n.contains(&"adapter.weight") && n.contains(&"adapter.scale") => {
            "x + W (s ⊙ a), W = adapter.weight [F, A], s = adapter.scale [A] (gated and ridge)"
        }
        ["adapter.weight"] => "x + W a, W = adapter.weight [F, A]",
        _ => bail!(
            "{}: not a learned injection (tensors {names:?}; expected adapter.gain, adapter.gate or adapter.sum_gate with adapter.scale, adapter.sum_gate with adapter.map, or adapter.weight with adapter.bias, adapter.scale or alone)",
            from.display()
        ),
    };
    std::fs::copy(from, out.join("injection.safetensors"))
        .with_context(|| format!("copying {} into {}", from.display(), out.display()))?;
    let json = serde_json::json!({
        "form": form,
        "from": from,
        "note": "a is the exported feature after the run's HM scaling (quick: minus training_mean.json's mean of the task); x the branch's own feature",
        "tensors": named.iter().map(|(n, t)| serde_json::json!({"name": n, "shape": t.size()})).collect::<Vec<_>>(),
    });
    std::fs::write(
        out.join("injection.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    println!(
        "learned injection ({form}) copied to {}",
        out.join("injection.safetensors").display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::write_injection;
    use tch::{Kind, Tensor};

    #[test]
    fn every_learned_injection_is_exported_with_how_to_apply_it() {
        let dir = tempfile::tempdir().expect("tempdir");
        let w = Tensor::zeros([4, 3], (Kind::Float, tch::Device::Cpu));
        let v = Tensor::ones([3], (Kind::Float, tch::Device::Cpu));
        let cases: [(&[&str], &str); 9] = [
            (&["adapter.gain"], "x + s a"),
            (
                &["adapter.sum_gate", "adapter.scale"],
                "x + a + g ⊙ (s ⊙ a)",
            ),
            (&["adapter.sum_gate", "adapter.map"], "x + a + g ⊙ (a M)"),
            (&["adapter.map", "adapter.sum_gate"], "x + a + g ⊙ (a M)"),
            (
                &["adapter.scale", "adapter.sum_gate"],
                "x + a + g ⊙ (s ⊙ a)",
            ),
            (&["adapter.weight", "adapter.bias"], "x + W a + b"),
            (&["adapter.weight", "adapter.scale"], "x + W (s ⊙ a)"),
            (&["adapter.weight"], "x + W a,"),
            (&["adapter.gate", "adapter.scale"], "x + g ⊙ (s ⊙ a)"),
        ];
        for (k, (names, form)) in cases.into_iter().enumerate() {
            let named: Vec<(String, Tensor)> = names
                .iter()
                .map(|n| {
                    let t = if *n == "adapter.weight" || *n == "adapter.map" {
                        &w
                    } else {
                        &v
                    };
                    (n.to_string(), t.copy())
                })
                .collect();
            let from = dir.path().join(format!("injection{k}.safetensors"));
            Tensor::write_safetensors(&named, &from).expect("write");
            let out = dir.path().join(format!("export{k}"));
            std::fs::create_dir_all(&out).expect("mkdir");
            write_injection(&from, &named, &out).expect("a learned injection");
            let json = std::fs::read_to_string(out.join("injection.json")).expect("json");
            assert!(json.contains(form), "{names:?}: {json}");
            assert!(out.join("injection.safetensors").exists());
        }
        let named = vec![("weight".to_string(), w)];
        let from = dir.path().join("other.safetensors");
        Tensor::write_safetensors(&named, &from).expect("write");
        let err = write_injection(&from, &named, dir.path()).expect_err("not an injection");
        assert!(err.to_string().contains("other.safetensors"), "{err}");
    }
}
