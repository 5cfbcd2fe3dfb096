//! What bf16 matrix products change in Uni-Hand's forecasts and HM latents, and what they save:
//! a trained checkpoint sampled at f32 and at bf16 on the same validation windows with the same
//! noise, for several sampling seeds. ADE / FDE are paired window by window; the bf16-minus-f32
//! difference is set against the float32 seed-to-seed spread (how far the mean ADE moves when
//! only the sampling noise changes). Run: `experiments bench precision --data DIR --checkpoint DIR`.

use crate::data_root::DataRoot;
use common::precision::{with_precision, Precision};
use hmf::eval::{mean_ci, per_window_errors, MeanCi};
use hmf::forecast::{forecast, COMPUTE_BATCH};
use hmf::model::{UniHand, UniHandConfig};
use std::path::Path;
use std::time::Instant;
use tch::Tensor;

/// One sampling seed's comparison.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SeedRow {
    pub seed: u64,
    pub ade_f32: MeanCi,
    pub ade_bf16: MeanCi,
    /// bf16 minus f32, window by window.
    pub ade_change: MeanCi,
    pub fde_change: MeanCi,
    /// ||HM latents (bf16) - HM latents (f32)|| / ||HM latents (f32)|| over the windows' full
    /// latent sequences.
    pub latent_relative_difference: f64,
}

/// The whole comparison.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PrecisionComparison {
    pub windows: usize,
    pub seeds: Vec<SeedRow>,
    /// bf16 minus f32 over every (seed, window) pair.
    pub ade_change: MeanCi,
    pub fde_change: MeanCi,
    /// Largest minus smallest per-seed mean f32 ADE.
    pub f32_seed_spread_ade: f64,
    pub f32_seed_spread_fde: f64,
    /// Whether the paired ADE interval lies within +- the f32 seed-to-seed spread.
    pub ade_within_spread: bool,
    /// Seconds a clip at the checkpoint's width (from sampling the evaluated windows), f32 and bf16.
    pub checkpoint_s_per_clip: [f64; 2],
    /// Seconds a clip at the paper's width and 112 HMF visits (one padded compute batch of
    /// untrained paper weights: the cost does not depend on them), f32 and bf16.
    pub paper_s_per_clip: [f64; 2],
}

/// Windows an HM cache computes per clip (22 RU-LSTM steps x 2 hands).
const WINDOWS_PER_CLIP: f64 = crate::visits_bench::WINDOWS_PER_CLIP;

fn relative_difference(a: &Tensor, b: &Tensor) -> f64 {
    let num = f64::try_from((a - b).norm()).unwrap_or(f64::NAN);
    let den = f64::try_from(b.norm()).unwrap_or(f64::NAN);
    num / den
}

