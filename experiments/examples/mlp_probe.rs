//! Diagnostic: how the MLP baseline's validation ADE grows with its training budget.
//! cargo run --release -p experiments --example mlp_probe -- DATA
use experiments::data_root::DataRoot;
use tch::Tensor;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let root = DataRoot::open(&a[1]).expect("data root");
    let cfg = hmf::model::UniHandConfig::quick(root.rgb.dim());
    let val = experiments::unihand_job::windows(&root, &root.annotations.validation, &cfg)
        .expect("windows");
    let train = experiments::unihand_job::windows(&root, &root.annotations.training, &cfg)
        .expect("windows");
    let ti = train.supervised();
    let vi: Vec<i64> = val.supervised().into_iter().step_by(5).collect();
    let gt = val
        .batch
        .future_waypoints
        .index_select(0, &Tensor::from_slice(&vi));
    println!(
        "stationary {:.4}",
        hmf::eval::errors(&hmf::eval::stationary(&val, &vi, 4), &gt)
            .ade
            .mean
    );
    for (n, epochs) in [
        (24_000usize, 3usize),
        (72_000, 1),
        (120_000, 3),
        (120_000, 10),
    ] {
        let idx: Vec<i64> = ti.iter().copied().step_by((ti.len() / n).max(1)).collect();
        let m = hmf::eval::MlpBaseline::train(&train, &idx, 10, 4, 256, epochs, 0);
        println!(
            "{} windows x {epochs} epochs (kept {}): ADE {:.4}",
            idx.len(),
            m.epochs_kept,
            hmf::eval::errors(&m.predict(&val, &vi, 10), &gt).ade.mean
        );
    }
}
