//! The HM-latent cache: per clip (annotation id), one pooled HM feature per RU-LSTM step
//! (14 anticipation + 8 early-recognition), the frame it belongs to and a validity flag, in
//! HDF5 shards that h5py reads with nothing extra (deflate + shuffle).
//!
//! Layout of a cache folder (schema 1):
//! - `cache.json`: [`CacheMeta`] (also stored in every shard as the attribute `meta`).
//! - `shard-NNNNN.h5`: datasets `clip_ids` [n] (UTF-8 strings), `features` f32 [n, S, d],
//!   `valid` u8 [n, S], `frames` u32 [n, S].
//!
//! Safety: HDF5 1.10 is not crash-safe, so each shard is written under `.partial` and renamed
//! when complete; an interrupted build leaves every finished shard readable and a rerun skips
//! the clips they hold.

use hdf5::types::VarLenUnicode;
use ndarray::{s, Array1, Array2, Array3};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::str::FromStr;

pub const SCHEMA_VERSION: u32 = 1;

/// What a cache holds and how it was made; a cache is refused when this differs from the request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheMeta {
    pub schema_version: u32,
    /// e.g. "future-mean/hands-mean/samples-1".
    pub pooling: String,
    /// The Uni-Hand config as JSON.
    pub unihand_config: serde_json::Value,
    pub checkpoint_hash: String,
    pub data_fingerprint: String,
    pub seed: u64,
    pub dim: usize,
    /// Names of the S steps, e.g. "anticipation 2.00 s", "early recognition 12.5 %".
    pub steps: Vec<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error("{file}: {message}")]
    Io { file: PathBuf, message: String },
    #[error("{file}: HDF5: {message}")]
    Hdf5 { file: PathBuf, message: String },
    #[error("{dir}: the cache was made with another {field} (cache: {cache}; requested: {requested}); pass --force to rebuild it")]
    Mismatch { dir: PathBuf, field: String, cache: String, requested: String },
    #[error("{dir}: clip `{clip}` is not in the cache")]
    MissingClip { dir: PathBuf, clip: String },
    #[error("{file}: corrupt shard: {message}")]
    Corrupt { file: PathBuf, message: String },
    #[error("{dir}: no cache here (no cache.json)")]
    NoCache { dir: PathBuf },
}

fn h5(file: &Path) -> impl Fn(hdf5::Error) -> CacheError + '_ {
    move |e| CacheError::Hdf5 { file: file.to_path_buf(), message: e.to_string() }
}

fn io(file: &Path) -> impl Fn(std::io::Error) -> CacheError + '_ {
    move |e| CacheError::Io { file: file.to_path_buf(), message: e.to_string() }
}

fn shard_name(k: usize) -> String {
    format!("shard-{k:05}.h5")
}

/// Compares two metas field by field, naming the first that differs.
fn first_difference(a: &CacheMeta, b: &CacheMeta) -> Option<(String, String, String)> {
    let fields = [
        ("schema version", a.schema_version.to_string(), b.schema_version.to_string()),
        ("pooling", a.pooling.clone(), b.pooling.clone()),
        ("Uni-Hand config", a.unihand_config.to_string(), b.unihand_config.to_string()),
        ("checkpoint", a.checkpoint_hash.clone(), b.checkpoint_hash.clone()),
        ("data fingerprint", a.data_fingerprint.clone(), b.data_fingerprint.clone()),
        ("seed", a.seed.to_string(), b.seed.to_string()),
        ("width", a.dim.to_string(), b.dim.to_string()),
        ("steps", a.steps.join("|"), b.steps.join("|")),
    ];
    fields.into_iter().find(|(_, x, y)| x != y).map(|(f, x, y)| (f.to_string(), x, y))
}

/// Writes shards of a cache.
pub struct HmCacheWriter {
    dir: PathBuf,
    meta: CacheMeta,
    next_shard: usize,
    /// Test hook: fail when writing this shard (simulates a crash or a full disk).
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
            let old: CacheMeta = serde_json::from_str(&text).map_err(|e| CacheError::Corrupt { file: mp.clone(), message: e.to_string() })?;
            if let Some((field, cache, requested)) = first_difference(&old, &meta) {
                if !force {
                    return Err(CacheError::Mismatch { dir, field, cache, requested });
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
        let tmp = mp.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(&meta).expect("meta serialises")).map_err(io(&tmp))?;
        std::fs::rename(&tmp, &mp).map_err(io(&mp))?;
        let next_shard = shard_files(&dir)?.len();
        Ok(HmCacheWriter { dir, meta, next_shard, fail_at_shard: None })
    }

