//! Facts about the machine that benchmarks and run summaries report: peak memory and the
//! measured matmul peak.

/// This process's peak resident memory (VmHWM) in GB; 0 where /proc is not available.
pub fn peak_rss_gb() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<f64>().ok())
        .unwrap_or(0.0)
        / 1e6
}

/// The measured f32 matmul rate of `device` (1024^3 products, 10 repetitions), GFLOP/s.
pub fn matmul_peak_gflops(device: tch::Device) -> f64 {
    use std::time::Instant;
    use tch::{Kind, Tensor};
    let (x, y) = (
        Tensor::randn([1024, 1024], (Kind::Float, device)),
        Tensor::randn([1024, 1024], (Kind::Float, device)),
    );
    let _ = x.matmul(&y);
    crate::device::synchronize(device);
    let st = Instant::now();
    for _ in 0..10 {
        let _ = x.matmul(&y);
    }
    crate::device::synchronize(device);
    10.0 * 2.0 * 1024f64.powi(3) / st.elapsed().as_secs_f64() / 1e9
}
