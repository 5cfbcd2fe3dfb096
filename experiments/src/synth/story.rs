//! The causal story of the synthetic world: what a kitchen, an action, the head, the hands and
//! the features are, as deterministic functions of time. Equations: `docs/synthetic_world.md`.

use super::config::StoryParams;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

pub const FPS: f64 = 30.0;

pub fn rng_for(seed: u64, parts: &[&[u8]]) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ common::hash::fnv1a_parts(parts))
}

fn gaussian_vec(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| StandardNormal.sample(rng)).collect()
}

fn smoothstep(u: f64) -> f64 {
    let u = u.clamp(0.0, 1.0);
    u * u * (3.0 - 2.0 * u)
}

fn lerp2(a: [f64; 2], b: [f64; 2], u: f64) -> [f64; 2] {
    [a[0] + (b[0] - a[0]) * u, a[1] + (b[1] - a[1]) * u]
}

/// A modality's generator: which share of an action embedding is verb, which noun.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Modality {
    Rgb,
    Flow,
    Obj,
}

impl Modality {
    pub const ALL: [Modality; 3] = [Modality::Rgb, Modality::Flow, Modality::Obj];
    pub fn name(&self) -> &'static str {
        match self {
            Modality::Rgb => "rgb",
            Modality::Flow => "flow",
            Modality::Obj => "obj",
        }
    }
    /// (verb weight, noun weight): appearance is mostly the object, motion mostly the verb,
    /// object detections only the object.
    fn weights(&self) -> (f32, f32) {
        match self {
            Modality::Rgb => (0.5, 1.0),
            Modality::Flow => (1.0, 0.4),
            Modality::Obj => (0.0, 1.0),
        }
    }
}

/// The world's fixed random parts: object layouts, embeddings, verb motion styles.
pub struct Universe {
    pub params: StoryParams,
    pub hand_signal: f64,
    pub seed: u64,
    /// Shared canonical location of each noun; kitchens displace it by `layout_jitter`.
    pub layouts: Vec<Vec<[f64; 2]>>,
    /// Per modality: verb and noun embeddings, scene vectors per kitchen.
    embed: Vec<ModalityEmbedding>,
    /// Per verb: lateral arc of the reach and (amplitude, frequency Hz, angle) of the manipulation.
    pub verb_arc: Vec<f64>,
    pub verb_wiggle: Vec<(f64, f64, f64)>,
    pub action_verb_noun: Vec<(usize, usize)>,
    pub dims: [usize; 3],
}

struct ModalityEmbedding {
    verbs: Vec<Vec<f32>>,
    nouns: Vec<Vec<f32>>,
    scenes: Vec<Vec<f32>>,
    noise: f32,
    weights: (f32, f32),
}

impl Universe {
    pub fn new(
        seed: u64,
        hand_signal: f64,
        params: StoryParams,
        kitchens: usize,
        verbs: usize,
        nouns: usize,
        action_verb_noun: Vec<(usize, usize)>,
        dims: [usize; 3],
    ) -> Self {
        let mut rng = rng_for(seed, &[b"universe"]);
        let canonical: Vec<[f64; 2]> = (0..nouns)
            .map(|_| [rng.gen_range(0.1..0.9), rng.gen_range(0.15..0.75)])
            .collect();
        let w = params.kitchen_place_share;
        let layouts = (0..kitchens)
            .map(|k| {
                // the kitchen's own places come from their own generator, so the shared draws
                // (and every world with w = 0) stay as they were
                let mut own = rng_for(seed, &[b"kitchen-places", &(k as u64).to_le_bytes()]);
                canonical
                    .iter()
                    .map(|c| {
                        let jx: f64 = StandardNormal.sample(&mut rng);
                        let jy: f64 = StandardNormal.sample(&mut rng);
                        let shared = [
                            c[0] + params.layout_jitter * jx,
                            c[1] + params.layout_jitter * jy,
                        ];
                        if w == 0.0 {
                            return shared;
                        }
                        let place = [own.gen_range(0.1..0.9), own.gen_range(0.15..0.75)];
                        lerp2(shared, place, w)
                    })
                    .collect()
            })
            .collect();
        let embed = Modality::ALL
            .iter()
            .zip(dims)
            .map(|(m, d)| ModalityEmbedding {
                verbs: (0..verbs).map(|_| gaussian_vec(&mut rng, d)).collect(),
                nouns: (0..nouns).map(|_| gaussian_vec(&mut rng, d)).collect(),
                scenes: (0..kitchens).map(|_| gaussian_vec(&mut rng, d)).collect(),
                noise: (params.feature_noise * (d as f64 / 64.0).sqrt()) as f32,
                weights: m.weights(),
            })
            .collect();
        let verb_arc = (0..verbs)
            .map(|_| rng.gen_range(-1.0..1.0) * params.verb_arc_max)
            .collect();
        let verb_wiggle = (0..verbs)
            .map(|_| {
                (
                    rng.gen_range(0.2..1.0) * params.verb_wiggle_max,
                    rng.gen_range(0.5..3.0),
                    rng.gen_range(0.0..std::f64::consts::PI),
                )
            })
            .collect();
        Universe {
            params,
            hand_signal,
            seed,
            layouts,
            embed,
            verb_arc,
            verb_wiggle,
            action_verb_noun,
            dims,
        }
    }
}

