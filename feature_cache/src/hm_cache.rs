//! The HM-latent cache: per clip (annotation id), one pooled HM feature per RU-LSTM step
//! (14 anticipation + 8 early-recognition), the frame RU-LSTM's sampler reads for it and its
//! status (valid, or why not), in HDF5 shards that h5py reads with nothing extra.
//!
//! Layout of a cache folder (schema 2, documented in `docs/hm_cache.md`):
//! - `cache.json`: [`CacheMeta`] (also stored in every shard as the attribute `meta`).
//! - `shards.json`: the index of finished shards (file, clips, bytes, FNV-1a hash).
//! - `shard-NNNNN.h5`: datasets `clip_ids` [n] and `videos` [n] (UTF-8 strings), `features`
//!   f32 [n, S, d], `valid` u8 [n, S], `invalid_reason` u8 [n, S] ([`StepStatus`] codes),
//!   `frames` u32 [n, S] (the sampler's frame of every step, valid or not); with `pooling.sequences`, also
//!   `sequences` f32 [n, S, 2, L, d] and `sequence_usable` u8 [n, S, 2] (hands left, right).
//!
//! Safety: HDF5 1.10 is not crash-safe, so each shard is written under `.partial` and renamed
//! when complete; an interrupted build leaves every finished shard readable and a rerun skips
//! the clips they hold. The index tells a deleted or truncated shard from one never written.

use crate::pooling::Pooling;
use hdf5::types::VarLenUnicode;
use ndarray::{s, Array1, Array2, Array3, ArrayD, IxDyn};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// 2: `frames` holds the sampler's frame of every step (schema 1 wrote 0 where no window could be
/// built) and `invalid_reason` says why a step is invalid. Older caches are refused, not misread.
pub const SCHEMA_VERSION: u32 = 2;

/// What a cached step holds: a feature, or zeros and the reason.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[repr(u8)]
pub enum StepStatus {
    Valid = 0,
    /// No Uni-Hand window ends at the step: its past reaches before the video's first frame, or
    /// before the first frame the visual store holds (a clip that starts within the window's
    /// history of the video start).
    TooLittleHistory = 1,
    /// A window was built, but no hand the pooling uses had a usable one (no usable past
    /// detection, or outside `hands_coverage.csv`).
    NoUsableHand = 2,
}

impl StepStatus {
    pub fn is_valid(self) -> bool {
        self == StepStatus::Valid
    }
    pub fn code(self) -> u8 {
        self as u8
    }
    pub fn from_code(code: u8) -> Option<Self> {
        match code {
            0 => Some(StepStatus::Valid),
            1 => Some(StepStatus::TooLittleHistory),
            2 => Some(StepStatus::NoUsableHand),
            _ => None,
        }
    }
    /// The name written in the export's validity sidecar and summary.
    pub fn name(self) -> &'static str {
        match self {
            StepStatus::Valid => "valid",
            StepStatus::TooLittleHistory => "too little history",
            StepStatus::NoUsableHand => "no usable hand",
        }
    }
}

/// What a cache holds and how it was made; a cache is refused when this differs from the request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheMeta {
    pub schema_version: u32,
    pub pooling: Pooling,
    /// The Uni-Hand config as JSON.
    pub unihand_config: serde_json::Value,
    pub checkpoint_hash: String,
    pub data_fingerprint: String,
    pub seed: u64,
    pub dim: usize,
    /// Names of the S steps, e.g. "anticipation 2.00 s", "early recognition 12.5 %".
    pub steps: Vec<String>,
    /// The precision of Uni-Hand's matrix products when the features were computed: `f32`, or
    /// `bf16` (bfloat16 operands, float32 everything else); `f32` in caches that predate it.
    #[serde(default = "f32_name")]
    pub precision: String,
}

fn f32_name() -> String {
    "f32".into()
}

#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error("{file}: {message}")]
    Io { file: PathBuf, message: String },
    #[error("{file}: HDF5: {message}")]
    Hdf5 { file: PathBuf, message: String },
    #[error("{dir}: the cache was made with another {field} (cache: {cache}; requested: {requested}); pass --force to rebuild it")]
    Mismatch {
        dir: PathBuf,
        field: String,
        cache: String,
        requested: String,
    },
    #[error("{dir}: clip `{clip}` is not in the cache (build the cache for its split, or check the annotation id)")]
    MissingClip { dir: PathBuf, clip: String },
    #[error("{file}: corrupt shard: {message}; delete it and rerun `experiments cache build` to recompute its clips")]
    Corrupt { file: PathBuf, message: String },
    #[error("{file}: shard listed in shards.json ({clips} clips) is missing; rerun `experiments cache build` to recompute its clips")]
    MissingShard { file: PathBuf, clips: usize },
    #[error("{dir}: no cache here (no cache.json)")]
    NoCache { dir: PathBuf },
    #[error("{what}: {message}")]
    Shape { what: String, message: String },
    #[error("{dir}: cache schema {found}, this build reads schema {expected} (schema 1 did not keep the sampler's frame of invalid steps); rebuild it with `experiments cache build --force`")]
    Schema {
        dir: PathBuf,
        found: u32,
        expected: u32,
    },
}

