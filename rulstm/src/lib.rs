//! RU-LSTM (Furnari & Farinella, "Rolling-Unrolling LSTMs for Action Anticipation from
//! First-Person Video") in Rust: the reference's annotation files and frame samplers, and (in
//! later modules) the model, its training and its metrics.

pub mod annotations;
pub mod error;
pub mod sampler;

pub use annotations::{
    read_actions, read_many_shot, read_split, ActionTable, Annotations, Labels, ManyShot, Segment,
};
pub use error::AnnotationError;
pub use sampler::{anticipation_frames, early_recognition_frames, SampledFrames, SamplerConfig};
pub mod cell;
pub mod model;
pub mod weights;

pub use model::{RuLstm, RuLstmConfig, RuLstmFusion, Unroll};
pub mod bench;
pub mod branch;
pub mod dataset;
pub mod metrics;
pub mod train;
