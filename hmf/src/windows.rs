//! Windows: what Uni-Hand sees of one hand at one moment. A window ends at frame f (an RU-LSTM
//! sampler frame); its N_p past frames and N_f future frames are spaced alpha apart on the same
//! float64 formula as RU-LSTM's sampler, anchored at the segment's start, so the past frames are
//! that sampler's own frames of the earlier steps (extended backwards) and exist in RU-LSTM's
//! "small" LMDBs.
//!
//! Causality: everything in a window's inputs comes from frames <= f: detections at or before
//! each frame, homographies whose `ref_frame` is <= f, visual features at or before each frame.
//! Future frames only give training targets.
//!
//! Rules (documented in `docs/unihand.md`):
//! - Waypoints are moved onto the canvas (the first past frame) by composing homographies.
//! - A detection counts for a window frame when the track has a row at that frame or at most
//!   `track_tolerance` frames earlier (trackers run below 30 fps); never later.
//! - A missed past detection is filled with the latest earlier valid waypoint of the window and
//!   flagged invalid; misses before the first valid one are zeros, flagged invalid.
//! - A homography row may likewise lie up to `track_tolerance` frames before a window frame.
//! - Frames outside `hands_coverage.csv` are unknown: flagged invalid like misses, and counted apart.
//! - A frame without a stored visual feature takes the nearest earlier stored frame's (counted).

use crate::homography::{apply, Homographies};
use crate::tracks::{HandTracks, Observation, Side};
use feature_cache::FeatureStore;
use rulstm::sampler::{time_offsets, SamplerConfig};
use serde::{Deserialize, Serialize};

/// Window geometry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WindowConfig {
    pub n_past: usize,
    pub n_future: usize,
    /// Frames a detection may lie before the window frame and still count (causal).
    pub track_tolerance: u32,
    /// Prediction target joint (`center` by default).
    pub joint: String,
}

impl Default for WindowConfig {
    fn default() -> Self {
        WindowConfig {
            n_past: 10,
            n_future: 4,
            track_tolerance: 3,
            joint: crate::tracks::CENTER.to_string(),
        }
    }
}

impl WindowConfig {
    pub fn len(&self) -> usize {
        self.n_past + self.n_future
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The frames of a segment's timeline, oldest first: the anticipation sampler's offsets extended
/// backwards by `extra_before` steps, then `after` steps at and after the start (offsets 0,
/// -alpha, ...), all as floor((start / fps - offset) * fps) in float64. Index `extra_before + k`
/// is anticipation step k (k = 0..L-1).
pub fn segment_timeline(
    start: u32,
    extra_before: usize,
    after: usize,
    cfg: &SamplerConfig,
) -> Vec<i64> {
    let mut offsets = time_offsets(cfg.alpha, cfg.seq_len() + extra_before);
    offsets.extend((0..after).map(|m| -(m as f64) * cfg.alpha));
    let t = start as f64 / cfg.fps;
    offsets
        .iter()
        .map(|o| ((t - o) * cfg.fps).floor() as i64)
        .collect()
}

/// Where a window is: its key (video, end frame, side) and its frames.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct WindowKey {
    pub video: String,
    pub end_frame: u32,
    pub side: Side,
}

/// A built window, as flat row-major arrays.
#[derive(Debug, Clone)]
pub struct Window {
    pub key: WindowKey,
    /// N_p past then N_f future frames.
    pub frames: Vec<u32>,
    /// [N_p, 3]: x, y on the canvas, valid flag.
    pub past_waypoints: Vec<f32>,
    /// [N_p + N_f, 9]: homography of each frame onto the canvas (h22 = 1). Future rows are the
    /// true future egomotion (training targets only; zeros when unknown).
    pub egomotion: Vec<f32>,
    /// [N_p + N_f, F]: visual features (future rows only for training).
    pub visual: Vec<f32>,
    /// [N_f, 2] future targets on the canvas and [N_f] their validity.
    pub future_waypoints: Vec<f32>,
    pub future_valid: Vec<f32>,
    /// [N_f] future interaction states from the `contact` column (0 where unlabelled), and
    /// whether any future detection carried a label.
    pub future_contact: Vec<f32>,
    pub contact_labelled: bool,
    /// Whether any past detection was usable.
    pub usable: bool,
    pub stats: WindowStats,
}

/// Counts for a run's summary.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct WindowStats {
    pub missed: usize,
    pub unknown: usize,
    pub visual_fallbacks: usize,
    /// Windows not built because a frame lies before the video's first stored visual feature (a
    /// clip that starts early in its video, read from a store that holds only sampler frames): a
    /// later frame would break causality, and zeros would look real.
    #[serde(default)]
    pub no_visual_history: usize,
    pub egomotion_gaps: usize,
}

impl std::ops::AddAssign for WindowStats {
    fn add_assign(&mut self, o: Self) {
        self.missed += o.missed;
        self.unknown += o.unknown;
        self.visual_fallbacks += o.visual_fallbacks;
        self.no_visual_history += o.no_visual_history;
        self.egomotion_gaps += o.egomotion_gaps;
    }
}