/// One action segment of a video, with the per-segment randomness of its performance.
#[derive(Debug, Clone)]
pub struct Performance {
    pub start_frame: u32,
    pub end_frame: u32,
    pub action: usize,
    pub verb: usize,
    pub noun: usize,
    /// The location the head and hand go to: S c_true + (1 - S) c_decoy (canonical coordinates).
    pub target: [f64; 2],
    pub right_hand: bool,
}

impl Performance {
    fn start(&self) -> f64 {
        self.start_frame as f64 / FPS
    }
    fn end(&self) -> f64 {
        self.end_frame as f64 / FPS
    }
}

/// A video: its kitchen and its segments sorted by start.
pub struct VideoStory {
    pub name: String,
    pub kitchen: usize,
    pub segments: Vec<Performance>,
    jitter: [(f64, f64, f64); 3],
}

/// True (noise-free) state at one instant.
#[derive(Debug, Clone, Copy)]
pub struct State {
    /// Head offset o(t): a canonical point c appears at image position c - o(t).
    pub head: [f64; 2],
    /// Hands in canonical coordinates (left, right).
    pub hands: [[f64; 2]; 2],
    pub contact: [bool; 2],
}

impl VideoStory {
    /// Builds a video from (start_frame, end_frame, action) rows; draws decoys and the acting hand.
    pub fn new(u: &Universe, name: &str, kitchen: usize, mut rows: Vec<(u32, u32, usize)>) -> Self {
        rows.sort_by_key(|r| (r.0, r.1));
        let mut rng = rng_for(u.seed, &[b"video", name.as_bytes()]);
        let nouns = u.layouts[kitchen].len();
        let s = u.hand_signal;
        let segments = rows
            .into_iter()
            .map(|(start_frame, end_frame, action)| {
                let (verb, noun) = u.action_verb_noun[action];
                let decoy = rng.gen_range(0..nouns);
                let (c, d) = (u.layouts[kitchen][noun], u.layouts[kitchen][decoy]);
                let right_hand = rng.gen_bool(u.params.right_hand_prob);
                Performance {
                    start_frame,
                    end_frame,
                    action,
                    verb,
                    noun,
                    target: lerp2(d, c, s),
                    right_hand,
                }
            })
            .collect();
        let mut j = || {
            (
                rng.gen_range(0.05..0.4),
                rng.gen_range(0.0..std::f64::consts::TAU),
                u.params.head_jitter,
            )
        };
        let jitter = [j(), j(), j()];
        VideoStory {
            name: name.to_string(),
            kitchen,
            segments,
            jitter,
        }
    }

    /// Index of the most recent segment started at or before t, and of the next one after t.
    fn around(&self, t: f64) -> (Option<usize>, Option<usize>) {
        let next = self.segments.partition_point(|p| p.start() <= t);
        (
            next.checked_sub(1),
            (next < self.segments.len()).then_some(next),
        )
    }

    fn head_target(&self, u: &Universe, p: &Performance) -> [f64; 2] {
        [
            u.params.head_gain * (p.target[0] - 0.5),
            u.params.head_gain * (p.target[1] - 0.5),
        ]
    }

    /// The true state at time t (s). With the `head_delay_s` control the head is the story's
    /// head of that much earlier (the hands stay at t).
    pub fn state(&self, u: &Universe, t: f64) -> State {
        let mut st = self.coupled_state(u, t);
        if u.params.head_delay_s != 0.0 {
            st.head = self.coupled_state(u, t - u.params.head_delay_s).head;
        }
        st
    }

