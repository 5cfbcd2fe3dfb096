//! Homography egomotion from RGB frames, as the public predecessors of Uni-Hand estimate it:
//! SIFT keypoints and descriptors, brute-force L2 matching with the ratio test, RANSAC, then a
//! least-squares refinement on the inliers; optionally with the hand and object boxes masked out
//! so that moving hands do not vote. Every homography maps normalised image coordinates
//! (x / width, y / height) of a frame into the previous one, the direction of a data root's
//! `homographies.csv`. A pair that fails gets no homography and a reason, never the identity.

mod estimate;
mod frames;
mod job;

pub use estimate::{
    corner_error_px, estimate_pair, features, normalised, EstimatorConfig, Failure, Features,
    PairEstimate,
};
pub use frames::{frame_file, list_frames, FrameReader};
pub use job::{estimate_folder, FolderSummary, Masks, VideoPlan, VideoSummary, HOMOGRAPHY_HEADER};

use std::path::PathBuf;

/// Errors of reading frames and writing homographies; each names the file (and the frame).
#[derive(Debug, thiserror::Error)]
pub enum FramesError {
    #[error("{file}: missing frame (native frame {frame} of video {video})")]
    Missing {
        file: PathBuf,
        video: String,
        frame: u64,
    },
    #[error("{file}: not a readable image")]
    Unreadable { file: PathBuf },
    #[error("{file}: {width}x{height} where video {video}'s first frame read ({first}) is {first_width}x{first_height}")]
    Size {
        file: PathBuf,
        video: String,
        width: i32,
        height: i32,
        first: PathBuf,
        first_width: i32,
        first_height: i32,
    },
    #[error("{dir}: no frame_%010d.jpg files (a folder of them, or the video's .tar beside it)")]
    NoFrames { dir: PathBuf },
    #[error("{file}: cannot read: {source}")]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}: cannot write: {source}")]
    Write {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{file} exists; pass --overwrite to replace it")]
    Exists { file: PathBuf },
    #[error("{context}: OpenCV: {source}")]
    OpenCv {
        context: String,
        #[source]
        source: opencv::Error,
    },
}
