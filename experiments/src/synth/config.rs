//! Configuration of the synthetic world: presets and the fixed story parameters.
//!
//! The story parameters below were fixed when the world was written (foundation issue) and are
//! not tuned to make any result look better; a change needs a stated reason in
//! `docs/synthetic_world.md`.

use serde::{Deserialize, Serialize};

/// Size presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Seconds to generate; for tests.
    Tiny,
    /// The main job's default world.
    Small,
    /// The real EK55 split CSVs, with synthesised features and tracks for the real segment timings.
    Ek55,
}

/// World families: stories that put the next action's identity in different places.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Family {
    /// The target's identity is its image position: the head turns part of the way (gain 0.6),
    /// so the hand ends where the object appears; objects share one layout across kitchens; the
    /// features carry a clear cue of the next action.
    #[default]
    Layout,
    /// The head turns to centre the next target before the hand moves (gain 1), so every hand
    /// ends near the image centre and the target's identity lives in the egomotion and in the
    /// hand's path on the canvas; each noun's place is half shared, half specific to the
    /// kitchen; the rgb cue of the next action is weak and the feature noise dominates.
    Gaze,
    /// `layout`, but the running action's visual evidence builds up during the action (its
    /// weight grows linearly from 0 at the start to `BUILDUP_CURRENT_SCALE` at the end), so early
    /// recognition is hard at 12.5 % observed and recognition stays off the ceiling.
    Buildup,
}

impl Family {
    pub fn name(self) -> &'static str {
        match self {
            Family::Layout => "layout",
            Family::Gaze => "gaze",
            Family::Buildup => "buildup",
        }
    }

    /// The story of the family: `Layout` is the default story, `Gaze` changes the head gain,
    /// the kitchens' share of each place, the cue and the noise (`docs/synthetic_world.md`).
    pub fn story(self) -> StoryParams {
        match self {
            Family::Layout => StoryParams::default(),
            Family::Gaze => StoryParams {
                head_gain: 1.0,
                kitchen_place_share: 0.5,
                cue_scale: GAZE_CUE_SCALE,
                feature_noise: GAZE_FEATURE_NOISE,
                ..StoryParams::default()
            },
            Family::Buildup => StoryParams {
                current_build_up: true,
                current_scale: BUILDUP_CURRENT_SCALE,
                ..StoryParams::default()
            },
        }
    }
}

/// The `gaze` family's cue of the next action and feature noise, fixed once by the calibration
/// in `docs/synthetic_world.md` (features-only probe within 3 points of the class prior).
pub const GAZE_CUE_SCALE: f64 = 0.2;
pub const GAZE_FEATURE_NOISE: f64 = 2.0;

/// The `buildup` family's weight of the running action at its end, fixed once by the
/// calibration in `docs/synthetic_world.md` (features-only probes at the observed fractions).
pub const BUILDUP_CURRENT_SCALE: f64 = 0.375;

fn is_layout(f: &Family) -> bool {
    *f == Family::Layout
}

/// The causal story's parameters (see `docs/synthetic_world.md` for the equations).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct StoryParams {
    /// Std of a kitchen's per-noun displacement of the shared object layout (normalised image units).
    pub layout_jitter: f64,
    /// Share of each noun's place that is specific to the kitchen: the place is
    /// (1 - w) (shared place + jitter) + w r_{k,n}, r_{k,n} drawn per kitchen. 0 (the default)
    /// shares the layout.
    #[serde(skip_serializing_if = "is_zero")]
    pub kitchen_place_share: f64,
    /// Head offset per unit of target offset from the image centre: o* = g (c* - 0.5).
    pub head_gain: f64,
    /// The head starts turning toward the target this long before the action start (s).
    pub head_lead_s: f64,
    /// The head has finished turning this long before the start (s).
    pub head_settle_s: f64,
    /// Control: the head moves as the story had it this long earlier (s), so its motion keeps its
    /// kind and size but is unrelated to what the hands do now. 0 (the default) couples them.
    #[serde(skip_serializing_if = "is_zero")]
    pub head_delay_s: f64,
    /// The hand starts reaching this long before the start and arrives at the start (s).
    pub hand_lead_s: f64,
    /// Head and hand return to neutral/rest over this long after the action ends (s).
    pub return_s: f64,
    /// Amplitude of the smooth head jitter (three sinusoids) in normalised units.
    pub head_jitter: f64,
    pub rest_left: [f64; 2],
    pub rest_right: [f64; 2],
    /// Probability that the right hand performs an action (independent of the action).
    pub right_hand_prob: f64,
    /// Largest lateral bend of the reach path of a verb (times the hand signal).
    pub verb_arc_max: f64,
    /// Largest amplitude of a verb's manipulation motion during the action (times the hand signal).
    pub verb_wiggle_max: f64,
    /// Detector noise std (normalised units), miss probability, score range.
    pub detection_noise: f64,
    pub miss_prob: f64,
    pub score_min: f64,
    /// Std of the homography estimation error on the translation terms.
    pub homography_noise: f64,
    /// Feature mixture weights: scene context, ongoing action, cue of the next action.
    pub scene_scale: f64,
    pub current_scale: f64,
    /// The running action's weight grows linearly over the action, from 0 at its start to
    /// `current_scale` at its end (false, the default: `current_scale` throughout).
    #[serde(skip_serializing_if = "is_false")]
    pub current_build_up: bool,
    pub cue_scale: f64,
    /// The cue grows as exp(-tau / cue_tau_s) with tau the time to the next start.
    pub cue_tau_s: f64,
    /// Feature noise std at 64 channels; scaled by sqrt(dim / 64) so difficulty is width-free.
    pub feature_noise: f64,
    /// Zipf exponent of the action frequencies (long tail).
    pub action_zipf: f64,
    /// Gap before and duration of a segment (uniform ranges, s), first start range (s).
    pub gap_s: [f64; 2],
    pub duration_s: [f64; 2],
    pub first_start_s: [f64; 2],
    /// Tracker rate inside the coverage ranges (frames on the 30 fps grid divisible by 30/fps).
    pub track_fps: f64,
    /// Coverage before the start and after the end of each action (s).
    pub coverage_before_s: f64,
    pub coverage_after_s: f64,
}

