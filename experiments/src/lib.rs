//! The `experiments` crate composes the suite's steps: data root -> splits (fit, selection,
//! validation: `splits`) -> Uni-Hand windows and training
//! (`unihand_job`) -> HM cache (`cache_job`) -> added features (`fusion`) -> RU-LSTM arms
//! (`arms`) -> statistics (`stats`) -> report (`report`, `plots`); `run` chains them. Beside them:
//! the synthetic world (`synth`), probes, the early-stopping study (`stopping`) and benchmarks.

pub mod arms;
pub mod bench;
pub mod cache_job;
pub mod cross_fit;
pub mod data_root;
pub mod ek_bench;
pub mod fusion;
pub mod observed_track;
pub mod plots;
pub mod precision_bench;
pub mod probe;
pub mod report;
pub mod splits;
pub mod stats;
pub mod stopping;
pub mod synth;
pub mod unihand_job;
pub mod visits_bench;
