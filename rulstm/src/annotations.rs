//! RU-LSTM's annotation files: `training.csv` / `validation.csv` (7 columns, no header),
//! `test_*.csv` (4 columns), `actions.csv` (header), and the many-shot class lists.
//!
//! The split CSVs use ", " separators and zero padding (`00330, P01_02, 0000000152, ...`).
//! Segment ids are kept as strings: integers in EK55, strings such as `P01_01_0` in EK100.

use crate::error::AnnotationError;
use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

/// One annotated action segment of a split (a row of `training.csv` / `validation.csv`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Segment {
    pub id: String,
    pub video: String,
    /// 1-based frame of the action start on the 30 fps grid.
    pub start_frame: u32,
    pub end_frame: u32,
    /// Labels; `None` for test splits (4 columns).
    pub labels: Option<Labels>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Labels {
    pub verb: usize,
    pub noun: usize,
    pub action: usize,
}

impl Segment {
    pub fn labels(&self) -> Option<Labels> {
        self.labels
    }
}

/// The action table (`actions.csv`): action id -> (verb, noun), ids 0..C-1 as RU-LSTM requires.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ActionTable {
    pub actions: Vec<ActionEntry>,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ActionEntry {
    pub id: usize,
    pub name: String,
    pub verb: usize,
    pub noun: usize,
}

impl ActionTable {
    pub fn num_actions(&self) -> usize {
        self.actions.len()
    }
    /// Number of verb columns: one per id from 0 to the largest used verb id (the reference's
    /// `get_marginal_indexes` convention).
    pub fn num_verbs(&self) -> usize {
        self.actions.iter().map(|a| a.verb + 1).max().unwrap_or(0)
    }
    pub fn num_nouns(&self) -> usize {
        self.actions.iter().map(|a| a.noun + 1).max().unwrap_or(0)
    }
    pub fn get(&self, action: usize) -> Option<&ActionEntry> {
        self.actions.get(action)
    }
}

fn io_err(file: &Path) -> impl FnOnce(std::io::Error) -> AnnotationError + '_ {
    move |source| AnnotationError::Io {
        file: file.to_path_buf(),
        source,
    }
}

fn csv_reader(
    path: &Path,
    has_headers: bool,
) -> Result<csv::Reader<std::fs::File>, AnnotationError> {
    let file = std::fs::File::open(path).map_err(io_err(path))?;
    Ok(csv::ReaderBuilder::new()
        .has_headers(has_headers)
        .trim(csv::Trim::All)
        .flexible(true)
        .from_reader(file))
}

fn csv_error(file: &Path, e: csv::Error) -> AnnotationError {
    let line = e.position().map(|p| p.line()).unwrap_or(0);
    AnnotationError::Csv {
        file: file.to_path_buf(),
        line,
        message: e.to_string(),
    }
}

/// Parses an unsigned integer field, naming file, line and field on failure.
pub(crate) fn parse_field<T: std::str::FromStr>(
    file: &Path,
    line: u64,
    field: &'static str,
    value: &str,
) -> Result<T, AnnotationError>
where
    T::Err: std::fmt::Display,
{
    value.parse::<T>().map_err(|e| AnnotationError::Field {
        file: file.to_path_buf(),
        line,
        field,
        value: value.to_string(),
        reason: e.to_string(),
    })
}

