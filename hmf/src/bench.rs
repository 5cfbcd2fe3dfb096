//! Uni-Hand speed: a training step, one HMF denoising visit and a full sampling run, at the
//! `paper` preset (batch 64, L = 14) or `quick`, with achieved GFLOP/s against the measured
//! matmul peak and peak memory. Run: `cargo bench -p hmf --bench unihand` or
//! `experiments bench unihand`. With MMTwin's times measured beside it
//! (`scripts/peers/mmtwin_step.py --json FILE`, then `experiments bench unihand --unihand-peer FILE` or
//! `UNIHAND_BENCH_PEER=FILE`) it prints the ratios to them.

use crate::model::{DiffusionBranch, UniHand, UniHandConfig, WindowBatch};
use common::peer::{PeerError, PeerFile};
use std::time::Instant;
use tch::{nn, Device, Kind, Tensor};

/// MMTwin's training step and full sampling run, read from its peer file.
struct MmtwinTimes {
    train_s: f64,
    sampling_run_s: f64,
    about: String,
}

fn mmtwin_times(
    peer: Option<&PeerFile>,
    cfg: &UniHandConfig,
) -> Result<Option<MmtwinTimes>, PeerError> {
    peer.map(|p| {
        p.check_sizes(&[
            ("batch", cfg.recipe.batch_size as u64),
            ("past", cfg.window.n_past as u64),
            ("future", cfg.window.n_future as u64),
            ("htp_gap", cfg.hmf_gap as u64),
        ])?;
        Ok(MmtwinTimes {
            train_s: p.seconds("train_s")?,
            sampling_run_s: p.seconds("sampling_run_s")?,
            about: format!("{}; {}", p.describe(), p.path().display()),
        })
    })
    .transpose()
}

/// Runs the benchmark for a preset (`paper`: features 1024, `quick`: 64) with `reps` timed
/// training steps after one warm-up, on `device`, with matrix products at `precision` (the peak
/// quoted is that precision's), and the ratios to `peer`'s (MMTwin's) times where given; prints
/// each result line and returns them.
pub fn unihand(
    cfg: UniHandConfig,
    reps: usize,
    device: Device,
    precision: common::precision::Precision,
    peer: Option<&PeerFile>,
) -> Result<Vec<String>, PeerError> {
    let peer = mmtwin_times(peer, &cfg)?;
    Ok(common::precision::with_precision(precision, || {
        unihand_at(cfg, reps, device, precision, peer.as_ref())
    }))
}

/// [`unihand`] with every selective scan in `form` (`tensor`: the pre-fusion baseline).
pub fn unihand_with_scan(
    cfg: UniHandConfig,
    reps: usize,
    device: Device,
    precision: common::precision::Precision,
    form: crate::scan::ScanForm,
    peer: Option<&PeerFile>,
) -> Result<Vec<String>, PeerError> {
    crate::scan::with_scan_form(form, || unihand(cfg, reps, device, precision, peer))
}

fn unihand_at(
    cfg: UniHandConfig,
    reps: usize,
    device: Device,
    precision: common::precision::Precision,
    peer: Option<&MmtwinTimes>,
) -> Vec<String> {
    use common::device::synchronize;
    let mut lines = Vec::new();
    macro_rules! say { ($($t:tt)*) => {{ let l = format!($($t)*); println!("{l}"); lines.push(l); }} }
    let preset = cfg.preset.clone();
    let feat = cfg.feat_dim;
    let b = cfg.recipe.batch_size as i64;
    let (np, nf, l) = (
        cfg.window.n_past as i64,
        cfg.window.n_future as i64,
        cfg.seq_len() as i64,
    );
    say!("preset {preset}: latent {}, EMF {} layers, HMF {} EAM layers (width {}), batch {b}, L {l}, threads {}, device {device:?}, precision {precision}, scan {}", cfg.latent, cfg.emf_layers, cfg.hmf_layers, cfg.eam_width(), tch::get_num_threads(), crate::scan::scan_form());
    tch::manual_seed(0);
    let vs = nn::VarStore::new(device);
    let model = UniHand::new(&vs.root(), &cfg);
    let f = (Kind::Float, device);
    let batch = WindowBatch {
        past_waypoints: Tensor::rand([b, np, 3], f),
        egomotion: Tensor::randn([b, l, 9], f) * 0.01,
        visual: Tensor::randn([b, l, feat as i64], f),
        future_waypoints: Tensor::rand([b, nf, 2], f),
        future_valid: Tensor::ones([b, nf], f),
        conditions: Default::default(),
    };
    let mut opt = common::optim::AdamW::new(cfg.recipe.lr);
    let t = Tensor::randint(1000, [b], (Kind::Int64, device));
    let w = Tensor::ones([b], f);
    let mut times = Vec::new();
    // one warm-up, then at least one timed step
    for r in 0..reps.max(1) + 1 {
        let st = Instant::now();
        let (loss, _) = model.training_loss(&batch, &t, &w, true);
        opt.step(&vs, &loss, &|_| 0.0);
        synchronize(device);
        if r > 0 {
            times.push(st.elapsed().as_secs_f64());
        }
    }
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let peak = common::machine::matmul_rate_gflops(device, precision.operand_kind(), 1024);
    say!("measured matmul peak (1024^3 {precision}): {peak:.1} GFLOP/s");
    let tr = times[times.len() / 2];
    let tr_flops = crate::flops::training_step(&cfg, b as usize);
    say!("training step: {tr:.3} s (median of {}); {:.1} GFLOP counted -> {:.1} GFLOP/s ({:.0} % of peak)", times.len(), tr_flops / 1e9, tr_flops / tr / 1e9, 100.0 * tr_flops / tr / 1e9 / peak);
    let d = cfg.latent as i64;
    let noise = |_: DiffusionBranch, _: usize| Tensor::randn([b, nf, d], f);
    let st = Instant::now();
    let _ = tch::no_grad(|| {
        model.sample(
            &batch.past_waypoints,
            &batch.egomotion.narrow(1, 0, np),
            &batch.visual.narrow(1, 0, np),
            &noise,
        )
    });
    synchronize(device);
    let full = st.elapsed().as_secs_f64();
    let visits =
        model.noise_draws(DiffusionBranch::Hmf) - 1 + model.noise_draws(DiffusionBranch::Emf) - 1;
    let (ev, hv) = (
        model.noise_draws(DiffusionBranch::Emf) - 1,
        model.noise_draws(DiffusionBranch::Hmf) - 1,
    );
    let s_flops = crate::flops::sampling_run(&cfg, b as usize, ev, hv);
    say!("full sampling run ({visits} denoiser visits: HMF gap {}, EMF gap {}): {full:.3} s = {:.4} s per visit on average; {:.1} GFLOP/s ({:.0} % of peak)", cfg.hmf_gap, cfg.emf_gap, full / visits as f64, s_flops / full / 1e9, 100.0 * s_flops / full / 1e9 / peak);
    let visit = crate::flops::hmf_call(&cfg, b as f64);
    say!("one HMF visit counts {:.2} GFLOP", visit / 1e9);
    if let Some(p) = peer {
        say!(
            "MMTwin measured beside this run at the same batch, window and HMF gap ({}): training step {:.3} s -> {:.2}x; full sampling run {:.3} s -> {:.2}x",
            p.about,
            p.train_s,
            p.train_s / tr,
            p.sampling_run_s,
            p.sampling_run_s / full
        );
    }
    say!(
        "peak memory (VmHWM): {:.2} GB",
        common::machine::peak_rss_gb()
    );
    lines
}
