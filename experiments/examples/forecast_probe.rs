//! Diagnostic: Uni-Hand's forecast learning curve (docs/unihand.md, forecast training).
//! Trains in memory on every supervised training window and, every EVERY batches, prints on 2,000
//! validation windows: the sampled ADE (step rule, gap GAP, respaced unless PUBLIC_RULE=1), the
//! same with the past egomotion replaced by "no motion" (how much the forecast uses the head),
//! the one-shot x0 at t = T - 1 (`UniHand::forecast_x0`), its t = 0 visit, the t = 0 visit on the
//! true future latents, and the stationary floor. The one-shot columns condition the HMF on EMF's
//! x0 at T - 1; with SAMPLED=1 it trained on EMF's sampled forecast instead, so read them as a
//! diagnostic only. Starts from `quick`; every knob below overrides the preset's (unset = off):
//! EGO, DISP (input scales), FF (forecast fraction), VISITS=1, SAMPLED=1, ROLLOUT=1, LR, BATCH,
//! EPOCHS, EVERY, MSEW (x0-MSE weight), TRAJW, HANDS_ONLY=1, GAP (default 999).
//! The new `quick`: EGO=10 DISP=10 FF=1 VISITS=1 SAMPLED=1 ROLLOUT=1.
//! cargo run --release -p experiments --example forecast_probe -- DATA
use experiments::data_root::DataRoot;
use hmf::dataset::WindowSet;
use hmf::model::{UniHand, UniHandConfig, WindowBatch};
use rand::SeedableRng;
use tch::Tensor;

fn env<T: std::str::FromStr>(k: &str) -> Option<T> {
    std::env::var(k).ok().and_then(|v| v.parse().ok())
}