    /// The state at time t with head and hands moving together, as the story tells it.
    fn coupled_state(&self, u: &Universe, t: f64) -> State {
        let prm = &u.params;
        let s = u.hand_signal;
        let rest = [prm.rest_left, prm.rest_right];
        let (cur, next) = self.around(t);
        // Base: holding the current action's target, or returning to neutral/rest after it.
        let mut head = [0.0, 0.0];
        let mut hands = rest;
        let mut contact = [false, false];
        if let Some(i) = cur {
            let p = &self.segments[i];
            let side = p.right_hand as usize;
            let (amp, freq, ang) = u.verb_wiggle[p.verb];
            let ret = if t <= p.end() {
                0.0
            } else {
                smoothstep((t - p.end()) / prm.return_s)
            };
            head = lerp2(self.head_target(u, p), [0.0, 0.0], ret);
            let w = s * amp * (std::f64::consts::TAU * freq * (t - p.start())).sin();
            let holding = [p.target[0] + w * ang.cos(), p.target[1] + w * ang.sin()];
            hands[side] = lerp2(holding, rest[side], ret);
            contact[side] = t <= p.end();
        }
        // Lead-in of the next action: the head turns first, then the hand reaches.
        if let Some(j) = next {
            let p = &self.segments[j];
            let tau = p.start() - t;
            if tau < prm.head_lead_s {
                let u_head =
                    smoothstep((prm.head_lead_s - tau) / (prm.head_lead_s - prm.head_settle_s));
                head = lerp2(head, self.head_target(u, p), u_head);
            }
            if tau < prm.hand_lead_s {
                let side = p.right_hand as usize;
                let prog = smoothstep((prm.hand_lead_s - tau) / prm.hand_lead_s);
                let from = hands[side];
                let mut pos = lerp2(from, p.target, prog);
                // verb-dependent bend of the path, perpendicular to the reach direction
                let (dx, dy) = (p.target[0] - from[0], p.target[1] - from[1]);
                let bend = s * u.verb_arc[p.verb] * (std::f64::consts::PI * prog).sin();
                let n = (dx * dx + dy * dy).sqrt().max(1e-9);
                pos[0] += -dy / n * bend;
                pos[1] += dx / n * bend;
                hands[side] = pos;
            }
        }
        for (f, phase, a) in self.jitter {
            head[0] += a * (std::f64::consts::TAU * f * t + phase).sin();
            head[1] += a * (std::f64::consts::TAU * f * 1.3 * t + phase * 0.7).cos();
        }
        State {
            head,
            hands,
            contact,
        }
    }

    /// The feature vector of a modality at a frame:
    /// x = a_s z_k + a_c sum_{i ongoing} b_i(t) E[a_i] + a_n exp(-tau/tau0) E[a_next] + sigma eps,
    /// b_i = 1, or the elapsed fraction of action i with `current_build_up`.
    pub fn feature(&self, u: &Universe, m: Modality, frame: u32) -> Vec<f32> {
        let e = &u.embed[m as usize];
        let prm = &u.params;
        let t = frame as f64 / FPS;
        let mut rng = rng_for(
            u.seed,
            &[
                b"feat",
                m.name().as_bytes(),
                self.name.as_bytes(),
                &frame.to_le_bytes(),
            ],
        );
        let mut x: Vec<f32> = (0..e.scenes[0].len())
            .map(|_| e.noise * rng.sample::<f32, _>(StandardNormal))
            .collect();
        let add = |x: &mut Vec<f32>, p: &Performance, w: f32| {
            let (wv, wn) = e.weights;
            for (k, xv) in x.iter_mut().enumerate() {
                *xv += w * (wv * e.verbs[p.verb][k] + wn * e.nouns[p.noun][k]);
            }
        };
        for (xv, z) in x.iter_mut().zip(&e.scenes[self.kitchen]) {
            *xv += prm.scene_scale as f32 * z;
        }
        let (cur, next) = self.around(t);
        if let Some(i) = cur {
            // every segment still running at t (real annotations overlap)
            for p in self.segments[..=i].iter().filter(|p| p.end() >= t) {
                let built = if prm.current_build_up {
                    ((t - p.start()) / (p.end() - p.start()).max(1e-9)).clamp(0.0, 1.0)
                } else {
                    1.0
                };
                add(&mut x, p, (prm.current_scale * built) as f32);
            }
        }
        if let Some(j) = next {
            let p = &self.segments[j];
            let tau = p.start() - t;
            add(
                &mut x,
                p,
                (prm.cue_scale * (-tau / prm.cue_tau_s).exp()) as f32,
            );
        }
        x
    }

