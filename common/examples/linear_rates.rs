//! f32 and bf16 rates of one linear layer at the paper preset's largest shape (896 tokens,
//! 2048 -> 8192), with and without the casts: `cargo run --release -p common --example linear_rates`.
use std::time::Instant;
use tch::{Kind, Tensor};

fn time(f: &dyn Fn() -> Tensor) -> f64 {
    let _ = f();
    let st = Instant::now();
    let mut n = 0;
    while n < 3 || st.elapsed().as_secs_f64() < 1.0 {
        let _ = f();
        n += 1;
    }
    st.elapsed().as_secs_f64() / n as f64
}

fn main() {
    let (m, k, o) = (896, 2048, 8192);
    let x = Tensor::randn([64, 14, k], (Kind::Float, tch::Device::Cpu));
    let w = Tensor::randn([o, k], (Kind::Float, tch::Device::Cpu));
    let (xb, wb) = (x.to_kind(Kind::BFloat16), w.to_kind(Kind::BFloat16));
    let wbt = wb.tr().contiguous();
    let flops = 2.0 * (m * k * o) as f64;
    let rate = |s: f64| flops / s / 1e9;
    let f32l = time(&|| x.linear(&w, None::<Tensor>));
    let bl = time(&|| xb.linear(&wb, None::<Tensor>));
    let bm = time(&|| xb.matmul(&wbt));
    let bmt = time(&|| xb.matmul(&wb.tr()));
    let bcast = time(&|| {
        x.to_kind(Kind::BFloat16)
            .linear(&w.to_kind(Kind::BFloat16), None::<Tensor>)
            .to_kind(Kind::Float)
    });
    let castw = time(&|| w.to_kind(Kind::BFloat16));
    println!(
        "f32 linear {:.1} ms ({:.0} GFLOP/s)",
        f32l * 1e3,
        rate(f32l)
    );
    println!(
        "bf16 linear, operands bf16 {:.1} ms ({:.0})",
        bl * 1e3,
        rate(bl)
    );
    println!(
        "bf16 matmul x @ W^T contiguous {:.1} ms ({:.0})",
        bm * 1e3,
        rate(bm)
    );
    println!(
        "bf16 matmul x @ W.tr() view {:.1} ms ({:.0})",
        bmt * 1e3,
        rate(bmt)
    );
    println!(
        "bf16 linear with casts {:.1} ms ({:.0})",
        bcast * 1e3,
        rate(bcast)
    );
    println!("cast of W to bf16 {:.1} ms", castw * 1e3);
}
