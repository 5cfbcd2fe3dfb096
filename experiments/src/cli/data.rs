//! `experiments data ...` and `experiments probe`: the synthetic world, data-root checks, probes.

use super::open_root;
use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use experiments::probe::{ProbeInputs, ProbeResult};
use experiments::stats::{mcnemar_exact, paired_t};
use experiments::synth::{self, Family, Preset, World, WorldConfig};
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum DataCommand {
    /// Write the built-in synthetic Epic-Kitchens world (real file formats) into --out.
    Synth(SynthArgs),
    /// Open and validate a data root: every CSV row, store, track and homography, and every frame the samplers read.
    Check {
        #[arg(long)]
        data: PathBuf,
    },
    /// Write hands.csv, hands_coverage.csv and hand_objects.csv into a data root from
    /// EPIC-KITCHENS hand-object detections (one <video_id>.pkl per video), on the 30 fps grid.
    ImportHands(ImportHandsArgs),
    /// Estimate homographies between the RGB frames a data root's windows read
    /// (DIR/<video_id>/frame_%010d.jpg or DIR/<video_id>.tar, native fps) into its homographies.csv, or with
    /// --all-frames between every consecutive pair of images into --out.
    Homographies(HomographiesArgs),
}

#[derive(Args, Clone)]
pub struct HomographiesArgs {
    /// Folder of EK's rgb_frames: per video a folder of frame_%010d.jpg, or EK's <video_id>.tar
    /// of them (read in place, not extracted).
    #[arg(long)]
    pub frames: PathBuf,
    /// The data root: its splits give the frames, homographies.csv receives the rows.
    #[arg(long, required_unless_present = "all_frames")]
    pub data: Option<PathBuf>,
    /// EK's video-info CSV (native fps per video), for the 30 fps grid -> native frame rule.
    #[arg(long, required_unless_present = "all_frames")]
    pub video_info: Option<PathBuf>,
    /// EK100 hand-object detections (<video_id>.pkl): hand and object boxes are masked out.
    #[arg(long)]
    pub detections: Option<PathBuf>,
    /// Boxes at or above these scores are masked.
    #[arg(long, default_value_t = 0.5, value_parser = unit_interval)]
    pub hand_threshold: f32,
    #[arg(long, default_value_t = 0.5, value_parser = unit_interval)]
    pub object_threshold: f32,
    /// Consecutive window frames further apart than this (seconds) are not paired.
    #[arg(long, default_value_t = 0.5)]
    pub max_gap_s: f64,
    /// Only these videos (comma-separated ids).
    #[arg(long, value_delimiter = ',')]
    pub videos: Option<Vec<String>>,
    /// Every consecutive pair of the images in each video folder, rows numbered by native frame,
    /// into --out (never into a data root).
    #[arg(long, requires = "out", conflicts_with = "data")]
    pub all_frames: bool,
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Replace an existing output file.
    #[arg(long)]
    pub overwrite: bool,
}

struct DetectionMasks {
    dir: PathBuf,
    hand: f32,
    object: f32,
}

impl egomotion::Masks for DetectionMasks {
    fn video(&self, video: &str) -> std::result::Result<Vec<Vec<[f32; 4]>>, String> {
        let pkl = self.dir.join(format!("{video}.pkl"));
        hmf::ek::frame_boxes(&pkl, video, self.hand, self.object).map_err(|e| e.to_string())
    }
}