/// Reads a split CSV: 7 columns (`id, video, start_frame, end_frame, verb, noun, action`) or,
/// for test splits, 4 columns (`id, video, start_frame, end_frame`). All rows must agree.
pub fn read_split(path: impl AsRef<Path>) -> Result<Vec<Segment>, AnnotationError> {
    let path = path.as_ref();
    let mut rdr = csv_reader(path, false)?;
    let mut out = Vec::new();
    let mut width: Option<usize> = None;
    let mut seen: HashMap<String, u64> = HashMap::new();
    for rec in rdr.records() {
        let rec = rec.map_err(|e| csv_error(path, e))?;
        let line = rec.position().map(|p| p.line()).unwrap_or(0);
        if rec.len() == 1 && rec[0].is_empty() {
            continue;
        }
        if rec.len() != 7 && rec.len() != 4 {
            return Err(AnnotationError::ColumnCount {
                file: path.to_path_buf(),
                line,
                expected:
                    "7 (id, video, start_frame, end_frame, verb, noun, action) or 4 (test split)"
                        .into(),
                found: rec.len(),
            });
        }
        match width {
            None => width = Some(rec.len()),
            Some(w) if w != rec.len() => {
                return Err(AnnotationError::ColumnCount {
                    file: path.to_path_buf(),
                    line,
                    expected: format!("{w} like the rows above"),
                    found: rec.len(),
                })
            }
            _ => {}
        }
        let id = rec[0].to_string();
        if id.is_empty() {
            return Err(field_err(path, line, "id", "", "empty"));
        }
        let video = rec[1].to_string();
        if video.is_empty() {
            return Err(field_err(path, line, "video", "", "empty"));
        }
        let start_frame: u32 = parse_field(path, line, "start_frame", &rec[2])?;
        let end_frame: u32 = parse_field(path, line, "end_frame", &rec[3])?;
        if end_frame < start_frame {
            return Err(field_err(
                path,
                line,
                "end_frame",
                &rec[3],
                &format!("ends before start_frame {start_frame}"),
            ));
        }
        let labels = if rec.len() == 7 {
            Some(Labels {
                verb: parse_field(path, line, "verb", &rec[4])?,
                noun: parse_field(path, line, "noun", &rec[5])?,
                action: parse_field(path, line, "action", &rec[6])?,
            })
        } else {
            None
        };
        if let Some(first) = seen.insert(id.clone(), line) {
            return Err(AnnotationError::Duplicate {
                file: path.to_path_buf(),
                line,
                what: "segment id",
                value: id,
                first_line: first,
            });
        }
        out.push(Segment {
            id,
            video,
            start_frame,
            end_frame,
            labels,
        });
    }
    Ok(out)
}

fn field_err(
    file: &Path,
    line: u64,
    field: &'static str,
    value: &str,
    reason: &str,
) -> AnnotationError {
    AnnotationError::Field {
        file: file.to_path_buf(),
        line,
        field,
        value: value.to_string(),
        reason: reason.to_string(),
    }
}

/// Finds the named columns of a header, in the order asked.
fn header_columns<const N: usize>(
    path: &Path,
    headers: &csv::StringRecord,
    names: [&'static str; N],
) -> Result<[usize; N], AnnotationError> {
    let mut idx = [0usize; N];
    for (k, name) in names.iter().enumerate() {
        idx[k] = headers.iter().position(|h| h == *name).ok_or_else(|| {
            AnnotationError::MissingColumn {
                file: path.to_path_buf(),
                column: name,
                found: headers.iter().collect::<Vec<_>>().join(","),
            }
        })?;
    }
    Ok(idx)
}

/// Reads `actions.csv` (header `id,action,verb,noun` or `id,verb,noun,action`; columns by name).
/// Ids must be exactly 0..C-1 (the reference uses them as column indices).
pub fn read_actions(path: impl AsRef<Path>) -> Result<ActionTable, AnnotationError> {
    let path = path.as_ref();
    let mut rdr = csv_reader(path, true)?;
    let headers = rdr.headers().map_err(|e| csv_error(path, e))?.clone();
    let [ci, ca, cv, cn] = header_columns(path, &headers, ["id", "action", "verb", "noun"])?;
    let mut rows: Vec<(u64, ActionEntry)> = Vec::new();
    for rec in rdr.records() {
        let rec = rec.map_err(|e| csv_error(path, e))?;
        let line = rec.position().map(|p| p.line()).unwrap_or(0);
        if rec.len() != headers.len() {
            return Err(AnnotationError::ColumnCount {
                file: path.to_path_buf(),
                line,
                expected: format!("{} as in the header", headers.len()),
                found: rec.len(),
            });
        }
        rows.push((
            line,
            ActionEntry {
                id: parse_field(path, line, "id", &rec[ci])?,
                name: rec[ca].to_string(),
                verb: parse_field(path, line, "verb", &rec[cv])?,
                noun: parse_field(path, line, "noun", &rec[cn])?,
            },
        ));
    }
    rows.sort_by_key(|(_, a)| a.id);
    for (k, (line, a)) in rows.iter().enumerate() {
        if a.id != k {
            return Err(field_err(
                path,
                *line,
                "id",
                &a.id.to_string(),
                &format!("action ids must be 0..C-1 without gaps or repeats; expected {k}"),
            ));
        }
    }
    Ok(ActionTable {
        actions: rows.into_iter().map(|(_, a)| a).collect(),
    })
}

/// Reads a many-shot list (`EPIC_many_shot_verbs.csv`: `verb_class,verb`; nouns: `noun_class,noun`).
/// `class_column` is `verb_class` or `noun_class`.
pub fn read_many_shot(
    path: impl AsRef<Path>,
    class_column: &'static str,
) -> Result<BTreeSet<usize>, AnnotationError> {
    let path = path.as_ref();
    let mut rdr = csv_reader(path, true)?;
    let headers = rdr.headers().map_err(|e| csv_error(path, e))?.clone();
    let [cc] = header_columns(path, &headers, [class_column])?;
    let mut out = BTreeSet::new();
    for rec in rdr.records() {
        let rec = rec.map_err(|e| csv_error(path, e))?;
        let line = rec.position().map(|p| p.line()).unwrap_or(0);
        let v = rec.get(cc).ok_or_else(|| AnnotationError::ColumnCount {
            file: path.to_path_buf(),
            line,
            expected: format!("{} as in the header", headers.len()),
            found: rec.len(),
        })?;
        out.insert(parse_field(path, line, class_column, v)?);
    }
    Ok(out)
}

/// Many-shot verbs, nouns and actions (an action is many-shot when its verb OR its noun is,
/// the reference's `get_many_shot`).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ManyShot {
    pub verbs: BTreeSet<usize>,
    pub nouns: BTreeSet<usize>,
    pub actions: BTreeSet<usize>,
}

