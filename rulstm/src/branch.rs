//! What the trainer trains: a single branch (optionally with a learned injection of added
//! features) or the MATT fusion of branches.

use crate::model::{RuLstm, RuLstmConfig, RuLstmFusion, Unroll};
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Device, Tensor};

/// A model that maps per-modality inputs [B, T, F_m] to logits of the steps `first_step..T`.
pub trait SequenceModel {
    fn logits(
        &self,
        inputs: &[Tensor],
        added: Option<&Tensor>,
        unroll: Unroll,
        first_step: usize,
        train: bool,
    ) -> Tensor;

    /// Where the parameters live; the trainer moves each batch here.
    fn device(&self) -> Device;

    /// A term added to the training loss (a prior on the model's own parameters); none by
    /// default.
    fn penalty(&self) -> Option<Tensor> {
        None
    }
}

/// How a branch's learned injection takes added features a [B, T, A] into its input
/// x [B, T, F]. Without one, added features are summed into the inputs by the caller
/// (x' = x + a, the paper's additive fusion). Every form stays additive in the branch input.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Injection {
    /// x + s a, a learned scalar `adapter.gain` initialised to 1 (A = F).
    Gain,
    /// x + W a + b, a learned linear map `adapter.weight` [F, A], `adapter.bias` [F]
    /// (PyTorch's default initialisation).
    Affine { from: usize },
    /// x + W a with `adapter.weight` initialised to diag(`scale`) (A = F) and no bias: the
    /// caller's scale sets how strong a enters the sum at the start; W is then learned.
    Matched { scale: Vec<f32> },
    /// x + W (s ⊙ a): a rescaled per channel by the fixed `scale` s (`adapter.scale`), then a
    /// learned map `adapter.weight` [F, A] initialised to 0 and no bias, so the branch starts as
    /// the branch without an injection and W grows only where the gradient says a helps.
    Gated { scale: Vec<f32> },
    /// The gated form with a ridge prior on its map: x + W (s ⊙ a), W from 0, and
    /// (`decay` / 2) ||W||² added to the training loss (SGD's weight decay `decay` on W alone),
    /// so W grows only where the gradient keeps pulling it against the shrinkage: latents that
    /// carry nothing leave the branch close to the plain one.
    Ridge { scale: Vec<f32>, decay: f64 },
    /// x + g (s ⊙ a): one learned scalar `adapter.gate` g, initialised to 0, on a rescaled per
    /// channel by the fixed `scale` s (`adapter.scale`). The branch starts as the plain one; g's
    /// gradient sums over every channel, so batch noise averages out where a W of A x F entries
    /// would drift.
    Gate { scale: Vec<f32> },
    /// x + g ⊙ (s ⊙ a) with one gate per sequence step (`adapter.gate` [steps, 1], from 0): the
    /// forecast may matter more at some anticipation times than at others; each gate still sums
    /// its gradient over every channel and clip.
    GateSteps { scale: Vec<f32>, steps: usize },
    /// x + g ⊙ (s ⊙ a) with one gate per feature channel (`adapter.gate` [F], from 0): a
    /// diagonal map, F parameters where `gated` has F x A.
    GateChannels { scale: Vec<f32> },
    /// x + (g + d) ⊙ (s ⊙ a): a shared scalar gate g (`adapter.gate`) plus one deviation per
    /// channel d (`adapter.gate_channels` [F]), all from 0. Under SGD the shared part moves with
    /// the gradient summed over channels, as `gate` does, and d lets channels differ; saved as the
    /// effective per-channel gate g + d (`adapter.gate` [F]).
    GateShared { scale: Vec<f32> },
    /// x + a + g (s ⊙ a): the paper's sum kept, plus `gate`'s learned scalar on a rescaled to
    /// the features' scale (`adapter.sum_gate`, from 0, named apart from `gate`'s so that an
    /// export says which sum it enters; `adapter.scale` fixed). The branch starts as
    /// x + a, so where the plain addition carries the latents it keeps them from the first
    /// epoch, and where they are quiet against the features the gate can still turn them up.
    AddGate { scale: Vec<f32> },
    /// x + a + g_t (s ⊙ a_t): `add-gate` with one gate per sequence step (`adapter.sum_gate`
    /// [steps, 1], each from 0), so the sum's late steps, where the features carry most of the
    /// answer, need not share the early steps' amplification.
    AddGateSteps { scale: Vec<f32>, steps: usize },
    /// x + a + γ_t (s ⊙ a_t) with fixed per-step gains γ (`adapter.sum_gate` [T, 1], not
    /// trained): `add-gate-steps`' sum with gains chosen before training (by the caller, on data
    /// apart from the fit part), so the branch cannot amplify a step the choice left at 0.
    AddFixedSteps { scale: Vec<f32>, gains: Vec<f32> },
    /// x + a + γ_t (a_t M): `add-fixed-steps` with a fixed map M [A, F] (`adapter.map`,
    /// row-major in `map`, `from` = A) in place of the per-channel scale, so the amplified
    /// latents can be written into other directions than the ones they share with x.
    AddFixedMap {
        from: usize,
        map: Vec<f32>,
        gains: Vec<f32>,
    },
}