fn h5(file: &Path) -> impl Fn(hdf5::Error) -> CacheError + '_ {
    move |e| CacheError::Hdf5 {
        file: file.to_path_buf(),
        message: e.to_string(),
    }
}

pub(crate) fn io(file: &Path) -> impl Fn(std::io::Error) -> CacheError + '_ {
    move |e| CacheError::Io {
        file: file.to_path_buf(),
        message: e.to_string(),
    }
}

fn corrupt(file: &Path) -> impl Fn(hdf5::Error) -> CacheError + '_ {
    move |e| CacheError::Corrupt {
        file: file.to_path_buf(),
        message: e.to_string(),
    }
}

fn shard_name(k: usize) -> String {
    format!("shard-{k:05}.h5")
}

/// FNV-1a over a file's bytes, hex.
fn file_hash(file: &Path) -> Result<String, CacheError> {
    let bytes = std::fs::read(file).map_err(io(file))?;
    let mut h = fnv::FnvHasher::default();
    std::hash::Hasher::write(&mut h, &bytes);
    Ok(format!("{:016x}", std::hash::Hasher::finish(&h)))
}

/// Writes `text` to `path` through a temporary sibling of this process's own and a rename, and
/// not at all where the file already holds it: processes that only open a finished cache (the
/// workers of `run --workers`, which open it at once) then never write, and two writers never
/// share a temporary file.
pub(crate) fn write_atomic(path: &Path, text: &str) -> Result<(), CacheError> {
    use std::sync::atomic::{AtomicUsize, Ordering};
    static WRITES: AtomicUsize = AtomicUsize::new(0);
    if std::fs::read_to_string(path).is_ok_and(|old| old == text) {
        return Ok(());
    }
    let n = WRITES.fetch_add(1, Ordering::Relaxed);
    let tmp = path.with_extension(format!("json.{}-{n}.tmp", std::process::id()));
    std::fs::write(&tmp, text).map_err(io(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io(path))
}

/// Compares two metas field by field, naming the first that differs.
fn first_difference(a: &CacheMeta, b: &CacheMeta) -> Option<(String, String, String)> {
    let fields = [
        (
            "schema version",
            a.schema_version.to_string(),
            b.schema_version.to_string(),
        ),
        ("pooling", a.pooling.describe(), b.pooling.describe()),
        (
            "Uni-Hand config",
            a.unihand_config.to_string(),
            b.unihand_config.to_string(),
        ),
        (
            "checkpoint",
            a.checkpoint_hash.clone(),
            b.checkpoint_hash.clone(),
        ),
        (
            "data fingerprint",
            a.data_fingerprint.clone(),
            b.data_fingerprint.clone(),
        ),
        ("seed", a.seed.to_string(), b.seed.to_string()),
        ("width", a.dim.to_string(), b.dim.to_string()),
        ("steps", a.steps.join("|"), b.steps.join("|")),
        ("precision", a.precision.clone(), b.precision.clone()),
    ];
    fields
        .into_iter()
        .find(|(_, x, y)| x != y)
        .map(|(f, x, y)| (f.to_string(), x, y))
}

/// One entry of `shards.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardEntry {
    pub file: String,
    pub clips: usize,
    pub bytes: u64,
    pub fnv64: String,
}

fn read_index(dir: &Path) -> Result<BTreeMap<String, ShardEntry>, CacheError> {
    let p = dir.join("shards.json");
    if !p.exists() {
        return Ok(BTreeMap::new());
    }
    let text = std::fs::read_to_string(&p).map_err(io(&p))?;
    let v: Vec<ShardEntry> = serde_json::from_str(&text).map_err(|e| CacheError::Corrupt {
        file: p.clone(),
        message: e.to_string(),
    })?;
    Ok(v.into_iter().map(|e| (e.file.clone(), e)).collect())
}

fn write_index(dir: &Path, index: &BTreeMap<String, ShardEntry>) -> Result<(), CacheError> {
    let v: Vec<&ShardEntry> = index.values().collect();
    write_atomic(
        &dir.join("shards.json"),
        &serde_json::to_string_pretty(&v).expect("index serialises"),
    )
}

fn entry_of(file: &Path, clips: usize) -> Result<ShardEntry, CacheError> {
    let bytes = std::fs::metadata(file).map_err(io(file))?.len();
    Ok(ShardEntry {
        file: file
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        clips,
        bytes,
        fnv64: file_hash(file)?,
    })
}

/// The full latent sequences of a shard's windows (with `pooling.sequences`).
#[derive(Debug, Clone, PartialEq)]
pub struct Sequences {
    /// L = N_p + N_f tokens per window.
    pub seq_len: usize,
    /// [n, S, 2, L, d], hands left then right; zeros where a hand's window is unusable.
    pub values: Vec<f32>,
    /// [n, S, 2]
    pub usable: Vec<bool>,
}

