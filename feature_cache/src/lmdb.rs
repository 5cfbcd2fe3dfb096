//! RU-LSTM's per-modality feature databases: an LMDB environment (a folder with `data.mdb`) whose
//! unnamed database maps `{video}_frame_{frame:010d}.jpg` to raw little-endian f32 values with no
//! header. The vector length is constant per store (1024 rgb/flow, 352 obj on EK55).

use heed::types::Bytes;
use heed::{CommitOrAbort, Database, Env, EnvFlags, EnvOpenOptions, RoTxn};
use std::path::{Path, PathBuf};

/// Errors of a feature store; each names the store and, where one is at fault, the key.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{store}: cannot open LMDB feature store: {message}")]
    Open { store: PathBuf, message: String },
    #[error("{store}: LMDB error: {source}")]
    Lmdb {
        store: PathBuf,
        #[source]
        source: heed::Error,
    },
    #[error("{store}: the store is empty")]
    Empty { store: PathBuf },
    #[error("{store}: missing key `{key}`")]
    MissingKey { store: PathBuf, key: String },
    #[error("{store}: key `{key}`: value of {found} bytes is not a whole number of f32 ({expected} floats expected)")]
    BadBytes {
        store: PathBuf,
        key: String,
        found: usize,
        expected: usize,
    },
    #[error("{store}: key `{key}`: {found} floats where the store holds {expected} per frame")]
    WrongLength {
        store: PathBuf,
        key: String,
        expected: usize,
        found: usize,
    },
    #[error("{store}: key `{key}`: non-finite value {value} at index {index}")]
    NonFinite {
        store: PathBuf,
        key: String,
        index: usize,
        value: f32,
    },
}

/// The LMDB key of a frame: `{video}_frame_{frame:010d}.jpg` (1-based frames at 30 fps).
pub fn frame_key(video: &str, frame: u32) -> String {
    format!("{video}_frame_{frame:010}.jpg")
}

/// Parses a frame key back into (video, frame); `None` when it is not of that form.
pub fn parse_frame_key(key: &str) -> Option<(&str, u32)> {
    let stem = key.strip_suffix(".jpg")?;
    let pos = stem.rfind("_frame_")?;
    let frame = stem[pos + 7..].parse().ok()?;
    Some((&stem[..pos], frame))
}

/// A read-only RU-LSTM feature store.
pub struct FeatureStore {
    path: PathBuf,
    env: Env,
    dim: usize,
    len: usize,
}

impl std::fmt::Debug for FeatureStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FeatureStore")
            .field("path", &self.path)
            .field("dim", &self.dim)
            .field("len", &self.len)
            .finish()
    }
}

impl FeatureStore {
    /// Opens a store read-only without a lock file (the reference opens with `lock=False`), and
    /// reads its vector length from the first entry.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, StoreError> {
        let path = path.as_ref().to_path_buf();
        if !path.join("data.mdb").is_file() {
            return Err(StoreError::Open {
                store: path.clone(),
                message: "no data.mdb in this folder".into(),
            });
        }
        // SAFETY: read-only and NO_LOCK, as the reference; nothing in this process writes to it.
        let env = unsafe {
            EnvOpenOptions::new()
                .map_size(1 << 40)
                .flags(EnvFlags::READ_ONLY | EnvFlags::NO_LOCK)
                .open(&path)
        }
        .map_err(|e| StoreError::Open {
            store: path.clone(),
            message: e.to_string(),
        })?;
        let mut store = FeatureStore {
            path,
            env,
            dim: 0,
            len: 0,
        };
        let (dim, len) = store.with_db(|db, rtxn, path| {
            let len = db.len(rtxn).map_err(|source| StoreError::Lmdb {
                store: path.to_path_buf(),
                source,
            })? as usize;
            let first = db.first(rtxn).map_err(|source| StoreError::Lmdb {
                store: path.to_path_buf(),
                source,
            })?;
            let Some((key, value)) = first else {
                return Err(StoreError::Empty {
                    store: path.to_path_buf(),
                });
            };
            if value.len() % 4 != 0 {
                return Err(StoreError::BadBytes {
                    store: path.to_path_buf(),
                    key: String::from_utf8_lossy(key).into_owned(),
                    found: value.len(),
                    expected: value.len() / 4,
                });
            }
            Ok((value.len() / 4, len))
        })?;
        store.dim = dim;
        store.len = len;
        Ok(store)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
    /// Floats per frame.
    pub fn dim(&self) -> usize {
        self.dim
    }
    /// Number of stored frames.
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    fn with_db<R>(
        &self,
        f: impl FnOnce(Database<'_, Bytes, Bytes>, &RoTxn<'_>, &Path) -> Result<R, StoreError>,
    ) -> Result<R, StoreError> {
        let lmdb = |source| StoreError::Lmdb {
            store: self.path.clone(),
            source,
        };
        let rtxn = self.env.read_txn().map_err(lmdb)?;
        let db: Database<Bytes, Bytes> = self
            .env
            .open_databases_and_commit(rtxn, |dbo, rtxn| {
                dbo.open_database(rtxn, None)
                    .map(CommitOrAbort::<_, ()>::Commit)
            })
            .map_err(lmdb)?
            .unwrap_commit()
            .ok_or_else(|| StoreError::Open {
                store: self.path.clone(),
                message: "no unnamed database".into(),
            })?;
        let rtxn = self.env.read_txn().map_err(lmdb)?;
        f(db, &rtxn, &self.path)
    }

