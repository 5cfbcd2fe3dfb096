//! Feature stores of the suite: RU-LSTM's LMDB modalities (read and write), the HDF5 cache of
//! Uni-Hand's HM latents (built whole, or in parts by a cluster job and merged), and the export of
//! a cache to an LMDB modality.

pub mod export;
pub mod hm_cache;
pub mod lmdb;
pub mod merge;
pub mod pooling;

pub use lmdb::{frame_key, parse_frame_key, FeatureStore, FeatureStoreWriter, StoreError};
