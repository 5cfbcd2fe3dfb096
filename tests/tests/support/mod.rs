//! What the suite's Uni-Hand tests share.

use hmf::model::UniHandConfig;

/// A Uni-Hand small enough for a test: latent 16, one epoch of batch 32, 4 HMF visits.
pub fn tiny_cfg(feat: usize) -> UniHandConfig {
    UniHandConfig {
        latent: 16,
        decoder_hidden: vec![16, 8],
        hmf_gap: 333,
        recipe: hmf::model::TrainingRecipe {
            epochs: 1,
            batch_size: 32,
            ..UniHandConfig::quick(feat).recipe
        },
        ..UniHandConfig::quick(feat)
    }
}
