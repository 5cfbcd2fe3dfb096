//! Building the HM-latent cache of a split with a trained Uni-Hand (`fusion` reads it back as
//! the features added to an RU-LSTM branch).
//!
//! Causality: the feature of a step at frame f comes from the window ending at f, whose inputs are
//! frames <= f only (see `hmf::windows`); its noise is seeded by (video, frame, hand, seed) and its
//! compute batch is fixed, so a feature depends only on (video, frame) — not on batch size, order,
//! threads or resume.

use crate::data_root::DataRoot;
use common::precision::{with_precision, Precision};
use feature_cache::hm_cache::{
    CacheMeta, HmCache, HmCacheWriter, Sequences, ShardData, StepStatus, SCHEMA_VERSION,
};
use feature_cache::merge::{PartRecord, ShardSpec};
use feature_cache::pooling::Pooling;
use hmf::dataset::{build_windows, Moment};
use hmf::forecast::forecast;
use hmf::model::UniHand;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::{Kind, Tensor};

/// Errors of building or reading the cache for a run.
#[derive(Debug, thiserror::Error)]
pub enum CacheJobError {
    #[error(transparent)]
    Cache(#[from] feature_cache::hm_cache::CacheError),
    #[error(transparent)]
    Merge(#[from] feature_cache::merge::MergeError),
    #[error(transparent)]
    Windows(#[from] hmf::windows::WindowError),
    #[error("{0}")]
    Width(String),
    #[error("{0}")]
    Steps(String),
    #[error("{dir}: cache meta field `precision`: {source}")]
    Precision {
        dir: std::path::PathBuf,
        source: common::precision::PrecisionError,
    },
    #[error(transparent)]
    DataRoot(#[from] crate::data_root::DataRootError),
    #[error("{dir}: the cache was built from another data root (its meta's data_fingerprint is {cache}; {root} has {root_fingerprint}); build one from this root with `experiments cache build --data {root}`")]
    OtherDataRoot {
        dir: std::path::PathBuf,
        cache: String,
        root: std::path::PathBuf,
        root_fingerprint: String,
    },
}

/// Which RU-LSTM steps a cache holds: all 22 (14 anticipation, then 8 early-recognition), or
/// one task's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepSet {
    All,
    Anticipation,
    EarlyRecognition,
}

impl StepSet {
    /// The moments of the set, in cache order.
    pub fn moments(self) -> Vec<Moment> {
        crate::unihand_job::cache_moments()
            .into_iter()
            .filter(|m| self.holds(*m))
            .collect()
    }
    fn holds(self, m: Moment) -> bool {
        matches!(
            (self, m),
            (StepSet::All, _)
                | (StepSet::Anticipation, Moment::Anticipation(_))
                | (StepSet::EarlyRecognition, Moment::EarlyRecognition(_))
        )
    }
    /// The step names stored in the cache's meta.
    pub fn names(self) -> Vec<String> {
        self.moments().into_iter().map(step_name).collect()
    }
}

/// The name of a cached step, e.g. "anticipation 1.00 s", "early recognition 12.5 %".
pub fn step_name(m: Moment) -> String {
    match m {
        Moment::Anticipation(k) => format!(
            "anticipation {:.2} s",
            rulstm::SamplerConfig::default().time_stamps()[k]
        ),
        Moment::EarlyRecognition(j) => format!("early recognition {:.1} %", 12.5 * (j + 1) as f64),
    }
}

/// The meta a cache of this model, data and pooling must carry.
pub fn requested_meta(
    root: &DataRoot,
    model: &UniHand,
    checkpoint: &Path,
    seed: u64,
    pooling: Pooling,
    steps: StepSet,
    precision: Precision,
) -> Result<CacheMeta, crate::data_root::DataRootError> {
    let ck = std::fs::read(checkpoint.join("model.safetensors")).unwrap_or_default();
    Ok(CacheMeta {
        schema_version: SCHEMA_VERSION,
        pooling,
        unihand_config: serde_json::to_value(&model.cfg).expect("config serialises"),
        checkpoint_hash: crate::data_root::fingerprint(&[&ck]),
        data_fingerprint: root.fingerprint()?,
        seed,
        dim: model.cfg.latent,
        steps: steps.names(),
        precision: precision.name().into(),
    })
}

/// A cache given to a run (`run --cache`) must have been built from the run's data root: its
/// meta's `data_fingerprint` is the root's content fingerprint. (Its Uni-Hand may be any: that is
/// what `--cache` is for; the report names it.)
pub fn check_built_from(cache: &HmCache, root: &DataRoot) -> Result<(), CacheJobError> {
    let now = root.fingerprint()?;
    if cache.meta.data_fingerprint == now {
        return Ok(());
    }
    Err(CacheJobError::OtherDataRoot {
        dir: cache.dir.clone(),
        cache: cache.meta.data_fingerprint.clone(),
        root: root.path.clone(),
        root_fingerprint: now,
    })
}

/// How a build runs (none of it changes a cached value).
#[derive(Debug, Clone)]
pub struct BuildOptions {
    /// Clips per shard, which is also the extraction batch.
    pub clips_per_shard: usize,
    /// Rebuild a cache of another meta instead of refusing it.
    pub force: bool,
    /// Test hook: fail when writing this shard.
    pub fail_at_shard: Option<usize>,
    /// Build only this part of a sharded build, into `dir/part-K-of-N/` (see [`partition`]).
    pub shard: Option<ShardSpec>,
}

impl Default for BuildOptions {
    fn default() -> Self {
        BuildOptions {
            clips_per_shard: 256,
            force: false,
            fail_at_shard: None,
            shard: None,
        }
    }
}

/// The part of a sharded build each clip belongs to: the clips' videos in sorted order, video i
/// to part i mod N. A clip's feature depends only on its video and frames, so a part computes
/// exactly what the unsharded build computes for its clips, whatever N is.
pub fn partition(clips: &[&rulstm::Segment], of: usize) -> Vec<usize> {
    let videos: std::collections::BTreeSet<&str> = clips.iter().map(|s| s.video.as_str()).collect();
    let part: HashMap<&str, usize> = videos
        .into_iter()
        .enumerate()
        .map(|(i, v)| (v, i % of.max(1)))
        .collect();
    clips.iter().map(|s| part[s.video.as_str()]).collect()
}

/// What a build did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BuildSummary {
    /// Clips in the cache after the build.
    pub clips: usize,
    /// Clips computed by this build (the rest were in finished shards).
    pub computed: usize,
    /// Segments left out because RU-LSTM's sampler drops them (start too early).
    pub dropped_by_sampler: usize,
    /// Shards found missing or damaged and recomputed.
    pub recomputed_shards: Vec<String>,
    pub windows: usize,
    pub usable_windows: usize,
    pub visual_fallbacks: usize,
    /// Windows not built because a frame lies before the video's first stored visual feature.
    pub no_visual_history: usize,
    pub seconds: f64,
}

/// The seed of sample `k` of a window (sample 0 uses the cache seed itself).
pub fn sample_seed(seed: u64, k: usize) -> u64 {
    if k == 0 {
        seed
    } else {
        common::hash::fnv1a_parts(&[&seed.to_le_bytes(), &(k as u64).to_le_bytes(), b"sample"])
    }
}

/// Builds (or resumes) the cache of `segments` into `dir`; with `opts.shard`, only that part's
/// clips into `dir/part-K-of-N/`, recording `part.json` when the part is complete.
pub fn build(
    root: &DataRoot,
    model: &UniHand,
    meta: CacheMeta,
    segments: &[rulstm::Segment],
    dir: &Path,
    opts: &BuildOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<BuildSummary, CacheJobError> {
    let t0 = std::time::Instant::now();
    let precision: Precision =
        meta.precision
            .parse()
            .map_err(|source| CacheJobError::Precision {
                dir: dir.to_path_buf(),
                source,
            })?;
    let part_dir = opts.shard.map(|s| s.dir(dir));
    let dir = part_dir.as_deref().unwrap_or(dir);
    let mut w = HmCacheWriter::open(dir, meta.clone(), opts.force)?;
    w.fail_at_shard = opts.fail_at_shard;
    let done = w.done_clips()?;
    let sc = rulstm::SamplerConfig::default();
    let all_kept = kept_clips(segments);
    let (kept, record) = match opts.shard {
        None => (all_kept.clone(), None),
        Some(spec) => {
            let parts = partition(&all_kept, spec.of);
            let mine: Vec<(usize, &rulstm::Segment)> = all_kept
                .iter()
                .enumerate()
                .filter(|(i, _)| parts[*i] == spec.shard)
                .map(|(i, s)| (i, *s))
                .collect();
            let record = PartRecord {
                spec,
                total: all_kept.len(),
                positions: mine.iter().map(|(i, s)| (s.id.clone(), *i)).collect(),
            };
            (mine.into_iter().map(|(_, s)| s).collect(), Some(record))
        }
    };
    let todo: Vec<rulstm::Segment> = kept
        .iter()
        .filter(|s| !done.contains(&s.id))
        .map(|s| (*s).clone())
        .collect();
    let moments: Vec<Moment> = crate::unihand_job::cache_moments()
        .into_iter()
        .filter(|m| meta.steps.contains(&step_name(*m)))
        .collect();
    if moments.len() != meta.steps.len() {
        return Err(CacheJobError::Steps(format!(
            "{}: the requested steps {:?} are not all RU-LSTM steps",
            dir.display(),
            meta.steps
        )));
    }
    let (np, nf, d) = (model.cfg.window.n_past, model.cfg.window.n_future, meta.dim);
    let l = np + nf;
    let (from, to) = meta.pooling.token_range(np, nf);
    let s_count = moments.len();
    let mut summary = BuildSummary {
        clips: done.len(),
        computed: 0,
        dropped_by_sampler: segments.len() - all_kept.len(),
        recomputed_shards: w.dropped.clone(),
        windows: 0,
        usable_windows: 0,
        visual_fallbacks: 0,
        no_visual_history: 0,
        seconds: 0.0,
    };
    for chunk in todo.chunks(opts.clips_per_shard.max(1)) {
        let set = build_windows(
            &root.tracks,
            root.homographies.as_ref(),
            &root.rgb,
            chunk,
            &moments,
            &model.cfg.window,
        )?;
        hmf::forecast::check_width(model, &set).map_err(CacheJobError::Width)?;
        summary.windows += set.len();
        summary.usable_windows += set.usable.iter().filter(|&&u| u).count();
        summary.visual_fallbacks += set.stats.visual_fallbacks;
        summary.no_visual_history += set.stats.no_visual_history;
        // only usable windows are forecast (the others are never read); a window's output does
        // not depend on the others in its compute batch, so this changes no value
        let idx: Vec<i64> = (0..set.len() as i64)
            .filter(|&i| set.usable[i as usize])
            .collect();
        let rows = Tensor::from_slice(&idx);
        let mut latents = Tensor::zeros(
            [set.len() as i64, l as i64, d as i64],
            (Kind::Float, tch::Device::Cpu),
        );
        if !idx.is_empty() {
            let computed = with_precision(precision, || {
                if meta.pooling.past_only() && !meta.pooling.sequences {
                    // the past tokens [n, N_p, d] are sampling's anchored ones: no noise, no visit
                    hmf::forecast::past_tokens(model, &set, &idx)
                } else {
                    // mean over samples of the full latent sequences [n, L, d]
                    let mut sum = forecast(model, &set, &idx, sample_seed(meta.seed, 0)).1;
                    for k in 1..meta.pooling.samples.max(1) {
                        sum += forecast(model, &set, &idx, sample_seed(meta.seed, k)).1;
                    }
                    sum / meta.pooling.samples.max(1) as f64
                }
            });
            let width = computed.size()[1];
            latents = latents.narrow(1, 0, width).index_copy(0, &rows, &computed);
        }
        let pooled =
            latents
                .narrow(1, from as i64, (to - from) as i64)
                .mean_dim(1, false, Kind::Float); // [n, d]
        let pooled = Vec::<f32>::try_from(pooled.flatten(0, -1)).expect("f32");
        let full = if meta.pooling.sequences {
            Some(Vec::<f32>::try_from(latents.flatten(0, -1)).expect("f32"))
        } else {
            None
        };
        let pos: HashMap<&str, usize> = chunk
            .iter()
            .enumerate()
            .map(|(i, s)| (s.id.as_str(), i))
            .collect();
        let n = chunk.len();
        let mut feats = vec![0f32; n * s_count * d];
        let mut count = vec![0u32; n * s_count];
        // every step records the sampler's frame and, until a window says otherwise, that no
        // window ends there (its past would reach before the video's first frame)
        let mut frames = vec![0u32; n * s_count];
        let mut status = vec![StepStatus::TooLittleHistory; n * s_count];
        for (c, seg) in chunk.iter().enumerate() {
            for (step, &m) in moments.iter().enumerate() {
                frames[c * s_count + step] = sampler_frame(seg, m, &sc);
            }
        }
        let mut seq = full.as_ref().map(|_| {
            (
                vec![0f32; n * s_count * 2 * l * d],
                vec![false; n * s_count * 2],
            )
        });
        for (w_i, (sid, m)) in set.segment_ids.iter().zip(&set.moments).enumerate() {
            let c = pos[sid.as_str()];
            let step = moments
                .iter()
                .position(|x| x == m)
                .expect("a cached moment");
            let slot = c * s_count + step;
            let hand = set.keys[w_i].side as usize;
            debug_assert_eq!(
                frames[slot], set.keys[w_i].end_frame,
                "a window ends at its step's sampler frame"
            );
            status[slot] = StepStatus::NoUsableHand;
            if !set.usable[w_i] {
                continue;
            }
            if let (Some((vals, usable)), Some(full)) = (seq.as_mut(), full.as_ref()) {
                let h = slot * 2 + hand;
                vals[h * l * d..(h + 1) * l * d]
                    .copy_from_slice(&full[w_i * l * d..(w_i + 1) * l * d]);
                usable[h] = true;
            }
            if meta.pooling.uses_hand(hand) {
                for k in 0..d {
                    feats[slot * d + k] += pooled[w_i * d + k];
                }
                count[slot] += 1;
            }
        }
        for (slot, &c) in count.iter().enumerate() {
            if c > 0 {
                status[slot] = StepStatus::Valid;
            }
            if c > 1 {
                for k in 0..d {
                    feats[slot * d + k] /= c as f32;
                }
            }
        }
        let data = ShardData {
            ids: chunk.iter().map(|s| s.id.clone()).collect(),
            videos: chunk.iter().map(|s| s.video.clone()).collect(),
            features: feats,
            status,
            frames,
            sequences: seq.map(|(values, usable)| Sequences {
                seq_len: l,
                values,
                usable,
            }),
        };
        w.write_shard(&data)?;
        summary.computed += n;
        summary.clips += n;
        progress(summary.computed, todo.len());
    }
    if let Some(record) = record {
        record.write(dir)?;
    }
    summary.seconds = t0.elapsed().as_secs_f64();
    Ok(summary)
}

/// The frame RU-LSTM's sampler reads for a segment at a cached step: the anticipation window's
/// frame (padded as the reference pads it) or the early-recognition frame.
pub fn sampler_frame(s: &rulstm::Segment, m: Moment, sc: &rulstm::SamplerConfig) -> u32 {
    match m {
        Moment::Anticipation(k) => {
            rulstm::anticipation_frames(s.start_frame, sc).frames[k].max(0) as u32
        }
        Moment::EarlyRecognition(j) => {
            rulstm::early_recognition_frames(s.start_frame, s.end_frame, 8)[j]
        }
    }
}

/// The clips a build computes: those the RU-LSTM sampler keeps.
fn kept_clips(segments: &[rulstm::Segment]) -> Vec<&rulstm::Segment> {
    let sc = rulstm::SamplerConfig::default();
    segments
        .iter()
        .filter(|s| rulstm::anticipation_frames(s.start_frame, &sc).valid)
        .collect()
}

/// The clips of both splits, as [`RunCache::build`] builds them by default.
fn run_clips(root: &DataRoot) -> Vec<rulstm::Segment> {
    root.annotations
        .training
        .iter()
        .chain(&root.annotations.validation)
        .cloned()
        .collect()
}

/// Where [`RunCache::build`] keeps the cache of a Uni-Hand folder, steps, pooling and
/// precision, and the meta it must have.
fn run_cache_location(
    root: &DataRoot,
    model: &UniHand,
    unihand_dir: &Path,
    steps: StepSet,
    pooling: Pooling,
    precision: Precision,
) -> Result<(PathBuf, CacheMeta), CacheJobError> {
    let meta = requested_meta(root, model, unihand_dir, 0, pooling, steps, precision)?;
    let name = unihand_dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    // the default pooling keeps the folder name it always had
    let pooled = match pooling == Pooling::default() {
        true => String::new(),
        false => format!(
            "-{}",
            &crate::data_root::fingerprint(&[serde_json::to_string(&pooling)
                .expect("pooling serialises")
                .as_bytes()])[..8]
        ),
    };
    // f32 keeps the folder name it always had
    let at = match precision {
        Precision::F32 => "",
        Precision::Bf16 => "-bf16",
    };
    let dir = Path::new(".cache/hm")
        .join(format!("{name}-{}-{:?}{pooled}{at}", meta.checkpoint_hash, steps).to_lowercase());
    Ok((dir, meta))
}

/// The cache stage of a run: the cache of one Uni-Hand (from `unihand_dir`) for both splits,
/// which steps, pooled how, at which precision, in `.cache/hm/`. It is keyed by the Uni-Hand
/// folder (preset, data, config) and the weights: two configs that train identical weights (a
/// new field at its default) still get their own caches; a bf16 build (products at `precision`)
/// gets its own folder too. Its parts can be built side by side by processes on one machine
/// (`run`'s workers) and merged into the cache [`RunCache::build`] builds.
pub struct RunCache<'a> {
    pub root: &'a DataRoot,
    pub model: &'a UniHand,
    pub unihand_dir: &'a Path,
    pub steps: StepSet,
    pub pooling: Pooling,
    pub precision: Precision,
}

impl RunCache<'_> {
    fn location(&self) -> Result<(PathBuf, CacheMeta), CacheJobError> {
        run_cache_location(
            self.root,
            self.model,
            self.unihand_dir,
            self.steps,
            self.pooling,
            self.precision,
        )
    }

    /// The cache's folder.
    pub fn dir(&self) -> Result<PathBuf, CacheJobError> {
        Ok(self.location()?.0)
    }

    /// Builds the cache of `clips` (`None`: every clip of both splits), resuming a begun build
    /// and reusing a finished one; a build of some clips only (a cross-fitting fold's held-out
    /// clips) shares the folder, since a feature depends only on the model and the clip.
    /// `progress(done, total)` in clips.
    pub fn build(
        &self,
        clips: Option<&[rulstm::Segment]>,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<(HmCache, BuildSummary), CacheJobError> {
        let (dir, meta) = self.location()?;
        let all;
        let clips = match clips {
            Some(c) => c,
            None => {
                all = run_clips(self.root);
                &all
            }
        };
        let summary = build(
            self.root,
            self.model,
            meta.clone(),
            clips,
            &dir,
            &BuildOptions::default(),
            progress,
        )?;
        let cache = HmCache::open(&dir)?;
        cache.check(&meta)?;
        Ok((cache, summary))
    }

    /// Whether the cache is finished: in its folder with the requested meta and every clip.
    pub fn finished(&self) -> Result<bool, CacheJobError> {
        let (dir, meta) = self.location()?;
        let all = run_clips(self.root);
        Ok(HmCache::open(&dir)
            .is_ok_and(|c| c.check(&meta).is_ok() && c.len() == kept_clips(&all).len()))
    }

    /// Builds part `shard` into the folder's `part-K-of-N/` (resumed when begun, nothing to do
    /// when finished); returns the part's folder.
    pub fn build_part(
        &self,
        shard: ShardSpec,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<PathBuf, CacheJobError> {
        let (dir, meta) = self.location()?;
        let opts = BuildOptions {
            shard: Some(shard),
            ..BuildOptions::default()
        };
        let all = run_clips(self.root);
        build(self.root, self.model, meta, &all, &dir, &opts, progress)?;
        Ok(shard.dir(&dir))
    }

    /// The most parts the cache can be built in: its clips' videos (a part is a set of videos,
    /// [`partition`]).
    pub fn max_parts(&self) -> usize {
        let all = run_clips(self.root);
        let videos: std::collections::BTreeSet<&str> =
            all.iter().map(|s| s.video.as_str()).collect();
        videos.len().max(1)
    }

    /// Whether part `shard` is finished.
    pub fn part_finished(&self, shard: ShardSpec) -> Result<bool, CacheJobError> {
        Ok(PartRecord::read(&shard.dir(&self.dir()?)).is_ok_and(|r| r.is_some()))
    }

    /// Merges the finished parts into the cache, in the unsharded build's shards.
    pub fn merge(&self) -> Result<feature_cache::merge::MergeSummary, CacheJobError> {
        Ok(feature_cache::merge::merge(
            &self.dir()?,
            BuildOptions::default().clips_per_shard,
        )?)
    }
}
