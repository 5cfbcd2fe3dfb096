//! RU-LSTM throughput at the reference configuration; the code is `rulstm::bench`.
//! Run: `cargo bench -p rulstm --bench throughput` (env RULSTM_BENCH_REPS, default 3;
//! BENCH_DEVICE=cpu|cuda|cuda:N; RULSTM_BENCH_PRECISION=f32|bf16, default f32;
//! RULSTM_BENCH_PEER=FILE: the reference's times from `scripts/peers/rulstm_reference.py --json`).

fn main() {
    common::machine::keep_freed_memory();
    let reps: usize = std::env::var("RULSTM_BENCH_REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    let device = match common::device::bench_device() {
        Ok(d) => d.tch(),
        Err(e) => {
            eprintln!("BENCH_DEVICE: {e}");
            std::process::exit(2)
        }
    };
    let precision = match std::env::var("RULSTM_BENCH_PRECISION") {
        Err(_) => common::precision::Precision::F32,
        Ok(v) => match v.parse() {
            Ok(p) => p,
            Err(e) => {
                eprintln!("RULSTM_BENCH_PRECISION: {e}");
                std::process::exit(2)
            }
        },
    };
    let peer = common::peer::PeerFile::from_env_or_exit("RULSTM_BENCH_PEER");
    if let Err(e) = rulstm::bench::throughput(reps, device, precision, peer.as_ref()) {
        eprintln!("RULSTM_BENCH_PEER: {e}");
        std::process::exit(2)
    }
}
