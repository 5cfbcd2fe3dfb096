//! Window sets: every window of a split (both hands, every anticipation and early-recognition
//! step of every kept segment), built in parallel and held as tensors.

use crate::homography::Homographies;
use crate::model::WindowBatch;
use crate::tracks::{HandTracks, Side};
use crate::windows::{
    anticipation_window_frames, frame_window_frames, Window, WindowConfig, WindowError, WindowKey,
    WindowSource, WindowStats,
};
use feature_cache::FeatureStore;
use rayon::prelude::*;
use rulstm::sampler::{anticipation_frames, early_recognition_frames, SamplerConfig};
use rulstm::Segment;
use std::collections::{BTreeSet, HashMap};
use tch::Tensor;

/// Which moment of a segment a window ends at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Moment {
    /// Anticipation step k (0..14) of RU-LSTM's sampler.
    Anticipation(usize),
    /// Early-recognition step j (0..8).
    EarlyRecognition(usize),
}

/// The windows of one split.
pub struct WindowSet {
    pub keys: Vec<WindowKey>,
    pub segment_ids: Vec<String>,
    pub moments: Vec<Moment>,
    pub usable: Vec<bool>,
    pub batch: WindowBatch,
    pub stats: WindowStats,
}

/// Frames of a segment's window at a moment.
pub fn moment_frames(
    s: &Segment,
    m: Moment,
    cfg: &WindowConfig,
    sc: &SamplerConfig,
) -> Option<(Vec<u32>, Vec<u32>)> {
    match m {
        Moment::Anticipation(k) => anticipation_window_frames(s.start_frame, k, cfg, sc),
        Moment::EarlyRecognition(j) => frame_window_frames(
            early_recognition_frames(s.start_frame, s.end_frame, 8)[j],
            cfg,
            sc,
        ),
    }
}

/// The stored frames of every video a set of segments touches (for the visual fallback).
pub fn stored_frames(
    store: &FeatureStore,
    segments: &[Segment],
) -> Result<HashMap<String, Vec<u32>>, feature_cache::StoreError> {
    let videos: BTreeSet<&str> = segments.iter().map(|s| s.video.as_str()).collect();
    videos
        .into_par_iter()
        .map(|v| store.frames_of(v).map(|f| (v.to_string(), f)))
        .collect()
}

/// Builds the windows of `segments` at `moments` for both hands.
pub fn build_windows(
    tracks: &HandTracks,
    homographies: Option<&Homographies>,
    visual: &FeatureStore,
    segments: &[Segment],
    moments: &[Moment],
    cfg: &WindowConfig,
) -> Result<WindowSet, WindowError> {
    let sc = SamplerConfig::default();
    let stored = stored_frames(visual, segments)?;
    let src = WindowSource {
        tracks,
        homographies,
        visual,
        stored: &stored,
    };
    let jobs: Vec<(&Segment, Moment, Side)> = segments
        .iter()
        .filter(|s| anticipation_frames(s.start_frame, &sc).valid)
        .flat_map(|s| {
            moments
                .iter()
                .flat_map(move |&m| Side::BOTH.into_iter().map(move |side| (s, m, side)))
        })
        .collect();
    let no_visual = std::sync::atomic::AtomicUsize::new(0);
    let built: Vec<Option<(Window, String, Moment)>> = jobs
        .par_iter()
        .map(|&(s, m, side)| match moment_frames(s, m, cfg, &sc) {
            None => Ok(None),
            Some((past, future)) => match src.build(cfg, &s.video, side, &past, &future) {
                Ok(w) => Ok(Some((w, s.id.clone(), m))),
                // nothing stored at or before a window frame: no causal visual input, no window
                Err(WindowError::NoVisual { .. }) => {
                    no_visual.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    Ok(None)
                }
                Err(e) => Err(e),
            },
        })
        .collect::<Result<_, _>>()?;
    let built: Vec<(Window, String, Moment)> = built.into_iter().flatten().collect();
    let mut set = assemble(built, cfg, visual.dim());
    set.stats.no_visual_history = no_visual.into_inner();
    Ok(set)
}

fn assemble(built: Vec<(Window, String, Moment)>, cfg: &WindowConfig, d: usize) -> WindowSet {
    let n = built.len() as i64;
    let (np, nf, l) = (cfg.n_past as i64, cfg.n_future as i64, cfg.len() as i64);
    let mut stats = WindowStats::default();
    let cat = |f: &dyn Fn(&Window) -> &Vec<f32>| -> Vec<f32> {
        built
            .iter()
            .flat_map(|(w, _, _)| f(w).iter().copied())
            .collect()
    };
    let batch = WindowBatch {
        past_waypoints: Tensor::from_slice(&cat(&|w| &w.past_waypoints)).view([n, np, 3]),
        egomotion: Tensor::from_slice(&cat(&|w| &w.egomotion)).view([n, l, 9]),
        visual: Tensor::from_slice(&cat(&|w| &w.visual)).view([n, l, d as i64]),
        future_waypoints: Tensor::from_slice(&cat(&|w| &w.future_waypoints)).view([n, nf, 2]),
        future_valid: Tensor::from_slice(&cat(&|w| &w.future_valid)).view([n, nf]),
        // contact labels where the track file has them (the interaction-state decoder's targets)
        conditions: crate::model::Conditions {
            future_contact: built
                .iter()
                .any(|(w, _, _)| w.contact_labelled)
                .then(|| Tensor::from_slice(&cat(&|w| &w.future_contact)).view([n, nf])),
            ..Default::default()
        },
    };
    for (w, _, _) in &built {
        stats += w.stats;
    }
    WindowSet {
        keys: built.iter().map(|(w, _, _)| w.key.clone()).collect(),
        segment_ids: built.iter().map(|(_, s, _)| s.clone()).collect(),
        moments: built.iter().map(|(_, _, m)| *m).collect(),
        usable: built.iter().map(|(w, _, _)| w.usable).collect(),
        batch,
        stats,
    }
}

impl WindowSet {
    pub fn len(&self) -> usize {
        self.keys.len()
    }
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Rows `idx` of every tensor.
    pub fn select(&self, idx: &Tensor) -> WindowBatch {
        self.batch.select(idx)
    }

    /// Indices of windows with a usable past and every future target present (for training and
    /// trajectory evaluation).
    pub fn supervised(&self) -> Vec<i64> {
        let full = Vec::<f32>::try_from(self.batch.future_valid.sum_dim_intlist(
            1,
            false,
            tch::Kind::Float,
        ))
        .expect("f32");
        let nf = self.batch.future_valid.size()[1] as f32;
        (0..self.len())
            .filter(|&i| self.usable[i] && full[i] == nf)
            .map(|i| i as i64)
            .collect()
    }
}
