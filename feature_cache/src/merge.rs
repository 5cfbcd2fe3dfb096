//! Sharded cache builds: each task of a cluster job builds the clips of its videos into
//! `DIR/part-K-of-N/` (a complete cache with the same meta) and records, when it finishes,
//! `part.json`: where each of its clips stands in the unsharded build's order. `merge` writes the
//! parts into `DIR` in that order and in shards of the same size, so the merged cache is the
//! unsharded build's, shard for shard (a feature depends only on its clip's video and frame).

use crate::hm_cache::{io, write_atomic, CacheError, HmCache, HmCacheWriter, Sequences, ShardData};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The record of a finished part.
pub const PART_FILE: &str = "part.json";

/// A part of a sharded build: task `shard` of `of` (0-based).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardSpec {
    pub shard: usize,
    pub of: usize,
}

impl ShardSpec {
    /// The part's folder inside the cache folder.
    pub fn dir(self, cache: &Path) -> PathBuf {
        cache.join(format!("part-{}-of-{}", self.shard, self.of))
    }
}

impl std::str::FromStr for ShardSpec {
    type Err = String;
    /// `K/N` with 0 <= K < N (a Slurm array task id and the array's size).
    fn from_str(s: &str) -> Result<Self, String> {
        let (k, n) = s
            .split_once('/')
            .ok_or_else(|| format!("`{s}`: expected K/N, e.g. 0/4"))?;
        let parse = |v: &str, what: &str| {
            v.trim()
                .parse::<usize>()
                .map_err(|_| format!("`{s}`: {what} `{v}` is not a whole number"))
        };
        let (shard, of) = (parse(k, "K")?, parse(n, "N")?);
        if of == 0 || shard >= of {
            return Err(format!("`{s}`: need 0 <= K < N"));
        }
        Ok(ShardSpec { shard, of })
    }
}

/// What a finished part holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PartRecord {
    pub spec: ShardSpec,
    /// Clips of the unsharded build (every part computes the same list).
    pub total: usize,
    /// For each of this part's clips, by id: its position in the unsharded build's order.
    pub positions: BTreeMap<String, usize>,
}

impl PartRecord {
    pub fn write(&self, part_dir: &Path) -> Result<(), CacheError> {
        write_atomic(
            &part_dir.join(PART_FILE),
            &serde_json::to_string_pretty(self).expect("part record serialises"),
        )
    }

    /// The record of a finished part (`None`: unfinished).
    pub fn read(part_dir: &Path) -> Result<Option<Self>, CacheError> {
        let p = part_dir.join(PART_FILE);
        if !p.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&p).map_err(io(&p))?;
        serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| CacheError::Corrupt {
                file: p,
                message: e.to_string(),
            })
    }
}

#[derive(Debug, thiserror::Error)]
pub enum MergeError {
    #[error(transparent)]
    Cache(#[from] CacheError),
    #[error("{dir}: no part-K-of-N folders to merge (build them with `cache build --shard K/N`)")]
    NoParts { dir: PathBuf },
    #[error("{dir}: parts of different sharding ({a} and {b} tasks); remove the stale ones")]
    MixedSharding { dir: PathBuf, a: usize, b: usize },
    #[error("{part}: missing or unfinished (no {PART_FILE}); rerun array task {shard} (`cache build --shard {shard}/{of}`), then merge again")]
    Unfinished {
        part: PathBuf,
        shard: usize,
        of: usize,
    },
    #[error(
        "{part}: holds {found} clips but its {PART_FILE} lists {listed}; rerun array task {shard}"
    )]
    Incomplete {
        part: PathBuf,
        shard: usize,
        found: usize,
        listed: usize,
    },
    #[error("{part}: {message}")]
    Inconsistent { part: PathBuf, message: String },
}

/// What a merge did.
#[derive(Debug, Clone, Serialize)]
pub struct MergeSummary {
    pub parts: usize,
    pub clips: usize,
    /// Clips written by this call (the rest were merged by an earlier, interrupted one).
    pub written: usize,
    pub shards: usize,
}

