//! f32 and bf16 matmul rates on this CPU at a few sizes:
//! `cargo run --release -p common --example matmul_rates`.
fn main() {
    println!(
        "bf16 matrix instructions reported: {}",
        common::machine::cpu_has_bf16()
    );
    for n in [256, 512, 1024, 2048] {
        let f = common::machine::matmul_rate_gflops(tch::Device::Cpu, tch::Kind::Float, n);
        let b = common::machine::matmul_rate_gflops(tch::Device::Cpu, tch::Kind::BFloat16, n);
        println!(
            "{n:>5}^3: f32 {f:7.1} GFLOP/s, bf16 {b:7.1} GFLOP/s, ratio {:.2}",
            b / f
        );
    }
}
