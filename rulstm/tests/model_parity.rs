//! RU-LSTM forward, sequence completion, context, SGD steps and fusion against the reference's
//! outputs (`golden/rulstm/*.npz`); every size comes from the manifest.

use rulstm::model::{anticipation_loss, RuLstm, RuLstmConfig, RuLstmFusion, Unroll};
use rulstm::weights::load_into;
use std::collections::HashMap;
use tch::{nn, Device, Kind, Tensor};

fn npz(name: &str) -> HashMap<String, Tensor> {
    let p = testkit::golden_dir("rulstm").join(name);
    Tensor::read_npz(&p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .into_iter()
        .collect()
}

fn cfg_of(file: &str) -> (RuLstmConfig, serde_json::Value) {
    let m = testkit::golden_manifest("rulstm");
    let c = m[file]["config"].clone();
    let u = |k: &str| c[k].as_u64().unwrap() as usize;
    (
        RuLstmConfig {
            feat_in: u("feat_in"),
            hidden: u("hidden"),
            num_class: u("num_class"),
            dropout: c["dropout"].as_f64().unwrap(),
        },
        c,
    )
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size());
    (a - b).abs().max().double_value(&[])
}

fn load(vs: &mut nn::VarStore, t: &HashMap<String, Tensor>, prefix: &str) {
    let named: Vec<(String, Tensor)> = t
        .iter()
        .map(|(k, v)| (k.clone(), v.shallow_clone()))
        .collect();
    load_into(vs, &named, prefix, std::path::Path::new("golden")).unwrap();
}

#[test]
fn forward_context_and_sequence_completion_match_reference() {
    let (cfg, _) = cfg_of("rulstm_forward.npz");
    let g = npz("rulstm_forward.npz");
    let mut vs = nn::VarStore::new(Device::Cpu);
    let m = RuLstm::new(&vs.root(), &cfg);
    load(&mut vs, &g, "");
    let out = tch::no_grad(|| m.forward(&g["input"], Unroll::Repeat, 0, false));
    let d = max_diff(&out.logits, &g["logits"]);
    assert!(d < 1e-5, "logits differ by {d}");
    let d = max_diff(&out.context, &g["context"]);
    assert!(d < 1e-5, "context differs by {d}");
    let scp = tch::no_grad(|| m.forward(&g["input"], Unroll::SequenceCompletion, 0, false));
    let d = max_diff(&scp.logits, &g["logits_sequence_completion"]);
    assert!(d < 1e-5, "sequence-completion logits differ by {d}");
    // computing only the scored (anticipation) steps gives the same numbers for them
    let (_, train) = cfg_of("rulstm_train_steps.npz");
    let s_ant = train["S_ant"].as_u64().unwrap() as i64;
    let t = g["logits"].size()[1];
    let tail = tch::no_grad(|| m.forward(&g["input"], Unroll::Repeat, (t - s_ant) as usize, false));
    let d = max_diff(&tail.logits, &g["logits"].narrow(1, t - s_ant, s_ant));
    assert!(d < 1e-6, "tail logits differ by {d}");
}

#[test]
fn three_sgd_steps_match_reference() {
    let (cfg, c) = cfg_of("rulstm_train_steps.npz");
    let g = npz("rulstm_train_steps.npz");
    let (lr, mom) = (c["lr"].as_f64().unwrap(), c["momentum"].as_f64().unwrap());
    let s_ant = c["S_ant"].as_u64().unwrap() as i64;
    let steps = c["steps"].as_u64().unwrap() as i64;
    let mut vs = nn::VarStore::new(Device::Cpu);
    let m = RuLstm::new(&vs.root(), &cfg);
    let init: HashMap<String, Tensor> = g
        .iter()
        .filter_map(|(k, v)| {
            k.strip_prefix("init/")
                .map(|n| (n.to_string(), v.shallow_clone()))
        })
        .collect();
    load(&mut vs, &init, "");
    let mut opt = common::optim::Sgd::new(&vs, lr, mom);
    let want_loss = Vec::<f32>::try_from(&g["loss"]).unwrap();
    for s in 0..steps {
        let x = g["inputs"].get(s);
        let y = g["labels"].get(s);
        let out = m.forward(&x, Unroll::Repeat, 0, true);
        let t = out.logits.size()[1];
        let loss = anticipation_loss(&out.logits.narrow(1, t - s_ant, s_ant), &y);
        let l = loss.double_value(&[]);
        assert!(
            (l - want_loss[s as usize] as f64).abs() < 1e-5,
            "step {s}: loss {l} vs {}",
            want_loss[s as usize]
        );
        opt.step(&vs, &loss);
    }
    for (name, var) in vs.variables() {
        let want = &g[&format!("final/{name}")];
        let d = max_diff(&var, want);
        assert!(d < 1e-5, "{name} after {steps} steps differs by {d}");
    }
}

#[test]
fn fusion_matches_reference() {
    let m = testkit::golden_manifest("rulstm");
    let c = &m["fusion_forward.npz"]["config"];
    let g = npz("fusion_forward.npz");
    let (hidden, classes, dropout) = (
        c["hidden"].as_u64().unwrap() as usize,
        c["num_class"].as_u64().unwrap() as usize,
        c["dropout"].as_f64().unwrap(),
    );
    let cfgs: Vec<RuLstmConfig> = c["branch_feat_in"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| RuLstmConfig {
            feat_in: f.as_u64().unwrap() as usize,
            hidden,
            num_class: classes,
            dropout,
        })
        .collect();
    let mut vs = nn::VarStore::new(Device::Cpu);
    let f = RuLstmFusion::new(&vs.root(), &cfgs, dropout);
    load(&mut vs, &g, "");
    let inputs: Vec<Tensor> = (0..cfgs.len())
        .map(|i| g[&format!("input_{i}")].shallow_clone())
        .collect();
    let out = tch::no_grad(|| f.forward(&inputs, Unroll::Repeat, 0, false));
    for (got, want) in [
        (&out.logits, "fused_logits"),
        (&out.matt_logits, "matt_logits"),
        (&out.matt_weights, "matt_weights"),
    ] {
        let d = max_diff(got, &g[want]);
        assert!(d < 1e-5, "{want} differs by {d}");
    }
    for (i, bl) in out.branch_logits.iter().enumerate() {
        let d = max_diff(bl, &g[&format!("branch_{i}_logits")]);
        assert!(d < 1e-5, "branch {i} logits differ by {d}");
    }
    let _ = Kind::Float;
}