/// Merges every `part-K-of-N` folder of `dir` into the cache `dir` itself, in the unsharded
/// build's clip order and `clips_per_shard` clips a shard. Refuses parts that are missing,
/// unfinished, of another meta or overlapping; an interrupted merge resumes.
pub fn merge(dir: &Path, clips_per_shard: usize) -> Result<MergeSummary, MergeError> {
    let parts = find_parts(dir)?;
    let of = parts[0].0.of;
    let mut caches = Vec::new();
    let mut order: Vec<Option<(usize, String)>> = Vec::new();
    for shard in 0..of {
        let spec = ShardSpec { shard, of };
        let part = spec.dir(dir);
        let record = PartRecord::read(&part)?.ok_or_else(|| MergeError::Unfinished {
            part: part.clone(),
            shard,
            of,
        })?;
        let cache = HmCache::open(&part)?;
        if cache.len() != record.positions.len() {
            return Err(MergeError::Incomplete {
                part,
                shard,
                found: cache.len(),
                listed: record.positions.len(),
            });
        }
        let inconsistent = |message: String| MergeError::Inconsistent {
            part: part.clone(),
            message,
        };
        if let Some((first, _)) = caches.first() {
            let first: &HmCache = first;
            cache.check(&first.meta)?;
            if order.len() != record.total {
                return Err(inconsistent(format!(
                    "its build had {} clips, part 0's {}",
                    record.total,
                    order.len()
                )));
            }
        } else {
            order = vec![None; record.total];
        }
        for (clip, &at) in &record.positions {
            let slot = order.get_mut(at).ok_or_else(|| {
                inconsistent(format!("clip {clip} at position {at} of {}", record.total))
            })?;
            if let Some((other, _)) = slot {
                return Err(inconsistent(format!(
                    "clip position {at} ({clip}) is also in part {other}"
                )));
            }
            *slot = Some((shard, clip.clone()));
        }
        caches.push((cache, record));
    }
    let missing = order.iter().filter(|s| s.is_none()).count();
    if missing > 0 {
        return Err(MergeError::Inconsistent {
            part: dir.to_path_buf(),
            message: format!("{missing} clips of the build are in no part"),
        });
    }
    let meta = caches[0].0.meta.clone();
    let mut w = HmCacheWriter::open(dir, meta.clone(), false)?;
    let done = w.done_clips()?;
    let todo: Vec<(usize, String)> = order
        .into_iter()
        .flatten()
        .filter(|(_, c)| !done.contains(c))
        .collect();
    let mut rows = RowReader::default();
    let mut written = 0;
    for chunk in todo.chunks(clips_per_shard.max(1)) {
        let mut out = ShardData::empty(meta.pooling.sequences);
        for (shard, clip) in chunk {
            rows.push_row(&caches[*shard].0, clip, &mut out)?;
        }
        w.write_shard(&out)?;
        written += chunk.len();
    }
    let merged = HmCache::open(dir)?;
    Ok(MergeSummary {
        parts: of,
        clips: merged.len(),
        written,
        shards: merged.shard_count(),
    })
}

/// The part folders of `dir`, checked to be of one sharding.
fn find_parts(dir: &Path) -> Result<Vec<(ShardSpec, PathBuf)>, MergeError> {
    let mut parts = Vec::new();
    for e in std::fs::read_dir(dir).map_err(io(dir))?.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(rest) = name.strip_prefix("part-") else {
            continue;
        };
        let Some((k, n)) = rest.split_once("-of-") else {
            continue;
        };
        if let (Ok(shard), Ok(of)) = (k.parse(), n.parse()) {
            parts.push((ShardSpec { shard, of }, e.path()));
        }
    }
    parts.sort_by_key(|(s, _)| (s.of, s.shard));
    let Some(first) = parts.first() else {
        return Err(MergeError::NoParts {
            dir: dir.to_path_buf(),
        });
    };
    if let Some(other) = parts.iter().find(|(s, _)| s.of != first.0.of) {
        return Err(MergeError::MixedSharding {
            dir: dir.to_path_buf(),
            a: first.0.of,
            b: other.0.of,
        });
    }
    Ok(parts)
}

/// Reads clips' rows from part caches, keeping the last shard read of each part (a part is read
/// in order, so each of its shards is read once).
#[derive(Default)]
struct RowReader {
    loaded: BTreeMap<PathBuf, (usize, ShardData)>,
}

impl RowReader {
    fn push_row(
        &mut self,
        cache: &HmCache,
        clip: &str,
        out: &mut ShardData,
    ) -> Result<(), CacheError> {
        let (k, row) = cache.locate(clip)?;
        let stale = self
            .loaded
            .get(&cache.dir)
            .is_none_or(|(loaded, _)| *loaded != k);
        if stale {
            self.loaded.insert(cache.dir.clone(), (k, cache.shard(k)?));
        }
        let (_, data) = &self.loaded[&cache.dir];
        out.push_row_of(data, row, cache.meta.steps.len(), cache.meta.dim);
        Ok(())
    }
}

impl ShardData {
    /// A shard with no clips (with or without full sequences).
    pub fn empty(sequences: bool) -> Self {
        ShardData {
            ids: Vec::new(),
            videos: Vec::new(),
            features: Vec::new(),
            status: Vec::new(),
            frames: Vec::new(),
            sequences: sequences.then(|| Sequences {
                seq_len: 0,
                values: Vec::new(),
                usable: Vec::new(),
            }),
        }
    }

    /// Appends clip `row` of `from` (S steps of width d).
    pub fn push_row_of(&mut self, from: &ShardData, row: usize, s: usize, d: usize) {
        self.ids.push(from.ids[row].clone());
        self.videos.push(from.videos[row].clone());
        self.features
            .extend_from_slice(&from.features[row * s * d..(row + 1) * s * d]);
        self.status
            .extend_from_slice(&from.status[row * s..(row + 1) * s]);
        self.frames
            .extend_from_slice(&from.frames[row * s..(row + 1) * s]);
        if let (Some(to), Some(src)) = (self.sequences.as_mut(), from.sequences.as_ref()) {
            let per = s * 2 * src.seq_len * d;
            to.seq_len = src.seq_len;
            to.values
                .extend_from_slice(&src.values[row * per..(row + 1) * per]);
            to.usable
                .extend_from_slice(&src.usable[row * s * 2..(row + 1) * s * 2]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shard_specs_parse_and_name_their_errors() {
        let s: ShardSpec = "2/5".parse().unwrap();
        assert_eq!(s, ShardSpec { shard: 2, of: 5 });
        assert_eq!(s.dir(Path::new("c")), Path::new("c/part-2-of-5"));
        for bad in ["5/5", "1", "a/3", "0/0"] {
            assert!(bad.parse::<ShardSpec>().is_err(), "{bad}");
        }
    }
}
