//! HM-cache build speed and memory; the code is `experiments::bench::cache`.
//! Run: `cargo bench -p experiments --bench cache`; CACHE_BENCH_CLIPS sets 1x (default 64),
//! CACHE_BENCH_PAPER=1 (or a list of clip counts, e.g. 1,2) adds the `paper` preset (about a
//! minute a clip on 2 cores, 32 clips a shard); CACHE_BENCH_PRECISION=f32,bf16 (default f32);
//! BENCH_DEVICE=cpu|cuda|cuda:N.

fn main() {
    common::machine::keep_freed_memory();
    let ws = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace")
        .to_path_buf();
    let base: usize = std::env::var("CACHE_BENCH_CLIPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(64);
    let paper = std::env::var("CACHE_BENCH_PAPER")
        .ok()
        .map(|v| v.split(',').filter_map(|x| x.parse().ok()).collect());
    let device = match common::device::bench_device() {
        Ok(d) => d,
        Err(e) => {
            eprintln!("BENCH_DEVICE: {e}");
            std::process::exit(2)
        }
    };
    let precisions: Result<Vec<common::precision::Precision>, _> =
        std::env::var("CACHE_BENCH_PRECISION")
            .unwrap_or_else(|_| "f32".into())
            .split(',')
            .map(str::parse)
            .collect();
    let precisions = match precisions {
        Ok(p) => p,
        Err(e) => {
            eprintln!("CACHE_BENCH_PRECISION: {e}");
            std::process::exit(2)
        }
    };
    experiments::bench::cache(
        std::path::Path::new(env!("CARGO_BIN_EXE_experiments")),
        &ws,
        base,
        paper,
        device,
        &precisions,
    );
}
