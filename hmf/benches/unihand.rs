//! Uni-Hand speed: a training step, one HMF denoising visit and a full sampling run, at the
//! `paper` preset (batch 64, L = 14) or `quick` (UNIHAND_BENCH_PRESET=quick), with peak memory.
//! Run: `cargo bench -p hmf --bench unihand`.

use hmf::model::{Branch, UniHand, UniHandConfig, WindowBatch};
use std::time::Instant;
use tch::{nn, Device, Kind, Tensor};


fn main() {
    let preset = std::env::var("UNIHAND_BENCH_PRESET").unwrap_or_else(|_| "paper".into());
    let feat = if preset == "quick" { 64 } else { 1024 };
    let mut cfg = if preset == "quick" { UniHandConfig::quick(feat) } else { UniHandConfig::paper(feat) };
    if let Ok(s) = std::env::var("UNIHAND_BENCH_DSTATE") {
        cfg.d_state = s.parse().unwrap();
    }
    if let Ok(b) = std::env::var("UNIHAND_BENCH_BATCH") {
        cfg.batch_size = b.parse().unwrap();
    }
    let b = cfg.batch_size as i64;
    let (np, nf, l) = (cfg.window.n_past as i64, cfg.window.n_future as i64, cfg.seq_len() as i64);
    println!("preset {preset}: latent {}, EMF {} layers, HMF {} EAM layers (width {}), batch {b}, L {l}, threads {}", cfg.latent, cfg.emf_layers, cfg.hmf_layers, cfg.eam_width(), tch::get_num_threads());
    tch::manual_seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let model = UniHand::new(&vs.root(), &cfg);
    let f = (Kind::Float, Device::Cpu);
    let batch = WindowBatch {
        past_waypoints: Tensor::rand([b, np, 3], f),
        egomotion: Tensor::randn([b, l, 9], f) * 0.01,
        visual: Tensor::randn([b, l, feat as i64], f),
        future_waypoints: Tensor::rand([b, nf, 2], f),
        future_valid: Tensor::ones([b, nf], f),
        conditions: Default::default(),
    };
    let mut opt = hmf::train::AdamW::new(cfg.lr);
    let t = Tensor::randint(1000, [b], (Kind::Int64, Device::Cpu));
    let w = Tensor::ones([b], f);
    let mut times = Vec::new();
    let reps: usize = std::env::var("UNIHAND_BENCH_REPS").ok().and_then(|v| v.parse().ok()).unwrap_or(3);
    for r in 0..reps + 1 {
        let st = Instant::now();
        let (loss, _) = model.training_loss(&batch, &t, &w, true);
        opt.step(&vs, &loss, &|_| 0.0);
        if r > 0 {
            times.push(st.elapsed().as_secs_f64());
        }
    }
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let peak = rulstm::machine::matmul_peak_gflops();
    println!("measured matmul peak (1024^3 f32): {peak:.1} GFLOP/s");
    let tr = times[times.len() / 2];
    let tr_flops = hmf::flops::training_step(&cfg, b as usize);
    println!("training step: {tr:.3} s (median of {}); {:.1} GFLOP counted -> {:.1} GFLOP/s ({:.0} % of peak)", times.len(), tr_flops / 1e9, tr_flops / tr / 1e9, 100.0 * tr_flops / tr / 1e9 / peak);
    let d = cfg.latent as i64;
    let noise = |_: Branch, _: usize| Tensor::randn([b, nf, d], f);
    let st = Instant::now();
    let _ = tch::no_grad(|| model.sample(&batch.past_waypoints, &batch.egomotion.narrow(1, 0, np), &batch.visual.narrow(1, 0, np), &noise));
    let full = st.elapsed().as_secs_f64();
    let visits = model.noise_draws(Branch::Hmf) - 1 + model.noise_draws(Branch::Emf) - 1;
    let (ev, hv) = (model.noise_draws(Branch::Emf) - 1, model.noise_draws(Branch::Hmf) - 1);
    let s_flops = hmf::flops::sampling_run(&cfg, b as usize, ev, hv);
    println!("full sampling run ({visits} denoiser visits: HMF gap {}, EMF gap {}): {full:.3} s = {:.4} s per visit on average; {:.1} GFLOP/s ({:.0} % of peak)", cfg.hmf_gap, cfg.emf_gap, full / visits as f64, s_flops / full / 1e9, 100.0 * s_flops / full / 1e9 / peak);
    let visit = hmf::flops::hmf_call(&cfg, b as f64);
    println!("one HMF visit counts {:.2} GFLOP", visit / 1e9);
    println!("peak memory (VmHWM): {:.2} GB", rulstm::machine::peak_rss_gb());
}
