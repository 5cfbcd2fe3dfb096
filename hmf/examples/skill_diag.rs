//! Trains a small Uni-Hand on one skill world and prints validation ADE next to the stationary
//! forecast, and the spread of the HM latents (how much they vary across windows compared to the
//! embedding noise sqrt(1 - alpha_bar_0) that training adds to them).
//!
//! cargo run --release -p hmf --example skill_diag -- WORLD [handsonly] [absolute]
//!     [respaced] [epochs=N] [lr=X] [mse=X] [traj=X] [gap=N] [n=N] [contactw=X]
//! WORLD: instruction | joints | obstacle | contact

use hmf::eval::{mean_ci, per_window_errors};
use hmf::model::{Conditions, DiffusionBranch, UniHand, UniHandConfig, WindowBatch};
#[path = "../tests/support/skill_worlds.rs"]
mod skill_worlds;
use hmf::voxel::VoxelConfig;
use skill_worlds::SkillWorldConfig;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let world = args
        .first()
        .cloned()
        .unwrap_or_else(|| "instruction".into());
    let flag = |f: &str| args.iter().any(|a| a == f);
    let val = |k: &str| {
        args.iter().find_map(|a| {
            a.strip_prefix(&format!("{k}="))
                .and_then(|v| v.parse::<f64>().ok())
        })
    };
    let w = SkillWorldConfig::default();
    let vox = VoxelConfig::quick();
    let mut c = UniHandConfig {
        latent: 32,
        emf_layers: 1,
        hmf_layers: 1,
        d_state: 4,
        decoder_hidden: vec![32, 16],
        hmf_gap: 333,
        dropout: 0.0,
        recipe: hmf::model::TrainingRecipe {
            lr: val("lr").unwrap_or(3e-3),
            epochs: val("epochs").unwrap_or(24.0) as usize,
            batch_size: 64,
            max_windows_per_epoch: None,
            ..UniHandConfig::quick(w.feat_dim).recipe
        },
        ..UniHandConfig::quick(w.feat_dim)
    };
    c.recipe.loss.mse = val("mse").unwrap_or(c.recipe.loss.mse);
    c.recipe.loss.trajectory = val("traj").unwrap_or(c.recipe.loss.trajectory);
    c.hmf_gap = val("gap").unwrap_or(333.0) as usize;
    c.ablation.respaced_sampling = flag("respaced");
    c.ablation.visual_input = !flag("handsonly");
    c.ablation.anchored_waypoints = !flag("absolute");
    let (train, valid): (WindowBatch, WindowBatch) = match world.as_str() {
        "instruction" => {
            c.text_dim = Some(w.text_dim);
            (
                skill_worlds::instruction(&w, 1536, 1).batch,
                skill_worlds::instruction(&w, 400, 2).batch,
            )
        }
        "joints" => {
            c.targets = w.joints.len();
            (
                skill_worlds::joints(&w, 512, 1, true).batch,
                skill_worlds::joints(&w, 150, 2, true).batch,
            )
        }
        "obstacle" => {
            c.coords = 3;
            c.egomotion_dim = 12;
            c.voxel = Some(vox.clone());
            (
                skill_worlds::obstacle(&w, &vox, 1536, 1).batch,
                skill_worlds::obstacle(&w, &vox, 400, 2).batch,
            )
        }
        "contact" => {
            c.contact = true;
            c.recipe.loss.contact = val("contactw").unwrap_or(200.0);
            let n = val("n").unwrap_or(1536.0) as usize;
            (
                skill_worlds::contact(&w, n, 1).batch,
                skill_worlds::contact(&w, 400, 2).batch,
            )
        }
        other => panic!("unknown world {other}"),
    };
    tch::manual_seed(11);
    let vs = VarStore::new(Device::Cpu);
    let m = UniHand::new(&vs.root(), &c);
    let t0 = std::time::Instant::now();
    let losses = hmf::train::fit(&m, &vs, &train, 11);
    let np = c.window.n_past as i64;
    let tr_ade = {
        let idx = Tensor::arange(400, (Kind::Int64, Device::Cpu));
        let t = train.select(&idx);
        let (n, nf, d) = (400, c.window.n_future as i64, c.latent as i64);
        tch::manual_seed(7);
        let draws: Vec<Vec<Tensor>> = [DiffusionBranch::Emf, DiffusionBranch::Hmf]
            .iter()
            .map(|&br| {
                (0..m.noise_draws(br))
                    .map(|_| Tensor::randn([n, nf, d], (Kind::Float, Device::Cpu)))
                    .collect()
            })
            .collect();
        let noise = |br: DiffusionBranch, k: usize| draws[br as usize][k].shallow_clone();
        let f = tch::no_grad(|| {
            m.sample_with(
                &t.past_waypoints,
                &t.egomotion.narrow(1, 0, np),
                &t.visual.narrow(1, 0, np),
                &t.conditions,
                &noise,
            )
        });
        mean_ci(&per_window_errors(&f.waypoints, &t.future_waypoints).0).mean
    };
    let (n, nf, d) = (
        valid.past_waypoints.size()[0],
        c.window.n_future as i64,
        c.latent as i64,
    );
    tch::manual_seed(7);
    let draws: Vec<Vec<Tensor>> = [DiffusionBranch::Emf, DiffusionBranch::Hmf]
        .iter()
        .map(|&br| {
            (0..m.noise_draws(br))
                .map(|_| Tensor::randn([n, nf, d], (Kind::Float, Device::Cpu)))
                .collect()
        })
        .collect();
    let noise = |br: DiffusionBranch, k: usize| draws[br as usize][k].shallow_clone();
    let f = tch::no_grad(|| {
        m.sample_with(
            &valid.past_waypoints,
            &valid.egomotion.narrow(1, 0, np),
            &valid.visual.narrow(1, 0, np),
            &valid.conditions,
            &noise,
        )
    });
    let ade = mean_ci(&per_window_errors(&f.waypoints, &valid.future_waypoints).0);
    let anchor = m
        .anchor(&valid.past_waypoints)
        .unsqueeze(1)
        .expand([-1, nf, -1], false);
    let stat = mean_ci(&per_window_errors(&anchor, &valid.future_waypoints).0);
    // spread of clean future latents across windows (encoder of the true future)
    let fut = Tensor::cat(
        &[
            valid.future_waypoints.shallow_clone(),
            valid.future_valid.unsqueeze(-1),
        ],
        -1,
    );
    let wp = Tensor::cat(&[valid.past_waypoints.shallow_clone(), fut], 1);
    let hm = tch::no_grad(|| {
        m.encode_hand(
            &valid.visual,
            &wp,
            &m.anchor(&valid.past_waypoints),
            &valid.conditions,
        )
    });
    let recon = tch::no_grad(|| m.decode(&hm.narrow(1, np, nf), &m.anchor(&valid.past_waypoints)));
    println!(
        "autoencoder (decode of the clean future latents): ADE {:.4}",
        mean_ci(&per_window_errors(&recon, &valid.future_waypoints).0).mean
    );
    let spread = hm
        .std_dim(0, true, false)
        .mean(Kind::Float)
        .double_value(&[]);
    let norm = hm
        .square()
        .sum_dim_intlist(-1, false, Kind::Float)
        .sqrt()
        .mean(Kind::Float)
        .double_value(&[]);
    let sigma0 = m.schedule.sqrt_one_minus_alphas_cumprod[0];
    let _ = Conditions::default();
    println!("{world} gap={} respaced={} anchored={} mse={} traj={} epochs={} lr={}: ADE {:.4} [{:.4}, {:.4}] (stationary {:.4}, training windows {:.4}); latent spread across windows {:.4} per channel, mean norm {:.3}, embedding noise {:.3}; final loss {:.3}; {:.0} s", c.hmf_gap, c.ablation.respaced_sampling, c.ablation.anchored_waypoints, c.recipe.loss.mse, c.recipe.loss.trajectory, c.recipe.epochs, c.recipe.lr, ade.mean, ade.lo, ade.hi, stat.mean, tr_ade, spread, norm, sigma0, losses.last().unwrap_or(&f64::NAN), t0.elapsed().as_secs_f64());
}