/// The contents of one shard.
#[derive(Debug, Clone, PartialEq)]
pub struct ShardData {
    pub ids: Vec<String>,
    pub videos: Vec<String>,
    /// [n, S, d]; zeros where a step is not valid
    pub features: Vec<f32>,
    /// [n, S]
    pub status: Vec<StepStatus>,
    /// [n, S]: the frame RU-LSTM's sampler reads for each step, valid or not
    pub frames: Vec<u32>,
    pub sequences: Option<Sequences>,
}

impl ShardData {
    fn check(&self, meta: &CacheMeta) -> Result<(), CacheError> {
        let (n, s, d) = (self.ids.len(), meta.steps.len(), meta.dim);
        let bad = |field: &str, found: usize, expected: usize| {
            Err(CacheError::Shape {
                what: format!("shard `{field}`"),
                message: format!(
                    "{found} values where {n} clips x {s} steps{} need {expected}",
                    if field == "features" {
                        format!(" x width {d}")
                    } else {
                        String::new()
                    }
                ),
            })
        };
        if self.videos.len() != n {
            return bad("videos", self.videos.len(), n);
        }
        // HDF5 strings end at a NUL byte: such an id would not read back as written
        if let Some(id) = self
            .ids
            .iter()
            .chain(&self.videos)
            .find(|s| s.contains('\0'))
        {
            return Err(CacheError::Shape {
                what: "shard `clip_ids`/`videos`".into(),
                message: format!("{id:?} holds a NUL byte, which an HDF5 string cannot store"),
            });
        }
        if self.features.len() != n * s * d {
            return bad("features", self.features.len(), n * s * d);
        }
        if self.status.len() != n * s {
            return bad("status", self.status.len(), n * s);
        }
        if self.frames.len() != n * s {
            return bad("frames", self.frames.len(), n * s);
        }
        match (&self.sequences, meta.pooling.sequences) {
            (Some(q), true)
                if q.values.len() == n * s * 2 * q.seq_len * d && q.usable.len() == n * s * 2 =>
            {
                Ok(())
            }
            (None, false) => Ok(()),
            (Some(_), true) => Err(CacheError::Shape {
                what: "shard `sequences`".into(),
                message: "not [n, S, 2, L, d] with usable [n, S, 2]".into(),
            }),
            (q, _) => Err(CacheError::Shape {
                what: "shard `sequences`".into(),
                message: format!(
                    "present: {}, but the pooling says sequences = {}",
                    q.is_some(),
                    meta.pooling.sequences
                ),
            }),
        }
    }
}

fn strings(v: &[String]) -> Array1<VarLenUnicode> {
    v.iter()
        .map(|i| VarLenUnicode::from_str(i).expect("clip ids and videos are valid strings"))
        .collect()
}

/// Writes shards of a cache.
pub struct HmCacheWriter {
    dir: PathBuf,
    meta: CacheMeta,
    next_shard: usize,
    index: BTreeMap<String, ShardEntry>,
    /// Shards that the index listed but that were gone or damaged when the writer opened (their
    /// clips are recomputed).
    pub dropped: Vec<String>,
    /// Test hook: fail when writing this shard (simulates a crash mid-write).
    pub fail_at_shard: Option<usize>,
}