#[derive(Debug, thiserror::Error)]
pub enum WindowError {
    #[error(transparent)]
    Store(#[from] feature_cache::StoreError),
    #[error("{0}")]
    Joint(String),
    #[error("{video}: no stored visual feature at or before frame {frame} in {store}")]
    NoVisual {
        video: String,
        frame: u32,
        store: String,
    },
}

/// What the tracks say at a window frame: the nearest detection at most `tol` frames before it
/// (never after), else missed if any of those frames was tracked, else unknown.
pub fn observe_causal(
    tracks: &HandTracks,
    video: &str,
    side: Side,
    joint: usize,
    frame: u32,
    tol: u32,
) -> Observation {
    let mut unknown = true;
    for back in 0..=tol {
        let Some(f) = frame.checked_sub(back) else {
            break;
        };
        match tracks.observe(video, side, joint, f) {
            Observation::Detected(d) => return Observation::Detected(d),
            Observation::Missed => unknown = false,
            Observation::Unknown => {}
        }
    }
    if unknown {
        Observation::Unknown
    } else {
        Observation::Missed
    }
}

/// The inputs windows are built from.
pub struct WindowSource<'a> {
    pub tracks: &'a HandTracks,
    pub homographies: Option<&'a Homographies>,
    pub visual: &'a FeatureStore,
    /// Stored frames per video (for the nearest-earlier fallback), filled lazily by the caller.
    pub stored: &'a std::collections::HashMap<String, Vec<u32>>,
}

fn flat_h(h: &nalgebra::Matrix3<f64>) -> [f32; 9] {
    let s = if h[(2, 2)].abs() > 1e-12 {
        h[(2, 2)]
    } else {
        1.0
    };
    let mut o = [0f32; 9];
    for r in 0..3 {
        for c in 0..3 {
            o[r * 3 + c] = (h[(r, c)] / s) as f32;
        }
    }
    o
}

impl WindowSource<'_> {
    fn detection(
        &self,
        video: &str,
        side: Side,
        joint: usize,
        frame: u32,
        tol: u32,
    ) -> Observation {
        observe_causal(self.tracks, video, side, joint, frame, tol)
    }

    fn visual_at(
        &self,
        video: &str,
        frame: u32,
        out: &mut [f32],
        stats: &mut WindowStats,
    ) -> Result<(), WindowError> {
        let frames = self.stored.get(video).map(|v| v.as_slice()).unwrap_or(&[]);
        let f = match frames.binary_search(&frame) {
            Ok(_) => frame,
            Err(0) => {
                return Err(WindowError::NoVisual {
                    video: video.into(),
                    frame,
                    store: self.visual.path().display().to_string(),
                })
            }
            Err(i) => {
                stats.visual_fallbacks += 1;
                frames[i - 1]
            }
        };
        self.visual.get_many(&[(video, f)], out)?;
        Ok(())
    }

    /// Builds the window of one hand with the given past (N_p) and future (N_f) frames.
    pub fn build(
        &self,
        cfg: &WindowConfig,
        video: &str,
        side: Side,
        past: &[u32],
        future: &[u32],
    ) -> Result<Window, WindowError> {
        let joint = self
            .tracks
            .joint_id(&cfg.joint)
            .map_err(WindowError::Joint)?;
        let end = *past.last().expect("a window has past frames");
        let canvas = past[0];
        let d = self.visual.dim();
        let mut stats = WindowStats::default();
        // Homography rows, like detections, may lie up to `track_tolerance` frames before a window
        // frame (estimated at the tracker's rate); the nearest earlier row stands in.
        let row_frame = |h: &Homographies, frame: u32| -> u32 {
            (0..=cfg.track_tolerance)
                .filter_map(|b| frame.checked_sub(b))
                .find(|&f| h.get(video, f).is_some())
                .unwrap_or(frame)
        };
        let to_canvas =
            |frame: u32, causal: bool, stats: &mut WindowStats| -> Option<nalgebra::Matrix3<f64>> {
                match self.homographies {
                    None => Some(nalgebra::Matrix3::identity()),
                    Some(h) => match h.to_canvas(
                        video,
                        row_frame(h, frame),
                        row_frame(h, canvas),
                        causal.then_some(end),
                    ) {
                        Ok(m) => Some(m),
                        Err(_) => {
                            stats.egomotion_gaps += 1;
                            None
                        }
                    },
                }
            };
        let n = past.len() + future.len();
        let mut egomotion = vec![0f32; n * 9];
        let mut visual = vec![0f32; n * d];
        let mut past_waypoints = vec![0f32; past.len() * 3];
        let mut last_valid: Option<(f32, f32)> = None;
        let mut usable = false;
        for (j, &fr) in past.iter().enumerate() {
            let h = to_canvas(fr, true, &mut stats);
            if let Some(h) = &h {
                egomotion[j * 9..j * 9 + 9].copy_from_slice(&flat_h(h));
            }
            self.visual_at(video, fr, &mut visual[j * d..(j + 1) * d], &mut stats)?;
            let obs = self.detection(video, side, joint, fr, cfg.track_tolerance);
            let point = match (obs, &h) {
                (Observation::Detected(det), Some(h)) => {
                    let (x, y) = apply(h, det.x as f64, det.y as f64);
                    Some((x as f32, y as f32))
                }
                (Observation::Unknown, _) => {
                    stats.unknown += 1;
                    None
                }
                _ => {
                    stats.missed += 1;
                    None
                }
            };
            let (x, y, v) = match point {
                Some((x, y)) => {
                    last_valid = Some((x, y));
                    usable = true;
                    (x, y, 1.0)
                }
                None => match last_valid {
                    Some((x, y)) => (x, y, 0.0),
                    None => (0.0, 0.0, 0.0),
                },
            };
            past_waypoints[j * 3..j * 3 + 3].copy_from_slice(&[x, y, v]);
        }
        let mut future_waypoints = vec![0f32; future.len() * 2];
        let mut future_valid = vec![0f32; future.len()];
        let (mut future_contact, mut contact_labelled) = (vec![0f32; future.len()], false);
        for (k, &fr) in future.iter().enumerate() {
            let j = past.len() + k;
            let h = to_canvas(fr, false, &mut stats);
            if let Some(h) = &h {
                egomotion[j * 9..j * 9 + 9].copy_from_slice(&flat_h(h));
            }
            let _ = self.visual_at(video, fr, &mut visual[j * d..(j + 1) * d], &mut stats);
            if let (Observation::Detected(det), Some(h)) = (
                self.detection(video, side, joint, fr, cfg.track_tolerance),
                &h,
            ) {
                let (x, y) = apply(h, det.x as f64, det.y as f64);
                future_waypoints[k * 2..k * 2 + 2].copy_from_slice(&[x as f32, y as f32]);
                future_valid[k] = 1.0;
                if let Some(c) = det.contact {
                    future_contact[k] = c as u8 as f32;
                    contact_labelled = true;
                }
            }
        }
        let frames = past.iter().chain(future).copied().collect();
        Ok(Window {
            key: WindowKey {
                video: video.into(),
                end_frame: end,
                side,
            },
            frames,
            past_waypoints,
            egomotion,
            visual,
            future_waypoints,
            future_valid,
            future_contact,
            contact_labelled,
            usable,
            stats,
        })
    }
}