impl ManyShot {
    pub fn from_lists(verbs: BTreeSet<usize>, nouns: BTreeSet<usize>, table: &ActionTable) -> Self {
        let actions = table
            .actions
            .iter()
            .filter(|a| verbs.contains(&a.verb) || nouns.contains(&a.noun))
            .map(|a| a.id)
            .collect();
        ManyShot {
            verbs,
            nouns,
            actions,
        }
    }
}

/// Checks that every labelled segment's (verb, noun, action) lies in the action table and agrees
/// with it. `file` names the split for the message.
pub fn check_labels(
    file: &Path,
    segments: &[Segment],
    table: &ActionTable,
) -> Result<(), AnnotationError> {
    for (k, s) in segments.iter().enumerate() {
        let Some(l) = s.labels else { continue };
        let line = k as u64 + 1;
        let Some(a) = table.get(l.action) else {
            return Err(field_err(
                file,
                line,
                "action",
                &l.action.to_string(),
                &format!("outside the action table (0..{})", table.num_actions()),
            ));
        };
        if a.verb != l.verb || a.noun != l.noun {
            return Err(field_err(
                file,
                line,
                "action",
                &l.action.to_string(),
                &format!(
                    "actions.csv says verb {} noun {}, the row says verb {} noun {}",
                    a.verb, a.noun, l.verb, l.noun
                ),
            ));
        }
    }
    Ok(())
}

/// The annotation files of a data root, as RU-LSTM lays them out.
#[derive(Debug, Clone)]
pub struct Annotations {
    pub training: Vec<Segment>,
    pub validation: Vec<Segment>,
    pub actions: ActionTable,
    pub many_shot: Option<ManyShot>,
}

