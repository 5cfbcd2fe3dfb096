//! The `experiments` crate composes the suite's steps: the synthetic world, probes and (later)
//! the Uni-Hand -> cache -> RU-LSTM pipelines, statistics and reports.

pub mod arms;
pub mod bench;
pub mod cache_job;
pub mod data_root;
pub mod ek_bench;
pub mod plots;
pub mod probe;
pub mod report;
pub mod stats;
pub mod synth;
pub mod unihand_job;
