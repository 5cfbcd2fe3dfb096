//! Feature stores of the suite: RU-LSTM's LMDB modalities (read and write) and, in a later
//! module, the HDF5 cache of Uni-Hand's HM latents.

pub mod lmdb;

pub use lmdb::{frame_key, parse_frame_key, FeatureStore, FeatureStoreWriter, StoreError};
pub mod hm_cache;