/// The set with every egomotion row replaced by the identity motion.
fn without_egomotion(set: &WindowSet) -> WindowSet {
    let e = set.batch.egomotion.zeros_like();
    for k in [0, 4, 8] {
        let _ = e.narrow(2, k, 1).fill_(1.0);
    }
    let b = &set.batch;
    WindowSet {
        keys: set.keys.clone(),
        segment_ids: set.segment_ids.clone(),
        moments: set.moments.clone(),
        usable: set.usable.clone(),
        batch: WindowBatch {
            past_waypoints: b.past_waypoints.shallow_clone(),
            egomotion: e,
            visual: b.visual.shallow_clone(),
            future_waypoints: b.future_waypoints.shallow_clone(),
            future_valid: b.future_valid.shallow_clone(),
            conditions: Default::default(),
        },
        stats: set.stats,
    }
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let root = DataRoot::open(&a[1]).expect("data root");
    let mut cfg = UniHandConfig::quick(root.rgb.dim());
    cfg.ablation.egomotion_scale = env("EGO");
    cfg.ablation.displacement_scale = env("DISP");
    cfg.ablation.forecast_fraction = env("FF").unwrap_or(0.0);
    cfg.recipe.lr = env("LR").unwrap_or(cfg.recipe.lr);
    cfg.recipe.batch_size = env("BATCH").unwrap_or(cfg.recipe.batch_size);
    cfg.recipe.loss.mse = env("MSEW").unwrap_or(cfg.recipe.loss.mse);
    cfg.recipe.loss.trajectory = env("TRAJW").unwrap_or(cfg.recipe.loss.trajectory);
    cfg.ablation.visual_input = std::env::var("HANDS_ONLY").is_err();
    cfg.ablation.sampled_motion = std::env::var("SAMPLED").is_ok();
    cfg.ablation.visit_training = std::env::var("VISITS").is_ok();
    cfg.ablation.rollout_training = std::env::var("ROLLOUT").is_ok();
    cfg.ablation.respaced_sampling = std::env::var("PUBLIC_RULE").is_err();
    cfg.hmf_gap = env("GAP").unwrap_or(999);
    let epochs: usize = env("EPOCHS").unwrap_or(1);
    let every: usize = env("EVERY").unwrap_or(200);
    eprintln!("{}", serde_json::to_string(&cfg).unwrap());
    let t0 = std::time::Instant::now();
    let train = experiments::unihand_job::windows(&root, &root.annotations.training, &cfg)
        .expect("train windows");
    let val = experiments::unihand_job::windows(&root, &root.annotations.validation, &cfg)
        .expect("val windows");
    let val_still = without_egomotion(&val);
    let sup = val.supervised();
    let idx: Vec<i64> = sup
        .iter()
        .copied()
        .step_by((sup.len() / 2000).max(1))
        .collect();
    let gt = val
        .batch
        .future_waypoints
        .index_select(0, &Tensor::from_slice(&idx));
    let floor = hmf::eval::errors(&hmf::eval::stationary(&val, &idx, 4), &gt)
        .ade
        .mean;
    let tr = train.supervised();
    eprintln!(
        "windows ready in {:.0} s: {} training, {} validation evaluated, stationary ADE {floor:.4}",
        t0.elapsed().as_secs_f64(),
        tr.len(),
        idx.len()
    );

    let vs = tch::nn::VarStore::new(tch::Device::Cpu);
    tch::manual_seed(0);
    let model = UniHand::new(&vs.root(), &cfg);
    let mut opt = common::optim::AdamW::new(cfg.recipe.lr);
    let mut sampler = hmf::diffusion::LossAwareSampler::new(cfg.diffusion_steps);
    let decay = |name: &str| {
        if UniHand::is_denoiser_param(name) {
            0.0
        } else {
            cfg.recipe.weight_decay
        }
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let eval = |seen: usize, loss: f64| {
        let ade = |set: &WindowSet| {
            hmf::eval::errors(&hmf::forecast::forecast(&model, set, &idx, 0).0, &gt).ade
        };
        let one_shot = |set: &WindowSet| {
            let b = set.select(&Tensor::from_slice(&idx));
            let (pe, pv) = (b.egomotion.narrow(1, 0, 10), b.visual.narrow(1, 0, 10));
            let c = Default::default();
            tch::no_grad(|| {
                let (wp, hm, em) = model.forecast_x0(&b.past_waypoints, &pe, &pv, &c);
                // the t = 0 visit on the one-shot x0; on the true future latents, with the true
                // and with the forecast future egomotion
                let refined = model
                    .denoise_future(&b.past_waypoints, &pe, &pv, &c, &hm, &em, 0)
                    .0;
                let fut3 = Tensor::cat(
                    &[
                        b.future_waypoints.shallow_clone(),
                        b.future_valid.unsqueeze(-1),
                    ],
                    -1,
                );
                let anchor = model.anchor(&b.past_waypoints);
                let hm_true = model
                    .encode_hand(
                        &b.visual,
                        &Tensor::cat(&[b.past_waypoints.shallow_clone(), fut3], 1),
                        &anchor,
                        &c,
                    )
                    .narrow(1, 10, 4);
                let em_true = model.encode_egomotion(&b.egomotion).narrow(1, 10, 4);
                let t0_true = model
                    .denoise_future(&b.past_waypoints, &pe, &pv, &c, &hm_true, &em_true, 0)
                    .0;
                let t0_true_hm = model
                    .denoise_future(&b.past_waypoints, &pe, &pv, &c, &hm_true, &em, 0)
                    .0;
                let e = |p: &Tensor| hmf::eval::errors(p, &gt).ade.mean;
                format!("one-shot {:.4}  its t=0 visit {:.4}  t=0 on truth {:.4} (forecast egomotion {:.4})", e(&wp), e(&refined), e(&t0_true), e(&t0_true_hm))
            })
        };
        let (u, s) = (ade(&val), ade(&val_still));
        println!("windows {seen:>7}  loss {loss:>8.4}  ADE {:.4} [{:.4}, {:.4}]  no-egomotion {:.4}  {}  stationary {floor:.4}  ({:.0} s)", u.mean, u.lo, u.hi, s.mean, one_shot(&val), t0.elapsed().as_secs_f64());
    };
    let (mut seen, mut run_loss, mut n) = (0usize, 0.0, 0usize);
    for epoch in 0..epochs {
        let mut order = tr.clone();
        rand::seq::SliceRandom::shuffle(
            order.as_mut_slice(),
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(epoch as u64),
        );
        for (bi, chunk) in order.chunks(cfg.recipe.batch_size).enumerate() {
            run_loss += hmf::train::train_step(
                &model,
                &vs,
                &mut opt,
                &mut sampler,
                &train.select(&Tensor::from_slice(chunk)),
                &mut rng,
                &decay,
            );
            n += 1;
            seen += chunk.len();
            if (bi + 1) % every == 0 {
                eval(seen, run_loss / n as f64);
                (run_loss, n) = (0.0, 0);
            }
        }
    }
    eval(seen, run_loss / n.max(1) as f64);
}
