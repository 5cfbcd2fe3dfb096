//! Uni-Hand in Rust: the inputs it owns (hand tracks, homography egomotion) and, in later
//! modules, its windows and the dual-branch diffusion model.

mod csvutil;
pub mod ek;
pub mod error;
pub mod homography;
pub mod tracks;

pub use error::InputError;
pub use homography::{FrameHomography, Homographies};
pub use tracks::{Detection, HandTracks, Observation, Side};
pub mod bench;
pub mod blocks;
pub mod contact;
pub mod dataset;
pub mod diffusion;
pub mod eval;
pub mod flops;
pub mod forecast;
pub mod losses;
pub mod mamba;
pub mod model;
pub mod scan;
pub mod text;
pub mod train;
pub mod voxel;
pub mod windows;
pub mod windows3d;
