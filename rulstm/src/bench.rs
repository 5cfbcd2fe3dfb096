//! RU-LSTM throughput at the reference configuration (features 1024, hidden 1024, 2513 classes,
//! batch 128, 14 steps, dropout 0.8) and at the main job's `quick` sizes: training step
//! (forward, backward, SGD) and evaluation batch, samples per second, ratio to the reference's
//! times, peak memory, and achieved GFLOP/s against the measured matmul peak.
//!
//! The reference's times are its own measurement beside this one where given
//! (`scripts/peers/rulstm_reference.py --json FILE`, then `--rulstm-peer FILE`), else the figures quoted
//! in `../shared/TECH.md` for this machine class (4.4 s a training batch, ~1.2 s an evaluation
//! batch), labelled as quoted.
//!
//! Run: `cargo bench -p rulstm --bench throughput` (env RULSTM_BENCH_REPS, default 3;
//! RULSTM_BENCH_PRECISION=f32|bf16; RULSTM_BENCH_PEER=FILE) or `experiments bench rulstm
//! --precision f32,bf16 [--rulstm-peer FILE]`. At bf16 the GFLOP/s are also given against the bf16
//! matmul peak measured beside the f32 one.

use crate::model::{anticipation_loss, RuLstm, RuLstmConfig, Unroll};
use common::optim::Sgd;
use common::peer::{PeerError, PeerFile};
use common::precision::{scoped, Precision};
use std::time::Instant;
use tch::{nn, Device, Kind, Tensor};

const REF_TRAIN_S: f64 = 4.4;
const REF_EVAL_S: f64 = 1.2;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Matmul FLOPs of one forward: rolling 14 steps (input + hidden projections), an unrolling from
/// every step t >= `first_step` (length 14 - t + 1: t = 6..13 are the 8 scored steps, 44
/// block-steps; the reference unrolls from t = 0, 119 block-steps, and keeps the last 8 outputs),
/// input projections once per step when shared, per copy otherwise, and the classifier on each
/// unrolled output.
fn forward_flops(b: f64, f: f64, h: f64, c: f64, shared_input: bool, first_step: usize) -> f64 {
    let g = 4.0 * h;
    let rolling = 14.0 * 2.0 * b * (f + h) * g;
    let outputs = (14 - first_step) as f64;
    let block_steps = (first_step..14).map(|t| 14 - t + 1).sum::<usize>() as f64;
    let unroll_in = if shared_input {
        outputs * 2.0 * b * f * g
    } else {
        block_steps * 2.0 * b * f * g
    };
    let unroll_h = block_steps * 2.0 * b * h * g;
    rolling + unroll_in + unroll_h + outputs * 2.0 * b * h * c
}

/// One benchmarked configuration.
struct Sizes {
    name: &'static str,
    batch: i64,
    feat: usize,
    hidden: usize,
    classes: usize,
    dropout: f64,
    /// Whether the reference's times apply to this configuration.
    reference: bool,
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
        reference: true,
    },
    Sizes {
        name: "quick (main job)",
        batch: 32,
        feat: 64,
        hidden: 128,
        classes: 100,
        dropout: 0.2,
        reference: false,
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
/// times as many, their steps being short) with every product at `precision`; the ratios are to
/// `peer`'s measured times, or to the quoted ones without it. Prints each result line and
/// returns them.
pub fn throughput(
    reps: usize,
    device: Device,
    precision: Precision,
    peer: Option<&PeerFile>,
) -> Result<Vec<String>, PeerError> {
    let _precision = scoped(precision);
    let mut lines = Vec::new();
    macro_rules! say { ($($t:tt)*) => {{ let l = format!($($t)*); println!("{l}"); lines.push(l); }} }
    say!(
        "threads: {} (tch::get_num_threads), device {device:?}, MKL: {}, precision {precision}",
        tch::get_num_threads(),
        tch::utils::has_mkl()
    );
    let (ref_train, ref_eval) = match peer {
        Some(p) => {
            let (train, eval) = (p.seconds("train_s")?, p.seconds("eval_s")?);
            say!(
                "reference: measured beside this run ({}; {}): training step {train:.4} s, evaluation batch {eval:.4} s",
                p.describe(),
                p.path().display()
            );
            (train, eval)
        }
        None => {
            say!("reference: the times quoted in ../shared/TECH.md ({REF_TRAIN_S} s a training step, {REF_EVAL_S} s an evaluation batch), not measured here; measure it beside this run with scripts/peers/rulstm_reference.py and --rulstm-peer");
            (REF_TRAIN_S, REF_EVAL_S)
        }
    };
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
        let reps = if sz.reference { reps } else { 20 * reps };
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
        let train_flops = 3.0 * forward_flops(bf, ff, hf, cf, sz.dropout == 0.0, 6);
        let eval_flops = forward_flops(bf, ff, hf, cf, true, 6);
        let ratio = |ours: f64, theirs: Option<f64>| match theirs {
            Some(r) => format!("; reference {r:.3} s -> {:.2}x", r / ours),
            None => String::new(),
        };
        say!("{}: training step (batch {b}, features {}, hidden {}, 14 steps, dropout {}, 8 scored outputs): {tr:.4} s = {:.1} samples/s{}; {:.1} GFLOP/s ({})", sz.name, sz.feat, sz.hidden, sz.dropout, bf / tr, ratio(tr, sz.reference.then_some(ref_train)), train_flops / tr / 1e9, of_peaks(train_flops / tr / 1e9));
        say!(
            "{}: evaluation batch (batch {b}): {ev:.4} s = {:.1} samples/s{}; {:.1} GFLOP/s ({})",
            sz.name,
            bf / ev,
            ratio(ev, sz.reference.then_some(ref_eval)),
            eval_flops / ev / 1e9,
            of_peaks(eval_flops / ev / 1e9)
        );
        if sz.reference {
            // the reference's own work: an unrolling from each of the 14 steps, every copy of the
            // input projected (its LSTM runs on the expanded copies, in training and evaluation)
            let ref_train_flops = 3.0 * forward_flops(bf, ff, hf, cf, false, 0);
            let ref_eval_flops = forward_flops(bf, ff, hf, cf, false, 0);
            say!(
                "{}: the reference unrolls from all 14 steps and keeps the last 8 outputs (119 block-steps against these 44; the scored outputs are the same, rulstm/tests/model_parity.rs): {:.0} GFLOP a training step, {:.0} an evaluation batch, against {:.0} and {:.0} here; at its times {:.1} and {:.1} GFLOP/s",
                sz.name,
                ref_train_flops / 1e9,
                ref_eval_flops / 1e9,
                train_flops / 1e9,
                eval_flops / 1e9,
                ref_train_flops / ref_train / 1e9,
                ref_eval_flops / ref_eval / 1e9
            );
        }
    }
    say!(
        "peak memory (VmHWM): {:.2} GB",
        common::machine::peak_rss_gb()
    );
    Ok(lines)
}