/// Every frame a window of the data root's splits reads (training, validation and every
/// `test_*.csv`), per video: Uni-Hand's default window at every anticipation and
/// early-recognition moment.
fn window_frames(
    root: &experiments::data_root::DataRoot,
) -> Result<std::collections::BTreeMap<String, std::collections::BTreeSet<u32>>> {
    use hmf::dataset::{moment_frames, Moment};
    let (cfg, sc) = (
        hmf::windows::WindowConfig::default(),
        rulstm::SamplerConfig::default(),
    );
    let moments: Vec<Moment> = (0..14)
        .map(Moment::Anticipation)
        .chain((0..8).map(Moment::EarlyRecognition))
        .collect();
    let mut out: std::collections::BTreeMap<String, std::collections::BTreeSet<u32>> =
        Default::default();
    let mut tests = Vec::new();
    for e in std::fs::read_dir(&root.path)?.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with("test_") && name.ends_with(".csv") {
            tests.extend(rulstm::read_split(e.path())?);
        }
    }
    let ann = &root.annotations;
    for s in ann.training.iter().chain(&ann.validation).chain(&tests) {
        for &m in &moments {
            if let Some((past, future)) = moment_frames(s, m, &cfg, &sc) {
                out.entry(s.video.clone())
                    .or_default()
                    .extend(past.into_iter().chain(future));
            }
        }
    }
    Ok(out)
}

type Plans = Vec<(String, egomotion::VideoPlan)>;

/// `--all-frames`: every frame of each video, from a folder of frames or EK's one tar per video.
fn all_frames_plans(args: &HomographiesArgs) -> Result<(Plans, PathBuf)> {
    let mut videos: Vec<String> = std::fs::read_dir(&args.frames)
        .with_context(|| format!("listing {}", args.frames.display()))?
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_str()?.to_string();
            match name.strip_suffix(".tar") {
                Some(stem) if e.path().is_file() => Some(stem.to_string()),
                _ if e.path().is_dir() => Some(name),
                _ => None,
            }
        })
        .collect();
    videos.sort();
    videos.dedup();
    if let Some(only) = &args.videos {
        videos.retain(|v| only.contains(v));
    }
    let out = args
        .out
        .clone()
        .context("--all-frames writes to --out FILE")?;
    let plans = videos
        .into_iter()
        .map(|v| (v, egomotion::VideoPlan::AllFrames))
        .collect();
    Ok((plans, out))
}

/// The 30 fps grid frames the windows of every split read, each with its native frame.
fn grid_plans(args: &HomographiesArgs) -> Result<(Plans, PathBuf)> {
    let data = args
        .data
        .as_ref()
        .context("--data ROOT is needed without --all-frames")?;
    let info = args
        .video_info
        .as_ref()
        .context("--video-info CSV is needed without --all-frames")?;
    let root = open_root(data)?;
    let rates = hmf::ek::read_video_info(info)?;
    let max_gap = (args.max_gap_s * 30.0).round().max(1.0) as u32;
    let mut plans = Vec::new();
    for (video, frames) in window_frames(&root)? {
        if args
            .videos
            .as_ref()
            .is_some_and(|only| !only.contains(&video))
        {
            continue;
        }
        let fps = rates.get(&video).with_context(|| {
            format!(
                "{}: no row for video {video} (needed for its native frame rate)",
                info.display()
            )
        })?;
        let frames: Vec<u32> = frames.into_iter().collect();
        let native = frames
            .iter()
            .map(|&f| fps.native_frame(f as u64, 30))
            .collect();
        let plan = egomotion::VideoPlan::Grid {
            frames,
            native,
            max_gap,
        };
        plans.push((video, plan));
    }
    Ok((plans, data.join("homographies.csv")))
}

