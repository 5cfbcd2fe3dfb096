//! What bf16 products do to one Uni-Hand training step: the loss and every parameter's gradient
//! of a trained checkpoint on the same validation windows, timesteps and noise, at f32 and at
//! bf16 (`common::precision`). Prints the losses and, per parameter group, the cosine between
//! the two gradients and the bf16 gradient's norm relative to f32's.
//!
//! With EPOCHS, a fresh model of the checkpoint's config (same initialisation) also trains for
//! EPOCHS epochs on those windows at each precision (`hmf::train::fit`), and the mean loss of
//! each epoch is printed side by side.
//!
//! Run: `cargo run --release -p experiments --example precision_training -- DATA CHECKPOINT [WINDOWS [EPOCHS]]`
//! (DATA a data root, CHECKPOINT a trained Uni-Hand folder such as `.cache/unihand/quick-*`).

use common::precision::{with_precision, Precision};
use std::collections::BTreeMap;
use tch::{Kind, Tensor};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let usage = "usage: precision_training DATA CHECKPOINT [WINDOWS]";
    let data = std::path::PathBuf::from(args.next().ok_or(anyhow::anyhow!(usage))?);
    let ck = std::path::PathBuf::from(args.next().ok_or(anyhow::anyhow!(usage))?);
    let windows: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(128);
    let epochs: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(0);
    let root = experiments::data_root::DataRoot::open(&data)?;
    let w = experiments::visits_bench::evaluated_windows(&root, &ck, windows)
        .map_err(anyhow::Error::msg)?;
    let batch = w.set.batch.select(&Tensor::from_slice(&w.idx));
    let n = w.idx.len() as i64;
    let steps = w.model.cfg.diffusion_steps as i64;
    // timesteps spread over the schedule, the same at both precisions
    let t = Tensor::arange(n, (Kind::Int64, tch::Device::Cpu)) * (steps - 1) / (n - 1).max(1);
    let weights = Tensor::ones([n], (Kind::Float, tch::Device::Cpu));
    let step = |p: Precision| {
        for v in w.vs.trainable_variables() {
            let mut g = v.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
        let _rng = common::rng::torch_rng();
        tch::manual_seed(7);
        let (loss, per_sample) =
            with_precision(p, || w.model.training_loss(&batch, &t, &weights, false));
        loss.backward();
        let grads: BTreeMap<String, Tensor> =
            w.vs.variables()
                .into_iter()
                .map(|(name, v)| (name, v.grad().detach().copy()))
                .collect();
        (
            loss.double_value(&[]),
            per_sample.mean(Kind::Double).double_value(&[]),
            grads,
        )
    };
    let (l32, hm32, g32) = step(Precision::F32);
    let (l16, hm16, g16) = step(Precision::Bf16);
    println!(
        "{} windows, timesteps 0..{}: loss f32 {l32:.5}, bf16 {l16:.5} ({:+.2} %); HM per-sample loss f32 {hm32:.5}, bf16 {hm16:.5}",
        n,
        steps - 1,
        100.0 * (l16 - l32) / l32
    );
    // per group: the first two name parts (e.g. `hmf.eam`, `egomotion_encoder.0`)
    let mut groups: BTreeMap<String, (f64, f64, f64)> = BTreeMap::new();
    for (name, a) in &g32 {
        let b = &g16[name];
        let key = name.split('.').take(2).collect::<Vec<_>>().join(".");
        let e = groups.entry(key).or_default();
        e.0 += (a * b).sum(Kind::Double).double_value(&[]);
        e.1 += a.square().sum(Kind::Double).double_value(&[]);
        e.2 += b.square().sum(Kind::Double).double_value(&[]);
    }
    println!("| parameters | cosine(grad f32, grad bf16) | norm bf16 / f32 |\n|---|---|---|");
    for (k, (ab, aa, bb)) in groups {
        if aa == 0.0 {
            continue;
        }
        println!(
            "| {k} | {:.5} | {:.4} |",
            ab / (aa * bb).sqrt(),
            (bb / aa).sqrt()
        );
    }
    // the single parameters furthest from f32 (a group's cosine can hide a small one)
    let mut worst: Vec<(f64, &String)> = g32
        .iter()
        .filter_map(|(name, a)| {
            let b = &g16[name];
            let aa = a.square().sum(Kind::Double).double_value(&[]);
            let bb = b.square().sum(Kind::Double).double_value(&[]);
            let ab = (a * b).sum(Kind::Double).double_value(&[]);
            (aa > 0.0 && bb > 0.0).then(|| (ab / (aa * bb).sqrt(), name))
        })
        .collect();
    worst.sort_by(|x, y| x.0.total_cmp(&y.0));
    let lowest: Vec<String> = worst
        .iter()
        .take(6)
        .map(|(c, n)| format!("{n} {c:.5}"))
        .collect();
    println!("\nlowest cosines: {}", lowest.join(", "));
    if epochs > 0 {
        let mut cfg = w.model.cfg.clone();
        cfg.recipe.epochs = epochs;
        let curve = |p: Precision| {
            let vs = tch::nn::VarStore::new(tch::Device::Cpu);
            let model = {
                let _rng = common::rng::torch_rng();
                tch::manual_seed(0);
                hmf::model::UniHand::new(&vs.root(), &cfg)
            };
            with_precision(p, || hmf::train::fit(&model, &vs, &batch, 0))
        };
        let (a, b) = (curve(Precision::F32), curve(Precision::Bf16));
        println!("\n| epoch | mean loss f32 | mean loss bf16 |\n|---|---|---|");
        for (e, (x, y)) in a.iter().zip(&b).enumerate() {
            println!("| {} | {x:.4} | {y:.4} |", e + 1);
        }
    }
    Ok(())
}