    /// The vector of one frame, checked for length and finiteness.
    pub fn get(&self, video: &str, frame: u32) -> Result<Vec<f32>, StoreError> {
        let mut out = vec![0f32; self.dim];
        self.get_many(&[(video, frame)], &mut out)?;
        Ok(out)
    }

    /// Reads several frames in one transaction into `out` (row-major, `keys.len() x dim`).
    pub fn get_many(&self, keys: &[(&str, u32)], out: &mut [f32]) -> Result<(), StoreError> {
        assert_eq!(
            out.len(),
            keys.len() * self.dim,
            "output buffer must hold keys.len() x dim floats"
        );
        self.with_db(|db, rtxn, path| {
            for (k, &(video, frame)) in keys.iter().enumerate() {
                let key = frame_key(video, frame);
                let value = db
                    .get(rtxn, key.as_bytes())
                    .map_err(|source| StoreError::Lmdb {
                        store: path.to_path_buf(),
                        source,
                    })?
                    .ok_or_else(|| StoreError::MissingKey {
                        store: path.to_path_buf(),
                        key: key.clone(),
                    })?;
                decode_into(
                    path,
                    &key,
                    value,
                    &mut out[k * self.dim..(k + 1) * self.dim],
                )?;
            }
            Ok(())
        })
    }

    /// Whether a frame is stored.
    pub fn contains(&self, video: &str, frame: u32) -> Result<bool, StoreError> {
        self.with_db(|db, rtxn, path| {
            db.get(rtxn, frame_key(video, frame).as_bytes())
                .map(|v| v.is_some())
                .map_err(|source| StoreError::Lmdb {
                    store: path.to_path_buf(),
                    source,
                })
        })
    }

    /// The stored frames of one video, ascending (keys sort lexicographically, and the frame
    /// number is zero-padded, so a prefix scan returns them in order).
    pub fn frames_of(&self, video: &str) -> Result<Vec<u32>, StoreError> {
        let prefix = format!("{video}_frame_");
        self.with_db(|db, rtxn, path| {
            let lmdb = |source| StoreError::Lmdb {
                store: path.to_path_buf(),
                source,
            };
            let mut frames = Vec::new();
            for item in db.prefix_iter(rtxn, prefix.as_bytes()).map_err(lmdb)? {
                let (key, _) = item.map_err(lmdb)?;
                let key = String::from_utf8_lossy(key);
                if let Some((v, f)) = parse_frame_key(&key) {
                    if v == video {
                        frames.push(f);
                    }
                }
            }
            Ok(frames)
        })
    }
}

fn decode_into(path: &Path, key: &str, value: &[u8], out: &mut [f32]) -> Result<(), StoreError> {
    if value.len() % 4 != 0 {
        return Err(StoreError::BadBytes {
            store: path.to_path_buf(),
            key: key.to_string(),
            found: value.len(),
            expected: out.len(),
        });
    }
    if value.len() / 4 != out.len() {
        return Err(StoreError::WrongLength {
            store: path.to_path_buf(),
            key: key.to_string(),
            expected: out.len(),
            found: value.len() / 4,
        });
    }
    // Values may be unaligned: decode per element instead of casting the slice.
    for (o, c) in out.iter_mut().zip(value.chunks_exact(4)) {
        *o = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
    }
    if let Some((index, &value)) = out.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(StoreError::NonFinite {
            store: path.to_path_buf(),
            key: key.to_string(),
            index,
            value,
        });
    }
    Ok(())
}