    /// A noisy detection of one hand at a frame, or `None` when the detector misses it.
    pub fn detect(
        &self,
        u: &Universe,
        st: &State,
        side: usize,
        frame: u32,
    ) -> Option<(f64, f64, f64)> {
        let prm = &u.params;
        let mut rng = rng_for(
            u.seed,
            &[
                b"det",
                self.name.as_bytes(),
                &frame.to_le_bytes(),
                &[side as u8],
            ],
        );
        let x = st.hands[side][0] - st.head[0]
            + prm.detection_noise * rng.sample::<f64, _>(StandardNormal);
        let y = st.hands[side][1] - st.head[1]
            + prm.detection_noise * rng.sample::<f64, _>(StandardNormal);
        let score = rng.gen_range(prm.score_min..1.0);
        let missed = rng.gen_bool(prm.miss_prob);
        let visible = (-0.1..=1.1).contains(&x) && (-0.1..=1.1).contains(&y);
        (visible && !missed).then_some((x, y, score))
    }

    /// The estimated homography from `frame` into `ref_frame`: the true image shift
    /// o(frame) - o(ref) plus estimation noise on the translation terms.
    pub fn homography(&self, u: &Universe, frame: u32, ref_frame: u32) -> [f64; 9] {
        let (a, b) = (
            self.state(u, frame as f64 / FPS).head,
            self.state(u, ref_frame as f64 / FPS).head,
        );
        let mut rng = rng_for(
            u.seed,
            &[b"hom", self.name.as_bytes(), &frame.to_le_bytes()],
        );
        let n = u.params.homography_noise;
        let dx = a[0] - b[0] + n * rng.sample::<f64, _>(StandardNormal);
        let dy = a[1] - b[1] + n * rng.sample::<f64, _>(StandardNormal);
        [1.0, 0.0, dx, 0.0, 1.0, dy, 0.0, 0.0, 1.0]
    }
}

/// Zipf weights 1/(k+1)^s, normalised.
pub fn zipf_weights(n: usize, s: f64) -> Vec<f64> {
    let w: Vec<f64> = (0..n).map(|k| 1.0 / ((k + 1) as f64).powf(s)).collect();
    let z: f64 = w.iter().sum();
    w.into_iter().map(|v| v / z).collect()
}

#[cfg(test)]
mod tests {
    use crate::synth::{Preset, World, WorldConfig};

    #[test]
    fn the_independent_head_control_delays_only_the_head() {
        let coupled = World::synthetic(WorldConfig::preset(Preset::Tiny, 3, 1.0)).unwrap();
        let mut cfg = WorldConfig::preset(Preset::Tiny, 3, 1.0);
        cfg.story.head_delay_s = 20.0;
        let delayed = World::synthetic(cfg).unwrap();
        let (a, b) = (&coupled.videos[0], &delayed.videos[0]);
        let mut moved = 0;
        for k in 0..400 {
            let t = 0.1 * k as f64;
            let (now, then, ctl) = (
                a.state(&coupled.universe, t),
                a.state(&coupled.universe, t - 20.0),
                b.state(&delayed.universe, t),
            );
            assert_eq!(ctl.hands, now.hands, "hands at t = {t}");
            assert_eq!(ctl.contact, now.contact);
            assert_eq!(ctl.head, then.head, "head at t = {t}");
            moved += (ctl.head != now.head) as usize;
        }
        assert!(
            moved > 300,
            "the delayed head equals the coupled one at {} of 400 times",
            400 - moved
        );
        // the default leaves world.json as it was before the control existed
        assert!(!serde_json::to_string(&coupled.config)
            .unwrap()
            .contains("head_delay_s"));
        assert!(serde_json::to_string(&delayed.config)
            .unwrap()
            .contains("head_delay_s"));
    }

