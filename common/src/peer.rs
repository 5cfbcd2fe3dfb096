//! A peer's times measured beside a benchmark: the JSON that `scripts/peers/*.py` write (the
//! reference RU-LSTM, MMTwin), read by `bench rulstm|unihand --peer FILE` so that the ratios the
//! benchmark prints are to a measurement on the same machine, not to quoted figures.

use std::path::{Path, PathBuf};

/// A peer file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum PeerError {
    #[error("{path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a peer script's JSON ({source})")]
    Parse {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{path}: field `{field}` must be a positive number of seconds, found {found}")]
    Seconds {
        path: PathBuf,
        field: String,
        found: String,
    },
    #[error("{path}: the peer was measured with `{field}` = {found}, this benchmark runs {ours}: no ratio between them")]
    Sizes {
        path: PathBuf,
        field: String,
        found: String,
        ours: u64,
    },
}

/// One peer file: its fields are read by name, each bench taking the times it compares.
#[derive(Clone, Debug)]
pub struct PeerFile {
    path: PathBuf,
    value: serde_json::Value,
}

impl PeerFile {
    pub fn read(path: &Path) -> Result<Self, PeerError> {
        let text = std::fs::read_to_string(path).map_err(|source| PeerError::Read {
            path: path.into(),
            source,
        })?;
        let value = serde_json::from_str(&text).map_err(|source| PeerError::Parse {
            path: path.into(),
            source,
        })?;
        Ok(PeerFile {
            path: path.into(),
            value,
        })
    }

    /// The peer file named by the environment variable `var` (`cargo bench`'s way of passing
    /// it), or none where `var` is unset; a bad file ends the benchmark with its error.
    pub fn from_env_or_exit(var: &str) -> Option<Self> {
        let path = std::env::var_os(var)?;
        match PeerFile::read(Path::new(&path)) {
            Ok(p) => Some(p),
            Err(e) => {
                eprintln!("{var}: {e}");
                std::process::exit(2)
            }
        }
    }

    /// The positive number of seconds in `field`.
    pub fn seconds(&self, field: &str) -> Result<f64, PeerError> {
        match self.value.get(field).and_then(|v| v.as_f64()) {
            Some(s) if s.is_finite() && s > 0.0 => Ok(s),
            _ => Err(PeerError::Seconds {
                path: self.path.clone(),
                field: field.into(),
                found: self
                    .value
                    .get(field)
                    .map_or("nothing".into(), |v| v.to_string()),
            }),
        }
    }

    /// Checks that the peer ran at these sizes: each (`field` of its `sizes` object, ours).
    pub fn check_sizes(&self, sizes: &[(&str, u64)]) -> Result<(), PeerError> {
        for &(field, ours) in sizes {
            let found = self.value.get("sizes").and_then(|s| s.get(field));
            if found.and_then(|v| v.as_u64()) != Some(ours) {
                return Err(PeerError::Sizes {
                    path: self.path.clone(),
                    field: format!("sizes.{field}"),
                    found: found.map_or("nothing".into(), |v| v.to_string()),
                    ours,
                });
            }
        }
        Ok(())
    }

    /// What was measured and how: "PyTorch 2.13.0, 2 threads, <time>" from the fields the scripts
    /// write (any that are missing are left out).
    pub fn describe(&self) -> String {
        let field = |k: &str| self.value.get(k);
        let mut parts = Vec::new();
        if let Some(t) = field("torch").and_then(|v| v.as_str()) {
            parts.push(format!("PyTorch {t}"));
        }
        if let Some(n) = field("threads").and_then(|v| v.as_u64()) {
            parts.push(format!("{n} threads"));
        }
        if let Some(t) = field("measured_at").and_then(|v| v.as_str()) {
            parts.push(t.to_string());
        }
        parts.join(", ")
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::{PeerError, PeerFile};

    #[test]
    fn a_peer_file_gives_its_times_and_bad_ones_name_what_is_wrong() {
        let dir = tempfile::tempdir().expect("tempdir");
        let file = |name: &str, text: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, text).expect("write");
            p
        };
        let good = file(
            "good.json",
            r#"{"torch": "2.13.0", "threads": 2, "train_s": 4.25, "eval_s": 1.5, "sizes": {"batch": 128}}"#,
        );
        let p = PeerFile::read(&good).expect("a peer file");
        assert_eq!(p.seconds("train_s").expect("train_s"), 4.25);
        assert_eq!(p.describe(), "PyTorch 2.13.0, 2 threads");
        let e = p.seconds("visit_s").expect_err("no visit_s");
        assert!(
            e.to_string().contains("good.json") && e.to_string().contains("`visit_s`"),
            "{e}"
        );
        let zero = file("zero.json", r#"{"train_s": 0.0}"#);
        let e = PeerFile::read(&zero)
            .expect("json")
            .seconds("train_s")
            .expect_err("a zero time");
        assert!(e.to_string().contains("found 0.0"), "{e}");
        p.check_sizes(&[("batch", 128)]).expect("the same batch");
        let e = p.check_sizes(&[("batch", 64)]).expect_err("another batch");
        assert!(
            e.to_string().contains("`sizes.batch` = 128") && e.to_string().contains("runs 64"),
            "{e}"
        );
        let e = p.check_sizes(&[("past", 10)]).expect_err("no past");
        assert!(e.to_string().contains("= nothing"), "{e}");
        let broken = file("broken.json", "{\"train_s\": ");
        let e = PeerFile::read(&broken).expect_err("not json");
        assert!(matches!(e, PeerError::Parse { .. }) && e.to_string().contains("broken.json"));
        let e = PeerFile::read(&dir.path().join("absent.json")).expect_err("no file");
        assert!(matches!(e, PeerError::Read { .. }) && e.to_string().contains("absent.json"));
    }
}
