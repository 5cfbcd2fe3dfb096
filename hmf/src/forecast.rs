//! Sampling over window sets with noise seeded per window by (video, end frame, hand, seed), so a
//! window's output does not depend on batch size, order, threads or resume.

use crate::dataset::WindowSet;
use crate::model::{DiffusionBranch, UniHand};
use crate::windows::WindowKey;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use tch::{Device, Kind, Tensor};

/// The stable seed of a window's noise.
pub fn window_seed(key: &WindowKey, seed: u64) -> u64 {
    use common::hash::{Fnv1a, OFFSET_BASIS};
    Fnv1a::with_basis(OFFSET_BASIS ^ seed.wrapping_mul(0x9e37_79b9_7f4a_7c15))
        .write(key.video.as_bytes())
        .write(key.end_frame.to_le_bytes())
        .write([key.side as u8])
        .finish()
}

/// Every noise draw of one window for one branch: `draws` x N_f x f floats.
fn window_noise(
    key: &WindowKey,
    seed: u64,
    branch: DiffusionBranch,
    draws: usize,
    per: usize,
) -> Vec<f32> {
    let tag = match branch {
        DiffusionBranch::Emf => 0x45u64,
        DiffusionBranch::Hmf => 0x48u64,
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
        window_seed(key, seed) ^ tag.wrapping_mul(0xdead_beef),
    );
    (0..draws * per)
        .map(|_| StandardNormal.sample(&mut rng))
        .collect()
}

/// Windows per compute batch. Every chunk is padded to exactly this many rows, because matmul
/// kernels pick different blockings (and so round differently) for different batch sizes: with
/// a fixed size, a window's output is bit-identical whatever batch it is requested in.
pub const COMPUTE_BATCH: usize = 32;

/// Forecasts of the windows `idx` of a set: waypoints [n, N_f, 2] and HM latents [n, L, f],
/// computed in padded chunks of [`COMPUTE_BATCH`] on the model's device, returned on the CPU.
///
/// Panics are avoided upstream: [`check_width`] tells a set whose visual width does not fit.
pub fn forecast(model: &UniHand, set: &WindowSet, idx: &[i64], seed: u64) -> (Tensor, Tensor) {
    let mut parts = (Vec::new(), Vec::new());
    for chunk in idx.chunks(COMPUTE_BATCH) {
        let mut padded = chunk.to_vec();
        padded.resize(COMPUTE_BATCH, *chunk.last().expect("non-empty chunk"));
        let (w, l) = forecast_exact(model, set, &padded, seed);
        parts.0.push(w.narrow(0, 0, chunk.len() as i64));
        parts.1.push(l.narrow(0, 0, chunk.len() as i64));
    }
    (Tensor::cat(&parts.0, 0), Tensor::cat(&parts.1, 0))
}

/// The past HM tokens of the windows `idx` [n, N_p, f]: what Uni-Hand's hand encoder makes of
/// the observed waypoints and visual features, without any forecasting. Sampling keeps exactly
/// these as its anchored past tokens, so this equals `forecast(..).1.narrow(1, 0, N_p)` bit for
/// bit at a fraction of the cost (no denoiser visit); same padded chunks of [`COMPUTE_BATCH`].
pub fn past_tokens(model: &UniHand, set: &WindowSet, idx: &[i64]) -> Tensor {
    let np = model.cfg.window.n_past as i64;
    let mut parts = Vec::new();
    tch::no_grad(|| {
        for chunk in idx.chunks(COMPUTE_BATCH) {
            let mut padded = chunk.to_vec();
            padded.resize(COMPUTE_BATCH, *chunk.last().expect("non-empty chunk"));
            let b = set
                .select(&Tensor::from_slice(&padded))
                .to_device(model.device());
            let anchor = model.anchor(&b.past_waypoints);
            let hm_past = model.encode_hand(
                &b.visual.narrow(1, 0, np),
                &b.past_waypoints,
                &anchor,
                &crate::model::Conditions::default(),
            );
            parts.push(hm_past.narrow(0, 0, chunk.len() as i64));
        }
    });
    Tensor::cat(&parts, 0).to_device(Device::Cpu)
}

/// A clear error when a set's visual features do not fit the model's channel adapter.
pub fn check_width(model: &UniHand, set: &WindowSet) -> Result<(), String> {
    let found = set.batch.visual.size()[2] as usize;
    if found != model.cfg.feat_dim {
        return Err(format!(
            "visual features of width {found} do not fit the model's channel adapter (feat_dim {})",
            model.cfg.feat_dim
        ));
    }
    Ok(())
}

/// One compute batch of exactly the given windows.
fn forecast_exact(model: &UniHand, set: &WindowSet, idx: &[i64], seed: u64) -> (Tensor, Tensor) {
    let batch = idx.len();
    let (np, nf, d) = (
        model.cfg.window.n_past as i64,
        model.cfg.window.n_future as i64,
        model.cfg.latent as i64,
    );
    let per = (nf * d) as usize;
    let (mut wps, mut lats) = (Vec::new(), Vec::new());
    tch::no_grad(|| {
        for chunk in idx.chunks(batch) {
            let b = set
                .select(&Tensor::from_slice(chunk))
                .to_device(model.device());
            let keys: Vec<&WindowKey> = chunk.iter().map(|&i| &set.keys[i as usize]).collect();
            let mut noise = std::collections::HashMap::new();
            for br in [DiffusionBranch::Emf, DiffusionBranch::Hmf] {
                let draws = model.noise_draws(br);
                let all: Vec<Vec<f32>> = keys
                    .iter()
                    .map(|k| window_noise(k, seed, br, draws, per))
                    .collect();
                noise.insert(br as u8, (draws, all));
            }
            let noise_fn = |br: DiffusionBranch, k: usize| -> Tensor {
                let (_, all) = &noise[&(br as u8)];
                let flat: Vec<f32> = all
                    .iter()
                    .flat_map(|w| w[k * per..(k + 1) * per].iter().copied())
                    .collect();
                // drawn on the CPU: a window's noise is the same on every device
                Tensor::from_slice(&flat)
                    .view([chunk.len() as i64, nf, d])
                    .to_device(model.device())
            };
            let out = model.sample(
                &b.past_waypoints,
                &b.egomotion.narrow(1, 0, np),
                &b.visual.narrow(1, 0, np),
                &noise_fn,
            );
            wps.push(out.waypoints);
            lats.push(out.hm_latents);
        }
    });
    (
        Tensor::cat(&wps, 0)
            .to_kind(Kind::Float)
            .to_device(Device::Cpu),
        Tensor::cat(&lats, 0).to_device(Device::Cpu),
    )
}