impl HmCacheWriter {
    /// Opens `dir` for `meta`: a new cache, or an existing one made with the same meta (to
    /// resume). With `force`, an existing cache of another meta is deleted first.
    pub fn open(dir: impl AsRef<Path>, meta: CacheMeta, force: bool) -> Result<Self, CacheError> {
        let dir = dir.as_ref().to_path_buf();
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        let mp = dir.join("cache.json");
        if mp.exists() {
            let text = std::fs::read_to_string(&mp).map_err(io(&mp))?;
            let old: CacheMeta = serde_json::from_str(&text).map_err(|e| CacheError::Corrupt {
                file: mp.clone(),
                message: e.to_string(),
            })?;
            if let Some((field, cache, requested)) = first_difference(&old, &meta) {
                if !force {
                    return Err(CacheError::Mismatch {
                        dir,
                        field,
                        cache,
                        requested,
                    });
                }
                for e in std::fs::read_dir(&dir).map_err(io(&dir))?.flatten() {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
        // stale partial shards of an interrupted build
        for e in std::fs::read_dir(&dir).map_err(io(&dir))?.flatten() {
            if e.file_name().to_string_lossy().ends_with(".partial") {
                let _ = std::fs::remove_file(e.path());
            }
        }
        write_atomic(
            &mp,
            &serde_json::to_string_pretty(&meta).expect("meta serialises"),
        )?;
        // Reconcile the index with the files: a listed shard that is gone or damaged is dropped
        // (its clips get recomputed); a finished shard the index missed (a crash between the
        // rename and the index update) is added.
        let mut index = read_index(&dir)?;
        let mut dropped = Vec::new();
        let files = shard_files(&dir)?;
        for name in index.keys().cloned().collect::<Vec<_>>() {
            let p = dir.join(&name);
            let ok = p.exists()
                && std::fs::metadata(&p).map(|m| m.len()).ok() == Some(index[&name].bytes)
                && read_ids(&p).is_ok();
            if !ok {
                index.remove(&name);
                let _ = std::fs::remove_file(&p);
                dropped.push(name);
            }
        }
        for f in &files {
            let name = f
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            if !index.contains_key(&name) && f.exists() {
                match read_ids(f) {
                    Ok(ids) => {
                        index.insert(name, entry_of(f, ids.len())?);
                    }
                    Err(_) => {
                        let _ = std::fs::remove_file(f);
                        dropped.push(name);
                    }
                }
            }
        }
        write_index(&dir, &index)?;
        let next_shard = shard_files(&dir)?
            .iter()
            .filter_map(|p| {
                p.file_name()?
                    .to_string_lossy()
                    .strip_prefix("shard-")?
                    .strip_suffix(".h5")?
                    .parse::<usize>()
                    .ok()
            })
            .max()
            .map_or(0, |k| k + 1);
        Ok(HmCacheWriter {
            dir,
            meta,
            next_shard,
            index,
            dropped,
            fail_at_shard: None,
        })
    }

    /// Clips already in finished shards (skipped by a resumed build).
    pub fn done_clips(&self) -> Result<BTreeSet<String>, CacheError> {
        let mut out = BTreeSet::new();
        for name in self.index.keys() {
            out.extend(read_ids(&self.dir.join(name))?);
        }
        Ok(out)
    }

    /// Writes one shard under a temporary name, renames it when complete, then updates the index.
    pub fn write_shard(&mut self, data: &ShardData) -> Result<PathBuf, CacheError> {
        data.check(&self.meta)?;
        let (n, s, d) = (data.ids.len(), self.meta.steps.len(), self.meta.dim);
        let k = self.next_shard;
        let fin = self.dir.join(shard_name(k));
        let part = self.dir.join(format!("{}.partial", shard_name(k)));
        if self.fail_at_shard == Some(k) {
            // a half-written shard, as a crash would leave it
            std::fs::write(&part, b"\x89HDF\r\n\x1a\n truncated").map_err(io(&part))?;
            return Err(CacheError::Io {
                file: part,
                message: "injected failure (test hook)".into(),
            });
        }
        let written = (|| -> Result<(), CacheError> {
            let file = hdf5::File::create(&part).map_err(h5(&part))?;
            file.new_dataset_builder()
                .with_data(&strings(&data.ids))
                .create("clip_ids")
                .map_err(h5(&part))?;
            file.new_dataset_builder()
                .with_data(&strings(&data.videos))
                .create("videos")
                .map_err(h5(&part))?;
            let feats =
                Array3::from_shape_vec((n, s, d), data.features.clone()).expect("shape checked");
            file.new_dataset_builder()
                .chunk((n.clamp(1, 64), s, d))
                .shuffle()
                .deflate(4)
                .with_data(&feats)
                .create("features")
                .map_err(h5(&part))?;
            let v = Array2::from_shape_vec(
                (n, s),
                data.status.iter().map(|st| st.is_valid() as u8).collect(),
            )
            .expect("shape checked");
            file.new_dataset_builder()
                .with_data(&v)
                .create("valid")
                .map_err(h5(&part))?;
            let r =
                Array2::from_shape_vec((n, s), data.status.iter().map(|st| st.code()).collect())
                    .expect("shape checked");
            file.new_dataset_builder()
                .with_data(&r)
                .create("invalid_reason")
                .map_err(h5(&part))?;
            let fr = Array2::from_shape_vec((n, s), data.frames.clone()).expect("shape checked");
            file.new_dataset_builder()
                .with_data(&fr)
                .create("frames")
                .map_err(h5(&part))?;
            if let Some(q) = &data.sequences {
                let l = q.seq_len;
                let vals = ArrayD::from_shape_vec(IxDyn(&[n, s, 2, l, d]), q.values.clone())
                    .expect("shape checked");
                file.new_dataset_builder()
                    .chunk(vec![n.clamp(1, 16), s, 2, l, d])
                    .shuffle()
                    .deflate(4)
                    .with_data(&vals)
                    .create("sequences")
                    .map_err(h5(&part))?;
                let u = ArrayD::from_shape_vec(
                    IxDyn(&[n, s, 2]),
                    q.usable.iter().map(|&b| b as u8).collect(),
                )
                .expect("shape checked");
                file.new_dataset_builder()
                    .with_data(&u)
                    .create("sequence_usable")
                    .map_err(h5(&part))?;
            }
            let meta = VarLenUnicode::from_str(&serde_json::to_string(&self.meta).expect("meta"))
                .expect("utf-8");
            file.new_attr::<VarLenUnicode>()
                .shape(())
                .create("meta")
                .map_err(h5(&part))?
                .as_writer()
                .write_scalar(&meta)
                .map_err(h5(&part))?;
            file.new_attr::<u32>()
                .shape(())
                .create("schema_version")
                .map_err(h5(&part))?
                .as_writer()
                .write_scalar(&SCHEMA_VERSION)
                .map_err(h5(&part))?;
            file.flush().map_err(h5(&part))?;
            file.close().map_err(h5(&part))?;
            // read back before the rename: a write that failed silently (a full disk) never counts
            let back = read_ids(&part)?;
            if back != data.ids {
                return Err(CacheError::Corrupt {
                    file: part.clone(),
                    message: "clip ids did not read back".into(),
                });
            }
            Ok(())
        })();
        if let Err(e) = written {
            let _ = std::fs::remove_file(&part);
            return Err(e);
        }
        std::fs::rename(&part, &fin).map_err(io(&fin))?;
        self.next_shard += 1;
        self.index.insert(shard_name(k), entry_of(&fin, n)?);
        write_index(&self.dir, &self.index)?;
        Ok(fin)
    }
}

fn shard_files(dir: &Path) -> Result<Vec<PathBuf>, CacheError> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io(dir))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name().is_some_and(|n| {
                n.to_string_lossy().starts_with("shard-") && n.to_string_lossy().ends_with(".h5")
            })
        })
        .collect();
    v.sort();
    Ok(v)
}

