//! Videos of frames -> `homographies.csv` rows, parallel over videos and resumable per video.

use super::estimate::{estimate_pair, features, EstimatorConfig, Failure, Features};
use super::frames::{list_frames, FrameReader};
use super::FramesError;
use rayon::prelude::*;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

pub const HOMOGRAPHY_HEADER: &str = "video_id,frame,ref_frame,h00,h01,h02,h10,h11,h12,h20,h21,h22";

/// Which pairs of a video to estimate.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum VideoPlan {
    /// Data-root frames (`frames`, ascending, e.g. the 30 fps grid frames the windows read), each
    /// shown by the native image `native[i]`; consecutive frames at most `max_gap` apart form a
    /// pair, and rows are numbered by `frames`.
    Grid {
        frames: Vec<u32>,
        native: Vec<u64>,
        max_gap: u32,
    },
    /// Every consecutive pair of the image files present (folder or tar), numbered by their
    /// native frames.
    AllFrames,
}

/// Hand and object boxes to mask, per native frame (index = native frame - 1), one video at a
/// time (`[left, top, right, bottom]`, normalised).
pub trait Masks: Sync {
    fn video(&self, video: &str) -> Result<Vec<Vec<[f32; 4]>>, String>;
}

/// Counts of one video.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VideoSummary {
    pub video: String,
    pub frames_read: u64,
    pub pairs: u64,
    pub rows: u64,
    pub too_few_matches: u64,
    pub too_few_inliers: u64,
    pub degenerate: u64,
    /// Consecutive frames further apart than the plan's gap: not estimated.
    pub gaps_skipped: u64,
    pub mean_inliers: f64,
    pub seconds: f64,
}

/// What [`estimate_folder`] did.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct FolderSummary {
    pub config: EstimatorConfig,
    pub masked: bool,
    pub videos: Vec<VideoSummary>,
    pub resumed: usize,
    pub seconds: f64,
    pub frames_per_s: f64,
}

fn io_write(file: &Path) -> impl Fn(std::io::Error) -> FramesError + '_ {
    move |source| FramesError::Write {
        file: file.to_path_buf(),
        source,
    }
}

fn fmt_row(video: &str, frame: u64, reference: u64, h: &[f64; 9]) -> String {
    let v: Vec<String> = h.iter().map(|x| format!("{x:.9e}")).collect();
    format!("{video},{frame},{reference},{}\n", v.join(","))
}

/// One video's rows (no header) and counts.
fn estimate_video(
    dir: &Path,
    video: &str,
    plan: &VideoPlan,
    cfg: &EstimatorConfig,
    masks: Option<&dyn Masks>,
) -> Result<(String, VideoSummary), FramesError> {
    let started = Instant::now();
    // (row frame, native image) in order, and whether each may pair with the one before
    let seq: Vec<(u64, u64, bool)> = match plan {
        VideoPlan::Grid {
            frames,
            native,
            max_gap,
        } => frames
            .iter()
            .zip(native)
            .enumerate()
            .map(|(i, (&f, &n))| (f as u64, n, i > 0 && f - frames[i - 1] <= *max_gap))
            .collect(),
        VideoPlan::AllFrames => list_frames(dir, video)?
            .into_iter()
            .enumerate()
            .map(|(i, n)| (n, n, i > 0))
            .collect(),
    };
    let boxes = match masks {
        Some(m) => Some(m.video(video).map_err(|e| FramesError::Io {
            file: PathBuf::from(format!("detections of {video}")),
            source: std::io::Error::other(e),
        })?),
        None => None,
    };
    let mut reader = FrameReader::open(dir, video)?;
    let mut s = VideoSummary {
        video: video.to_string(),
        ..Default::default()
    };
    let mut rows = String::new();
    let mut prev: Option<(u64, Features)> = None;
    let mut inlier_sum = 0u64;
    for (k, &(frame, native, pairs)) in seq.iter().enumerate() {
        // a frame is read when it pairs with the one before or the one after pairs with it
        let needed = pairs || seq.get(k + 1).is_some_and(|x| x.2);
        if !needed {
            prev = None;
            continue;
        }
        if k > 0 && !pairs {
            s.gaps_skipped += 1;
        }
        let img = reader.read(native)?;
        s.frames_read += 1;
        let mask: &[[f32; 4]] = boxes
            .as_ref()
            .and_then(|b| b.get(native as usize - 1))
            .map(|v| v.as_slice())
            .unwrap_or(&[]);
        let f = features(&img, mask)?;
        if let (true, Some((pf, pfeat))) = (pairs, &prev) {
            s.pairs += 1;
            match estimate_pair(pfeat, &f, cfg)? {
                Ok(e) => {
                    s.rows += 1;
                    inlier_sum += e.inliers as u64;
                    rows.push_str(&fmt_row(video, frame, *pf, &e.h));
                }
                Err(Failure::TooFewMatches(_)) => s.too_few_matches += 1,
                Err(Failure::TooFewInliers(_)) => s.too_few_inliers += 1,
                Err(Failure::Degenerate(_)) => s.degenerate += 1,
            }
        }
        prev = Some((frame, f));
    }
    s.mean_inliers = inlier_sum as f64 / s.rows.max(1) as f64;
    s.seconds = started.elapsed().as_secs_f64();
    Ok((rows, s))
}

