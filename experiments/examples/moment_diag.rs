//! Diagnostic: ADE per window moment (anticipation step / early-recognition step) for holding
//! still, constant velocity, the MLP baseline and (optionally) a Uni-Hand checkpoint.
//! Also the autoencoder path (decode of the encoded true window) and, with DUMP=1, a few raw
//! windows at the 0.75 s step. GAP=g and RESPACED=1 override the checkpoint's sampling.
//! cargo run --release -p experiments --example moment_diag -- DATA [CHECKPOINT]
use experiments::data_root::DataRoot;
use hmf::dataset::Moment;
use std::collections::BTreeMap;
use tch::Tensor;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let root = DataRoot::open(&a[1]).expect("data root");
    let ckpt = a.get(2).map(|p| {
        hmf::train::open_checkpoint(std::path::Path::new(p), tch::Device::Cpu, |c| {
            if let Some(g) = std::env::var("GAP").ok().and_then(|v| v.parse().ok()) {
                c.hmf_gap = g;
            }
            c.ablation.respaced_sampling = std::env::var("RESPACED").is_ok();
        })
        .expect("checkpoint")
    });
    let cfg = ckpt
        .as_ref()
        .map(|(_, m)| m.cfg.clone())
        .unwrap_or_else(|| hmf::model::UniHandConfig::quick(root.rgb.dim()));
    let val = experiments::unihand_job::windows(&root, &root.annotations.validation, &cfg)
        .expect("val windows");
    let train = experiments::unihand_job::windows(&root, &root.annotations.training, &cfg)
        .expect("train windows");
    let sup_t = train.supervised();
    let mlp_idx: Vec<i64> = sup_t
        .iter()
        .copied()
        .step_by((sup_t.len() / 20000).max(1))
        .collect();
    let mlp = hmf::eval::MlpBaseline::train(&train, &mlp_idx, 10, 4, 256, 10, 0);
    {
        let ti: Vec<i64> = mlp_idx.iter().copied().take(3000).collect();
        let g = train
            .batch
            .future_waypoints
            .index_select(0, &Tensor::from_slice(&ti));
        let e = hmf::eval::errors(&mlp.predict(&train, &ti, 10), &g);
        let st = hmf::eval::errors(&hmf::eval::stationary(&train, &ti, 4), &g);
        println!(
            "train windows: mlp {:.4} stationary {:.4}",
            e.ade.mean, st.ade.mean
        );
    }
    let sup = val.supervised();
    let idx: Vec<i64> = sup
        .iter()
        .copied()
        .step_by((sup.len() / 4000).max(1))
        .collect();
    let gt = val
        .batch
        .future_waypoints
        .index_select(0, &Tensor::from_slice(&idx));
    let mut methods: Vec<(&str, Tensor)> = vec![
        ("stationary", hmf::eval::stationary(&val, &idx, 4)),
        ("cvh", hmf::eval::constant_velocity(&val, &idx, 4)),
        ("mlp", mlp.predict(&val, &idx, 10)),
    ];
    if let Some((_, m)) = &ckpt {
        methods.push(("unihand", hmf::forecast::forecast(m, &val, &idx, 0).0));
    }
    if let Some((_, m)) = &ckpt {
        // the autoencoder path: decode(encode(true window)) on the future tokens
        let b = val.select(&Tensor::from_slice(&idx));
        let fut3 = Tensor::cat(
            &[
                b.future_waypoints.shallow_clone(),
                b.future_valid.unsqueeze(-1),
            ],
            -1,
        );
        let wp3 = Tensor::cat(&[b.past_waypoints.shallow_clone(), fut3], 1);
        let anchor = m.anchor(&b.past_waypoints);
        let ae = tch::no_grad(|| {
            m.decode(
                &m.encode_hand(&b.visual, &wp3, &anchor, &b.conditions),
                &anchor,
            )
        })
        .narrow(1, 10, 4);
        let hm = tch::no_grad(|| m.encode_hand(&b.visual, &wp3, &anchor, &b.conditions));
        println!(
            "latent spread per channel (future tokens): {:.4}",
            f64::try_from(
                hm.narrow(1, 10, 4)
                    .std_dim(0, true, false)
                    .mean(tch::Kind::Float)
            )
            .unwrap()
        );
        methods.push(("autoenc", ae));
    }
    let errs: Vec<(&str, Vec<f64>)> = methods
        .iter()
        .map(|(n, p)| (*n, hmf::eval::per_window_errors(p, &gt).0))
        .collect();
    let mut by: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for (k, &w) in idx.iter().enumerate() {
        let m = match val.moments[w as usize] {
            Moment::Anticipation(s) => format!("A{:02} tau={:.2}", s, 3.5 - 0.25 * s as f64),
            Moment::EarlyRecognition(j) => format!("E{j}"),
        };
        by.entry(format!("{m} {:?}", val.keys[w as usize].side))
            .or_default()
            .push(k);
    }
    print!("{:<22} {:>5}", "moment", "n");
    for (n, _) in &errs {
        print!(" {n:>10}");
    }
    println!();
    for (m, ks) in &by {
        print!("{m:<22} {:>5}", ks.len());
        for (_, e) in &errs {
            print!(
                " {:>10.4}",
                ks.iter().map(|&k| e[k]).sum::<f64>() / ks.len() as f64
            );
        }
        println!();
    }
    if std::env::var("DUMP").is_ok() {
        for (k, &w) in idx.iter().enumerate() {
            if val.moments[w as usize] == Moment::Anticipation(11) && k % 7 == 0 {
                let p =
                    Vec::<f32>::try_from(val.batch.past_waypoints.get(w).flatten(0, -1)).unwrap();
                let f =
                    Vec::<f32>::try_from(val.batch.future_waypoints.get(w).flatten(0, -1)).unwrap();
                let e = Vec::<f32>::try_from(val.batch.egomotion.get(w).flatten(0, -1)).unwrap();
                println!(
                    "{:?} {:?}\n past {:?}\n fut {:?}\n ego tx {:?}",
                    val.keys[w as usize].side,
                    val.keys[w as usize].video,
                    p.chunks(3)
                        .map(|c| format!("{:.3},{:.3},{}", c[0], c[1], c[2]))
                        .collect::<Vec<_>>(),
                    f.chunks(2)
                        .map(|c| format!("{:.3},{:.3}", c[0], c[1]))
                        .collect::<Vec<_>>(),
                    e.chunks(9)
                        .map(|c| format!("{:.3},{:.3}", c[2], c[5]))
                        .collect::<Vec<_>>()
                );
            }
        }
    }
    print!("{:<22} {:>5}", "all", idx.len());
    for (_, e) in &errs {
        print!(" {:>10.4}", e.iter().sum::<f64>() / e.len() as f64);
    }
    println!();
}