fn read_strings(f: &hdf5::File, name: &str, file: &Path) -> Result<Vec<String>, CacheError> {
    let v: Vec<VarLenUnicode> = f
        .dataset(name)
        .map_err(corrupt(file))?
        .read_raw()
        .map_err(corrupt(file))?;
    Ok(v.into_iter().map(|s| s.as_str().to_string()).collect())
}

fn read_ids(file: &Path) -> Result<Vec<String>, CacheError> {
    let f = hdf5::File::open(file).map_err(corrupt(file))?;
    read_strings(&f, "clip_ids", file)
}

fn read_status(
    f: &hdf5::File,
    file: &Path,
    sel: Option<usize>,
) -> Result<Vec<StepStatus>, CacheError> {
    let c = corrupt(file);
    let ds = f.dataset("invalid_reason").map_err(&c)?;
    let codes: Vec<u8> = match sel {
        Some(row) => ds
            .read_slice::<u8, _, ndarray::Ix2>(s![row..row + 1, ..])
            .map_err(&c)?
            .iter()
            .copied()
            .collect(),
        None => ds.read_raw().map_err(&c)?,
    };
    codes
        .into_iter()
        .map(|k| {
            StepStatus::from_code(k).ok_or_else(|| CacheError::Corrupt {
                file: file.to_path_buf(),
                message: format!("`invalid_reason` holds the unknown code {k}"),
            })
        })
        .collect()
}

/// The cached steps of one clip.
#[derive(Debug, Clone, PartialEq)]
pub struct ClipFeatures {
    pub video: String,
    /// [S, d]
    pub features: Vec<f32>,
    pub status: Vec<StepStatus>,
    /// The sampler's frame of every step.
    pub frames: Vec<u32>,
}

impl ClipFeatures {
    pub fn valid(&self, step: usize) -> bool {
        self.status[step].is_valid()
    }
}

/// What [`HmCache::verify`] found.
#[derive(Debug, Clone, Serialize)]
pub struct VerifyReport {
    pub shards: usize,
    pub clips: usize,
    pub valid_steps: usize,
    pub steps: usize,
    pub bytes: u64,
}

/// A read-only cache.
pub struct HmCache {
    pub dir: PathBuf,
    pub meta: CacheMeta,
    index: HashMap<String, (usize, usize)>,
    shards: Vec<PathBuf>,
    entries: BTreeMap<String, ShardEntry>,
}

