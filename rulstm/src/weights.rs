//! Loading weights stored under the reference's state-dict names (`rolling_lstm.lstm.weight_ih_l0`,
//! ..., `classifier.1.weight`, `branches.N.*`, `MATT.*`) from `.npz` or `.safetensors`.
//!
//! A released reference checkpoint (`.pth.tar`, a pickled dict with `state_dict`) converts once
//! with Python: `np.savez(out, **{k: v.numpy() for k, v in torch.load(p)['state_dict'].items()})`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::nn::VarStore;
use tch::Tensor;

#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("{file}: cannot read weights: {message}")]
    Read { file: PathBuf, message: String },
    #[error("{file}: no tensor `{name}` (the model needs it; the file has {available} tensors)")]
    Missing {
        file: PathBuf,
        name: String,
        available: usize,
    },
    #[error("{file}: tensor `{name}` has shape {found:?}, the model needs {expected:?}")]
    Shape {
        file: PathBuf,
        name: String,
        expected: Vec<i64>,
        found: Vec<i64>,
    },
}

/// Reads named tensors from `.npz` or `.safetensors`.
pub fn read_named(file: &Path) -> Result<Vec<(String, Tensor)>, WeightsError> {
    let err = |e: tch::TchError| WeightsError::Read {
        file: file.to_path_buf(),
        message: e.to_string(),
    };
    match file.extension().and_then(|e| e.to_str()) {
        Some("safetensors") => Tensor::read_safetensors(file).map_err(err),
        _ => Tensor::read_npz(file).map_err(err),
    }
}

/// Copies every variable of `vs` from the tensor named `prefix + variable name`.
pub fn load_into(
    vs: &mut VarStore,
    named: &[(String, Tensor)],
    prefix: &str,
    file: &Path,
) -> Result<(), WeightsError> {
    let by_name: HashMap<&str, &Tensor> = named.iter().map(|(n, t)| (n.as_str(), t)).collect();
    let vars = vs.variables();
    tch::no_grad(|| {
        for (name, mut var) in vars {
            let key = format!("{prefix}{name}");
            let src = by_name
                .get(key.as_str())
                .ok_or_else(|| WeightsError::Missing {
                    file: file.to_path_buf(),
                    name: key.clone(),
                    available: named.len(),
                })?;
            if src.size() != var.size() {
                return Err(WeightsError::Shape {
                    file: file.to_path_buf(),
                    name: key,
                    expected: var.size(),
                    found: src.size(),
                });
            }
            var.copy_(&src.to_kind(var.kind()));
        }
        Ok(())
    })
}