/// The comparison for the checkpoint in `checkpoint` on at most `windows` supervised validation
/// windows of `root` (spread over the split) and sampling seeds `0..seeds`, on the CPU; with
/// `paper_cost`, also the paper-width cost per clip at both precisions (about two minutes).
pub fn compare(
    root: &DataRoot,
    checkpoint: &Path,
    windows: usize,
    seeds: u64,
    paper_cost: bool,
) -> Result<PrecisionComparison, String> {
    if seeds == 0 {
        return Err("no sampling seed".into());
    }
    let crate::visits_bench::EvaluatedWindows {
        model,
        set,
        idx,
        truth: gt,
        ..
    } = crate::visits_bench::evaluated_windows(root, checkpoint, windows)?;
    let mut rows = Vec::new();
    let (mut all_ade, mut all_fde) = (Vec::new(), Vec::new());
    let (mut f32_ade, mut f32_fde) = (Vec::new(), Vec::new());
    let mut secs = [0.0; 2];
    for seed in 0..seeds {
        let t0 = Instant::now();
        let (p32, l32) = forecast(&model, &set, &idx, seed);
        secs[0] += t0.elapsed().as_secs_f64();
        let t0 = Instant::now();
        let (p16, l16) = with_precision(Precision::Bf16, || forecast(&model, &set, &idx, seed));
        secs[1] += t0.elapsed().as_secs_f64();
        let (a32, e32) = per_window_errors(&p32, &gt);
        let (a16, e16) = per_window_errors(&p16, &gt);
        let da: Vec<f64> = a16.iter().zip(&a32).map(|(x, y)| x - y).collect();
        let de: Vec<f64> = e16.iter().zip(&e32).map(|(x, y)| x - y).collect();
        f32_ade.push(mean_ci(&a32).mean);
        f32_fde.push(mean_ci(&e32).mean);
        rows.push(SeedRow {
            seed,
            ade_f32: mean_ci(&a32),
            ade_bf16: mean_ci(&a16),
            ade_change: mean_ci(&da),
            fde_change: mean_ci(&de),
            latent_relative_difference: relative_difference(&l16, &l32),
        });
        all_ade.extend(da);
        all_fde.extend(de);
    }
    let spread = |v: &[f64]| {
        v.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
            - v.iter().cloned().fold(f64::INFINITY, f64::min)
    };
    let ade_change = mean_ci(&all_ade);
    let f32_seed_spread_ade = spread(&f32_ade);
    let per_clip = |s: f64| s / (seeds as f64 * idx.len() as f64) * WINDOWS_PER_CLIP;
    let paper_s_per_clip = if paper_cost {
        let mut cfg = UniHandConfig::paper(model.cfg.feat_dim);
        cfg.hmf_gap = 9;
        tch::manual_seed(0);
        let vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let paper = UniHand::new(&vs.root(), &cfg);
        let batch: Vec<i64> = idx.iter().copied().take(COMPUTE_BATCH).collect();
        let mut out = [0.0; 2];
        for (k, p) in [Precision::F32, Precision::Bf16].into_iter().enumerate() {
            let t0 = Instant::now();
            let _ = with_precision(p, || forecast(&paper, &set, &batch, 0));
            out[k] = t0.elapsed().as_secs_f64() / COMPUTE_BATCH as f64 * WINDOWS_PER_CLIP;
        }
        out
    } else {
        [f64::NAN; 2]
    };
    Ok(PrecisionComparison {
        windows: idx.len(),
        seeds: rows,
        ade_within_spread: ade_change.lo >= -f32_seed_spread_ade
            && ade_change.hi <= f32_seed_spread_ade,
        ade_change,
        fde_change: mean_ci(&all_fde),
        f32_seed_spread_ade,
        f32_seed_spread_fde: spread(&f32_fde),
        checkpoint_s_per_clip: [per_clip(secs[0]), per_clip(secs[1])],
        paper_s_per_clip,
    })
}

/// The comparison as markdown: one row per sampling seed, then the pooled difference, the
/// spread it is judged against and the costs.
pub fn markdown(c: &PrecisionComparison) -> String {
    let ci = |m: &MeanCi| format!("{:.4} [{:.4}, {:.4}]", m.mean, m.lo, m.hi);
    let change = |m: &MeanCi| format!("{:+.5} [{:+.5}, {:+.5}]", m.mean, m.lo, m.hi);
    let mut s = format!(
        "{} validation windows, the same noise at both precisions.\n\n| sampling seed | ADE f32 | ADE bf16 | ADE bf16 - f32 | FDE bf16 - f32 | HM latents, relative difference |\n|---|---|---|---|---|---|\n",
        c.windows
    );
    for r in &c.seeds {
        s += &format!(
            "| {} | {} | {} | {} | {} | {:.2e} |\n",
            r.seed,
            ci(&r.ade_f32),
            ci(&r.ade_bf16),
            change(&r.ade_change),
            change(&r.fde_change),
            r.latent_relative_difference
        );
    }
    s += &format!(
        "\nPooled over seeds and windows: ADE bf16 - f32 {}, FDE {}. float32's seed-to-seed spread (largest minus smallest mean over sampling seeds): ADE {:.5}, FDE {:.5}. The paired ADE interval lies within +- that spread: {}.\n",
        change(&c.ade_change),
        change(&c.fde_change),
        c.f32_seed_spread_ade,
        c.f32_seed_spread_fde,
        if c.ade_within_spread { "yes" } else { "no" }
    );
    s += &format!(
        "\nCost a clip ({} windows): checkpoint width f32 {:.3} s, bf16 {:.3} s; paper width, 112 HMF visits: f32 {:.1} s, bf16 {:.1} s.\n",
        WINDOWS_PER_CLIP, c.checkpoint_s_per_clip[0], c.checkpoint_s_per_clip[1], c.paper_s_per_clip[0], c.paper_s_per_clip[1]
    );
    s
}
