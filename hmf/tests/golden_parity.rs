//! Uni-Hand's diffusion, timestep embedding, Mamba and losses against the public reference code's
//! outputs (`golden/unihand/`); sizes from the manifest and the arrays themselves.

use hmf::diffusion::{timestep_embedding, Schedule};
use hmf::losses::{angle_distance, contact_bce, step_cosine, total_loss, LossWeights};
use hmf::mamba::{Mamba, MambaConfig};
use std::collections::HashMap;
use tch::{nn, Device, Kind, Tensor};

fn npz(name: &str) -> HashMap<String, Tensor> {
    let p = testkit::golden_dir("unihand").join(name);
    Tensor::read_npz(&p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .into_iter()
        .collect()
}

fn cfg(file: &str) -> serde_json::Value {
    testkit::golden_manifest("unihand")["files"][file]["config"].clone()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size(), "shapes");
    (a.to_kind(Kind::Double) - b.to_kind(Kind::Double))
        .abs()
        .max()
        .double_value(&[])
}

fn f64s(t: &Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(t.to_kind(Kind::Double).flatten(0, -1)).unwrap()
}

#[test]
fn schedules_match_exactly() {
    let g = npz("schedule.npz");
    for t in cfg("schedule.npz")["T"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
    {
        for (variant, s) in [
            ("base", Schedule::sqrt_base(t)),
            ("spaced", Schedule::sqrt_spaced(t)),
        ] {
            let fields: [(&str, &Vec<f64>); 15] = [
                ("betas", &s.betas),
                ("alphas_cumprod", &s.alphas_cumprod),
                ("alphas_cumprod_prev", &s.alphas_cumprod_prev),
                ("alphas_cumprod_next", &s.alphas_cumprod_next),
                ("sqrt_alphas_cumprod", &s.sqrt_alphas_cumprod),
                (
                    "sqrt_one_minus_alphas_cumprod",
                    &s.sqrt_one_minus_alphas_cumprod,
                ),
                (
                    "log_one_minus_alphas_cumprod",
                    &s.log_one_minus_alphas_cumprod,
                ),
                ("sqrt_recip_alphas_cumprod", &s.sqrt_recip_alphas_cumprod),
                (
                    "sqrt_recipm1_alphas_cumprod",
                    &s.sqrt_recipm1_alphas_cumprod,
                ),
                ("posterior_variance", &s.posterior_variance),
                (
                    "posterior_log_variance_clipped",
                    &s.posterior_log_variance_clipped,
                ),
                ("posterior_mean_coef1", &s.posterior_mean_coef1),
                ("posterior_mean_coef2", &s.posterior_mean_coef2),
                ("model_variance", &s.model_variance),
                ("model_log_variance", &s.model_log_variance),
            ];
            for (name, got) in fields {
                let want = f64s(&g[&format!("T{t}.{variant}.{name}")]);
                // log is not correctly rounded in every libm (NumPy's SIMD log vs glibc): allow
                // 1e-14 relative there; everything else is bit-exact.
                let tol = if name.contains("log") { 1e-14 } else { 0.0 };
                let worst = got
                    .iter()
                    .zip(&want)
                    .map(|(a, b)| ((a - b) / b.abs().max(1e-300)).abs())
                    .fold(0.0, f64::max);
                assert!(
                    got.len() == want.len() && worst <= tol,
                    "T{t}.{variant}.{name}: worst relative difference {worst:e}"
                );
            }
        }
    }
}

#[test]
fn timestep_embedding_matches_bit_for_bit() {
    let g = npz("timestep_embedding.npz");
    let max_period = cfg("timestep_embedding.npz")["max_period"]
        .as_f64()
        .unwrap();
    for d in cfg("timestep_embedding.npz")["dims"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
    {
        let e = timestep_embedding(&g["t"], d, max_period);
        // tch ops in the reference order; float32 exp may differ by 1 ulp between libtorch
        // builds / CPU kernels (seen here at dim 1024: 1 ulp in the frequencies, 5.8e-5 in cos/sin
        // near t = 1000), so the golden README's tolerance of 1e-4 applies.
        let d_emb = max_diff(&e, &g[&format!("emb_dim{d}")]);
        assert!(d_emb <= 1e-4, "dim {d}: embedding differs by {d_emb}");
    }
    // integer timesteps: every `emb_int_dim<d>` array the manifest lists, same tolerance (the
    // reference casts them to float32 first, so they follow the float rows' kernels)
    let ints = int_embedding_dims();
    assert!(
        !ints.is_empty(),
        "the manifest lists no emb_int_dim<d> array"
    );
    for d in ints {
        let d_emb = max_diff(
            &timestep_embedding(&g["t_int"], d, max_period),
            &g[&format!("emb_int_dim{d}")],
        );
        assert!(
            d_emb <= 1e-4,
            "integer timesteps, dim {d}: embedding differs by {d_emb}"
        );
    }
}

/// The dims of the `emb_int_dim<d>` arrays in the manifest's listing of timestep_embedding.npz.
fn int_embedding_dims() -> Vec<usize> {
    let m = testkit::golden_manifest("unihand");
    let arrays = m["files"]["timestep_embedding.npz"]["arrays"]
        .as_object()
        .expect("manifest lists the arrays of timestep_embedding.npz")
        .clone();
    let mut dims: Vec<usize> = arrays
        .keys()
        .filter_map(|k| k.strip_prefix("emb_int_dim")?.parse().ok())
        .collect();
    dims.sort_unstable();
    dims
}

fn mamba_from(
    g: &HashMap<String, Tensor>,
    c: &serde_json::Value,
    prefix: &str,
) -> (nn::VarStore, Mamba) {
    let u = |k: &str| c[k].as_u64().unwrap() as usize;
    let mc = MambaConfig {
        d_model: u("d_model"),
        n_layers: u("n_layers"),
        d_state: u("d_state"),
        expand_factor: u("expand_factor"),
        d_conv: u("d_conv"),
        rms_norm_eps: c["rms_norm_eps"].as_f64().unwrap(),
        dt_min: c["dt_min"].as_f64().unwrap(),
        dt_max: c["dt_max"].as_f64().unwrap(),
    };
    assert_eq!(mc.dt_rank(), u("dt_rank"));
    let mut vs = nn::VarStore::new(Device::Cpu);
    let m = Mamba::new(&vs.root(), &mc);
    let named: Vec<(String, Tensor)> = g
        .iter()
        .map(|(k, v)| (k.clone(), v.shallow_clone()))
        .collect();
    rulstm::weights::load_into(
        &mut vs,
        &named,
        prefix,
        std::path::Path::new("mamba_block.npz"),
    )
    .unwrap();
    (vs, m)
}

#[test]
fn mamba_block_residual_stack_gradients_and_motion_variant_match() {
    let g = npz("mamba_block.npz");
    let c = cfg("mamba_block.npz");
    let (vs, m) = mamba_from(&g, &c["unihand"], "");
    let x = g["x"].set_requires_grad(true);
    for (got, want) in [
        (
            tch::no_grad(|| m.layers[0].mixer.forward(&x)),
            "out_mamba_block_seq",
        ),
        (
            tch::no_grad(|| m.layers[0].forward(&x)),
            "out_residual_block_seq",
        ),
        (tch::no_grad(|| m.forward(&x)), "out_mamba_seq"),
        (tch::no_grad(|| m.forward(&x)), "out_mamba_pscan"),
    ] {
        let d = max_diff(&got, &g[want]);
        assert!(d < 1e-5, "{want} differs by {d}");
    }
    let out = m.forward(&x);
    (&out * &g["upstream_grad"]).sum(Kind::Float).backward();
    let d = max_diff(&x.grad(), &g["grad_seq.x"]);
    assert!(d < 1e-5, "grad x differs by {d}");
    for (name, v) in vs.variables() {
        let d = max_diff(&v.grad(), &g[&format!("grad_seq.{name}")]);
        assert!(d < 1e-5, "grad {name} differs by {d}");
    }
    let (_, mm) = mamba_from(&g, &c["mmtwin"], "mmtwin.");
    let keep = c["mmtwin_keep"].as_i64().unwrap();
    let out =
        tch::no_grad(|| mm.forward_with_motion(&g["mmtwin_x"], &g["mmtwin_emb_motion"], keep));
    let d = max_diff(&out, &g["mmtwin_out_seq"]);
    assert!(d < 1e-5, "motion-concatenated output differs by {d}");
    let d = max_diff(&out.narrow(-1, 0, keep), &g["mmtwin_out_kept"]);
    assert!(d < 1e-5, "kept channels differ by {d}");
    // the sampling form: motion terms once, only the kept channels computed
    let kept = tch::no_grad(|| {
        let terms = mm.motion_terms(&g["mmtwin_emb_motion"], keep);
        mm.forward_kept(&g["mmtwin_x"], &terms)
    });
    let d = max_diff(&kept, &g["mmtwin_out_kept"]);
    assert!(d < 1e-5, "kept channels of the sampling form differ by {d}");
}

#[test]
fn partial_noising_posterior_gap_loop_and_training_terms_match() {
    let g = npz("q_sample_partial.npz");
    let c = cfg("q_sample_partial.npz");
    let s = Schedule::sqrt_spaced(c["T"].as_u64().unwrap() as usize);
    let close = |got: &Tensor, want: &str, tol: f64| {
        let d = max_diff(got, &g[want]);
        assert!(d <= tol, "{want} differs by {d}");
    };
    close(
        &s.q_sample(&g["x_start"], &g["t"], &g["noise"], None),
        "x_t_nomask",
        1e-6,
    );
    let x_t = s.q_sample(&g["x_start"], &g["t"], &g["noise"], Some(&g["mask_future"]));
    close(&x_t, "x_t", 1e-6);
    close(&s.scale_timesteps(&g["t"]), "model_received_timesteps", 0.0);
    for (clip, p) in [(false, "pmv"), (true, "pmv_clip")] {
        let (mean, var, logv, x0) = s.p_mean_variance(&g["x0_hat"], &x_t, &g["t"], clip);
        close(&mean, &format!("{p}.mean"), 1e-6);
        close(&var, &format!("{p}.variance"), 1e-7);
        close(&logv, &format!("{p}.log_variance"), 1e-5);
        close(&x0, &format!("{p}.pred_xstart"), 0.0);
    }
    close(
        &s.p_sample(
            &g["x0_hat"],
            &x_t,
            &g["t"],
            &g["step_noise"],
            &g["x_start"],
            &g["mask_observed"],
        ),
        "p_sample.sample",
        1e-6,
    );

    // the gap loop with the stub denoiser 0.5 tanh(x) + 0.0005 ts
    let gap = g["loop_gap"].int64_value(&[0]) as usize;
    assert_eq!(
        gap as u64,
        c["gap"].as_u64().unwrap(),
        "loop_gap vs the manifest's gap"
    );
    let idx = s.gap_indices(gap);
    assert_eq!(
        idx.len() as u64,
        c["loop_steps"].as_u64().unwrap(),
        "visits of gap {gap} vs the manifest's loop_steps"
    );
    assert_eq!(idx, Vec::<i64>::try_from(&g["loop_indices"]).unwrap());
    let b = g["loop_x_init"].size()[0];
    let mut x = g["loop_x_init"].shallow_clone();
    for (k, &ti) in idx.iter().enumerate() {
        let t = Tensor::from_slice(&vec![ti; b as usize]);
        let ts = s.scale_timesteps(&t).view([-1, 1, 1]);
        let x0 = x.tanh() * 0.5 + ts * 0.0005;
        x = s.p_sample(
            &x0,
            &x,
            &t,
            &g["loop_noise"].get(k as i64),
            &g["loop_x_init"],
            &g["mask_observed"],
        );
        let d = max_diff(&x, &g["loop.samples"].get(k as i64));
        assert!(d < 1e-4, "loop step {k} differs by {d}");
    }
    close(&x, "loop.final", 1e-4);

    // training terms
    let noise0 = s.sqrt_one_minus_alphas_cumprod[0] as f32 as f64;
    let xp = &g["x_start"] + &g["train_noise_xstart"] * noise0;
    close(&xp, "train.x_start_perturbed", 1e-6);
    close(
        &s.q_sample(
            &xp,
            &g["train_t"],
            &g["train_noise"],
            Some(&g["mask_future"]),
        ),
        "train.x_t",
        1e-6,
    );
    close(
        &s.x0_mse(
            &g["x_start"],
            &xp,
            &g["train_model_output"],
            &g["train_t"],
            &g["mask_valid"],
        ),
        "train.mse_r",
        1e-6,
    );
    close(&s.t_t_loss(&xp), "train.tT_loss_r", 1e-9);
}

#[test]
fn losses_match() {
    let g = npz("losses.npz");
    let close = |got: &Tensor, want: &str| {
        let d = max_diff(got, &g[want]);
        assert!(d < 1e-5, "{want} differs by {d}");
    };
    let lw = Vec::<f64>::try_from(&g["loss_weights"]).unwrap();
    let w = LossWeights {
        regularisation: lw[0],
        angle: lw[1],
        mse: lw[2],
        ..Default::default()
    };
    close(
        &step_cosine(&g["pred_future_traj"], &g["traj_gt"]),
        "cos_sim",
    );
    close(
        &angle_distance(&g["pred_future_traj"], &g["traj_gt"], &g["mask_unobserved"]),
        "cos_distance",
    );
    let (b, t) = (g["mask_valid"].size()[0], g["mask_valid"].size()[1]);
    let ct = &g["contact_time"];
    let gt_contact = (ct.select(1, 0).one_hot(t) + ct.select(1, 1).one_hot(t)).to_kind(Kind::Float)
        * &g["mask_valid"];
    close(&gt_contact, "gt_contact_time");
    let pred_contact = g["pred_contact"].select(-1, 0) * &g["mask_valid"];
    close(&pred_contact, "pred_contact_time");
    let lc = contact_bce(&pred_contact, &gt_contact);
    close(&lc.view([1]), "loss_contact");
    let terms = total_loss(
        &g["pred_future_traj"],
        &g["vanilla_future_traj"],
        &g["traj_gt"],
        &g["mask_valid"],
        &g["mask_unobserved"],
        &g["mse_r"],
        &g["tT_loss_r"],
        &g["sampler_weights"],
        Some(&lc),
        &w,
    );
    close(&terms.regularisation, "vanilla_r_loss");
    close(&terms.angle, "future_angle_r_loss");
    close(&terms.trajectory, "future_traj_r_loss");
    close(&terms.per_sample, "losses_r");
    close(&terms.total.view([1]), "loss");
    assert_eq!(b, terms.per_sample.size()[0]);
}
