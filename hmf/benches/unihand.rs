//! Uni-Hand speed; the code is `hmf::bench`. Run: `cargo bench -p hmf --bench unihand`
//! (UNIHAND_BENCH_PRESET=quick|paper, UNIHAND_BENCH_REPS, UNIHAND_BENCH_DSTATE, UNIHAND_BENCH_BATCH,
//! UNIHAND_BENCH_GAP (the HMF gap of the full sampling run), UNIHAND_BENCH_PRECISION=f32|bf16,
//! BENCH_DEVICE=cpu|cuda|cuda:N).

use hmf::model::UniHandConfig;

fn main() {
    common::machine::keep_freed_memory();
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<usize>().ok());
    let preset = std::env::var("UNIHAND_BENCH_PRESET").unwrap_or_else(|_| "paper".into());
    let mut cfg = if preset == "quick" {
        UniHandConfig::quick(64)
    } else {
        UniHandConfig::paper(1024)
    };
    if let Some(s) = env("UNIHAND_BENCH_DSTATE") {
        cfg.d_state = s;
    }
    if let Some(g) = env("UNIHAND_BENCH_GAP") {
        cfg.hmf_gap = g;
    }
    if let Some(b) = env("UNIHAND_BENCH_BATCH") {
        cfg.recipe.batch_size = b;
    }
    let device = match common::device::bench_device() {
        Ok(d) => d.tch(),
        Err(e) => {
            eprintln!("BENCH_DEVICE: {e}");
            std::process::exit(2)
        }
    };
    let precision = match std::env::var("UNIHAND_BENCH_PRECISION") {
        Ok(p) => match p.parse() {
            Ok(p) => p,
            Err(e) => {
                eprintln!("UNIHAND_BENCH_PRECISION: {e}");
                std::process::exit(2)
            }
        },
        Err(_) => common::precision::Precision::F32,
    };
    let peer = common::peer::PeerFile::from_env_or_exit("UNIHAND_BENCH_PEER");
    if let Err(e) = hmf::bench::unihand(
        cfg,
        env("UNIHAND_BENCH_REPS").unwrap_or(3),
        device,
        precision,
        peer.as_ref(),
    ) {
        eprintln!("UNIHAND_BENCH_PEER: {e}");
        std::process::exit(2)
    }
}