    /// Clips already in complete shards (skipped by a resumed build).
    pub fn done_clips(&self) -> Result<BTreeSet<String>, CacheError> {
        let mut out = BTreeSet::new();
        for f in shard_files(&self.dir)? {
            out.extend(read_ids(&f)?);
        }
        Ok(out)
    }

    /// Writes one shard: `features` [n, S, d], `valid` [n, S], `frames` [n, S].
    pub fn write_shard(&mut self, ids: &[String], features: &[f32], valid: &[bool], frames: &[u32]) -> Result<PathBuf, CacheError> {
        let (n, s, d) = (ids.len(), self.meta.steps.len(), self.meta.dim);
        assert_eq!(features.len(), n * s * d, "features must be n x S x d");
        let k = self.next_shard;
        let fin = self.dir.join(shard_name(k));
        let part = self.dir.join(format!("{}.partial", shard_name(k)));
        if self.fail_at_shard == Some(k) {
            // a half-written shard, as a crash would leave it
            std::fs::write(&part, b"\x89HDF\r\n\x1a\n truncated").map_err(io(&part))?;
            return Err(CacheError::Io { file: part, message: "injected failure (test hook)".into() });
        }
        {
            let file = hdf5::File::create(&part).map_err(h5(&part))?;
            let ids_arr: Array1<VarLenUnicode> = ids.iter().map(|i| VarLenUnicode::from_str(i).expect("clip ids are valid strings")).collect();
            file.new_dataset_builder().with_data(&ids_arr).create("clip_ids").map_err(h5(&part))?;
            let feats = Array3::from_shape_vec((n, s, d), features.to_vec()).expect("shape checked");
            let chunk = (n.clamp(1, 64), s, d);
            file.new_dataset_builder().chunk(chunk).shuffle().deflate(4).with_data(&feats).create("features").map_err(h5(&part))?;
            let v = Array2::from_shape_vec((n, s), valid.iter().map(|&b| b as u8).collect()).expect("shape");
            file.new_dataset_builder().with_data(&v).create("valid").map_err(h5(&part))?;
            let fr = Array2::from_shape_vec((n, s), frames.to_vec()).expect("shape");
            file.new_dataset_builder().with_data(&fr).create("frames").map_err(h5(&part))?;
            let meta = VarLenUnicode::from_str(&serde_json::to_string(&self.meta).expect("meta")).expect("utf-8");
            file.new_attr::<VarLenUnicode>().shape(()).create("meta").map_err(h5(&part))?.as_writer().write_scalar(&meta).map_err(h5(&part))?;
            file.new_attr::<u32>().shape(()).create("schema_version").map_err(h5(&part))?.as_writer().write_scalar(&SCHEMA_VERSION).map_err(h5(&part))?;
            file.flush().map_err(h5(&part))?;
        }
        std::fs::rename(&part, &fin).map_err(io(&fin))?;
        self.next_shard += 1;
        Ok(fin)
    }
}

fn shard_files(dir: &Path) -> Result<Vec<PathBuf>, CacheError> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io(dir))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("shard-") && n.to_string_lossy().ends_with(".h5")))
        .collect();
    v.sort();
    Ok(v)
}

fn read_ids(file: &Path) -> Result<Vec<String>, CacheError> {
    let corrupt = |e: hdf5::Error| CacheError::Corrupt { file: file.to_path_buf(), message: e.to_string() };
    let f = hdf5::File::open(file).map_err(corrupt)?;
    let ids: Vec<VarLenUnicode> = f.dataset("clip_ids").map_err(corrupt)?.read_raw().map_err(corrupt)?;
    Ok(ids.into_iter().map(|s| s.as_str().to_string()).collect())
}

/// The cached steps of one clip.
#[derive(Debug, Clone, PartialEq)]
pub struct ClipFeatures {
    /// [S, d]
    pub features: Vec<f32>,
    pub valid: Vec<bool>,
    pub frames: Vec<u32>,
}

/// A read-only cache.
pub struct HmCache {
    pub dir: PathBuf,
    pub meta: CacheMeta,
    index: HashMap<String, (usize, usize)>,
    shards: Vec<PathBuf>,
}

impl HmCache {
    /// Opens a cache and indexes its shards (a corrupt shard is named).
    pub fn open(dir: impl AsRef<Path>) -> Result<Self, CacheError> {
        let dir = dir.as_ref().to_path_buf();
        let mp = dir.join("cache.json");
        if !mp.exists() {
            return Err(CacheError::NoCache { dir });
        }
        let meta: CacheMeta = serde_json::from_str(&std::fs::read_to_string(&mp).map_err(io(&mp))?).map_err(|e| CacheError::Corrupt { file: mp.clone(), message: e.to_string() })?;
        let shards = shard_files(&dir)?;
        let mut index = HashMap::new();
        for (k, f) in shards.iter().enumerate() {
            for (row, id) in read_ids(f)?.into_iter().enumerate() {
                index.insert(id, (k, row));
            }
        }
        Ok(HmCache { dir, meta, index, shards })
    }

