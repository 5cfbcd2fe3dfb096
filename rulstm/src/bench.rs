//! RU-LSTM throughput at the reference configuration (features 1024, hidden 1024, 2513 classes,
//! batch 128, 14 steps, dropout 0.8): training step (forward, backward, SGD) and evaluation
//! batch, samples per second, ratio to the reference's figures on this machine class
//! (`../shared/TECH.md`: 4.4 s per training batch, ~1.2 s per evaluation batch), peak memory,
//! and achieved GFLOP/s against the measured matmul peak.
//!
//! Run: `cargo bench -p rulstm --bench throughput` (env RULSTM_BENCH_REPS, default 3) or
//! `experiments bench rulstm`.

use crate::model::{anticipation_loss, RuLstm, RuLstmConfig, Unroll};
use common::optim::Sgd;
use std::time::Instant;
use tch::{nn, Device, Kind, Tensor};

const REF_TRAIN_S: f64 = 4.4;
const REF_EVAL_S: f64 = 1.2;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// Matmul FLOPs of one forward over the 8 scored steps: rolling 14 steps (input + hidden
/// projections), unrolls t = 6..13 (lengths 9..2 = 44 block-steps; input projections once per
/// step when shared, per copy otherwise), classifier.
fn forward_flops(b: f64, f: f64, h: f64, c: f64, shared_input: bool) -> f64 {
    let g = 4.0 * h;
    let rolling = 14.0 * 2.0 * b * (f + h) * g;
    let block_steps = (2..=9).sum::<usize>() as f64;
    let unroll_in = if shared_input {
        8.0 * 2.0 * b * f * g
    } else {
        block_steps * 2.0 * b * f * g
    };
    let unroll_h = block_steps * 2.0 * b * h * g;
    rolling + unroll_in + unroll_h + 8.0 * 2.0 * b * h * c
}

/// Runs the benchmark with `reps` timed repetitions (after one warm-up); prints each result
/// line and returns them.
pub fn throughput(reps: usize, device: Device) -> Vec<String> {
    use common::device::synchronize;
    let mut lines = Vec::new();
    macro_rules! say { ($($t:tt)*) => {{ let l = format!($($t)*); println!("{l}"); lines.push(l); }} }
    let (b, t, f, h, c) = (128i64, 14i64, 1024usize, 1024usize, 2513usize);
    say!(
        "threads: {} (tch::get_num_threads), device {device:?}, MKL: {}",
        tch::get_num_threads(),
        tch::utils::has_mkl()
    );
    let peak = common::machine::matmul_peak_gflops(device);
    say!("measured matmul peak (1024^3 f32): {peak:.1} GFLOP/s");

    tch::manual_seed(0);
    let vs = nn::VarStore::new(device);
    let cfg = RuLstmConfig {
        feat_in: f,
        hidden: h,
        num_class: c,
        dropout: 0.8,
    };
    let m = RuLstm::new(&vs.root(), &cfg);
    let mut opt = Sgd::new(&vs, 0.01, 0.9);
    let xb = Tensor::randn([b, t, f as i64], (Kind::Float, device));
    let yb = Tensor::randint(c as i64, [b], (Kind::Int64, device));
    let mut train_s = Vec::new();
    for r in 0..reps + 1 {
        let st = Instant::now();
        let out = m.forward(&xb, Unroll::Repeat, 6, true);
        let loss = anticipation_loss(&out.logits, &yb);
        opt.step(&vs, &loss);
        synchronize(device);
        let el = st.elapsed().as_secs_f64();
        if r > 0 {
            train_s.push(el);
        }
    }
    let mut eval_s = Vec::new();
    for r in 0..reps + 1 {
        let st = Instant::now();
        let _ = tch::no_grad(|| m.forward(&xb, Unroll::Repeat, 6, false).logits);
        synchronize(device);
        let el = st.elapsed().as_secs_f64();
        if r > 0 {
            eval_s.push(el);
        }
    }
    let (tr, ev) = (median(train_s), median(eval_s));
    let (bf, ff, hf, cf) = (b as f64, f as f64, h as f64, c as f64);
    let train_flops = 3.0 * forward_flops(bf, ff, hf, cf, false);
    let eval_flops = forward_flops(bf, ff, hf, cf, true);
    say!("training step (batch {b}, 14 steps, dropout 0.8, 8 scored outputs): {tr:.3} s = {:.1} samples/s; reference {REF_TRAIN_S} s -> {:.2}x; {:.1} GFLOP/s ({:.0} % of peak)", bf / tr, REF_TRAIN_S / tr, train_flops / tr / 1e9, 100.0 * train_flops / tr / 1e9 / peak);
    say!("evaluation batch (batch {b}): {ev:.3} s = {:.1} samples/s; reference {REF_EVAL_S} s -> {:.2}x; {:.1} GFLOP/s ({:.0} % of peak)", bf / ev, REF_EVAL_S / ev, eval_flops / ev / 1e9, 100.0 * eval_flops / ev / 1e9 / peak);
    say!(
        "peak memory (VmHWM): {:.2} GB",
        common::machine::peak_rss_gb()
    );
    lines
}