#[derive(Debug)]
enum Injector {
    Gain(Tensor),
    Linear(nn::Linear),
    /// The learned map, the fixed per-channel scale applied before it and the ridge penalty's
    /// weight on the map (0: none).
    Gated(nn::Linear, Tensor, f64),
    /// The learned gate (a scalar, one per step [T, 1] or one per channel [F], broadcast over
    /// [B, T, F]), per-channel deviations added to it (`gate-shared`) and the fixed per-channel
    /// scale.
    Gate(Tensor, Option<Tensor>, Tensor),
    /// `add-gate`: the learned gate ([1], or [T, 1] per step) and the fixed per-channel scale,
    /// on top of x + a.
    AddGate(Tensor, Tensor),
    /// `add-fixed-map`: the fixed gains [T, 1] and the fixed map [A, F], on top of x + a.
    AddMap(Tensor, Tensor),
}

/// One RU-LSTM branch, with an optional learned injection of added features.
#[derive(Debug)]
pub struct Branch {
    pub net: RuLstm,
    injector: Option<Injector>,
    /// The probability that a training clip's whole injected term is left out (HM dropout);
    /// 0: never. Selection, validation and export always see the term.
    hm_dropout: f64,
}

impl Branch {
    /// The RU-LSTM's parameters are created first, so for a given torch seed a branch with an
    /// injection starts from the same RU-LSTM weights as one without.
    pub fn new(p: &nn::Path, cfg: &RuLstmConfig, injection: Option<&Injection>) -> Self {
        let net = RuLstm::new(p, cfg);
        let f = cfg.feat_in as i64;
        let injector = injection.map(|inj| match inj {
            // `var`, not `ones`: tch's `ones` makes an untrained buffer
            Injection::Gain => {
                Injector::Gain((p / "adapter").var("gain", &[1], nn::Init::Const(1.0)))
            }
            Injection::Affine { from } => Injector::Linear(nn::linear(
                p / "adapter",
                *from as i64,
                f,
                Default::default(),
            )),
            Injection::Matched { scale } => {
                let lin = nn::linear(
                    p / "adapter",
                    scale.len() as i64,
                    f,
                    nn::LinearConfig {
                        bias: false,
                        ..Default::default()
                    },
                );
                tch::no_grad(|| {
                    let mut ws = lin.ws.shallow_clone();
                    ws.copy_(&Tensor::from_slice(scale).diag(0).to_device(p.device()));
                });
                Injector::Linear(lin)
            }
            Injection::Gate { scale }
            | Injection::GateSteps { scale, .. }
            | Injection::GateChannels { scale }
            | Injection::GateShared { scale } => {
                let shape: Vec<i64> = match inj {
                    Injection::GateSteps { steps, .. } => vec![*steps as i64, 1],
                    Injection::GateChannels { .. } => vec![f],
                    _ => vec![1],
                };
                let channels = matches!(inj, Injection::GateShared { .. })
                    .then(|| (p / "adapter").var("gate_channels", &[f], nn::Init::Const(0.0)));
                Injector::Gate(
                    (p / "adapter").var("gate", &shape, nn::Init::Const(0.0)),
                    channels,
                    Tensor::from_slice(scale).to_device(p.device()),
                )
            }
            Injection::AddGate { scale } | Injection::AddGateSteps { scale, .. } => {
                let shape: Vec<i64> = match inj {
                    Injection::AddGateSteps { steps, .. } => vec![*steps as i64, 1],
                    _ => vec![1],
                };
                Injector::AddGate(
                    (p / "adapter").var("sum_gate", &shape, nn::Init::Const(0.0)),
                    Tensor::from_slice(scale).to_device(p.device()),
                )
            }
            Injection::AddFixedSteps { scale, gains } => {
                // a buffer, not a parameter: saved and loaded with the branch, never trained
                let g = (p / "adapter").zeros_no_train("sum_gate", &[gains.len() as i64, 1]);
                tch::no_grad(|| {
                    let mut g = g.shallow_clone();
                    g.copy_(
                        &Tensor::from_slice(gains)
                            .view([-1, 1])
                            .to_device(p.device()),
                    );
                });
                Injector::AddGate(g, Tensor::from_slice(scale).to_device(p.device()))
            }
            Injection::AddFixedMap { from, map, gains } => {
                // buffers, not parameters: saved and loaded with the branch, never trained
                let g = (p / "adapter").zeros_no_train("sum_gate", &[gains.len() as i64, 1]);
                let m = (p / "adapter").zeros_no_train("map", &[*from as i64, f]);
                tch::no_grad(|| {
                    let (mut g, mut m) = (g.shallow_clone(), m.shallow_clone());
                    g.copy_(
                        &Tensor::from_slice(gains)
                            .view([-1, 1])
                            .to_device(p.device()),
                    );
                    m.copy_(
                        &Tensor::from_slice(map)
                            .view([*from as i64, f])
                            .to_device(p.device()),
                    );
                });
                Injector::AddMap(g, m)
            }
            Injection::Gated { scale } | Injection::Ridge { scale, .. } => {
                let decay = match inj {
                    Injection::Ridge { decay, .. } => *decay,
                    _ => 0.0,
                };
                let lin = nn::linear(
                    p / "adapter",
                    scale.len() as i64,
                    f,
                    nn::LinearConfig {
                        ws_init: nn::Init::Const(0.0),
                        bias: false,
                        ..Default::default()
                    },
                );
                Injector::Gated(lin, Tensor::from_slice(scale).to_device(p.device()), decay)
            }
        });
        Branch {
            net,
            injector,
            hm_dropout: 0.0,
        }
    }