pub fn homographies(args: &HomographiesArgs) -> Result<egomotion::FolderSummary> {
    let cfg = egomotion::EstimatorConfig::default();
    let (plans, out) = if args.all_frames {
        all_frames_plans(args)?
    } else {
        grid_plans(args)?
    };
    let masks = args.detections.as_ref().map(|dir| DetectionMasks {
        dir: dir.clone(),
        hand: args.hand_threshold,
        object: args.object_threshold,
    });
    let bar = indicatif::ProgressBar::new(plans.len() as u64);
    let s = egomotion::estimate_folder(
        &args.frames,
        &plans,
        &cfg,
        masks.as_ref().map(|m| m as &dyn egomotion::Masks),
        &out,
        args.overwrite,
        &|v| {
            bar.inc(1);
            bar.set_message(v.video.clone());
        },
    )
    .with_context(|| format!("estimating homographies into {}", out.display()))?;
    bar.finish_and_clear();
    let sum = |f: fn(&egomotion::VideoSummary) -> u64| s.videos.iter().map(f).sum::<u64>();
    let summary = format!(
        "{}: {} videos ({} resumed), {} frames read, {} pairs -> {} rows; failed: {} too few matches, {} too few inliers, {} degenerate (no row: the chain breaks there); {} gaps over {} s not paired; masks {}; {:.1} s, {:.1} frames/s",
        out.display(),
        s.videos.len(),
        s.resumed,
        sum(|v| v.frames_read),
        sum(|v| v.pairs),
        sum(|v| v.rows),
        sum(|v| v.too_few_matches),
        sum(|v| v.too_few_inliers),
        sum(|v| v.degenerate),
        sum(|v| v.gaps_skipped),
        args.max_gap_s,
        if s.masked { "on" } else { "off" },
        s.seconds,
        s.frames_per_s
    );
    eprintln!("{summary}");
    let json = out.with_extension("json");
    std::fs::write(&json, serde_json::to_string_pretty(&s)?)
        .with_context(|| format!("writing {}", json.display()))?;
    Ok(s)
}

#[derive(Args, Clone)]
pub struct ImportHandsArgs {
    /// Folder of EK100 hand-object detection files, <video_id>.pkl (every one is imported).
    #[arg(long)]
    pub detections: PathBuf,
    /// EK's video-info CSV, for each video's native fps (EPIC_100_video_info.csv or EK55's
    /// EPIC_video_info.csv).
    #[arg(long)]
    pub video_info: PathBuf,
    /// The data root that receives the hand files.
    #[arg(long)]
    pub data: PathBuf,
    /// Keep a hand box when its score is at least this (the release recommends 0.5).
    #[arg(long, default_value_t = 0.5, value_parser = unit_interval)]
    pub hand_threshold: f32,
    /// An object box can be a hand's object when its score is at least this.
    #[arg(long, default_value_t = 0.5, value_parser = unit_interval)]
    pub object_threshold: f32,
    /// Import only these videos (comma-separated ids).
    #[arg(long, value_delimiter = ',')]
    pub videos: Option<Vec<String>>,
    /// Replace hand files that the data root already has.
    #[arg(long)]
    pub overwrite: bool,
}

fn unit_interval(s: &str) -> std::result::Result<f32, String> {
    let v: f32 = s.parse().map_err(|e| format!("{e}"))?;
    if (0.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v} is not in [0, 1]"))
    }
}

pub fn import_hands(args: &ImportHandsArgs) -> Result<hmf::ek::FolderImport> {
    let cfg = hmf::ek::ImportConfig {
        hand_threshold: args.hand_threshold,
        object_threshold: args.object_threshold,
        ..Default::default()
    };
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template("import-hands {bar:30} {pos}/{len} videos {msg}")
            .expect("a valid template"),
    );
    let total = std::fs::read_dir(&args.detections)
        .map(|d| {
            d.flatten()
                .filter(|e| e.path().extension().is_some_and(|x| x == "pkl"))
                .count()
        })
        .unwrap_or(0);
    bar.set_length(args.videos.as_ref().map_or(total, |v| v.len()) as u64);
    let out = hmf::ek::import_folder(
        &args.detections,
        &args.video_info,
        &args.data,
        &cfg,
        args.videos.as_deref(),
        args.overwrite,
        &|s| {
            bar.inc(1);
            bar.set_message(s.video.clone());
        },
    )
    .with_context(|| format!("importing hand detections into {}", args.data.display()))?;
    bar.finish_and_clear();
    let sum = |f: fn(&hmf::ek::VideoSummary) -> u64| out.videos.iter().map(f).sum::<u64>();
    let native = sum(|s| s.native_frames);
    eprintln!(
        "{}: {} videos ({} resumed), {} native frames -> {} grid frames at {} fps; rows kept: {} left, {} right; {} grid frames without a hand; {} rows in contact, {} with an object; {} of {} hand boxes below the threshold {}; {:.1} s ({:.0} native frames/s), peak memory {:.3} GB",
        args.data.display(),
        out.videos.len(),
        out.resumed,
        native,
        sum(|s| s.grid_frames),
        cfg.grid_fps,
        sum(|s| s.left_rows),
        sum(|s| s.right_rows),
        sum(|s| s.grid_frames_without_hand),
        sum(|s| s.rows_in_contact),
        sum(|s| s.rows_with_object),
        sum(|s| s.native_hand_boxes_below_threshold),
        sum(|s| s.native_hand_boxes),
        cfg.hand_threshold,
        out.seconds,
        native as f64 / out.seconds.max(1e-9),
        common::machine::peak_rss_gb()
    );
    Ok(out)
}

