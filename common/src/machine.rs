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

/// Makes glibc's malloc keep freed memory for reuse instead of returning it to the kernel.
///
/// By default every allocation above the mmap threshold (128 KB, rising to at most 32 MB) is a
/// fresh mapping, and every freed one is unmapped: each large tensor libtorch makes then costs a
/// page fault and a zeroed page per 4 KB. Measured with `perf` on a `paper` training step, the
/// kernel's page clearing and faults were over a quarter of the time. Served from the heap
/// (no mmap, no trimming), the same step is 1.5 times faster with identical values; peak memory
/// grows by about a tenth (README, "Measured performance"). Call it once at the start of a
/// process, before libtorch allocates; it does nothing where the C library is not glibc.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; it is called before other threads allocate.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 256 << 20);
    }
}

/// The measured f32 matmul rate of `device` (1024^3 products, 10 repetitions), GFLOP/s.
pub fn matmul_peak_gflops(device: tch::Device) -> f64 {
    matmul_rate_gflops(device, tch::Kind::Float, 1024)
}

/// The measured matmul rate of `n` x `n` x `n` products in `kind` on `device` (one warm-up, then
/// repetitions for at least 0.5 s), GFLOP/s: the peak that benchmarks quote per precision.
pub fn matmul_rate_gflops(device: tch::Device, kind: tch::Kind, n: i64) -> f64 {
    use std::time::Instant;
    use tch::Tensor;
    let (x, y) = (
        Tensor::randn([n, n], (kind, device)),
        Tensor::randn([n, n], (kind, device)),
    );
    let _ = x.matmul(&y);
    crate::device::synchronize(device);
    let st = Instant::now();
    let mut reps = 0u32;
    while reps < 3 || st.elapsed().as_secs_f64() < 0.5 {
        let _ = x.matmul(&y);
        crate::device::synchronize(device);
        reps += 1;
    }
    reps as f64 * 2.0 * (n as f64).powi(3) / st.elapsed().as_secs_f64() / 1e9
}

/// Whether the CPU reports bf16 matrix instructions (AVX512-BF16 or AMX-BF16), read from
/// /proc/cpuinfo's flags; false where that file is absent.
pub fn cpu_has_bf16() -> bool {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    info.lines()
        .find(|l| l.starts_with("flags"))
        .is_some_and(|l| {
            l.split_whitespace()
                .any(|f| f == "avx512_bf16" || f == "amx_bf16")
        })
}