    /// Refuses a cache whose meta differs from the request, naming the field.
    pub fn check(&self, requested: &CacheMeta) -> Result<(), CacheError> {
        match first_difference(&self.meta, requested) {
            None => Ok(()),
            Some((field, cache, requested)) => Err(CacheError::Mismatch { dir: self.dir.clone(), field, cache, requested }),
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
    pub fn clips(&self) -> impl Iterator<Item = &str> {
        self.index.keys().map(|s| s.as_str())
    }
    pub fn shard_count(&self) -> usize {
        self.shards.len()
    }

    /// The cached steps of one clip.
    pub fn get(&self, clip: &str) -> Result<ClipFeatures, CacheError> {
        let &(k, row) = self.index.get(clip).ok_or_else(|| CacheError::MissingClip { dir: self.dir.clone(), clip: clip.to_string() })?;
        let file = &self.shards[k];
        let corrupt = |e: hdf5::Error| CacheError::Corrupt { file: file.clone(), message: e.to_string() };
        let f = hdf5::File::open(file).map_err(corrupt)?;
        let feats: Array3<f32> = f.dataset("features").map_err(corrupt)?.read_slice(s![row..row + 1, .., ..]).map_err(corrupt)?;
        let valid: Array2<u8> = f.dataset("valid").map_err(corrupt)?.read_slice(s![row..row + 1, ..]).map_err(corrupt)?;
        let frames: Array2<u32> = f.dataset("frames").map_err(corrupt)?.read_slice(s![row..row + 1, ..]).map_err(corrupt)?;
        Ok(ClipFeatures { features: feats.iter().copied().collect(), valid: valid.iter().map(|&v| v != 0).collect(), frames: frames.iter().copied().collect() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta(dim: usize) -> CacheMeta {
        CacheMeta { schema_version: SCHEMA_VERSION, pooling: "future-mean".into(), unihand_config: serde_json::json!({"latent": dim}), checkpoint_hash: "abc".into(), data_fingerprint: "d1".into(), seed: 0, dim, steps: vec!["a".into(), "b".into()] }
    }

    #[test]
    fn shards_round_trip_resume_and_refuse_mismatch() {
        let d = tempfile::tempdir().unwrap();
        let mut w = HmCacheWriter::open(d.path(), meta(3), false).unwrap();
        let feats: Vec<f32> = (0..12).map(|x| x as f32).collect();
        w.write_shard(&["c1".into(), "c2".into()], &feats, &[true, false, true, true], &[5, 6, 7, 8]).unwrap();
        w.fail_at_shard = Some(1);
        assert!(w.write_shard(&["c3".into()], &feats[..6], &[true, true], &[1, 2]).is_err());
        // after the failure: the finished shard reads back, the partial one is ignored
        let c = HmCache::open(d.path()).unwrap();
        assert_eq!(c.len(), 2);
        let g = c.get("c2").unwrap();
        assert_eq!(g.features, (6..12).map(|x| x as f32).collect::<Vec<_>>());
        assert_eq!(g.valid, vec![true, true]);
        assert_eq!(g.frames, vec![7, 8]);
        assert!(c.get("c3").unwrap_err().to_string().contains("`c3` is not in the cache"));
        // a rerun resumes: the done clips are known, the stale partial is gone
        let mut w = HmCacheWriter::open(d.path(), meta(3), false).unwrap();
        assert_eq!(w.done_clips().unwrap().into_iter().collect::<Vec<_>>(), vec!["c1".to_string(), "c2".to_string()]);
        w.write_shard(&["c3".into()], &feats[..6], &[true, true], &[1, 2]).unwrap();
        assert_eq!(HmCache::open(d.path()).unwrap().len(), 3);
        // another meta is refused by name, unless forced
        let e = HmCacheWriter::open(d.path(), meta(4), false).err().unwrap().to_string();
        assert!(e.contains("Uni-Hand config") || e.contains("width"), "{e}");
        let c = HmCache::open(d.path()).unwrap();
        assert!(c.check(&meta(4)).is_err() && c.check(&meta(3)).is_ok());
        HmCacheWriter::open(d.path(), meta(4), true).unwrap();
        assert_eq!(HmCache::open(d.path()).unwrap().len(), 0);
    }
}
