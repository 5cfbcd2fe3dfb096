//! RU-LSTM throughput at the reference configuration (features 1024, hidden 1024, 2513 classes,
//! batch 128, 14 steps, dropout 0.8) and at the main job's `quick` sizes: training step
//! (forward, backward, SGD) and evaluation batch, samples per second, ratio to the reference's
//! figures on this machine class (`../shared/TECH.md`: 4.4 s per training batch, ~1.2 s per
//! evaluation batch), peak memory, and achieved GFLOP/s against the measured matmul peak.
//!
//! Run: `cargo bench -p rulstm --bench throughput` (env RULSTM_BENCH_REPS, default 3;
//! RULSTM_BENCH_PRECISION=f32|bf16) or `experiments bench rulstm --precision f32,bf16`. At bf16 the
//! GFLOP/s are also given against the bf16 matmul peak measured beside the f32 one.

use crate::model::{anticipation_loss, RuLstm, RuLstmConfig, Unroll};
use common::optim::Sgd;
use common::precision::{scoped, Precision};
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

/// One benchmarked configuration.
struct Sizes {
    name: &'static str,
    batch: i64,
    feat: usize,
    hidden: usize,
    classes: usize,
    dropout: f64,
    /// The reference's times for this configuration, where it has them.
    reference: Option<(f64, f64)>,
}

/// The reference configuration, then the main job's `quick` arms (features 64, hidden 128, 100
/// classes, batch 32, dropout 0.2): the second is what `run`'s wall time is made of.
const SIZES: [Sizes; 2] = [
    Sizes {
        name: "reference",
        batch: 128,
        feat: 1024,
        hidden: 1024,
        classes: 2513,
        dropout: 0.8,
        reference: Some((REF_TRAIN_S, REF_EVAL_S)),
    },
    Sizes {
        name: "quick (main job)",
        batch: 32,
        feat: 64,
        hidden: 128,
        classes: 100,
        dropout: 0.2,
        reference: None,
    },
];

/// Median seconds of `reps` timed calls of `f` after one warm-up.
fn timed(reps: usize, device: Device, mut f: impl FnMut()) -> f64 {
    let mut s = Vec::with_capacity(reps);
    for r in 0..reps + 1 {
        let st = Instant::now();
        f();
        common::device::synchronize(device);
        if r > 0 {
            s.push(st.elapsed().as_secs_f64());
        }
    }
    median(s)
}

/// Runs the benchmark with `reps` timed repetitions (after one warm-up; the quick sizes take 20
/// times as many, their steps being short) with every product at `precision`; prints each
/// result line and returns them.
pub fn throughput(reps: usize, device: Device, precision: Precision) -> Vec<String> {
    let _precision = scoped(precision);
    let mut lines = Vec::new();
    macro_rules! say { ($($t:tt)*) => {{ let l = format!($($t)*); println!("{l}"); lines.push(l); }} }
    say!(
        "threads: {} (tch::get_num_threads), device {device:?}, MKL: {}, precision {precision}",
        tch::get_num_threads(),
        tch::utils::has_mkl()
    );
    let peak = common::machine::matmul_peak_gflops(device);
    say!("measured matmul peak (1024^3 f32): {peak:.1} GFLOP/s");
    // at bf16 the products' own peak, measured the same way
    let own_peak = match precision {
        Precision::F32 => None,
        Precision::Bf16 => {
            let p = common::machine::matmul_rate_gflops(device, Kind::BFloat16, 1024);
            say!("measured matmul peak (1024^3 bf16): {p:.1} GFLOP/s");
            Some(p)
        }
    };
    let of_peaks = |gflops: f64| match own_peak {
        None => format!("{:.0} % of peak", 100.0 * gflops / peak),
        Some(p) => format!(
            "{:.0} % of the f32 peak, {:.0} % of the bf16 peak",
            100.0 * gflops / peak,
            100.0 * gflops / p
        ),
    };
    for sz in &SIZES {
        let reps = if sz.reference.is_some() {
            reps
        } else {
            20 * reps
        };
        let (b, t) = (sz.batch, 14i64);
        tch::manual_seed(0);
        let vs = nn::VarStore::new(device);
        let cfg = RuLstmConfig {
            feat_in: sz.feat,
            hidden: sz.hidden,
            num_class: sz.classes,
            dropout: sz.dropout,
        };
        let m = RuLstm::new(&vs.root(), &cfg);
        let mut opt = Sgd::new(&vs, 0.01, 0.9);
        let xb = Tensor::randn([b, t, sz.feat as i64], (Kind::Float, device));
        let yb = Tensor::randint(sz.classes as i64, [b], (Kind::Int64, device));
        let tr = timed(reps, device, || {
            let out = m.forward(&xb, Unroll::Repeat, 6, true);
            let loss = anticipation_loss(&out.logits, &yb);
            opt.step(&vs, &loss);
        });
        let ev = timed(reps, device, || {
            let _ = tch::no_grad(|| m.forward(&xb, Unroll::Repeat, 6, false).logits);
        });
        let (bf, ff, hf, cf) = (
            b as f64,
            sz.feat as f64,
            sz.hidden as f64,
            sz.classes as f64,
        );
        let train_flops = 3.0 * forward_flops(bf, ff, hf, cf, sz.dropout == 0.0);
        let eval_flops = forward_flops(bf, ff, hf, cf, true);
        let ratio = |ours: f64, theirs: Option<f64>| match theirs {
            Some(r) => format!("; reference {r} s -> {:.2}x", r / ours),
            None => String::new(),
        };
        say!("{}: training step (batch {b}, features {}, hidden {}, 14 steps, dropout {}, 8 scored outputs): {tr:.4} s = {:.1} samples/s{}; {:.1} GFLOP/s ({})", sz.name, sz.feat, sz.hidden, sz.dropout, bf / tr, ratio(tr, sz.reference.map(|r| r.0)), train_flops / tr / 1e9, of_peaks(train_flops / tr / 1e9));
        say!(
            "{}: evaluation batch (batch {b}): {ev:.4} s = {:.1} samples/s{}; {:.1} GFLOP/s ({})",
            sz.name,
            bf / ev,
            ratio(ev, sz.reference.map(|r| r.1)),
            eval_flops / ev / 1e9,
            of_peaks(eval_flops / ev / 1e9)
        );
    }
    say!(
        "peak memory (VmHWM): {:.2} GB",
        common::machine::peak_rss_gb()
    );
    lines
}
