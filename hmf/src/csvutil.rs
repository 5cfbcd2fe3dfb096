//! Header-by-name CSV reading shared by the track and homography readers.

use crate::error::InputError;
use std::path::Path;

pub(crate) struct NamedCsv {
    pub file: std::path::PathBuf,
    pub headers: csv::StringRecord,
    pub reader: csv::Reader<std::fs::File>,
}

impl NamedCsv {
    pub fn open(path: &Path) -> Result<Self, InputError> {
        let f = std::fs::File::open(path).map_err(|source| InputError::Io {
            file: path.to_path_buf(),
            source,
        })?;
        let mut reader = csv::ReaderBuilder::new()
            .has_headers(true)
            .trim(csv::Trim::All)
            .flexible(true)
            .from_reader(f);
        let headers = reader.headers().map_err(|e| csv_err(path, e))?.clone();
        Ok(NamedCsv {
            file: path.to_path_buf(),
            headers,
            reader,
        })
    }

    /// Index of a required column.
    pub fn column(&self, name: &'static str) -> Result<usize, InputError> {
        self.optional(name)
            .ok_or_else(|| InputError::MissingColumn {
                file: self.file.clone(),
                column: name,
                found: self.headers.iter().collect::<Vec<_>>().join(","),
            })
    }

    pub fn optional(&self, name: &str) -> Option<usize> {
        self.headers.iter().position(|h| h == name)
    }

    /// Iterates records as (line, record), checking the column count.
    pub fn for_each(
        &mut self,
        mut f: impl FnMut(u64, &csv::StringRecord) -> Result<(), InputError>,
    ) -> Result<(), InputError> {
        let mut rec = csv::StringRecord::new();
        loop {
            match self.reader.read_record(&mut rec) {
                Ok(false) => return Ok(()),
                Ok(true) => {}
                Err(e) => return Err(csv_err(&self.file, e)),
            }
            let line = rec.position().map(|p| p.line()).unwrap_or(0);
            if rec.len() == 1 && rec[0].is_empty() {
                continue;
            }
            if rec.len() != self.headers.len() {
                return Err(InputError::ColumnCount {
                    file: self.file.clone(),
                    line,
                    expected: self.headers.len(),
                    found: rec.len(),
                });
            }
            f(line, &rec)?;
        }
    }

    pub fn parse<T: std::str::FromStr>(
        &self,
        line: u64,
        field: &'static str,
        value: &str,
    ) -> Result<T, InputError>
    where
        T::Err: std::fmt::Display,
    {
        value
            .parse::<T>()
            .map_err(|e| self.field_err(line, field, value, &e.to_string()))
    }

    /// A finite float.
    pub fn finite(&self, line: u64, field: &'static str, value: &str) -> Result<f64, InputError> {
        let v: f64 = self.parse(line, field, value)?;
        if !v.is_finite() {
            return Err(self.field_err(line, field, value, "not finite"));
        }
        Ok(v)
    }

    pub fn field_err(
        &self,
        line: u64,
        field: &'static str,
        value: &str,
        reason: &str,
    ) -> InputError {
        InputError::Field {
            file: self.file.clone(),
            line,
            field,
            value: value.to_string(),
            reason: reason.to_string(),
        }
    }
}

fn csv_err(path: &Path, e: csv::Error) -> InputError {
    InputError::Csv {
        file: path.to_path_buf(),
        line: e.position().map(|p| p.line()).unwrap_or(0),
        message: e.to_string(),
    }
}