// Default-valued controls are left out of `world.json`, so adding one keeps existing worlds' files
// (and the caches keyed by them) unchanged.
fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

fn is_false(v: &bool) -> bool {
    !*v
}

impl Default for StoryParams {
    fn default() -> Self {
        StoryParams {
            layout_jitter: 0.05,
            kitchen_place_share: 0.0,
            head_gain: 0.6,
            head_lead_s: 2.0,
            head_settle_s: 0.5,
            head_delay_s: 0.0,
            hand_lead_s: 1.25,
            return_s: 0.75,
            head_jitter: 0.01,
            rest_left: [0.3, 0.85],
            rest_right: [0.7, 0.85],
            right_hand_prob: 0.7,
            verb_arc_max: 0.12,
            verb_wiggle_max: 0.03,
            detection_noise: 0.015,
            miss_prob: 0.1,
            score_min: 0.5,
            homography_noise: 0.006,
            scene_scale: 1.0,
            current_scale: 1.0,
            current_build_up: false,
            cue_scale: 0.5,
            cue_tau_s: 1.0,
            feature_noise: 1.0,
            action_zipf: 0.6,
            gap_s: [1.0, 3.0],
            duration_s: [1.0, 4.0],
            first_start_s: [6.5, 9.0],
            track_fps: 10.0,
            coverage_before_s: 6.0,
            coverage_after_s: 0.5,
        }
    }
}

/// Everything that decides a world; written to `world.json` in the data root.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorldConfig {
    pub preset: Preset,
    /// The story's family (left out of `world.json` for `layout`, so existing worlds keep their
    /// files and the caches keyed by them).
    #[serde(default, skip_serializing_if = "is_layout")]
    pub family: Family,
    pub seed: u64,
    /// In [0, 1]: how much hands and head reveal the upcoming action beyond the features.
    pub hand_signal: f64,
    pub kitchens: usize,
    pub train_videos: usize,
    pub val_videos: usize,
    pub segments_per_video: usize,
    pub verbs: usize,
    pub nouns: usize,
    pub actions: usize,
    /// Width of the rgb and flow features (equals Uni-Hand quick's latent width for `small`).
    pub feat_dim: usize,
    pub obj_dim: usize,
    /// Extra past steps written before the 14 anticipation frames, so Uni-Hand's 10-frame past
    /// windows ending at any anticipation step find stored frames.
    pub extra_past_steps: usize,
    /// `ek55` only: keep the first N videos (sorted by name) of the real CSVs; `None` keeps all.
    #[serde(default)]
    pub max_videos: Option<usize>,
    pub story: StoryParams,
}

impl WorldConfig {
    pub fn preset(preset: Preset, seed: u64, hand_signal: f64) -> Self {
        let base = WorldConfig {
            preset,
            family: Family::Layout,
            seed,
            hand_signal,
            kitchens: 2,
            train_videos: 6,
            val_videos: 3,
            segments_per_video: 8,
            verbs: 6,
            nouns: 10,
            actions: 16,
            feat_dim: 16,
            obj_dim: 8,
            extra_past_steps: 9,
            max_videos: None,
            story: StoryParams::default(),
        };
        match preset {
            Preset::Tiny => base,
            Preset::Small => WorldConfig {
                kitchens: 8,
                train_videos: 100,
                val_videos: 40,
                segments_per_video: 30,
                verbs: 15,
                nouns: 30,
                actions: 100,
                feat_dim: 64,
                obj_dim: 32,
                ..base
            },
            // Videos, segments and classes come from the real CSVs.
            Preset::Ek55 => WorldConfig {
                kitchens: 0,
                train_videos: 0,
                val_videos: 0,
                segments_per_video: 0,
                verbs: 0,
                nouns: 0,
                actions: 0,
                feat_dim: 1024,
                obj_dim: 352,
                ..base
            },
        }
    }

    /// The preset's sizes with a family's story.
    pub fn family(preset: Preset, family: Family, seed: u64, hand_signal: f64) -> Self {
        WorldConfig {
            family,
            story: family.story(),
            ..Self::preset(preset, seed, hand_signal)
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        if !(0.0..=1.0).contains(&self.hand_signal) {
            return Err(format!(
                "--hand-signal must lie in [0, 1], got {}",
                self.hand_signal
            ));
        }
        if self.preset != Preset::Ek55
            && (self.verbs == 0 || self.nouns == 0 || self.actions == 0 || self.kitchens == 0)
        {
            return Err("a world needs at least one kitchen, verb, noun and action".into());
        }
        if self.preset != Preset::Ek55 && self.actions > self.verbs * self.nouns {
            return Err(format!(
                "{} actions cannot be distinct (verb, noun) pairs of {} verbs and {} nouns",
                self.actions, self.verbs, self.nouns
            ));
        }
        Ok(())
    }
}