impl Annotations {
    /// Reads `training.csv`, `validation.csv`, `actions.csv` and, when both exist, the many-shot lists.
    pub fn read(root: impl AsRef<Path>) -> Result<Self, AnnotationError> {
        let root = root.as_ref();
        let p = |n: &str| -> PathBuf { root.join(n) };
        let actions = read_actions(p("actions.csv"))?;
        let training = read_split(p("training.csv"))?;
        let validation = read_split(p("validation.csv"))?;
        for (name, split) in [("training.csv", &training), ("validation.csv", &validation)] {
            if split.iter().any(|s| s.labels.is_none()) {
                return Err(AnnotationError::Invalid {
                    file: p(name),
                    message: "labelled split expected (7 columns), found a test split (4 columns)"
                        .into(),
                });
            }
            check_labels(&p(name), split, &actions)?;
        }
        let (mv, mn) = (p("EPIC_many_shot_verbs.csv"), p("EPIC_many_shot_nouns.csv"));
        let many_shot = if mv.exists() && mn.exists() {
            Some(ManyShot::from_lists(
                read_many_shot(&mv, "verb_class")?,
                read_many_shot(&mn, "noun_class")?,
                &actions,
            ))
        } else {
            None
        };
        Ok(Annotations {
            training,
            validation,
            actions,
            many_shot,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::File::create(&p)
            .unwrap()
            .write_all(text.as_bytes())
            .unwrap();
        p
    }

    #[test]
    fn reads_ek55_and_ek100_style_rows() {
        let d = tempdir();
        let p = write(
            &d,
            "a.csv",
            "00330, P01_02, 0000000152, 0000000205, 000, 004, 0194\n",
        );
        let s = read_split(&p).unwrap();
        assert_eq!(s[0].id, "00330");
        assert_eq!((s[0].start_frame, s[0].end_frame), (152, 205));
        assert_eq!(
            s[0].labels,
            Some(Labels {
                verb: 0,
                noun: 4,
                action: 194
            })
        );
        let p = write(
            &d,
            "b.csv",
            "P01_01_0,P01_01,8,202,0,10,7\nP01_01_1,P01_01,262,370,1,10,8\n",
        );
        let s = read_split(&p).unwrap();
        assert_eq!(s[1].id, "P01_01_1");
        let p = write(&d, "t.csv", "01924, P01_11, 0000000001, 0000000056\n");
        assert_eq!(read_split(&p).unwrap()[0].labels, None);
    }

    #[test]
    fn rejects_bad_rows_naming_line_and_field() {
        let d = tempdir();
        let p = write(
            &d,
            "bad.csv",
            "0, P01, 1, 5, 0, 1, 2\n1, P01, x7, 9, 0, 1, 2\n",
        );
        let e = read_split(&p).unwrap_err().to_string();
        assert!(
            e.contains("bad.csv:2") && e.contains("start_frame") && e.contains("x7"),
            "{e}"
        );
        let p = write(&d, "cols.csv", "0, P01, 1, 5, 0, 1, 2\n1, P01, 1, 9, 0\n");
        let e = read_split(&p).unwrap_err().to_string();
        assert!(e.contains("cols.csv:2") && e.contains("found 5"), "{e}");
        let p = write(&d, "mixed.csv", "0, P01, 1, 5, 0, 1, 2\n1, P01, 1, 9\n");
        assert!(read_split(&p)
            .unwrap_err()
            .to_string()
            .contains("mixed.csv:2"));
        let p = write(
            &d,
            "dup.csv",
            "0, P01, 1, 5, 0, 1, 2\n0, P01, 7, 9, 0, 1, 2\n",
        );
        assert!(read_split(&p)
            .unwrap_err()
            .to_string()
            .contains("duplicate segment id"));
        let p = write(&d, "neg.csv", "0, P01, 9, 5, 0, 1, 2\n");
        assert!(read_split(&p)
            .unwrap_err()
            .to_string()
            .contains("end_frame"));
    }

    #[test]
    fn actions_by_column_name_in_either_order() {
        let d = tempdir();
        let a = write(
            &d,
            "a1.csv",
            "id,action,verb,noun\n0, take_pan,0,1\n1, open_fridge,2,10\n",
        );
        let b = write(
            &d,
            "a2.csv",
            "id,verb,noun,action\n1,2,10,open fridge\n0,0,1,take pan\n",
        );
        let (a, b) = (read_actions(a).unwrap(), read_actions(b).unwrap());
        assert_eq!(a.actions[1].verb, 2);
        assert_eq!(b.actions[1].noun, 10);
        assert_eq!((a.num_verbs(), a.num_nouns()), (3, 11));
        let gap = write(&d, "gap.csv", "id,action,verb,noun\n0,a,0,1\n2,b,2,10\n");
        assert!(read_actions(gap)
            .unwrap_err()
            .to_string()
            .contains("0..C-1"));
        let miss = write(&d, "miss.csv", "id,action,verb\n0,a,0\n");
        assert!(read_actions(miss)
            .unwrap_err()
            .to_string()
            .contains("missing column `noun`"));
    }

    fn tempdir() -> PathBuf {
        tempfile::tempdir().unwrap().keep()
    }
}