#[derive(Args, Clone)]
pub struct SynthArgs {
    /// Output folder (written atomically; an existing identical world is reused).
    #[arg(long)]
    pub out: PathBuf,
    /// Size: tiny (tests), small (the main job's default), ek55 (real EK55 CSVs, 1024-d features).
    #[arg(long, value_enum, default_value_t = Preset::Small)]
    pub preset: Preset,
    /// The story's family: layout (the target's identity in its image position), gaze (the
    /// head centres the target; its identity in the egomotion and the hand's canvas path) or
    /// buildup (layout, with the running action's evidence growing over the action).
    #[arg(long, value_enum, default_value_t = Family::Layout)]
    pub family: Family,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// How much hands and head reveal the upcoming action beyond the features, in [0, 1]; 0 is the negative control.
    #[arg(long, default_value_t = 1.0)]
    pub hand_signal: f64,
    /// Folder with the real EK55 CSVs (training.csv, validation.csv, actions.csv, many-shot lists); for --preset ek55.
    #[arg(long)]
    pub ek55_csvs: Option<PathBuf>,
    /// With --preset ek55: keep only the first N videos (by name), for a quick look.
    #[arg(long)]
    pub max_videos: Option<usize>,
    /// Control world: the head does not lead the hand (it turns only once the action starts);
    /// it still moves with the hand (that step, and the return after the action).
    #[arg(long)]
    pub no_head_lead: bool,
    /// Control world: the head moves as it did 20 s earlier in the story, so head motion keeps
    /// its kind and size but carries nothing about the hands (neither leads nor moves with them).
    #[arg(long)]
    pub independent_head: bool,
    /// The first action of each video starts uniformly in MIN,MAX seconds (default 6.5,9). Below
    /// about 6 s some steps' Uni-Hand windows reach before the video's first frame, as in EK
    /// clips that start early in their video.
    #[arg(long, value_delimiter = ',', value_name = "MIN,MAX")]
    pub first_start_s: Option<Vec<f64>>,
}

/// Long against a segment cycle (gap 1-3 s plus duration 1-4 s): the delayed head's turns fall
/// about four actions away from the hands' current one.
const INDEPENDENT_HEAD_DELAY_S: f64 = 20.0;