/// Writes an RU-LSTM feature store. Entries are committed in batches; `finish` commits the rest.
/// A store is written into a temporary sibling folder and renamed on `finish`, so an interrupted
/// write never leaves a half store under the final name.
pub struct FeatureStoreWriter {
    final_path: PathBuf,
    tmp_path: PathBuf,
    env: Env,
    dim: usize,
    pending: Vec<(String, Vec<u8>)>,
    batch: usize,
}

impl FeatureStoreWriter {
    /// Creates a new store at `path` (which must not exist) for vectors of `dim` floats.
    pub fn create(path: impl AsRef<Path>, dim: usize) -> Result<Self, StoreError> {
        let final_path = path.as_ref().to_path_buf();
        if final_path.exists() {
            return Err(StoreError::Open {
                store: final_path,
                message: "already exists".into(),
            });
        }
        let name = final_path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let tmp_path = final_path.with_file_name(format!(".{name}.partial"));
        let _ = std::fs::remove_dir_all(&tmp_path);
        std::fs::create_dir_all(&tmp_path).map_err(|e| StoreError::Open {
            store: tmp_path.clone(),
            message: e.to_string(),
        })?;
        // SAFETY: a fresh folder that only this writer uses.
        let env =
            unsafe { EnvOpenOptions::new().map_size(1 << 38).open(&tmp_path) }.map_err(|e| {
                StoreError::Open {
                    store: tmp_path.clone(),
                    message: e.to_string(),
                }
            })?;
        Ok(FeatureStoreWriter {
            final_path,
            tmp_path,
            env,
            dim,
            pending: Vec::new(),
            batch: 4096,
        })
    }

