//! Matmul FLOP counts of Uni-Hand's forward passes (linears, attention, the SSM's input and
//! read-out products, the depthwise conv), for the benchmark's achieved GFLOP/s. Elementwise
//! work (norms, activations, exp of the discretisation) is not counted.

use crate::mamba::MambaConfig;
use crate::model::UniHandConfig;

fn linear(rows: f64, i: usize, o: usize) -> f64 {
    2.0 * rows * i as f64 * o as f64
}

/// One Mamba layer over `rows` = B x L tokens.
pub fn mamba_layer(cfg: &MambaConfig, rows: f64) -> f64 {
    eam_layer(cfg, rows, cfg.d_model, cfg.d_model)
}

/// One Mamba layer whose in_proj reads `input` of its `d_model` channels (the rest given as
/// precomputed motion terms) and whose out_proj makes only the `kept` channels.
fn eam_layer(cfg: &MambaConfig, rows: f64, input: usize, kept: usize) -> f64 {
    let (ei, r, n, k) = (cfg.d_inner(), cfg.dt_rank(), cfg.d_state, cfg.d_conv);
    linear(rows, input, 2 * ei) // in_proj
        + 2.0 * rows * (ei * k) as f64 // depthwise conv
        + linear(rows, ei, r + 2 * n) // x_proj
        + linear(rows, r, ei) // dt_proj
        + 2.0 * rows * (ei * n) as f64 // delta x B (the scan's input)
        + 2.0 * rows * (ei * n) as f64 // h . C read-out
        + linear(rows, ei, kept) // out_proj
}

fn mlp(rows: f64, sizes: &[usize]) -> f64 {
    sizes.windows(2).map(|w| linear(rows, w[0], w[1])).sum()
}

/// FLOPs of the encoders and the decoder for a batch (decoder applied `decodes` times).
fn encoders(cfg: &UniHandConfig, b: f64, decodes: f64) -> f64 {
    let (d, l) = (cfg.latent, cfg.seq_len() as f64);
    let rows = b * l;
    let mut dec = vec![d];
    dec.extend(&cfg.decoder_hidden);
    dec.push(2);
    mlp(rows, &[9, d, d])
        + linear(rows, cfg.feat_dim, d)
        + mlp(
            rows,
            &[
                if cfg.ablation.anchored_waypoints {
                    5
                } else {
                    3
                },
                d,
                d,
            ],
        )
        + mlp(rows, &[2 * d, d, d])
        + decodes * mlp(rows, &dec)
}

fn token_input(cfg: &UniHandConfig, b: f64) -> f64 {
    mlp(b, &[cfg.latent, 2 * cfg.latent, cfg.latent])
}

/// One EMF denoiser call.
pub fn emf_call(cfg: &UniHandConfig, b: f64) -> f64 {
    let rows = b * cfg.seq_len() as f64;
    let mc = MambaConfig {
        d_state: cfg.d_state,
        ..MambaConfig::new(cfg.latent, cfg.emf_layers)
    };
    token_input(cfg, b)
        + cfg.emf_layers as f64 * mamba_layer(&mc, rows)
        + linear(rows, cfg.latent, cfg.latent)
}

fn eam_config(cfg: &UniHandConfig) -> MambaConfig {
    MambaConfig {
        d_state: cfg.d_state,
        ..MambaConfig::new(cfg.eam_width(), cfg.hmf_layers)
    }
}

/// One HMF denoiser call as training makes it: the egomotion-aware Mamba at width 2f (only
/// the f kept channels of each out_proj), then the Transformer stage, for every token.
pub fn hmf_call(cfg: &UniHandConfig, b: f64) -> f64 {
    hmf_queries(cfg, b, cfg.seq_len(), cfg.eam_width())
}

/// One HMF visit of sampling: the motion half of each in_proj is given (see
/// [`motion_terms`]), and only the N_f future tokens are Transformer queries and outputs.
pub fn hmf_visit(cfg: &UniHandConfig, b: f64) -> f64 {
    hmf_queries(cfg, b, cfg.window.n_future, cfg.latent)
}

/// The motion terms of a sampling run's HMF, computed once: W_m (m w_m) in every EAM layer.
pub fn motion_terms(cfg: &UniHandConfig, b: f64) -> f64 {
    let mc = eam_config(cfg);
    let rows = b * cfg.seq_len() as f64;
    cfg.hmf_layers as f64 * linear(rows, cfg.latent, 2 * mc.d_inner())
}

fn hmf_queries(cfg: &UniHandConfig, b: f64, queries: usize, in_proj_input: usize) -> f64 {
    let (d, l) = (cfg.latent, cfg.seq_len() as f64);
    let (rows, q) = (b * l, b * queries as f64);
    let attention = 2.0 * linear(rows, d, d) + 2.0 * linear(q, d, d) + 2.0 * 2.0 * q * l * d as f64;
    let transformer = attention + mlp(q, &[d, cfg.mlp_ratio * d, d]);
    token_input(cfg, b)
        + cfg.hmf_layers as f64 * eam_layer(&eam_config(cfg), rows, in_proj_input, d)
        + transformer
        + linear(q, d, d)
}

/// A training step: encoders, one EMF and one HMF call, the decoder twice; backward counted as
/// twice the forward.
pub fn training_step(cfg: &UniHandConfig, b: usize) -> f64 {
    let b = b as f64;
    3.0 * (encoders(cfg, b, 2.0) + emf_call(cfg, b) + hmf_call(cfg, b))
}

/// A full sampling run of `b` windows: the encoders, every EMF and HMF visit, the decoder once.
pub fn sampling_run(cfg: &UniHandConfig, b: usize, emf_visits: usize, hmf_visits: usize) -> f64 {
    let b = b as f64;
    encoders(cfg, b, 1.0)
        + emf_visits as f64 * emf_call(cfg, b)
        + motion_terms(cfg, b)
        + hmf_visits as f64 * hmf_visit(cfg, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_linear_layer_counts_two_flops_per_multiply_add() {
        assert_eq!(linear(3.0, 4, 5), 120.0);
        let cfg = UniHandConfig::paper(1024);
        // the HMF call is dominated by the 2f-wide Mamba: in_proj alone is 2 * rows * 2048 * 8192
        let rows = 64.0 * 14.0;
        assert!(hmf_call(&cfg, 64.0) > 2.0 * rows * 2048.0 * 8192.0);
        assert!(training_step(&cfg, 64) > 3.0 * hmf_call(&cfg, 64.0));
        // a sampling visit leaves out the motion half of in_proj and the past tokens' queries
        let saved = hmf_call(&cfg, 64.0) - hmf_visit(&cfg, 64.0);
        assert!(saved > cfg.hmf_layers as f64 * 2.0 * rows * 1024.0 * 8192.0);
        assert_eq!(motion_terms(&cfg, 64.0), 2.0 * 2.0 * rows * 1024.0 * 8192.0);
    }
}
