//! RU-LSTM throughput at the reference configuration; the code is `rulstm::bench`.
//! Run: `cargo bench -p rulstm --bench throughput` (env RULSTM_BENCH_REPS, default 3).

fn main() {
    let reps: usize = std::env::var("RULSTM_BENCH_REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    rulstm::bench::throughput(reps);
}