    /// HM dropout: in training each clip's injected term (the branch input minus x) is left
    /// out with probability `q`, the whole sequence at once, so the recogniser also learns to
    /// answer from the features alone; at evaluation every clip has it. Only an injecting
    /// branch has a term to leave out.
    pub fn with_hm_dropout(mut self, q: f64) -> Self {
        self.hm_dropout = q;
        self
    }

    /// The learned injection's parameters (`adapter.*`), for saving beside a run's features.
    pub fn injection_parameters(&self) -> Vec<(String, Tensor)> {
        match &self.injector {
            None => Vec::new(),
            Some(Injector::Gain(g)) => vec![("adapter.gain".into(), g.detach().copy())],
            Some(Injector::Linear(l)) => {
                let mut v = vec![("adapter.weight".into(), l.ws.detach().copy())];
                if let Some(b) = &l.bs {
                    v.push(("adapter.bias".into(), b.detach().copy()));
                }
                v
            }
            Some(Injector::Gate(g, d, scale)) => vec![
                ("adapter.gate".into(), gate(g, d.as_ref()).detach().copy()),
                ("adapter.scale".into(), scale.copy()),
            ],
            Some(Injector::AddGate(g, scale)) => vec![
                ("adapter.sum_gate".into(), g.detach().copy()),
                ("adapter.scale".into(), scale.copy()),
            ],
            Some(Injector::AddMap(g, m)) => vec![
                ("adapter.sum_gate".into(), g.detach().copy()),
                ("adapter.map".into(), m.detach().copy()),
            ],
            Some(Injector::Gated(l, scale, _)) => vec![
                ("adapter.weight".into(), l.ws.detach().copy()),
                ("adapter.scale".into(), scale.copy()),
            ],
        }
    }
}

/// The effective gate: g, or g + d with per-channel deviations.
fn gate(g: &Tensor, d: Option<&Tensor>) -> Tensor {
    match d {
        Some(d) => g + d,
        None => g.shallow_clone(),
    }
}