impl HmCache {
    /// Opens a cache and indexes its shards; a listed shard that is missing, or whose size
    /// differs from the index, or that HDF5 cannot open, is named.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self, CacheError> {
        let dir = dir.as_ref().to_path_buf();
        let mp = dir.join("cache.json");
        if !mp.exists() {
            return Err(CacheError::NoCache { dir });
        }
        let meta: CacheMeta = serde_json::from_str(&std::fs::read_to_string(&mp).map_err(io(&mp))?)
            .map_err(|e| CacheError::Corrupt {
                file: mp.clone(),
                message: e.to_string(),
            })?;
        if meta.schema_version != SCHEMA_VERSION {
            return Err(CacheError::Schema {
                dir,
                found: meta.schema_version,
                expected: SCHEMA_VERSION,
            });
        }
        let entries = read_index(&dir)?;
        for e in entries.values() {
            let p = dir.join(&e.file);
            let len =
                std::fs::metadata(&p)
                    .map(|m| m.len())
                    .map_err(|_| CacheError::MissingShard {
                        file: p.clone(),
                        clips: e.clips,
                    })?;
            if len != e.bytes {
                return Err(CacheError::Corrupt {
                    file: p,
                    message: format!("{len} bytes where shards.json recorded {}", e.bytes),
                });
            }
        }
        let shards = shard_files(&dir)?;
        let mut index = HashMap::new();
        for (k, f) in shards.iter().enumerate() {
            for (row, id) in read_ids(f)?.into_iter().enumerate() {
                index.insert(id, (k, row));
            }
        }
        Ok(HmCache {
            dir,
            meta,
            index,
            shards,
            entries,
        })
    }

    /// Refuses a cache whose meta differs from the request, naming the field.
    pub fn check(&self, requested: &CacheMeta) -> Result<(), CacheError> {
        match first_difference(&self.meta, requested) {
            None => Ok(()),
            Some((field, cache, requested)) => Err(CacheError::Mismatch {
                dir: self.dir.clone(),
                field,
                cache,
                requested,
            }),
        }
    }

    pub fn len(&self) -> usize {
        self.index.len()
    }
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }
    pub fn contains(&self, clip: &str) -> bool {
        self.index.contains_key(clip)
    }
    /// Clip ids, sorted.
    pub fn clips(&self) -> Vec<&str> {
        let mut v: Vec<&str> = self.index.keys().map(|s| s.as_str()).collect();
        v.sort();
        v
    }
    pub fn shard_count(&self) -> usize {
        self.shards.len()
    }

    /// The cached steps of one clip.
    /// The shard and row of a clip.
    pub fn locate(&self, clip: &str) -> Result<(usize, usize), CacheError> {
        self.index
            .get(clip)
            .copied()
            .ok_or_else(|| CacheError::MissingClip {
                dir: self.dir.clone(),
                clip: clip.to_string(),
            })
    }

    pub fn get(&self, clip: &str) -> Result<ClipFeatures, CacheError> {
        let (k, row) = self.locate(clip)?;
        let file = &self.shards[k];
        let c = corrupt(file);
        let f = hdf5::File::open(file).map_err(&c)?;
        let feats: Array3<f32> = f
            .dataset("features")
            .map_err(&c)?
            .read_slice(s![row..row + 1, .., ..])
            .map_err(&c)?;
        let status = read_status(&f, file, Some(row))?;
        let frames: Array2<u32> = f
            .dataset("frames")
            .map_err(&c)?
            .read_slice(s![row..row + 1, ..])
            .map_err(&c)?;
        let videos = read_strings(&f, "videos", file)?;
        Ok(ClipFeatures {
            video: videos[row].clone(),
            features: feats.iter().copied().collect(),
            status,
            frames: frames.iter().copied().collect(),
        })
    }

    /// Every dataset of shard `k`, shape-checked against the meta.
    pub fn shard(&self, k: usize) -> Result<ShardData, CacheError> {
        let file = &self.shards[k];
        let c = corrupt(file);
        let f = hdf5::File::open(file).map_err(&c)?;
        let ids = read_strings(&f, "clip_ids", file)?;
        let videos = read_strings(&f, "videos", file)?;
        let features: Vec<f32> = f.dataset("features").map_err(&c)?.read_raw().map_err(&c)?;
        let status = read_status(&f, file, None)?;
        let frames: Vec<u32> = f.dataset("frames").map_err(&c)?.read_raw().map_err(&c)?;
        let sequences = if self.meta.pooling.sequences {
            let ds = f.dataset("sequences").map_err(&c)?;
            let seq_len = ds.shape().get(3).copied().unwrap_or(0);
            let usable: Vec<u8> = f
                .dataset("sequence_usable")
                .map_err(&c)?
                .read_raw()
                .map_err(&c)?;
            Some(Sequences {
                seq_len,
                values: ds.read_raw().map_err(&c)?,
                usable: usable.into_iter().map(|b| b != 0).collect(),
            })
        } else {
            None
        };
        let data = ShardData {
            ids,
            videos,
            features,
            status,
            frames,
            sequences,
        };
        data.check(&self.meta).map_err(|e| CacheError::Corrupt {
            file: file.clone(),
            message: e.to_string(),
        })?;
        Ok(data)
    }

    /// Reads every shard whole: hashes against the index, shapes against the meta, finite values.
    pub fn verify(&self) -> Result<VerifyReport, CacheError> {
        let mut r = VerifyReport {
            shards: self.shards.len(),
            clips: 0,
            valid_steps: 0,
            steps: 0,
            bytes: 0,
        };
        for (k, file) in self.shards.iter().enumerate() {
            let name = file
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            if let Some(e) = self.entries.get(&name) {
                let h = file_hash(file)?;
                if h != e.fnv64 {
                    return Err(CacheError::Corrupt {
                        file: file.clone(),
                        message: format!("content hash {h} differs from shards.json's {}", e.fnv64),
                    });
                }
            }
            let data = self.shard(k)?;
            if let Some(i) = data.features.iter().position(|v| !v.is_finite()) {
                let (s, d) = (self.meta.steps.len(), self.meta.dim);
                return Err(CacheError::Corrupt {
                    file: file.clone(),
                    message: format!(
                        "non-finite feature of clip `{}` at step {}",
                        data.ids[i / (s * d)],
                        (i / d) % s
                    ),
                });
            }
            r.clips += data.ids.len();
            let valid: Vec<u8> = hdf5::File::open(file)
                .and_then(|f| f.dataset("valid")?.read_raw())
                .map_err(corrupt(file))?;
            if valid
                .iter()
                .zip(&data.status)
                .any(|(&v, st)| (v != 0) != st.is_valid())
            {
                return Err(CacheError::Corrupt {
                    file: file.clone(),
                    message: "`valid` disagrees with `invalid_reason`".into(),
                });
            }
            r.steps += data.status.len();
            r.valid_steps += data.status.iter().filter(|st| st.is_valid()).count();
            r.bytes += std::fs::metadata(file).map_err(io(file))?.len();
        }
        Ok(r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta(dim: usize) -> CacheMeta {
        CacheMeta {
            schema_version: SCHEMA_VERSION,
            pooling: Pooling::default(),
            unihand_config: serde_json::json!({"latent": dim}),
            checkpoint_hash: "abc".into(),
            data_fingerprint: "d1".into(),
            seed: 0,
            dim,
            steps: vec!["a".into(), "b".into()],
            precision: "f32".into(),
        }
    }

    fn shard(ids: &[&str], first: usize, d: usize) -> ShardData {
        let n = ids.len();
        ShardData {
            ids: ids.iter().map(|s| s.to_string()).collect(),
            videos: ids.iter().map(|_| "V".to_string()).collect(),
            features: (first..first + n * 2 * d).map(|x| x as f32).collect(),
            status: (0..n * 2)
                .map(|i| {
                    if i == 1 {
                        StepStatus::NoUsableHand
                    } else {
                        StepStatus::Valid
                    }
                })
                .collect(),
            frames: (0..n * 2).map(|i| 5 + i as u32).collect(),
            sequences: None,
        }
    }

    #[test]
    fn processes_opening_a_finished_cache_at_once_do_not_race() {
        // `run --workers` children open the parent's finished cache together: opening writes
        // nothing then, and a write never shares its temporary file with another writer
        let d = tempfile::tempdir().unwrap();
        let mut w = HmCacheWriter::open(d.path(), meta(3), false).unwrap();
        w.write_shard(&shard(&["c1", "c2"], 0, 3)).unwrap();
        let before = std::fs::read_to_string(d.path().join("cache.json")).unwrap();
        std::thread::scope(|s| {
            for _ in 0..8 {
                s.spawn(|| {
                    for _ in 0..20 {
                        let w = HmCacheWriter::open(d.path(), meta(3), false).unwrap();
                        assert_eq!(w.done_clips().unwrap().len(), 2);
                    }
                });
            }
        });
        assert_eq!(
            std::fs::read_to_string(d.path().join("cache.json")).unwrap(),
            before
        );
        let leftovers: Vec<String> = std::fs::read_dir(d.path())
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".tmp"))
            .collect();
        assert!(leftovers.is_empty(), "{leftovers:?}");
    }

    #[test]
    fn shards_round_trip_resume_and_refuse_mismatch() {
        let d = tempfile::tempdir().unwrap();
        let mut w = HmCacheWriter::open(d.path(), meta(3), false).unwrap();
        w.write_shard(&shard(&["c1", "c2"], 0, 3)).unwrap();
        w.fail_at_shard = Some(1);
        assert!(w.write_shard(&shard(&["c3"], 100, 3)).is_err());
        // after the failure: the finished shard reads back, the partial one is ignored
        let c = HmCache::open(d.path()).unwrap();
        assert_eq!(c.len(), 2);
        let g = c.get("c2").unwrap();
        assert_eq!(g.features, (6..12).map(|x| x as f32).collect::<Vec<_>>());
        assert_eq!(
            (g.status, g.frames, g.video),
            (
                vec![StepStatus::Valid, StepStatus::Valid],
                vec![7, 8],
                "V".to_string()
            )
        );
        assert_eq!(
            c.get("c1").unwrap().status,
            vec![StepStatus::Valid, StepStatus::NoUsableHand]
        );
        assert!(c
            .get("c3")
            .unwrap_err()
            .to_string()
            .contains("`c3` is not in the cache"));
        assert_eq!(c.verify().unwrap().clips, 2);
        // a rerun resumes: the done clips are known, the stale partial is gone
        let mut w = HmCacheWriter::open(d.path(), meta(3), false).unwrap();
        assert_eq!(
            w.done_clips().unwrap().into_iter().collect::<Vec<_>>(),
            vec!["c1".to_string(), "c2".to_string()]
        );
        w.write_shard(&shard(&["c3"], 100, 3)).unwrap();
        assert_eq!(HmCache::open(d.path()).unwrap().len(), 3);
        // a clip id with a NUL byte is refused by name, not a panic
        let e = w
            .write_shard(&shard(&["c\0x"], 0, 3))
            .unwrap_err()
            .to_string();
        assert!(e.contains("NUL byte") && e.contains("c\\0x"), "{e}");
        // a shard of the wrong shape is refused before anything is written
        let mut bad = shard(&["c4"], 0, 3);
        bad.features.pop();
        assert!(w
            .write_shard(&bad)
            .unwrap_err()
            .to_string()
            .contains("`features`"));
        // another meta is refused by name, unless forced
        let e = HmCacheWriter::open(d.path(), meta(4), false)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("Uni-Hand config") || e.contains("width"), "{e}");
        let c = HmCache::open(d.path()).unwrap();
        assert!(c.check(&meta(4)).is_err() && c.check(&meta(3)).is_ok());
        HmCacheWriter::open(d.path(), meta(4), true).unwrap();
        assert_eq!(HmCache::open(d.path()).unwrap().len(), 0);
    }

    #[test]
    fn precision_is_part_of_the_meta_and_defaults_to_f32() {
        let d = tempfile::tempdir().unwrap();
        HmCacheWriter::open(d.path(), meta(2), false)
            .unwrap()
            .write_shard(&shard(&["a"], 0, 2))
            .unwrap();
        let bf16 = CacheMeta {
            precision: "bf16".into(),
            ..meta(2)
        };
        let e = HmCacheWriter::open(d.path(), bf16.clone(), false)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("another precision") && e.contains("bf16"), "{e}");
        assert!(HmCache::open(d.path()).unwrap().check(&bf16).is_err());
        // a meta written before the field existed reads as f32
        let p = d.path().join("cache.json");
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        v.as_object_mut().unwrap().remove("precision");
        std::fs::write(&p, v.to_string()).unwrap();
        assert_eq!(HmCache::open(d.path()).unwrap().meta.precision, "f32");
    }

    #[test]
    fn an_older_schema_is_refused_by_name() {
        let d = tempfile::tempdir().unwrap();
        HmCacheWriter::open(d.path(), meta(2), false)
            .unwrap()
            .write_shard(&shard(&["a"], 0, 2))
            .unwrap();
        let p = d.path().join("cache.json");
        let text = std::fs::read_to_string(&p).unwrap().replace(
            &format!("\"schema_version\": {SCHEMA_VERSION}"),
            "\"schema_version\": 1",
        );
        std::fs::write(&p, text).unwrap();
        let e = HmCache::open(d.path()).err().unwrap().to_string();
        assert!(e.contains("cache schema 1") && e.contains("--force"), "{e}");
        // the writer refuses it too, unless forced
        assert!(HmCacheWriter::open(d.path(), meta(2), false)
            .err()
            .unwrap()
            .to_string()
            .contains("schema version"));
    }

    #[test]
    fn missing_and_damaged_shards_are_named_and_recomputed() {
        let d = tempfile::tempdir().unwrap();
        let mut w = HmCacheWriter::open(d.path(), meta(2), false).unwrap();
        for (k, ids) in [["a", "b"], ["c", "d"], ["e", "f"]].iter().enumerate() {
            w.write_shard(&shard(ids, 10 * k, 2)).unwrap();
        }
        std::fs::remove_file(d.path().join("shard-00001.h5")).unwrap();
        let e = HmCache::open(d.path()).err().unwrap().to_string();
        assert!(
            e.contains("shard-00001.h5") && e.contains("missing") && e.contains("2 clips"),
            "{e}"
        );
        // damage another: truncated to half its size
        let p = d.path().join("shard-00002.h5");
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
        // the writer drops both and the rerun recomputes their clips
        let w = HmCacheWriter::open(d.path(), meta(2), false).unwrap();
        assert_eq!(
            w.dropped,
            vec!["shard-00001.h5".to_string(), "shard-00002.h5".to_string()]
        );
        assert_eq!(w.done_clips().unwrap().len(), 2);
        assert_eq!(HmCache::open(d.path()).unwrap().len(), 2);
        // flipped bytes of the same length are caught by verify's hash
        let p = d.path().join("shard-00000.h5");
        let mut bytes = std::fs::read(&p).unwrap();
        let n = bytes.len();
        bytes[n - 9] ^= 0xff;
        std::fs::write(&p, &bytes).unwrap();
        let e = HmCache::open(d.path())
            .unwrap()
            .verify()
            .unwrap_err()
            .to_string();
        assert!(e.contains("shard-00000.h5") && e.contains("hash"), "{e}");
    }

    #[test]
    fn sequences_are_stored_when_asked() {
        let d = tempfile::tempdir().unwrap();
        let mut m = meta(2);
        m.pooling.sequences = true;
        let mut w = HmCacheWriter::open(d.path(), m, false).unwrap();
        let mut s = shard(&["a"], 0, 2);
        s.sequences = Some(Sequences {
            seq_len: 3,
            values: (0..2 * 2 * 3 * 2).map(|x| x as f32).collect(),
            usable: vec![true, false, true, true],
        });
        w.write_shard(&s).unwrap();
        let c = HmCache::open(d.path()).unwrap();
        assert_eq!(c.shard(0).unwrap(), s);
        let mut no = shard(&["b"], 0, 2);
        no.sequences = None;
        assert!(w.write_shard(&no).is_err());
    }
}
