//! One Mamba block's forward + backward and its selective scan's share, in the fused and the
//! tensor form side by side, at a given width (default: the quick preset's EAM, D 128, batch
//! 128, L 14, N 8). `cargo run --release -p hmf --example scan_cost [D B L N]`.
use hmf::mamba::{MambaBlock, MambaConfig};
use hmf::scan::{with_scan_form, ScanForm};
use std::time::Instant;
use tch::{nn, Device, Kind, Tensor};

fn main() {
    common::machine::keep_freed_memory();
    let a: Vec<i64> = std::env::args()
        .skip(1)
        .map(|s| s.parse().expect("sizes are whole numbers: D B L N"))
        .collect();
    let size = |i: usize, default: i64| *a.get(i).unwrap_or(&default);
    let (d, b, l, n) = (size(0, 128), size(1, 128), size(2, 14), size(3, 8));
    tch::manual_seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let mut cfg = MambaConfig::new(d as usize, 1);
    cfg.d_state = n as usize;
    let block = MambaBlock::new(vs.root() / "m", &cfg);
    let x = Tensor::randn([b, l, d], (Kind::Float, Device::Cpu));
    let xs = Tensor::randn([b, l, 2 * d], (Kind::Float, Device::Cpu)).set_requires_grad(true);
    let ms = |f: &dyn Fn()| {
        f();
        let t = Instant::now();
        for _ in 0..20 {
            f();
        }
        t.elapsed().as_secs_f64() / 20.0 * 1e3
    };
    let zero_grads = || {
        for mut v in vs.trainable_variables() {
            v.zero_grad();
        }
    };
    println!(
        "D {d}, batch {b}, L {l}, N {n}, {} threads",
        tch::get_num_threads()
    );
    for form in [ScanForm::Fused, ScanForm::Tensor] {
        with_scan_form(form, || {
            let block_ms = ms(&|| {
                zero_grads();
                block.forward(&x).sum(Kind::Float).backward();
            });
            let scan_ms = ms(&|| {
                zero_grads();
                block.ssm(&xs).sum(Kind::Float).backward();
            });
            let sampling_ms = ms(&|| {
                let _ = tch::no_grad(|| block.ssm(&xs.detach()));
            });
            println!("{form:>6}: block forward + backward {block_ms:.2} ms, scan forward + backward {scan_ms:.2} ms, scan forward without gradient {sampling_ms:.2} ms");
        });
    }
}
