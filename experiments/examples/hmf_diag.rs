//! Diagnostic: per-future-step errors of a Uni-Hand checkpoint on validation windows.
//! cargo run --release -p experiments --example hmf_diag -- DATA CHECKPOINT [GAP] [RESPACED]
use experiments::data_root::DataRoot;
use tch::{Kind, Tensor};

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let root = DataRoot::open(&a[1]).unwrap();
    let gap: Option<usize> = a.get(3).and_then(|v| v.parse().ok());
    let resp = a.get(4).is_some();
    let (_vs, model) =
        hmf::train::open_checkpoint(std::path::Path::new(&a[2]), tch::Device::Cpu, |c| {
            if let Some(g) = gap {
                c.hmf_gap = g;
            }
            c.ablation.respaced_sampling = resp;
        })
        .unwrap();
    let set =
        experiments::unihand_job::windows(&root, &root.annotations.validation, &model.cfg).unwrap();
    let mut idx = set.supervised();
    idx.truncate(1500);
    let gt = set
        .batch
        .future_waypoints
        .index_select(0, &Tensor::from_slice(&idx));
    let past = set
        .batch
        .past_waypoints
        .index_select(0, &Tensor::from_slice(&idx));
    let (pred, _) = hmf::forecast::forecast(&model, &set, &idx, 0);
    let per_step = |p: &Tensor| {
        Vec::<f64>::try_from(
            (p - &gt)
                .square()
                .sum_dim_intlist(-1, false, Kind::Float)
                .sqrt()
                .mean_dim(0, false, Kind::Double),
        )
        .unwrap()
    };
    println!("unihand per future step: {:?}", per_step(&pred));
    let last = past
        .narrow(1, 9, 1)
        .narrow(2, 0, 2)
        .expand([-1, 4, 2], false);
    println!("hold last past point:    {:?}", per_step(&last));
    let cv = hmf::eval::constant_velocity(&set, &idx, 4);
    println!("constant velocity:       {:?}", per_step(&cv));
    // spread of predictions vs ground truth
    let sd = |t: &Tensor| f64::try_from(t.std_dim(0, true, false).mean(Kind::Float)).unwrap();
    println!(
        "sd over windows: pred {:.4}, gt {:.4}, pred - last {:.4}, gt - last {:.4}",
        sd(&pred),
        sd(&gt),
        sd(&(&pred - &last)),
        sd(&(&gt - &last))
    );
    println!(
        "first windows pred {:?}",
        Vec::<f32>::try_from(pred.narrow(0, 0, 2).flatten(0, -1)).unwrap()
    );
    println!(
        "first windows gt   {:?}",
        Vec::<f32>::try_from(gt.narrow(0, 0, 2).flatten(0, -1)).unwrap()
    );
    println!(
        "first windows last {:?}",
        Vec::<f32>::try_from(last.narrow(0, 0, 2).narrow(1, 0, 1).flatten(0, -1)).unwrap()
    );
}