    #[test]
    fn the_gaze_family_centres_the_target_and_gives_kitchens_their_own_places() {
        use crate::synth::Family;
        let layout = World::synthetic(WorldConfig::preset(Preset::Tiny, 3, 1.0)).unwrap();
        let gaze =
            World::synthetic(WorldConfig::family(Preset::Tiny, Family::Gaze, 3, 1.0)).unwrap();
        // the acting hand's image position h - o at each action's start: the image centre in
        // gaze (up to head jitter and the verb's motion), spread over the image in layout
        let offsets = |w: &World| -> Vec<f64> {
            let mut d = Vec::new();
            for v in &w.videos {
                for p in &v.segments {
                    let st = v.state(&w.universe, p.start_frame as f64 / super::FPS);
                    let h = st.hands[p.right_hand as usize];
                    let img = [h[0] - st.head[0], h[1] - st.head[1]];
                    d.push(((img[0] - 0.5).powi(2) + (img[1] - 0.5).powi(2)).sqrt());
                }
            }
            d
        };
        let (lo, go) = (offsets(&layout), offsets(&gaze));
        let max = |v: &[f64]| v.iter().cloned().fold(0.0, f64::max);
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        assert!(
            max(&go) < 0.06,
            "gaze: a hand ends {} from the centre",
            max(&go)
        );
        assert!(
            mean(&lo) > 0.1,
            "layout: hands end {} from the centre on average",
            mean(&lo)
        );
        // a noun's place differs between the two kitchens by the jitter (layout) or by half
        // the kitchens' own places (gaze)
        let spread = |w: &World| {
            let l = &w.universe.layouts;
            mean(
                &(0..l[0].len())
                    .map(|n| {
                        ((l[0][n][0] - l[1][n][0]).powi(2) + (l[0][n][1] - l[1][n][1]).powi(2))
                            .sqrt()
                    })
                    .collect::<Vec<_>>(),
            )
        };
        assert!(
            spread(&gaze) > 2.0 * spread(&layout),
            "{} vs {}",
            spread(&gaze),
            spread(&layout)
        );
        // layout worlds keep their world.json (no family, no kitchen share written)
        let (lj, gj) = (
            serde_json::to_string(&layout.config).unwrap(),
            serde_json::to_string(&gaze.config).unwrap(),
        );
        assert!(
            !lj.contains("family") && !lj.contains("kitchen_place_share"),
            "{lj}"
        );
        assert!(
            gj.contains("\"family\":\"gaze\"") && gj.contains("kitchen_place_share"),
            "{gj}"
        );
    }

    #[test]
    fn the_buildup_family_lets_the_running_actions_evidence_grow() {
        use crate::synth::Family;
        // mean over segments of the rgb feature's projection on the running action's embedding
        // at 12.5 % and at 100 % of the action
        let evidence = |w: &World, u: f64| -> f64 {
            let e = &w.universe.embed[super::Modality::Rgb as usize];
            let (wv, wn) = e.weights;
            let mut sum = (0.0, 0usize);
            for v in &w.videos {
                for p in &v.segments {
                    let t = p.start() + u * (p.end() - p.start()) - 0.5 / super::FPS;
                    let x = v.feature(&w.universe, super::Modality::Rgb, (t * super::FPS) as u32);
                    sum.0 += x
                        .iter()
                        .enumerate()
                        .map(|(k, xk)| {
                            (xk * (wv * e.verbs[p.verb][k] + wn * e.nouns[p.noun][k])) as f64
                        })
                        .sum::<f64>();
                    sum.1 += 1;
                }
            }
            sum.0 / sum.1 as f64
        };
        let layout = World::synthetic(WorldConfig::preset(Preset::Tiny, 3, 1.0)).unwrap();
        let buildup =
            World::synthetic(WorldConfig::family(Preset::Tiny, Family::Buildup, 3, 1.0)).unwrap();
        let (le, ll) = (evidence(&layout, 0.125), evidence(&layout, 1.0));
        let (be, bl) = (evidence(&buildup, 0.125), evidence(&buildup, 1.0));
        assert!(
            ll < 1.5 * le && le < 1.5 * ll,
            "layout: {le} at 12.5 %, {ll} at 100 %"
        );
        assert!(bl > 3.0 * be, "buildup: {be} at 12.5 %, {bl} at 100 %");
        assert!(
            bl < ll,
            "buildup ends below layout's constant weight: {bl} vs {ll}"
        );
        // layout worlds do not write the new field
        assert!(!serde_json::to_string(&layout.config)
            .unwrap()
            .contains("current_build_up"));
    }
}
