//! What the number of HMF visits buys and costs: a trained Uni-Hand sampled with every gap that
//! divides 999 (2, 4, 10, 28, 38 and 112 visits), its ADE / FDE on the same validation windows
//! paired window by window against its 2-visit forecasts, and the extraction cost per clip at
//! the checkpoint's width and at the paper's (untrained paper weights: cost does not depend on
//! them). Run: `experiments bench visits --data DIR --checkpoint DIR`.

use crate::data_root::DataRoot;
use hmf::eval::{mean_ci, per_window_errors, MeanCi};
use hmf::forecast::{forecast, COMPUTE_BATCH};
use hmf::model::{UniHand, UniHandConfig};
use std::path::Path;
use std::time::Instant;
use tch::Tensor;

/// The HMF gaps whose visits end at t = 0 (g divides T - 1 = 999), fewest visits first.
pub const GAPS: [usize; 6] = [999, 333, 111, 37, 27, 9];
/// Windows an HM cache computes per clip (22 RU-LSTM steps x 2 hands).
pub const WINDOWS_PER_CLIP: f64 = 44.0;

/// One row of the table.
#[derive(Debug, Clone, serde::Serialize)]
pub struct VisitsRow {
    pub gap: usize,
    pub visits: usize,
    pub ade: MeanCi,
    pub fde: MeanCi,
    /// ADE minus the 2-visit ADE, window by window (negative: more visits help).
    pub ade_change: MeanCi,
    pub fde_change: MeanCi,
    /// Seconds a clip at the checkpoint's width, from sampling the evaluated windows.
    pub checkpoint_s_per_clip: f64,
    /// Seconds a clip at the paper's width, from one padded compute batch.
    pub paper_s_per_clip: f64,
    /// Matmul GFLOP/s of that paper batch.
    pub paper_gflops: f64,
}

fn hmf_visits(cfg: &UniHandConfig) -> (usize, usize) {
    let s = hmf::diffusion::Schedule::sqrt_spaced(cfg.diffusion_steps);
    (
        s.gap_indices(cfg.emf_gap).len(),
        s.gap_indices(cfg.hmf_gap).len(),
    )
}

fn paired(after: &[f64], before: &[f64]) -> MeanCi {
    let d: Vec<f64> = after.iter().zip(before).map(|(a, b)| a - b).collect();
    mean_ci(&d)
}

/// A checkpoint on the CPU with at most `windows` supervised validation windows of `root`
/// (spread over the split) and their true future waypoints: what the benchmarks that compare
/// forecasts evaluate.
pub struct EvaluatedWindows {
    pub vs: tch::nn::VarStore,
    pub model: UniHand,
    pub set: hmf::dataset::WindowSet,
    pub idx: Vec<i64>,
    pub truth: Tensor,
}

/// Opens the checkpoint in `checkpoint` and picks [`EvaluatedWindows`].
pub fn evaluated_windows(
    root: &DataRoot,
    checkpoint: &Path,
    windows: usize,
) -> Result<EvaluatedWindows, String> {
    let (vs, model) = hmf::train::open_checkpoint(checkpoint, tch::Device::Cpu, |_| {})
        .map_err(|e| e.to_string())?;
    let set = crate::unihand_job::windows(root, &root.annotations.validation, &model.cfg)
        .map_err(|e| e.to_string())?;
    hmf::forecast::check_width(&model, &set)?;
    let sup = set.supervised();
    let idx: Vec<i64> = sup
        .iter()
        .copied()
        .step_by((sup.len() / windows.max(1)).max(1))
        .take(windows)
        .collect();
    if idx.is_empty() {
        return Err("no supervised validation window".into());
    }
    let truth = set
        .batch
        .future_waypoints
        .index_select(0, &Tensor::from_slice(&idx));
    Ok(EvaluatedWindows {
        vs,
        model,
        set,
        idx,
        truth,
    })
}

/// The table's rows for the checkpoint in `checkpoint` on at most `windows` supervised
/// validation windows of `root` (spread over the split), all on the CPU.
pub fn visits(
    root: &DataRoot,
    checkpoint: &Path,
    windows: usize,
) -> Result<Vec<VisitsRow>, String> {
    let EvaluatedWindows {
        model,
        set,
        idx,
        truth: gt,
        ..
    } = evaluated_windows(root, checkpoint, windows)?;
    let paper_cfg = UniHandConfig::paper(model.cfg.feat_dim);
    tch::manual_seed(0);
    let paper_vs = tch::nn::VarStore::new(tch::Device::Cpu);
    let mut paper = UniHand::new(&paper_vs.root(), &paper_cfg);
    let batch: Vec<i64> = idx.iter().copied().take(COMPUTE_BATCH).collect();
    let mut rows: Vec<VisitsRow> = Vec::new();
    let mut first: Option<(Vec<f64>, Vec<f64>)> = None;
    for gap in GAPS {
        let (_vs, m) =
            hmf::train::open_checkpoint(checkpoint, tch::Device::Cpu, |c| c.hmf_gap = gap)
                .map_err(|e| e.to_string())?;
        let t0 = Instant::now();
        let (pred, _) = forecast(&m, &set, &idx, 0);
        let quick_s = t0.elapsed().as_secs_f64() / idx.len() as f64 * WINDOWS_PER_CLIP;
        let (ade, fde) = per_window_errors(&pred, &gt);
        let (ade0, fde0) = first
            .get_or_insert_with(|| (ade.clone(), fde.clone()))
            .clone();
        // sampling reads the gap from the config at every call
        paper.cfg.hmf_gap = gap;
        let t0 = Instant::now();
        let _ = forecast(&paper, &set, &batch, 0);
        let secs = t0.elapsed().as_secs_f64();
        let (ev, hv) = hmf_visits(&paper.cfg);
        let flops = hmf::flops::sampling_run(&paper.cfg, COMPUTE_BATCH, ev, hv);
        rows.push(VisitsRow {
            gap,
            visits: hmf_visits(&m.cfg).1,
            ade: mean_ci(&ade),
            fde: mean_ci(&fde),
            ade_change: paired(&ade, &ade0),
            fde_change: paired(&fde, &fde0),
            checkpoint_s_per_clip: quick_s,
            paper_s_per_clip: secs / COMPUTE_BATCH as f64 * WINDOWS_PER_CLIP,
            paper_gflops: flops / secs / 1e9,
        });
    }
    Ok(rows)
}

/// The rows as a markdown table, `width` the checkpoint's latent width.
pub fn markdown(rows: &[VisitsRow], width: usize, peak: f64) -> String {
    let ci = |m: &MeanCi| format!("{:.4} [{:.4}, {:.4}]", m.mean, m.lo, m.hi);
    let change = |m: &MeanCi| format!("{:+.4} [{:+.4}, {:+.4}]", m.mean, m.lo, m.hi);
    let mut s = format!(
        "| HMF gap | visits | ADE | FDE | ADE change vs 2 visits | FDE change | s a clip, width {width} | s a clip, width 1024 | GFLOP/s at 1024 (peak {peak:.0}) |\n|---|---|---|---|---|---|---|---|---|\n"
    );
    for r in rows {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {:.3} | {:.1} | {:.1} |\n",
            r.gap,
            r.visits,
            ci(&r.ade),
            ci(&r.fde),
            change(&r.ade_change),
            change(&r.fde_change),
            r.checkpoint_s_per_clip,
            r.paper_s_per_clip,
            r.paper_gflops
        );
    }
    s
}
