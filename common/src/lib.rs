//! Utilities that both `hmf` (Uni-Hand) and `rulstm` (the recogniser) need, so that neither
//! imports the other's training code for them.
//!
//! - [`rng`]: the lock around libtorch's process-global generator.
//! - [`optim`]: SGD with momentum and AdamW, written out so their state is named and checkpoints.
//! - [`machine`]: peak memory and the measured matmul peak, for benchmarks and run summaries.
//! - [`hash`]: FNV-1a, the stable hash behind seeds, fingerprints and per-key randomness.
//! - [`digest`]: XXH3-128 content digests of files and tensors (data roots, training sets).
//! - [`device`]: `--device cpu|cuda[:N]`, checked when parsed, and where tensors live.
//! - [`fs`]: atomic writes that concurrent processes may make.
//! - [`precision`]: `--precision f32|bf16`, the precision of matrix products.
//! - [`peer`]: a peer's times measured beside a benchmark (`--peer FILE`).
//! - [`vecmath`]: float32 exp, sigmoid and tanh that vectorise inside fused kernels.

pub mod device;
pub mod digest;
pub mod fs;
pub mod hash;
pub mod machine;
pub mod optim;
pub mod peer;
pub mod precision;
pub mod rng;
pub mod vecmath;