pub fn synth_world(args: &SynthArgs) -> Result<synth::WorldSummary> {
    let mut cfg = WorldConfig::family(args.preset, args.family, args.seed, args.hand_signal);
    cfg.max_videos = args.max_videos;
    if args.no_head_lead {
        cfg.story.head_lead_s = 0.0;
        cfg.story.head_settle_s = 0.0;
    }
    if args.independent_head {
        cfg.story.head_delay_s = INDEPENDENT_HEAD_DELAY_S;
    }
    if let Some(r) = &args.first_start_s {
        let &[lo, hi] = r.as_slice() else {
            anyhow::bail!("--first-start-s takes two values, MIN,MAX (seconds); got {r:?}")
        };
        if !(lo.is_finite() && hi.is_finite() && 0.0 < lo && lo < hi) {
            anyhow::bail!("--first-start-s {lo},{hi}: need 0 < MIN < MAX (seconds)");
        }
        cfg.story.first_start_s = [lo, hi];
    }
    let world = match args.preset {
        Preset::Ek55 => {
            let dir = args.ek55_csvs.clone().context(
                "--preset ek55 needs --ek55-csvs DIR (the real EK55 split CSVs of RU-LSTM)",
            )?;
            World::ek55(cfg, &dir)
                .with_context(|| format!("reading EK55 CSVs in {}", dir.display()))?
        }
        _ => World::synthetic(cfg)?,
    };
    let bar = indicatif::ProgressBar::new_spinner();
    let summary = synth::generate(&world, &args.out, &|m| bar.set_message(m.to_string()))?;
    bar.finish_and_clear();
    eprintln!(
        "{}: {:?} world of the {} family, seed {}, hand signal {}: {} training / {} validation segments, {} videos, {} actions, {} stored frames, {} hand rows, {} homography rows, {:.1} MB, {:.1} s",
        args.out.display(),
        summary.config.preset,
        summary.config.family.name(),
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

pub fn data(cmd: DataCommand) -> Result<()> {
    match cmd {
        DataCommand::Synth(args) => {
            synth_world(&args)?;
        }
        DataCommand::Check { data } => {
            let root = open_root(&data)?;
            let n = root
                .check_sampler_frames()
                .with_context(|| format!("checking sampler frames of {}", data.display()))?;
            println!("{}: valid data root; {} frames read by the samplers are present and well-formed (width, finite values) in rgb, flow{}", data.display(), n, if root.obj.is_some() { " and obj" } else { "" });
        }
        DataCommand::ImportHands(args) => {
            import_hands(&args)?;
        }
        DataCommand::Homographies(args) => {
            homographies(&args)?;
        }
    }
    Ok(())
}

pub fn probe(
    data: &std::path::Path,
    at: experiments::probe::ProbeAt,
    hm_cache: Option<&std::path::Path>,
) -> Result<()> {
    use experiments::probe::run_probe_at;
    let root = open_root(data)?;
    let (features, tracks) = (
        run_probe_at(&root, at, ProbeInputs::Features, None, 0)?,
        run_probe_at(&root, at, ProbeInputs::FeaturesAndTracks, None, 0)?,
    );
    let where_ = at.describe();
    print_probe_pair(&where_, "features+tracks", &features, &tracks);
    if let Some(dir) = hm_cache {
        let cache = feature_cache::hm_cache::HmCache::open(dir)
            .with_context(|| format!("opening the HM cache {}", dir.display()))?;
        for (name, inputs) in [
            ("features (+) HM concatenated", ProbeInputs::FeaturesAndHm),
            ("features + HM added", ProbeInputs::FeaturesPlusHm),
        ] {
            let c = run_probe_at(&root, at, inputs, Some(&cache), 0)?;
            print_probe_pair(&where_, name, &features, &c);
        }
    }
    Ok(())
}

/// One probe pair's line; `at` is where it probed ("1.00 s", "50.0 % observed").
pub fn print_probe_pair(at: &str, name: &str, base: &ProbeResult, with: &ProbeResult) -> String {
    let d: Vec<f64> = base
        .top5_hits
        .iter()
        .zip(&with.top5_hits)
        .map(|(x, y)| *y as u8 as f64 - *x as u8 as f64)
        .collect();
    let t = paired_t(&d);
    let (ob, oa, p) = mcnemar_exact(&base.top5_hits, &with.top5_hits);
    let s = format!(
        "probe at {at}, {} validation clips: top-5 action accuracy features {:.2} %, {name} {:.2} %; paired gain {:+.2} points (95 % CI {:+.2} .. {:+.2}); exact McNemar {ob} vs {oa} discordant, p = {p:.3e}",
        d.len(),
        100.0 * base.top5_accuracy,
        100.0 * with.top5_accuracy,
        100.0 * t.mean,
        100.0 * t.ci95.0,
        100.0 * t.ci95.1
    );
    println!("{s}");
    s
}
