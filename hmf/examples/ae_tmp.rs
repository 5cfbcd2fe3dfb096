use hmf::model::{UniHand, UniHandConfig};
use hmf::skill_worlds::{self, SkillWorldConfig};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};
fn main() {
    let w = SkillWorldConfig::default();
    let mut c = UniHandConfig { latent: 32, emf_layers: 1, hmf_layers: 1, d_state: 4, decoder_hidden: vec![32, 16], lr: 3e-3, ..UniHandConfig::quick(w.feat_dim) };
    c.targets = 3; c.loss.mse = std::env::args().nth(1).and_then(|v| v.parse().ok()).unwrap_or(1.0); c.loss.trajectory = std::env::args().nth(2).and_then(|v| v.parse().ok()).unwrap_or(1.0);
    let data = skill_worlds::joints(&w, 512, 1, true).batch;
    tch::manual_seed(1);
    let vs = VarStore::new(Device::Cpu);
    let m = UniHand::new(&vs.root(), &c);
    let mut opt = hmf::train::AdamW::new(3e-3);
    let n = data.past_waypoints.size()[0];
    for step in 0..600 {
        let idx = Tensor::randint(n, [64], (Kind::Int64, Device::Cpu));
        let b = hmf::train::select(&data, &idx);
        let fut = Tensor::cat(&[b.future_waypoints.shallow_clone(), b.future_valid.unsqueeze(-1)], -1);
        let wp = Tensor::cat(&[b.past_waypoints.shallow_clone(), fut], 1);
        let a = m.anchor(&b.past_waypoints);
        let hm = m.encode_hand(&b.visual, &wp, &a, &b.conditions);
        let dec = m.decode(&hm.narrow(1, 10, 4), &a);
        let ae = (dec - &b.future_waypoints).square().sum(Kind::Float) / 64.0;
        let t = Tensor::randint(1000, [64], (Kind::Int64, Device::Cpu));
        let (loss, _) = m.training_loss(&b, &t, &Tensor::ones([64], (Kind::Float, Device::Cpu)), true);
        opt.step(&vs, &loss, &|_| 0.0);
        if step % 100 == 0 { println!("step {step} loss {:.5} ae {:.5}", loss.double_value(&[]), ae.double_value(&[])); }
    }
}