impl Branch {
    /// The branch input x' [B, T, F] for features x and added features a: the injection's sum,
    /// or x itself without one (the caller has formed x + a).
    pub fn input(&self, x: &Tensor, added: Option<&Tensor>) -> Tensor {
        match (&self.injector, added) {
            (Some(Injector::Gain(s)), Some(a)) => x + s * a,
            (Some(Injector::Linear(w)), Some(a)) => x + w.forward(a),
            (Some(Injector::Gated(w, scale, _)), Some(a)) => x + w.forward(&(a * scale)),
            // g is [1], [T, 1] or [F]: it broadcasts over [B, T, F]
            (Some(Injector::Gate(g, d, scale)), Some(a)) => x + gate(g, d.as_ref()) * (a * scale),
            // (x + a) first: at g = 0 the input is the paper's sum to the bit; g is [1] or [T, 1]
            (Some(Injector::AddGate(g, scale)), Some(a)) => x + a + g * (a * scale),
            (Some(Injector::AddMap(g, m)), Some(a)) => x + a + g * a.matmul(m),
            _ => x.shallow_clone(),
        }
    }
}

impl SequenceModel for Branch {
    fn logits(
        &self,
        inputs: &[Tensor],
        added: Option<&Tensor>,
        unroll: Unroll,
        first_step: usize,
        train: bool,
    ) -> Tensor {
        let x = &inputs[0];
        let mut input = self.input(x, added);
        if train && self.hm_dropout > 0.0 && added.is_some() && self.injector.is_some() {
            // one Bernoulli draw per clip [B, 1, 1]: the clip keeps its term or loses all of it
            let keep = Tensor::rand([x.size()[0], 1, 1], (x.kind(), x.device()))
                .ge(self.hm_dropout)
                .to_kind(x.kind());
            input = x + keep * (input - x);
        }
        self.net.forward(&input, unroll, first_step, train).logits
    }

    fn device(&self) -> Device {
        self.net.classifier.ws.device()
    }

    /// (λ / 2) ||W||² of a ridge injection.
    fn penalty(&self) -> Option<Tensor> {
        match &self.injector {
            Some(Injector::Gated(w, _, decay)) if *decay > 0.0 => {
                Some(w.ws.square().sum(tch::Kind::Float) * (0.5 * decay))
            }
            _ => None,
        }
    }
}

impl SequenceModel for RuLstmFusion {
    fn logits(
        &self,
        inputs: &[Tensor],
        _added: Option<&Tensor>,
        unroll: Unroll,
        first_step: usize,
        train: bool,
    ) -> Tensor {
        self.forward(inputs, unroll, first_step, train).logits
    }

