//! Task instructions: an embedding per instruction, tiled into VL-fusion and used as the
//! key/value of the task-aware Transformer. The paper encodes instructions with CLIP, which
//! cannot run here; embeddings are read from a file computed elsewhere (any encoder), and a
//! deterministic built-in encoder serves tests and the synthetic world.
//!
//! File format: CSV with a header `instruction,e0,e1,...`, one row per instruction.

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum TextError {
    #[error("{file}: {why}")]
    Read { file: PathBuf, why: String },
    #[error("{file}:{line}: field `{field}`: {why}")]
    Field {
        file: PathBuf,
        line: u64,
        field: String,
        why: String,
    },
    #[error("{source_name}: no embedding for the instruction {instruction:?}")]
    Missing {
        source_name: String,
        instruction: String,
    },
}

/// Where instruction embeddings come from.
pub trait TextEncoder {
    fn dim(&self) -> usize;
    fn embed(&self, instruction: &str) -> Result<Vec<f32>, TextError>;
}

/// Embeddings read from a CSV file.
#[derive(Debug, Clone)]
pub struct EmbeddingFile {
    file: PathBuf,
    dim: usize,
    rows: HashMap<String, Vec<f32>>,
}

impl EmbeddingFile {
    pub fn load(file: &Path) -> Result<Self, TextError> {
        let read = |why: String| TextError::Read {
            file: file.into(),
            why,
        };
        let mut rdr = csv::Reader::from_path(file).map_err(|e| read(e.to_string()))?;
        let header = rdr.headers().map_err(|e| read(e.to_string()))?.clone();
        if header.get(0) != Some("instruction") || header.len() < 2 {
            return Err(read("the header must be `instruction,e0,e1,...`".into()));
        }
        let dim = header.len() - 1;
        let mut rows = HashMap::new();
        for rec in rdr.records() {
            let rec = rec.map_err(|e| read(e.to_string()))?;
            let line = rec.position().map(|p| p.line()).unwrap_or(0);
            let values =
                (1..header.len())
                    .map(|k| {
                        let field = || header.get(k).unwrap_or("?").to_string();
                        let v: f32 = rec.get(k).unwrap_or("").trim().parse().map_err(|_| {
                            TextError::Field {
                                file: file.into(),
                                line,
                                field: field(),
                                why: format!("not a number: {:?}", rec.get(k).unwrap_or("")),
                            }
                        })?;
                        if v.is_finite() {
                            Ok(v)
                        } else {
                            Err(TextError::Field {
                                file: file.into(),
                                line,
                                field: field(),
                                why: "not finite".into(),
                            })
                        }
                    })
                    .collect::<Result<Vec<f32>, _>>()?;
            rows.insert(rec.get(0).unwrap_or("").to_string(), values);
        }
        Ok(EmbeddingFile {
            file: file.into(),
            dim,
            rows,
        })
    }
}

impl TextEncoder for EmbeddingFile {
    fn dim(&self) -> usize {
        self.dim
    }
    fn embed(&self, instruction: &str) -> Result<Vec<f32>, TextError> {
        self.rows
            .get(instruction)
            .cloned()
            .ok_or_else(|| TextError::Missing {
                source_name: self.file.display().to_string(),
                instruction: instruction.into(),
            })
    }
}

/// The built-in encoder: the normalised mean of one Gaussian vector per lower-cased word, each
/// drawn from a generator seeded by the word's FNV-1a hash. Deterministic on every machine;
/// instructions that share words get similar embeddings. Not a language model.
#[derive(Debug, Clone, Copy)]
pub struct BagOfWords {
    pub dim: usize,
}

impl TextEncoder for BagOfWords {
    fn dim(&self) -> usize {
        self.dim
    }
    fn embed(&self, instruction: &str) -> Result<Vec<f32>, TextError> {
        let mut acc = vec![0f64; self.dim];
        let words: Vec<String> = instruction
            .split_whitespace()
            .map(|w| w.to_lowercase())
            .collect();
        if words.is_empty() {
            return Err(TextError::Missing {
                source_name: "the built-in encoder".into(),
                instruction: instruction.into(),
            });
        }
        for w in &words {
            let h = common::hash::fnv1a(w.as_bytes());
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(h);
            for a in acc.iter_mut() {
                let x: f64 = StandardNormal.sample(&mut rng);
                *a += x;
            }
        }
        let norm = acc.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
        Ok(acc
            .iter()
            .map(|x| (x / norm * (self.dim as f64).sqrt()) as f32)
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedding_file_and_built_in_encoder() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("instructions.csv");
        std::fs::write(
            &f,
            "instruction,e0,e1\npick up the cup,0.5,-1\nopen the drawer,1,2\n",
        )
        .unwrap();
        let e = EmbeddingFile::load(&f).unwrap();
        assert_eq!(
            (e.dim(), e.embed("pick up the cup").unwrap()),
            (2, vec![0.5, -1.0])
        );
        let missing = e.embed("wash the pan").unwrap_err().to_string();
        assert!(
            missing.contains("instructions.csv") && missing.contains("wash the pan"),
            "{missing}"
        );
        std::fs::write(&f, "instruction,e0,e1\npick up the cup,0.5,x\n").unwrap();
        let bad = EmbeddingFile::load(&f).unwrap_err().to_string();
        assert!(
            bad.contains("instructions.csv:2") && bad.contains("e1"),
            "{bad}"
        );
        let b = BagOfWords { dim: 16 };
        assert_eq!(
            b.embed("Pick up the cup").unwrap(),
            b.embed("pick  up the cup").unwrap()
        );
        assert_ne!(
            b.embed("pick up the cup").unwrap(),
            b.embed("open the drawer").unwrap()
        );
        assert!(b.embed("   ").is_err());
    }
}
