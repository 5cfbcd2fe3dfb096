//! Time one Mamba block's forward + backward at a given width (the quick preset's EAM: 128),
//! and the selective scan's share of it. `cargo run --release -p hmf --example scan_cost [D B L N]`.
use hmf::mamba::{MambaBlock, MambaConfig};
use std::time::Instant;
use tch::{nn, Device, Kind, Tensor};

fn main() {
    common::machine::keep_freed_memory();
    let a: Vec<i64> = std::env::args()
        .skip(1)
        .map(|s| s.parse().expect("a number"))
        .collect();
    let (d, b, l, n) = (
        *a.first().unwrap_or(&128),
        *a.get(1).unwrap_or(&128),
        *a.get(2).unwrap_or(&14),
        *a.get(3).unwrap_or(&8),
    );
    tch::manual_seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let mut cfg = MambaConfig::new(d as usize, 1);
    cfg.d_state = n as usize;
    let block = MambaBlock::new(vs.root() / "m", &cfg);
    let x = Tensor::randn([b, l, d], (Kind::Float, Device::Cpu));
    let xs = Tensor::randn([b, l, 2 * d], (Kind::Float, Device::Cpu)).set_requires_grad(true);
    let time = |f: &dyn Fn()| {
        f();
        let t = Instant::now();
        for _ in 0..20 {
            f();
        }
        t.elapsed().as_secs_f64() / 20.0 * 1e3
    };
    if std::env::var("FUSED_ONLY").is_ok() {
        let xd = xs.detach();
        for _ in 0..200 {
            let _ = tch::no_grad(|| block.ssm(&xd));
        }
        return;
    }
    if std::env::var("SSM_ONLY").is_ok() {
        for _ in 0..200 {
            block.ssm(&xs).sum(Kind::Float).backward();
        }
        return;
    }
    let whole = time(&|| {
        for mut v in vs.trainable_variables() {
            v.zero_grad();
        }
        block.forward(&x).sum(Kind::Float).backward();
    });
    let scan = time(&|| {
        for mut v in vs.trainable_variables() {
            v.zero_grad();
        }
        block.ssm(&xs).sum(Kind::Float).backward();
    });
    let fwd = time(&|| {
        let _ = block.ssm(&xs);
    });
    let fused = time(&|| {
        let _ = tch::no_grad(|| block.ssm(&xs.detach()));
    });
    println!("fused forward (no grad): {fused:.2} ms");
    println!("D {d} B {b} L {l} N {n} threads {}: block fwd+bwd {whole:.2} ms, ssm fwd+bwd {scan:.2} ms, ssm fwd {fwd:.2} ms", tch::get_num_threads());
}