#[derive(serde::Serialize, serde::Deserialize, PartialEq)]
struct PartKey {
    config: EstimatorConfig,
    plan: VideoPlan,
    masked: bool,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct Part {
    key: PartKey,
    summary: VideoSummary,
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), FramesError> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, bytes)
        .and_then(|_| std::fs::rename(&tmp, path))
        .map_err(io_write(path))
}

/// Estimates every video's pairs from `frames_dir/<video>/frame_%010d.jpg` and writes `out`
/// (the header and every video's rows, in the given order) whole or not at all. Finished videos
/// wait in `out`'s sibling folder `.<name>.parts/` until the merge, so a rerun with the same
/// plans resumes. OpenCV runs one thread per video; videos run in parallel.
pub fn estimate_folder(
    frames_dir: &Path,
    videos: &[(String, VideoPlan)],
    cfg: &EstimatorConfig,
    masks: Option<&dyn Masks>,
    out: &Path,
    overwrite: bool,
    progress: &(dyn Fn(&VideoSummary) + Sync),
) -> Result<FolderSummary, FramesError> {
    let started = Instant::now();
    if out.exists() && !overwrite {
        return Err(FramesError::Exists {
            file: out.to_path_buf(),
        });
    }
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "homographies.csv".into());
    let parts = out.with_file_name(format!(".{name}.parts"));
    std::fs::create_dir_all(&parts).map_err(io_write(&parts))?;
    let _ = opencv::core::set_num_threads(1);
    let done: Vec<Result<(VideoSummary, bool), FramesError>> = videos
        .par_iter()
        .map(|(video, plan)| {
            let key = PartKey {
                config: cfg.clone(),
                plan: plan.clone(),
                masked: masks.is_some(),
            };
            let json = parts.join(format!("{video}.json"));
            if let Some(p) = std::fs::read_to_string(&json)
                .ok()
                .and_then(|t| serde_json::from_str::<Part>(&t).ok())
                .filter(|p| p.key == key)
            {
                progress(&p.summary);
                return Ok((p.summary, true));
            }
            let (rows, summary) = estimate_video(frames_dir, video, plan, cfg, masks)?;
            write_atomic(&parts.join(format!("{video}.csv")), rows.as_bytes())?;
            let part = Part { key, summary };
            write_atomic(
                &json,
                serde_json::to_string_pretty(&part)
                    .expect("summaries serialise")
                    .as_bytes(),
            )?;
            progress(&part.summary);
            Ok((part.summary, false))
        })
        .collect();
    let mut summaries = Vec::new();
    let mut resumed = 0;
    for r in done {
        let (s, reused) = r?;
        resumed += reused as usize;
        summaries.push(s);
    }
    let mut tmp = out.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    {
        let mut w = std::io::BufWriter::new(std::fs::File::create(&tmp).map_err(io_write(&tmp))?);
        writeln!(w, "{HOMOGRAPHY_HEADER}").map_err(io_write(&tmp))?;
        for s in &summaries {
            let p = parts.join(format!("{}.csv", s.video));
            let mut r = std::fs::File::open(&p).map_err(|source| FramesError::Io {
                file: p.clone(),
                source,
            })?;
            std::io::copy(&mut r, &mut w).map_err(io_write(&tmp))?;
        }
        w.flush().map_err(io_write(&tmp))?;
    }
    std::fs::rename(&tmp, out).map_err(io_write(out))?;
    std::fs::remove_dir_all(&parts).map_err(io_write(&parts))?;
    let seconds = started.elapsed().as_secs_f64();
    let frames: u64 = summaries.iter().map(|s| s.frames_read).sum();
    Ok(FolderSummary {
        config: cfg.clone(),
        masked: masks.is_some(),
        videos: summaries,
        resumed,
        seconds,
        frames_per_s: frames as f64 / seconds.max(1e-9),
    })
}
