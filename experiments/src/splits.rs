//! The three splits of a run: RU-LSTM's training split is cut by video into a **fit** part (what
//! Uni-Hand and the RU-LSTM arms train on) and a **selection** part (what every decision is made
//! on: the best epoch, early stopping, the probes' regularisation); the validation split is only
//! reported, never used for a decision.

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rulstm::Segment;
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;

/// How the selection part is chosen: named videos, or a seeded draw of a fraction of the training
/// videos (at least one video in each part).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SelectionSpec {
    /// Fraction of the training videos drawn into the selection part.
    pub fraction: f64,
    /// Seed of the draw (ChaCha8 over the sorted video ids).
    pub seed: u64,
    /// These videos instead of a draw.
    pub videos: Option<Vec<String>>,
}

impl Default for SelectionSpec {
    fn default() -> Self {
        SelectionSpec {
            fraction: 0.15,
            seed: 0,
            videos: None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SplitError {
    #[error("selection video `{0}` has no segment in training.csv")]
    UnknownVideo(String),
    #[error("selection fraction {0}: must lie strictly between 0 and 1")]
    Fraction(f64),
    #[error("training.csv has {0} video(s): the fit and selection parts need one each at least")]
    TooFewVideos(usize),
    #[error("the selection videos take every training video: nothing is left to fit on")]
    NothingToFit,
}

/// A run's splits, each in the order of its CSV.
#[derive(Debug, Clone)]
pub struct Splits {
    pub fit: Vec<Segment>,
    pub selection: Vec<Segment>,
    pub validation: Vec<Segment>,
    pub selection_videos: Vec<String>,
    pub spec: SelectionSpec,
}

impl Splits {
    /// Cuts `training` by video (see [`SelectionSpec`]).
    pub fn carve(
        training: &[Segment],
        validation: &[Segment],
        spec: &SelectionSpec,
    ) -> Result<Self, SplitError> {
        let videos: BTreeSet<&str> = training.iter().map(|s| s.video.as_str()).collect();
        let chosen: BTreeSet<String> = match &spec.videos {
            Some(named) => {
                for v in named {
                    if !videos.contains(v.as_str()) {
                        return Err(SplitError::UnknownVideo(v.clone()));
                    }
                }
                named.iter().cloned().collect()
            }
            None => {
                if !(spec.fraction > 0.0 && spec.fraction < 1.0) {
                    return Err(SplitError::Fraction(spec.fraction));
                }
                if videos.len() < 2 {
                    return Err(SplitError::TooFewVideos(videos.len()));
                }
                let mut order: Vec<&str> = videos.iter().copied().collect();
                order.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(spec.seed));
                let n = ((spec.fraction * videos.len() as f64).round() as usize)
                    .clamp(1, videos.len() - 1);
                order[..n].iter().map(|v| v.to_string()).collect()
            }
        };
        let (selection, fit): (Vec<Segment>, Vec<Segment>) = training
            .iter()
            .cloned()
            .partition(|s| chosen.contains(&s.video));
        if fit.is_empty() {
            return Err(SplitError::NothingToFit);
        }
        Ok(Splits {
            fit,
            selection,
            validation: validation.to_vec(),
            selection_videos: chosen.into_iter().collect(),
            spec: spec.clone(),
        })
    }

    /// One line for reports: the three parts and their sizes.
    pub fn describe(&self) -> String {
        let videos = |s: &[Segment]| s.iter().map(|x| &x.video).collect::<BTreeSet<_>>().len();
        format!(
            "fit {} clips ({} videos), selection {} clips ({} videos: {}), validation {} clips ({} videos); selection {}",
            self.fit.len(),
            videos(&self.fit),
            self.selection.len(),
            videos(&self.selection),
            self.selection_videos.join(", "),
            self.validation.len(),
            videos(&self.validation),
            match &self.spec.videos {
                Some(_) => "named with --selection-videos".to_string(),
                None => format!(
                    "drawn by video: fraction {}, seed {}",
                    self.spec.fraction, self.spec.seed
                ),
            }
        )
    }

    /// A digest of the fit part's clip ids (keys the Uni-Hand trained on it).
    pub fn fit_digest(&self) -> String {
        let ids: Vec<&[u8]> = self.fit.iter().map(|s| s.id.as_bytes()).collect();
        crate::data_root::fingerprint(&ids)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn seg(id: usize, video: &str) -> Segment {
        Segment {
            id: id.to_string(),
            video: video.into(),
            start_frame: 100,
            end_frame: 200,
            labels: None,
        }
    }

    #[test]
    fn the_selection_part_is_whole_videos_drawn_by_seed_or_named() {
        let training: Vec<Segment> = (0..60)
            .map(|i| seg(i, &format!("P{:02}_01", i % 20)))
            .collect();
        let s = Splits::carve(&training, &[], &SelectionSpec::default()).unwrap();
        assert_eq!(s.selection_videos.len(), 3); // 15 % of 20
        assert_eq!(s.fit.len() + s.selection.len(), 60);
        let fit_videos: BTreeSet<&str> = s.fit.iter().map(|x| x.video.as_str()).collect();
        assert!(s
            .selection
            .iter()
            .all(|x| !fit_videos.contains(x.video.as_str())));
        let again = Splits::carve(&training, &[], &SelectionSpec::default()).unwrap();
        assert_eq!(s.selection_videos, again.selection_videos);
        let other = SelectionSpec {
            seed: 1,
            ..Default::default()
        };
        assert_ne!(
            Splits::carve(&training, &[], &other)
                .unwrap()
                .selection_videos,
            s.selection_videos
        );
        let named = SelectionSpec {
            videos: Some(vec!["P07_01".into()]),
            ..Default::default()
        };
        let n = Splits::carve(&training, &[], &named).unwrap();
        assert_eq!((n.selection.len(), n.fit.len()), (3, 57));
        let unknown = SelectionSpec {
            videos: Some(vec!["P99_01".into()]),
            ..Default::default()
        };
        assert!(matches!(
            Splits::carve(&training, &[], &unknown),
            Err(SplitError::UnknownVideo(v)) if v == "P99_01"
        ));
    }
}