    /// Adds one frame's vector (checked for length and finiteness).
    pub fn put(&mut self, video: &str, frame: u32, value: &[f32]) -> Result<(), StoreError> {
        let key = frame_key(video, frame);
        if value.len() != self.dim {
            return Err(StoreError::WrongLength {
                store: self.final_path.clone(),
                key,
                expected: self.dim,
                found: value.len(),
            });
        }
        if let Some((index, &v)) = value.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(StoreError::NonFinite {
                store: self.final_path.clone(),
                key,
                index,
                value: v,
            });
        }
        let bytes: Vec<u8> = value.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.pending.push((key, bytes));
        if self.pending.len() >= self.batch {
            self.flush()?;
        }
        Ok(())
    }

    /// Writes a raw value under a raw key, unchecked (for tests of the reader's checks).
    #[doc(hidden)]
    pub fn put_raw(&mut self, key: &str, bytes: Vec<u8>) -> Result<(), StoreError> {
        self.pending.push((key.to_string(), bytes));
        self.flush()
    }

    fn flush(&mut self) -> Result<(), StoreError> {
        let lmdb = |source| StoreError::Lmdb {
            store: self.tmp_path.clone(),
            source,
        };
        let wtxn = self.env.write_txn().map_err(lmdb)?;
        let db: Database<Bytes, Bytes> = self
            .env
            .create_databases_and_commit(wtxn, |dbo, wtxn| {
                dbo.create_database(wtxn, None)
                    .map(CommitOrAbort::<_, ()>::Commit)
            })
            .map_err(lmdb)?
            .unwrap_commit();
        let mut wtxn = self.env.write_txn().map_err(lmdb)?;
        for (k, v) in self.pending.drain(..) {
            db.put(&mut wtxn, k.as_bytes(), &v).map_err(lmdb)?;
        }
        wtxn.commit().map_err(lmdb)
    }

    /// Writes a file beside `data.mdb` (a summary or sidecar), so that it appears with the store
    /// on `finish` and never without it.
    pub fn write_sidecar(&self, name: &str, bytes: &[u8]) -> Result<(), StoreError> {
        let p = self.tmp_path.join(name);
        std::fs::write(&p, bytes).map_err(|e| StoreError::Open {
            store: self.final_path.clone(),
            message: format!("writing {}: {e}", p.display()),
        })
    }

    /// Commits what is pending and moves the store to its final name.
    pub fn finish(mut self) -> Result<PathBuf, StoreError> {
        self.flush()?;
        self.env.force_sync().map_err(|source| StoreError::Lmdb {
            store: self.tmp_path.clone(),
            source,
        })?;
        let (tmp, fin) = (self.tmp_path.clone(), self.final_path.clone());
        drop(self);
        std::fs::rename(&tmp, &fin).map_err(|e| StoreError::Open {
            store: fin.clone(),
            message: format!("rename from {}: {e}", tmp.display()),
        })?;
        Ok(fin)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn store_with(dir: &Path, name: &str, rows: &[(&str, u32, Vec<f32>)]) -> PathBuf {
        let mut w = FeatureStoreWriter::create(dir.join(name), rows[0].2.len()).unwrap();
        for (v, f, x) in rows {
            w.put(v, *f, x).unwrap();
        }
        w.finish().unwrap()
    }

    #[test]
    fn keys_round_trip() {
        assert_eq!(frame_key("P01_01", 52), "P01_01_frame_0000000052.jpg");
        assert_eq!(
            parse_frame_key("P01_01_frame_0000000052.jpg"),
            Some(("P01_01", 52))
        );
        assert_eq!(parse_frame_key("P01_01.jpg"), None);
    }

    #[test]
    fn write_then_read() {
        let d = tempfile::tempdir().unwrap();
        let p = store_with(
            d.path(),
            "rgb",
            &[
                ("P01_01", 7, vec![1.0, 2.0, 3.0]),
                ("P01_01", 52, vec![4.0, 5.0, 6.0]),
                ("P01_10", 3, vec![0.0, -1.0, 0.5]),
            ],
        );
        let s = FeatureStore::open(&p).unwrap();
        assert_eq!((s.dim(), s.len()), (3, 3));
        assert_eq!(s.get("P01_01", 52).unwrap(), vec![4.0, 5.0, 6.0]);
        assert_eq!(s.frames_of("P01_01").unwrap(), vec![7, 52]);
        assert!(s.frames_of("P01_1").unwrap().is_empty());
        let mut out = vec![0.0; 6];
        s.get_many(&[("P01_10", 3), ("P01_01", 7)], &mut out)
            .unwrap();
        assert_eq!(out, vec![0.0, -1.0, 0.5, 1.0, 2.0, 3.0]);
        let e = s.get("P01_01", 8).unwrap_err().to_string();
        assert!(
            e.contains("missing key `P01_01_frame_0000000008.jpg`") && e.contains("rgb"),
            "{e}"
        );
    }

    #[test]
    fn bad_values_are_named() {
        let d = tempfile::tempdir().unwrap();
        let mut w = FeatureStoreWriter::create(d.path().join("flow"), 2).unwrap();
        w.put("V", 1, &[1.0, 2.0]).unwrap();
        assert!(w
            .put("V", 2, &[1.0])
            .unwrap_err()
            .to_string()
            .contains("1 floats where the store holds 2"));
        assert!(w
            .put("V", 2, &[f32::NAN, 0.0])
            .unwrap_err()
            .to_string()
            .contains("non-finite"));
        w.put_raw(
            &frame_key("V", 3),
            [1f32, 2.0, 3.0]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
        )
        .unwrap();
        w.put_raw(
            &frame_key("V", 4),
            [f32::INFINITY, 2.0]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
        )
        .unwrap();
        w.put_raw(&frame_key("V", 5), vec![0u8; 7]).unwrap();
        let s = FeatureStore::open(w.finish().unwrap()).unwrap();
        let e = s.get("V", 3).unwrap_err().to_string();
        assert!(
            e.contains("V_frame_0000000003.jpg") && e.contains("3 floats where the store holds 2"),
            "{e}"
        );
        assert!(s
            .get("V", 4)
            .unwrap_err()
            .to_string()
            .contains("non-finite value inf at index 0"));
        assert!(s.get("V", 5).unwrap_err().to_string().contains("7 bytes"));
    }

    #[test]
    fn open_errors_name_the_folder() {
        let d = tempfile::tempdir().unwrap();
        let e = FeatureStore::open(d.path().join("nope"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("nope") && e.contains("data.mdb"), "{e}");
    }
}
