//! The subcommands of `experiments`, one module each, and what they share.

pub mod bench;
pub mod cache;
pub mod choose_gain;
pub mod compare;
pub mod data;
pub mod hmf;
pub mod reproduce;
pub mod run;
mod run_cross_fit;
mod run_workers;
pub mod tune;
pub mod tune_injection;
pub mod tune_stopping;

use anyhow::{Context, Result};
use clap::ValueEnum;
use experiments::data_root::DataRoot;
use std::path::Path;

/// A count flag that must be at least 1 (`--seeds`, `--epochs`, `--batch-size`, ...).
pub fn positive(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(format!("not a whole number: {e}")),
    }
}

/// An anticipation time that is one of the sampler's time stamps (2.0, 1.75, ..., 0.25 s).
pub fn anticipation_time(s: &str) -> Result<f64, String> {
    let t: f64 = s.parse().map_err(|e| format!("not a number: {e}"))?;
    let cfg = rulstm::SamplerConfig::default();
    match experiments::probe::step_of(t, &cfg) {
        Some(_) => Ok(t),
        None => Err(format!(
            "{t} s is not an anticipation time of the sampler (one of {})",
            cfg.anticipation_times()
                .iter()
                .map(|x| format!("{x}"))
                .collect::<Vec<_>>()
                .join(", ")
        )),
    }
}

/// An observed fraction of early recognition (0.125, 0.25, ..., 1) as its index 0..8.
pub fn observed_fraction(s: &str) -> Result<usize, String> {
    let f: f64 = s.parse().map_err(|e| format!("not a number: {e}"))?;
    experiments::probe::observed_index(f).ok_or_else(|| {
        format!("{f} is not an observed fraction of early recognition (one of 0.125, 0.25, ..., 1)")
    })
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum RunPreset {
    Quick,
    Paper,
}

pub fn open_root(data: &Path) -> Result<DataRoot> {
    let root =
        DataRoot::open(data).with_context(|| format!("opening data root {}", data.display()))?;
    if root.homographies.is_none() {
        eprintln!(
            "note: {} has no homographies.csv; egomotion is the identity",
            data.display()
        );
    }
    Ok(root)
}
