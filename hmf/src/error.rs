use std::path::PathBuf;

/// Errors of reading hand tracks and homographies; each names the file and, for one bad row,
/// the 1-based line and the field.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    #[error("{file}: cannot read: {source}")]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}:{line}: malformed CSV: {message}")]
    Csv {
        file: PathBuf,
        line: u64,
        message: String,
    },
    #[error("{file}: missing column `{column}` in the header (found: {found})")]
    MissingColumn {
        file: PathBuf,
        column: &'static str,
        found: String,
    },
    #[error("{file}:{line}: expected {expected} columns as in the header, found {found}")]
    ColumnCount {
        file: PathBuf,
        line: u64,
        expected: usize,
        found: usize,
    },
    #[error("{file}:{line}: field `{field}`: {reason} (value {value:?})")]
    Field {
        file: PathBuf,
        line: u64,
        field: &'static str,
        value: String,
        reason: String,
    },
    #[error("{file}:{line}: duplicate row for {what} (first on line {first_line})")]
    Duplicate {
        file: PathBuf,
        line: u64,
        what: String,
        first_line: u64,
    },
    #[error("{file}:{line}: homography {frame} -> {ref_frame} of {video}: {reason}")]
    BadHomography {
        file: PathBuf,
        line: u64,
        video: String,
        frame: u32,
        ref_frame: u32,
        reason: String,
    },
    #[error("homographies of {video}: no chain of rows links frame {from} to frame {to}")]
    NoHomographyPath { video: String, from: u32, to: u32 },
}