    fn device(&self) -> Device {
        self.matt[0].ws.device()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    fn branch(injection: Option<&Injection>) -> (nn::VarStore, Branch) {
        let vs = nn::VarStore::new(Device::Cpu);
        let cfg = RuLstmConfig {
            feat_in: 3,
            hidden: 4,
            num_class: 5,
            dropout: 0.0,
        };
        // libtorch's generator is the process's: hold it so a test beside this one cannot draw
        // between the seed and the initialisation
        let _rng = common::rng::torch_rng();
        tch::manual_seed(7);
        let b = Branch::new(&vs.root(), &cfg, injection);
        (vs, b)
    }

    /// Standard normal draws, under the generator's lock: a draw beside another test's seeded
    /// initialisation would change that test's weights.
    fn randn(shape: impl Into<Vec<i64>>) -> Tensor {
        let shape: Vec<i64> = shape.into();
        let _rng = common::rng::torch_rng();
        Tensor::randn(shape.as_slice(), (Kind::Float, Device::Cpu))
    }

    /// The variable `name` of a store (a handle that shares its storage).
    fn variable(vs: &nn::VarStore, name: &str) -> Tensor {
        vs.variables()
            .into_iter()
            .find(|(n, _)| n == name)
            .map(|(_, t)| t)
            .expect(name)
    }

    #[test]
    fn injections_start_as_documented_and_keep_the_rulstm_initialisation() {
        let x = randn([2, 14, 3]);
        let a = randn([2, 14, 3]);
        let (_, plain) = branch(None);
        let run = |b: &Branch, inputs: &Tensor, added: Option<&Tensor>| {
            b.logits(&[inputs.shallow_clone()], added, Unroll::Repeat, 6, false)
        };
        let scale = vec![2.0f32, 0.5, -1.0];
        let cases: [(Injection, Tensor); 2] = [
            (Injection::Gain, &x + &a),
            (
                Injection::Matched {
                    scale: scale.clone(),
                },
                &x + &a * Tensor::from_slice(&scale),
            ),
        ];
        for (inj, summed) in cases {
            let (vs, b) = branch(Some(&inj));
            // the same RU-LSTM weights as the branch without an injection, for the same seed
            let diff = run(&b, &summed, None) - run(&plain, &summed, None);
            assert_eq!(diff.abs().max().double_value(&[]), 0.0, "{inj:?}");
            // at initialisation the branch adds a as documented
            let diff = run(&b, &x, Some(&a)) - run(&plain, &summed, None);
            assert!(diff.abs().max().double_value(&[]) < 1e-5, "{inj:?}");
            let names: Vec<String> = b
                .injection_parameters()
                .into_iter()
                .map(|(n, _)| n)
                .collect();
            let trained: Vec<String> = vs
                .variables()
                .into_iter()
                .filter(|(_, t)| t.requires_grad())
                .map(|(n, _)| n)
                .collect();
            assert!(
                names.iter().all(|n| trained.contains(n)),
                "{names:?} not all trained"
            );
        }
        // gated, ridge and gate start as the plain branch, name their parameters as saved, and
        // train the learned one
        let starts_plain = |inj: Injection, saved: [&str; 2]| {
            let (vs, b) = branch(Some(&inj));
            let diff = run(&b, &x, Some(&a)) - run(&plain, &x, None);
            assert_eq!(diff.abs().max().double_value(&[]), 0.0, "{inj:?}");
            let names: Vec<String> = b
                .injection_parameters()
                .into_iter()
                .map(|(n, _)| n)
                .collect();
            assert_eq!(names, saved);
            assert!(vs
                .variables()
                .iter()
                .any(|(n, t)| n == saved[0] && t.requires_grad()));
            (vs, b)
        };
        let scale = vec![2.0, 0.5, 1.0];
        let gated = Injection::Gated {
            scale: scale.clone(),
        };
        let (_, gated) = starts_plain(gated, ["adapter.weight", "adapter.scale"]);
        assert!(gated.penalty().is_none());
        let s = Tensor::from_slice(&scale);
        // the gates: one scalar, one per step, one per channel, a shared one (its deviations
        // at 0); each entry scales its own part of s ⊙ a
        let gates: [(Injection, Vec<i64>); 4] = [
            (
                Injection::Gate {
                    scale: scale.clone(),
                },
                vec![1],
            ),
            (
                Injection::GateSteps {
                    scale: scale.clone(),
                    steps: 14,
                },
                vec![14, 1],
            ),
            (
                Injection::GateChannels {
                    scale: scale.clone(),
                },
                vec![3],
            ),
            (
                Injection::GateShared {
                    scale: scale.clone(),
                },
                vec![1],
            ),
        ];
        for (inj, shape) in gates {
            let (vs, b) = starts_plain(inj.clone(), ["adapter.gate", "adapter.scale"]);
            let g = variable(&vs, "adapter.gate");
            assert_eq!(g.size(), shape, "{inj:?}");
            let values = randn(shape.clone());
            tch::no_grad(|| {
                g.shallow_clone().copy_(&values);
            });
            // the gate written out per (step, channel), independent of broadcasting
            let v = Vec::<f32>::try_from(values.flatten(0, -1)).expect("f32");
            let full: Vec<f32> = (0..14)
                .flat_map(|t| (0..3).map(move |c| (t, c)))
                .map(|(t, c)| match v.len() {
                    1 => v[0],
                    14 => v[t],
                    _ => v[c],
                })
                .collect();
            let full = Tensor::from_slice(&full).view([1, 14, 3]);
            let expected = &x + full * &a * &s;
            let diff = b.input(&x, Some(&a)) - expected;
            assert!(diff.abs().max().double_value(&[]) < 1e-6, "{inj:?}");
        }
        // gate-shared: the shared gate plus its per-channel deviations, saved as their sum
        let (vs, b) = branch(Some(&Injection::GateShared {
            scale: scale.clone(),
        }));
        tch::no_grad(|| {
            variable(&vs, "adapter.gate").copy_(&Tensor::from_slice(&[0.5f32]));
            variable(&vs, "adapter.gate_channels").copy_(&Tensor::from_slice(&[1.0f32, -0.5, 0.0]));
        });
        let effective = Tensor::from_slice(&[1.5f32, 0.0, 0.5]);
        let diff = b.input(&x, Some(&a)) - (&x + &effective * (&a * &s));
        assert!(diff.abs().max().double_value(&[]) < 1e-6);
        let saved = b.injection_parameters();
        assert_eq!(saved[0].0, "adapter.gate");
        assert_eq!(
            Vec::<f32>::try_from(&saved[0].1).expect("f32"),
            [1.5, 0.0, 0.5]
        );
        // add-gate starts as the paper's sum x + a to the bit and adds g (s ⊙ a) on top
        let (vs, b) = branch(Some(&Injection::AddGate {
            scale: scale.clone(),
        }));
        let diff = run(&b, &x, Some(&a)) - run(&plain, &(&x + &a), None);
        assert_eq!(diff.abs().max().double_value(&[]), 0.0);
        tch::no_grad(|| {
            variable(&vs, "adapter.sum_gate").copy_(&Tensor::from_slice(&[0.5f32]));
        });
        let diff = b.input(&x, Some(&a)) - (&x + &a + (&a * &s) * 0.5);
        assert!(diff.abs().max().double_value(&[]) < 1e-6);
        let names: Vec<String> = b
            .injection_parameters()
            .into_iter()
            .map(|(n, _)| n)
            .collect();
        assert_eq!(names, ["adapter.sum_gate", "adapter.scale"]);
        assert!(variable(&vs, "adapter.sum_gate").requires_grad());
        // add-gate-steps: the same start, one gate per sequence step
        let (vs, b) = branch(Some(&Injection::AddGateSteps {
            scale: scale.clone(),
            steps: 14,
        }));
        let diff = run(&b, &x, Some(&a)) - run(&plain, &(&x + &a), None);
        assert_eq!(diff.abs().max().double_value(&[]), 0.0);
        let g = variable(&vs, "adapter.sum_gate");
        assert_eq!(g.size(), [14, 1]);
        assert!(g.requires_grad());
        let per_step: Vec<f32> = (0..14).map(|t| t as f32 / 7.0 - 1.0).collect();
        tch::no_grad(|| {
            g.shallow_clone()
                .copy_(&Tensor::from_slice(&per_step).view([14, 1]));
        });
        for t in [0i64, 6, 13] {
            let step = |v: &Tensor| v.select(1, t);
            let expected = step(&x) + step(&a) + step(&a) * &s * f64::from(per_step[t as usize]);
            let diff = step(&b.input(&x, Some(&a))) - expected;
            assert!(diff.abs().max().double_value(&[]) < 1e-6, "step {t}");
        }
        // add-fixed-steps: the given gains, a buffer the optimiser never sees; all 0 is x + a
        let (vs, b) = branch(Some(&Injection::AddFixedSteps {
            scale: scale.clone(),
            gains: vec![0.0; 14],
        }));
        let diff = run(&b, &x, Some(&a)) - run(&plain, &(&x + &a), None);
        assert_eq!(diff.abs().max().double_value(&[]), 0.0);
        let (plain_vs, _) = branch(None);
        assert_eq!(
            vs.trainable_variables().len(),
            plain_vs.trainable_variables().len()
        );
        let (vs, b) = branch(Some(&Injection::AddFixedSteps {
            scale: scale.clone(),
            gains: per_step.clone(),
        }));
        let g = variable(&vs, "adapter.sum_gate");
        assert!(!g.requires_grad());
        for t in [0i64, 6, 13] {
            let step = |v: &Tensor| v.select(1, t);
            let expected = step(&x) + step(&a) + step(&a) * &s * f64::from(per_step[t as usize]);
            let diff = step(&b.input(&x, Some(&a))) - expected;
            assert!(diff.abs().max().double_value(&[]) < 1e-6, "step {t}");
        }
        let saved = b.injection_parameters();
        assert_eq!(saved[0].0, "adapter.sum_gate");
        assert_eq!(
            Vec::<f32>::try_from(saved[0].1.view([-1])).expect("f32"),
            per_step
        );
        // add-fixed-map: the same with a map in place of the scale; no parameter is trained
        let map: Vec<f32> = (0..9).map(|i| (i as f32 - 4.0) / 3.0).collect();
        let (vs, b) = branch(Some(&Injection::AddFixedMap {
            from: 3,
            map: map.clone(),
            gains: per_step.clone(),
        }));
        assert_eq!(
            vs.trainable_variables().len(),
            plain_vs.trainable_variables().len()
        );
        let m = Tensor::from_slice(&map).view([3, 3]);
        for t in [0i64, 6, 13] {
            let step = |v: &Tensor| v.select(1, t);
            let amplified = step(&a).matmul(&m) * f64::from(per_step[t as usize]);
            let diff = step(&b.input(&x, Some(&a))) - (step(&x) + step(&a) + amplified);
            assert!(diff.abs().max().double_value(&[]) < 1e-6, "step {t}");
        }
        let names: Vec<String> = b
            .injection_parameters()
            .into_iter()
            .map(|(n, _)| n)
            .collect();
        assert_eq!(names, ["adapter.sum_gate", "adapter.map"]);
        // ridge's penalty is (λ / 2) ||W||², whose gradient is SGD's weight decay λ W
        let ridge = Injection::Ridge { scale, decay: 0.1 };
        let (vs, ridge) = starts_plain(ridge, ["adapter.weight", "adapter.scale"]);
        let w = variable(&vs, "adapter.weight");
        tch::no_grad(|| {
            w.shallow_clone().copy_(&randn([3, 3]));
        });
        let penalty = ridge.penalty().expect("a ridge penalty");
        let expected = w.square().sum(Kind::Float).double_value(&[]) * 0.05;
        assert!((penalty.double_value(&[]) - expected).abs() < 1e-5);
        penalty.backward();
        let decay = w.grad() - &w * 0.1;
        assert!(decay.abs().max().double_value(&[]) < 1e-6);
        let (_, affine) = branch(Some(&Injection::Affine { from: 3 }));
        let names: Vec<String> = affine
            .injection_parameters()
            .into_iter()
            .map(|(n, _)| n)
            .collect();
        assert_eq!(names, ["adapter.weight", "adapter.bias"]);
    }

    #[test]
    fn hm_dropout_leaves_out_a_clips_whole_term_in_training_only() {
        let (b_clips, t) = (64, 14);
        let x = randn([b_clips, t, 3]);
        let a = randn([b_clips, t, 3]);
        let injection = Injection::AddFixedSteps {
            scale: vec![2.0, 0.5, -1.0],
            gains: vec![1.5; t as usize],
        };
        let (_, plain) = branch(None);
        let (_, full) = branch(Some(&injection));
        let (_, dropped) = branch(Some(&injection));
        let dropped = dropped.with_hm_dropout(0.5);
        let run = |b: &Branch, train: bool| {
            b.logits(&[x.shallow_clone()], Some(&a), Unroll::Repeat, 6, train)
        };
        // the net's own dropout is 0, so a training pass differs only by the HM dropout
        let without = plain.logits(&[x.shallow_clone()], None, Unroll::Repeat, 6, true);
        let with = run(&full, true);
        let max_diff = |u: &Tensor, v: &Tensor| (u - v).abs().max().double_value(&[]);
        assert_eq!(max_diff(&run(&dropped, false), &run(&full, false)), 0.0);
        let trained = {
            let _rng = common::rng::torch_rng();
            tch::manual_seed(3);
            run(&dropped, true)
        };
        let (mut kept, mut left_out) = (0, 0);
        for clip in 0..b_clips {
            let row = trained.get(clip);
            if max_diff(&row, &with.get(clip)) < 1e-5 {
                kept += 1;
            } else {
                assert!(max_diff(&row, &without.get(clip)) < 1e-5, "clip {clip}");
                left_out += 1;
            }
        }
        assert!(kept > 0 && left_out > 0, "{kept} kept, {left_out} left out");
        // q = 1 leaves every clip's term out: the plain branch on x
        let all_out = full.with_hm_dropout(1.0);
        assert!(max_diff(&run(&all_out, true), &without) < 1e-5);
    }
}
