use std::path::PathBuf;

/// Errors of reading RU-LSTM's annotation files. Every variant names the file, and where a
/// single row or value is at fault, the 1-based line and the field.
#[derive(Debug, thiserror::Error)]
pub enum AnnotationError {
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
    #[error("{file}:{line}: expected {expected} columns, found {found}")]
    ColumnCount {
        file: PathBuf,
        line: u64,
        expected: String,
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
    #[error("{file}: missing column `{column}` in the header (found: {found})")]
    MissingColumn {
        file: PathBuf,
        column: &'static str,
        found: String,
    },
    #[error("{file}:{line}: duplicate {what} {value:?} (first seen on line {first_line})")]
    Duplicate {
        file: PathBuf,
        line: u64,
        what: &'static str,
        value: String,
        first_line: u64,
    },
    #[error("{file}: {message}")]
    Invalid { file: PathBuf, message: String },
}
