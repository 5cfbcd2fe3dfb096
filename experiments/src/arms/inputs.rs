//! What an arm's checkpoints were trained on, recorded beside them (`inputs.json`) and checked
//! before a resume: a rerun into the same folder with another control, HM scaling, cache, data
//! root or RU-LSTM setting changes one of these digests, and is refused with the field named
//! instead of evaluating the earlier run's weights on the new inputs.

use super::RuLstmPreset;
use rulstm::dataset::SequenceSet;
use rulstm::model::RuLstmConfig;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tch::Tensor;

/// The record's file name inside an arm's checkpoint folder.
pub const INPUTS_FILE: &str = "inputs.json";

/// An arm's inputs: its identity, its settings and a content digest of every tensor it trains
/// and is selected on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArmInputs {
    pub arm: String,
    pub seed: u64,
    pub model: RuLstmConfig,
    /// The RU-LSTM settings with `epochs` left at 0: a resume may train for more epochs.
    pub preset: RuLstmPreset,
    /// The fit part's sequences (for the enhanced arm: x + a, so the HM features are in it).
    pub training_sequences: String,
    pub selection_sequences: String,
    pub validation_sequences: String,
    /// The HM features the branch's adapter adds (x + W a + b): fit, selection, validation.
    pub adapter_features: Option<[String; 3]>,
    /// The branch's learned injection of them (with its initialisation).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub injection: Option<rulstm::branch::Injection>,
    /// `cuda:N` for a GPU run (other kernels and generator); absent on the CPU.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<String>,
    /// `bf16` for products at bf16; absent at f32.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub precision: Option<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum InputsError {
    #[error("{dir}: these checkpoints were trained on other inputs (`{field}` was {was}, this run has {now}); pass another --out, or delete the folder to retrain")]
    Other {
        dir: PathBuf,
        field: String,
        was: String,
        now: String,
    },
    #[error("{dir}: checkpoints without a record of their inputs ({INPUTS_FILE}); they cannot be resumed safely: pass another --out, or delete the folder to retrain")]
    Unrecorded { dir: PathBuf },
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
}

/// The digest of a sequence set: its clip ids, labels and features.
pub fn sequences_digest(s: &SequenceSet) -> String {
    let ids = s.ids.join("\n");
    let labels: Vec<u8> = s
        .labels
        .iter()
        .flat_map(|&l| (l as u64).to_le_bytes())
        .collect();
    let features = common::digest::tensor_digest(&s.features).to_le_bytes();
    crate::data_root::fingerprint(&[ids.as_bytes(), &labels, &features])
}

pub fn tensor_hex(t: &Tensor) -> String {
    common::digest::hex(common::digest::tensor_digest(t))
}

impl ArmInputs {
    /// Records these inputs in `dir`, or checks them against the record already there. A folder
    /// with training state but no record (an older run) is refused.
    pub fn record_or_check(&self, dir: &Path) -> Result<(), InputsError> {
        let path = dir.join(INPUTS_FILE);
        let file_err = |path: &Path, e: &dyn std::fmt::Display| InputsError::File {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let now = serde_json::to_value(self).expect("inputs serialise");
        if path.exists() {
            let text = std::fs::read_to_string(&path).map_err(|e| file_err(&path, &e))?;
            let was: serde_json::Value =
                serde_json::from_str(&text).map_err(|e| file_err(&path, &e))?;
            return match first_difference(&was, &now) {
                None => Ok(()),
                Some((field, was, now)) => Err(InputsError::Other {
                    dir: dir.to_path_buf(),
                    field,
                    was,
                    now,
                }),
            };
        }
        if ["scp", "fine"]
            .iter()
            .any(|d| dir.join(d).join("state.json").exists())
        {
            return Err(InputsError::Unrecorded {
                dir: dir.to_path_buf(),
            });
        }
        std::fs::create_dir_all(dir).map_err(|e| file_err(dir, &e))?;
        let tmp = dir.join(format!("{INPUTS_FILE}.tmp"));
        let text = serde_json::to_string_pretty(&now).expect("inputs serialise");
        std::fs::write(&tmp, text).map_err(|e| file_err(&tmp, &e))?;
        std::fs::rename(&tmp, &path).map_err(|e| file_err(&path, &e))
    }
}

/// The first top-level field whose value differs, with both values as JSON.
fn first_difference(
    was: &serde_json::Value,
    now: &serde_json::Value,
) -> Option<(String, String, String)> {
    let (Some(w), Some(n)) = (was.as_object(), now.as_object()) else {
        return (was != now).then(|| ("record".into(), was.to_string(), now.to_string()));
    };
    let missing = serde_json::Value::Null;
    n.keys()
        .chain(w.keys().filter(|k| !n.contains_key(*k)))
        .find_map(|k| {
            let (a, b) = (w.get(k).unwrap_or(&missing), n.get(k).unwrap_or(&missing));
            (a != b).then(|| (k.clone(), a.to_string(), b.to_string()))
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn inputs(train: &str) -> ArmInputs {
        ArmInputs {
            arm: "enhanced".into(),
            seed: 0,
            model: RuLstmConfig {
                feat_in: 16,
                hidden: 8,
                num_class: 5,
                dropout: 0.5,
            },
            preset: RuLstmPreset::quick(rulstm::dataset::Task::Anticipation),
            training_sequences: train.into(),
            selection_sequences: "s".into(),
            validation_sequences: "v".into(),
            adapter_features: None,
            injection: None,
            device: None,
            precision: None,
        }
    }

    #[test]
    fn a_record_is_kept_and_another_one_refused_with_its_field() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().join("enhanced-seed0");
        inputs("a").record_or_check(&d).unwrap();
        inputs("a").record_or_check(&d).unwrap();
        let e = inputs("b").record_or_check(&d).unwrap_err().to_string();
        assert!(
            e.contains("`training_sequences` was \"a\", this run has \"b\""),
            "{e}"
        );
    }

    #[test]
    fn checkpoints_trained_at_bf16_are_not_resumed_at_f32() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().join("vanilla-seed0");
        let bf16 = ArmInputs {
            precision: Some("bf16".into()),
            ..inputs("a")
        };
        bf16.record_or_check(&d).unwrap();
        let e = inputs("a").record_or_check(&d).unwrap_err().to_string();
        assert!(
            e.contains("`precision` was \"bf16\", this run has null"),
            "{e}"
        );
        // an f32 record reads the same as before the field existed
        let f32_dir = dir.path().join("enhanced-seed0");
        inputs("a").record_or_check(&f32_dir).unwrap();
        let text = std::fs::read_to_string(f32_dir.join(INPUTS_FILE)).unwrap();
        assert!(!text.contains("precision"), "{text}");
    }

    #[test]
    fn checkpoints_without_a_record_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().join("vanilla-seed0");
        std::fs::create_dir_all(d.join("fine")).unwrap();
        std::fs::write(d.join("fine/state.json"), "{}").unwrap();
        let e = inputs("a").record_or_check(&d).unwrap_err();
        assert!(matches!(e, InputsError::Unrecorded { .. }), "{e}");
    }
}
