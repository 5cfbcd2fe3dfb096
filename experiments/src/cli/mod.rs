//! The subcommands of `experiments`, one module each, and what they share.

pub mod bench;
pub mod cache;
pub mod data;
pub mod hmf;
pub mod reproduce;
pub mod run;

use anyhow::{Context, Result};
use clap::ValueEnum;
use experiments::data_root::DataRoot;
use std::path::Path;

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