/// The past and future frames of the window ending at anticipation step `step` of a segment
/// starting at `start` (None where a frame would be below 1).
pub fn anticipation_window_frames(
    start: u32,
    step: usize,
    cfg: &WindowConfig,
    sc: &SamplerConfig,
) -> Option<(Vec<u32>, Vec<u32>)> {
    let extra = cfg.n_past - 1;
    let tl = segment_timeline(start, extra, cfg.n_future, sc);
    let end = extra + step;
    let past = &tl[end + 1 - cfg.n_past..=end];
    let future = &tl[end + 1..end + 1 + cfg.n_future];
    if past.iter().chain(future).any(|&f| f < 1) {
        return None;
    }
    Some((
        past.iter().map(|&f| f as u32).collect(),
        future.iter().map(|&f| f as u32).collect(),
    ))
}

/// Past and future frames of a window ending at an arbitrary frame f (early-recognition steps):
/// floor((f / fps - m alpha) * fps) for m = N_p-1 .. 1, then f itself, then the future steps.
pub fn frame_window_frames(
    f: u32,
    cfg: &WindowConfig,
    sc: &SamplerConfig,
) -> Option<(Vec<u32>, Vec<u32>)> {
    let t = f as f64 / sc.fps;
    let at = |m: f64| ((t - m * sc.alpha) * sc.fps).floor() as i64;
    let mut past: Vec<i64> = (1..cfg.n_past).rev().map(|m| at(m as f64)).collect();
    past.push(f as i64);
    let future: Vec<i64> = (1..=cfg.n_future).map(|m| at(-(m as f64))).collect();
    if past.iter().chain(&future).any(|&x| x < 1) {
        return None;
    }
    Some((
        past.iter().map(|&x| x as u32).collect(),
        future.iter().map(|&x| x as u32).collect(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn anticipation_windows_reuse_sampler_frames() {
        let sc = SamplerConfig::default();
        let cfg = WindowConfig::default();
        let start = 1000;
        let sampler = rulstm::anticipation_frames(start, &sc).frames;
        for step in 0..14 {
            let (past, future) = anticipation_window_frames(start, step, &cfg, &sc).unwrap();
            assert_eq!(past.len(), 10);
            assert_eq!(future.len(), 4);
            assert_eq!(*past.last().unwrap() as i64, sampler[step]);
            // the past frames of the window are sampler frames of earlier steps where they exist
            for (k, &p) in past.iter().enumerate() {
                let s = step as i64 - 9 + k as i64;
                if s >= 0 {
                    assert_eq!(p as i64, sampler[s as usize]);
                }
            }
            assert!(future.iter().all(|&f| f > *past.last().unwrap()));
        }
    }
}
