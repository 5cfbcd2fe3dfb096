//! The `experiments` crate composes the suite's steps: the synthetic world, probes and (later)
//! the Uni-Hand -> cache -> RU-LSTM pipelines, statistics and reports.

pub mod synth;
pub mod data_root;
pub mod probe;
pub mod stats;
pub mod arms;
pub mod report;
pub mod unihand_job;
pub mod cache_job;
pub mod plots;
pub mod bench;
