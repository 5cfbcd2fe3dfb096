//! A data root: RU-LSTM's layout plus hand tracks, opened and validated through the readers of
//! the crates that own each file (rulstm: CSVs; feature_cache: LMDB; hmf: tracks, homographies).

use feature_cache::FeatureStore;
use hmf::{HandTracks, Homographies};
use rulstm::Annotations;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum DataRootError {
    #[error("{0}: not a folder")]
    NotADir(PathBuf),
    #[error("{0}: required file or folder is missing")]
    Missing(PathBuf),
    #[error(transparent)]
    Annotations(#[from] rulstm::AnnotationError),
    #[error(transparent)]
    Store(#[from] feature_cache::StoreError),
    #[error(transparent)]
    Input(#[from] hmf::InputError),
    #[error("{store}: features of `{key}` in `{split}` ({segment_id}) are missing; the samplers need them")]
    MissingFrame {
        store: PathBuf,
        split: &'static str,
        segment_id: String,
        key: String,
    },
    #[error(transparent)]
    Cache(#[from] feature_cache::hm_cache::CacheError),
    #[error("{path}: reading it for the data fingerprint: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("HM cache: clip {clip} has no step at frame {frame}")]
    HmStep { clip: String, frame: u32 },
}

/// An opened data root.
pub struct DataRoot {
    pub path: PathBuf,
    pub annotations: Annotations,
    pub rgb: FeatureStore,
    pub flow: FeatureStore,
    pub obj: Option<FeatureStore>,
    pub tracks: HandTracks,
    /// `None` when `homographies.csv` is absent: egomotion is then the identity.
    pub homographies: Option<Homographies>,
    fingerprint: std::sync::OnceLock<String>,
}

impl DataRoot {
    /// The data root's fingerprint: every file the runs read, by content (the split and action
    /// CSVs, world.json, the hand tracks, their coverage, the homographies and each LMDB store's
    /// data file), each with its name and whether it is present. It keys the trained Uni-Hand, the
    /// HM caches built from this root and the run folders. Computed once per opened root.
    pub fn fingerprint(&self) -> Result<String, DataRootError> {
        if let Some(fp) = self.fingerprint.get() {
            return Ok(fp.clone());
        }
        let fp = content_fingerprint(&self.path)?;
        Ok(self.fingerprint.get_or_init(|| fp).clone())
    }

    /// Opens and validates every file of the layout (see `docs/data_root.md`).
    pub fn open(path: impl AsRef<Path>) -> Result<Self, DataRootError> {
        let path = path.as_ref().to_path_buf();
        if !path.is_dir() {
            return Err(DataRootError::NotADir(path));
        }
        let need = |name: &str| -> Result<PathBuf, DataRootError> {
            let p = path.join(name);
            if p.exists() {
                Ok(p)
            } else {
                Err(DataRootError::Missing(p))
            }
        };
        let annotations = Annotations::read(&path)?;
        let rgb = FeatureStore::open(need("rgb")?)?;
        let flow = FeatureStore::open(need("flow")?)?;
        let obj = if path.join("obj").exists() {
            Some(FeatureStore::open(path.join("obj"))?)
        } else {
            None
        };
        let coverage = path.join("hands_coverage.csv");
        let tracks = HandTracks::read(
            need("hands.csv")?,
            coverage.exists().then_some(coverage.as_path()),
        )?;
        let hp = path.join("homographies.csv");
        let homographies = if hp.exists() {
            Some(Homographies::read(&hp)?)
        } else {
            None
        };
        Ok(DataRoot {
            path,
            annotations,
            rgb,
            flow,
            obj,
            tracks,
            homographies,
            fingerprint: std::sync::OnceLock::new(),
        })
    }

    /// Reads every frame RU-LSTM's samplers read for the kept segments from the rgb and flow
    /// stores (and obj when present) and checks each value as `run` does (a whole number of
    /// float32 of the store's width, all finite), naming the first missing or bad key.
    pub fn check_sampler_frames(&self) -> Result<usize, DataRootError> {
        let cfg = rulstm::SamplerConfig::default();
        let stores: Vec<&FeatureStore> = [Some(&self.rgb), Some(&self.flow), self.obj.as_ref()]
            .into_iter()
            .flatten()
            .collect();
        let mut n = 0;
        for (split, segs) in [
            ("training", &self.annotations.training),
            ("validation", &self.annotations.validation),
        ] {
            for s in segs.iter() {
                let past = rulstm::anticipation_frames(s.start_frame, &cfg);
                if !past.valid {
                    continue;
                }
                let er = rulstm::early_recognition_frames(s.start_frame, s.end_frame, 8);
                let frames: Vec<u32> = past.frames.iter().map(|&f| f as u32).chain(er).collect();
                let keys: Vec<(&str, u32)> =
                    frames.iter().map(|&f| (s.video.as_str(), f)).collect();
                for store in &stores {
                    let mut values = vec![0f32; keys.len() * store.dim()];
                    store.get_many(&keys, &mut values).map_err(|e| match e {
                        feature_cache::StoreError::MissingKey { store, key } => {
                            DataRootError::MissingFrame {
                                store,
                                split,
                                segment_id: s.id.clone(),
                                key,
                            }
                        }
                        e => DataRootError::Store(e),
                    })?;
                }
                n += frames.len();
            }
        }
        Ok(n)
    }
}

/// A stable hash of byte strings, hex (FNV-1a over the parts).
pub fn fingerprint(parts: &[&[u8]]) -> String {
    format!("{:016x}", common::hash::fnv1a_parts(parts))
}

/// The files of a data root that decide a run's result (docs/data_root.md), relative to it.
pub const FINGERPRINTED: [&str; 12] = [
    "training.csv",
    "validation.csv",
    "actions.csv",
    "EPIC_many_shot_verbs.csv",
    "EPIC_many_shot_nouns.csv",
    "world.json",
    "hands.csv",
    "hands_coverage.csv",
    "homographies.csv",
    "rgb/data.mdb",
    "flow/data.mdb",
    "obj/data.mdb",
];

/// The fingerprint of the files of [`FINGERPRINTED`] under `root`: for each its name, then
/// "absent" or its length and the XXH3-128 digest of its bytes (streamed: an LMDB store of EK
/// features is tens of GB).
pub fn content_fingerprint(root: &Path) -> Result<String, DataRootError> {
    let mut parts: Vec<Vec<u8>> = Vec::new();
    for name in FINGERPRINTED {
        let path = root.join(name);
        parts.push(name.as_bytes().to_vec());
        match common::digest::file_digest(&path) {
            Ok(Some((len, digest))) => {
                parts.push(len.to_le_bytes().to_vec());
                parts.push(digest.to_le_bytes().to_vec());
            }
            Ok(None) => parts.push(b"absent".to_vec()),
            Err(source) => return Err(DataRootError::Read { path, source }),
        }
    }
    let parts: Vec<&[u8]> = parts.iter().map(|p| p.as_slice()).collect();
    Ok(fingerprint(&parts))
}
