//! Hand tracks from what EPIC-KITCHENS ships: the EK100 hand-object detections (one pickle of
//! serialized protobuf messages per video, every native frame) and the video-info CSVs (native
//! frame rates), mapped onto the 30 fps grid of RU-LSTM's CSVs and feature keys.
//! `experiments data import-hands` drives [`import_folder`]; docs/real_data.md is the user guide.

mod import;
pub mod proto;
mod video_info;

pub use import::{
    for_each_frame, frame_boxes, import_folder, import_video, FolderImport, ImportConfig,
    VideoSummary, HANDS_HEADER, OBJECTS_HEADER,
};
pub use video_info::{read_video_info, Fps};

use std::path::{Path, PathBuf};

/// Writes `frames` as the release does: a pickled list of serialized `Detections` messages,
/// element i for native frame i + 1 (for tests, benchmarks and synthetic data roots).
pub fn write_detections(path: &Path, frames: &[proto::Detections]) -> Result<(), ImportError> {
    use prost::Message;
    let list: Vec<serde_bytes::ByteBuf> = frames
        .iter()
        .map(|d| serde_bytes::ByteBuf::from(d.encode_to_vec()))
        .collect();
    let bytes = serde_pickle::to_vec(&list, serde_pickle::SerOptions::new()).map_err(|e| {
        ImportError::Write {
            file: path.to_path_buf(),
            source: std::io::Error::other(e.to_string()),
        }
    })?;
    std::fs::write(path, bytes).map_err(|source| ImportError::Write {
        file: path.to_path_buf(),
        source,
    })
}

/// Errors of importing detections; each names the file and, where there is one, the element
/// (0-based list index; native frame = element + 1), CSV line or field.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error(transparent)]
    Input(#[from] crate::error::InputError),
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
    #[error("{file}: not a complete pickle (truncated or corrupt): {message}")]
    Pickle { file: PathBuf, message: String },
    #[error("{file}: expected a pickled list of bytes (one serialized Detections message per native frame): {message}")]
    NotListOfBytes { file: PathBuf, message: String },
    #[error("{file}: element {element} (native frame {}): {message}", element + 1)]
    Message {
        file: PathBuf,
        element: usize,
        message: String,
    },
    #[error("{video_info}: no row for video {video} (needed for the frame rate of {file})")]
    UnknownVideo {
        video_info: PathBuf,
        video: String,
        file: PathBuf,
    },
    #[error("{folder}: no detections file {video}.pkl for the requested video {video}")]
    MissingVideo { folder: PathBuf, video: String },
    #[error("{folder}: no <video_id>.pkl detections files")]
    NoDetections { folder: PathBuf },
    #[error("{file} exists; pass --overwrite to replace it")]
    Exists { file: PathBuf },
}
