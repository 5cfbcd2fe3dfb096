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
}

impl DataRoot {
    /// The data root's fingerprint: the annotation CSVs, hands.csv's size and world.json if
    /// present (it keys the trained Uni-Hand and the caches built from this root).
    pub fn fingerprint(&self) -> String {
        let read = |n: &str| std::fs::read(self.path.join(n)).unwrap_or_default();
        let hands = std::fs::metadata(self.path.join("hands.csv"))
            .map(|m| m.len())
            .unwrap_or(0)
            .to_le_bytes();
        fingerprint(&[
            &read("training.csv"),
            &read("validation.csv"),
            &read("actions.csv"),
            &read("world.json"),
            &hands,
        ])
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
