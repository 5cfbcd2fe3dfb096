//! Hand tracks (`hands.csv`) and their coverage (`hands_coverage.csv`).
//!
//! `hands.csv` has a header; columns are found by name: `video_id,frame,side,x,y` and optional
//! `score` (default 1.0), `joint` (default `center`), `contact` (0/1) and `z` (3D tracks: then
//! `x,y,z` are metres in that frame's camera coordinates). `frame` is 1-based on
//! the 30 fps grid of the feature keys; `x,y` are normalised image coordinates (a little outside
//! [0,1] is legal). Inside a coverage range a frame without a row for a side means "not
//! detected"; outside every range nothing is known. Without a coverage file the whole video
//! counts as tracked.

use crate::csvutil::NamedCsv;
use crate::error::InputError;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

/// Which hand.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    Left,
    Right,
}

impl Side {
    pub const BOTH: [Side; 2] = [Side::Left, Side::Right];
    pub fn as_str(&self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Right => "right",
        }
    }
}

impl std::str::FromStr for Side {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "left" => Ok(Side::Left),
            "right" => Ok(Side::Right),
            _ => Err("side must be `left` or `right`".into()),
        }
    }
}

/// The joint every track file has unless it says otherwise: the hand centre.
pub const CENTER: &str = "center";

/// One detection of a hand (or of one of its joints) at one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    pub x: f32,
    pub y: f32,
    pub score: f32,
    /// Depth coordinate of a 3D track (metres, camera frame); `None` in 2D files.
    pub z: Option<f32>,
    /// Hand-object contact where labelled.
    pub contact: Option<bool>,
}

/// What the tracks say about a hand at a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Observation {
    Detected(Detection),
    /// Tracked, but the hand was not detected.
    Missed,
    /// Outside every coverage range: nothing is known.
    Unknown,
}

type TrackKey = (Side, usize);

/// All tracks of a data root.
#[derive(Debug, Clone, Default)]
pub struct HandTracks {
    /// Joint names, index = joint id; `center` first when present.
    joints: Vec<String>,
    tracks: HashMap<String, HashMap<TrackKey, BTreeMap<u32, Detection>>>,
    /// Tracked frame ranges per video (inclusive); `None` = every video fully tracked.
    coverage: Option<HashMap<String, Vec<(u32, u32)>>>,
}

impl HandTracks {
    /// Reads `hands.csv` and, if `coverage` is given, `hands_coverage.csv`.
    pub fn read(hands: impl AsRef<Path>, coverage: Option<&Path>) -> Result<Self, InputError> {
        let mut csv = NamedCsv::open(hands.as_ref())?;
        let (cv, cf, cs, cx, cy) = (
            csv.column("video_id")?,
            csv.column("frame")?,
            csv.column("side")?,
            csv.column("x")?,
            csv.column("y")?,
        );
        let (cscore, cjoint, ccontact, cz) = (
            csv.optional("score"),
            csv.optional("joint"),
            csv.optional("contact"),
            csv.optional("z"),
        );
        let mut joint_ids: HashMap<String, usize> = HashMap::new();
        let mut joints: Vec<String> = Vec::new();
        let mut tracks: HashMap<String, HashMap<TrackKey, BTreeMap<u32, Detection>>> =
            HashMap::new();
        let mut first_line: HashMap<(String, TrackKey, u32), u64> = HashMap::new();
        let mut rows = Vec::new();
        csv.for_each(|line, rec| {
            rows.push((line, rec.clone()));
            Ok(())
        })?;
        for (line, rec) in rows {
            let video = rec[cv].to_string();
            if video.is_empty() {
                return Err(csv.field_err(line, "video_id", "", "empty"));
            }
            let frame: u32 = csv.parse(line, "frame", &rec[cf])?;
            if frame == 0 {
                return Err(csv.field_err(line, "frame", &rec[cf], "frames are 1-based"));
            }
            let side: Side = rec[cs]
                .parse()
                .map_err(|e: String| csv.field_err(line, "side", &rec[cs], &e))?;
            let x = csv.finite(line, "x", &rec[cx])? as f32;
            let y = csv.finite(line, "y", &rec[cy])? as f32;
            let z = match cz {
                Some(c) => Some(csv.finite(line, "z", &rec[c])? as f32),
                None => None,
            };
            let score = match cscore {
                Some(c) if !rec[c].is_empty() => csv.finite(line, "score", &rec[c])? as f32,
                _ => 1.0,
            };
            let joint = match cjoint {
                Some(c) if !rec[c].is_empty() => rec[c].to_string(),
                _ => CENTER.to_string(),
            };
            let contact = match ccontact {
                Some(c) if !rec[c].is_empty() => match &rec[c] {
                    "0" => Some(false),
                    "1" => Some(true),
                    v => {
                        return Err(csv.field_err(
                            line,
                            "contact",
                            v,
                            "contact must be 0 or 1 (or empty)",
                        ))
                    }
                },
                _ => None,
            };
            let jid = *joint_ids.entry(joint.clone()).or_insert_with(|| {
                joints.push(joint.clone());
                joints.len() - 1
            });
            let key = (side, jid);
            if let Some(first) = first_line.insert((video.clone(), key, frame), line) {
                return Err(InputError::Duplicate {
                    file: csv.file.clone(),
                    line,
                    what: format!("{video} frame {frame} {} {joint}", side.as_str()),
                    first_line: first,
                });
            }
            tracks
                .entry(video)
                .or_default()
                .entry(key)
                .or_default()
                .insert(
                    frame,
                    Detection {
                        x,
                        y,
                        score,
                        z,
                        contact,
                    },
                );
        }
        let coverage = coverage.map(read_coverage).transpose()?;
        Ok(HandTracks {
            joints,
            tracks,
            coverage,
        })
    }

    /// Joint names in the order of their ids.
    pub fn joints(&self) -> &[String] {
        &self.joints
    }

    /// The id of a joint, or a clear error naming the joints the file provides.
    pub fn joint_id(&self, name: &str) -> Result<usize, String> {
        self.joints.iter().position(|j| j == name).ok_or_else(|| {
            format!(
                "no row of hands.csv provides joint `{name}` (joints present: {})",
                self.joints.join(", ")
            )
        })
    }

    pub fn videos(&self) -> impl Iterator<Item = &str> {
        self.tracks.keys().map(|s| s.as_str())
    }

    pub fn has_coverage_file(&self) -> bool {
        self.coverage.is_some()
    }

    /// Whether a frame of a video was tracked at all.
    pub fn is_tracked(&self, video: &str, frame: u32) -> bool {
        match &self.coverage {
            None => true,
            Some(c) => c
                .get(video)
                .is_some_and(|r| r.iter().any(|&(a, b)| a <= frame && frame <= b)),
        }
    }

    /// What the tracks say about one hand's joint at a frame.
    pub fn observe(&self, video: &str, side: Side, joint: usize, frame: u32) -> Observation {
        if !self.is_tracked(video, frame) {
            return Observation::Unknown;
        }
        match self
            .tracks
            .get(video)
            .and_then(|v| v.get(&(side, joint)))
            .and_then(|t| t.get(&frame))
        {
            Some(d) => Observation::Detected(*d),
            None => Observation::Missed,
        }
    }

    /// The detections of one track in a frame range (inclusive), ascending.
    pub fn detections(
        &self,
        video: &str,
        side: Side,
        joint: usize,
        from: u32,
        to: u32,
    ) -> Vec<(u32, Detection)> {
        self.tracks
            .get(video)
            .and_then(|v| v.get(&(side, joint)))
            .map(|t| t.range(from..=to).map(|(f, d)| (*f, *d)).collect())
            .unwrap_or_default()
    }

    /// Number of detection rows.
    pub fn len(&self) -> usize {
        self.tracks
            .values()
            .flat_map(|v| v.values())
            .map(|t| t.len())
            .sum()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Joints present for each side, for summaries.
    pub fn sides_and_joints(&self) -> BTreeSet<(Side, String)> {
        self.tracks
            .values()
            .flat_map(|v| v.keys())
            .map(|(s, j)| (*s, self.joints[*j].clone()))
            .collect()
    }
}

/// Reads `hands_coverage.csv` (`video_id,start_frame,end_frame`, inclusive ranges).
pub fn read_coverage(path: &Path) -> Result<HashMap<String, Vec<(u32, u32)>>, InputError> {
    let mut csv = NamedCsv::open(path)?;
    let (cv, cs, ce) = (
        csv.column("video_id")?,
        csv.column("start_frame")?,
        csv.column("end_frame")?,
    );
    let mut rows = Vec::new();
    csv.for_each(|line, rec| {
        rows.push((line, rec.clone()));
        Ok(())
    })?;
    let mut out: HashMap<String, Vec<(u32, u32)>> = HashMap::new();
    for (line, rec) in rows {
        let s: u32 = csv.parse(line, "start_frame", &rec[cs])?;
        let e: u32 = csv.parse(line, "end_frame", &rec[ce])?;
        if e < s {
            return Err(csv.field_err(line, "end_frame", &rec[ce], "ends before start_frame"));
        }
        out.entry(rec[cv].to_string()).or_default().push((s, e));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn file(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
        let p = dir.join(name);
        std::fs::File::create(&p)
            .unwrap()
            .write_all(text.as_bytes())
            .unwrap();
        p
    }

    #[test]
    fn reads_columns_by_name_with_defaults() {
        let d = tempfile::tempdir().unwrap();
        let h = file(
            d.path(),
            "hands.csv",
            "frame,x,y,side,video_id\n10,0.5,0.6,left,P01_01\n12,1.02,-0.01,right,P01_01\n",
        );
        let t = HandTracks::read(&h, None).unwrap();
        assert_eq!(t.joints(), &["center".to_string()]);
        let Observation::Detected(det) = t.observe("P01_01", Side::Left, 0, 10) else {
            panic!()
        };
        assert_eq!(
            (det.x, det.y, det.score, det.contact),
            (0.5, 0.6, 1.0, None)
        );
        assert_eq!(t.observe("P01_01", Side::Left, 0, 11), Observation::Missed);
        assert!(t
            .joint_id("wrist")
            .unwrap_err()
            .contains("joints present: center"));
    }

    #[test]
    fn coverage_separates_missed_from_unknown() {
        let d = tempfile::tempdir().unwrap();
        let h = file(d.path(), "hands.csv", "video_id,frame,side,x,y,score,joint,contact\nV,10,left,0.5,0.5,0.9,wrist,1\nV,10,left,0.4,0.5,0.9,center,0\n");
        let c = file(
            d.path(),
            "hands_coverage.csv",
            "video_id,start_frame,end_frame\nV,5,20\n",
        );
        let t = HandTracks::read(&h, Some(&c)).unwrap();
        let w = t.joint_id("wrist").unwrap();
        assert!(
            matches!(t.observe("V", Side::Left, w, 10), Observation::Detected(d) if d.contact == Some(true))
        );
        assert_eq!(t.observe("V", Side::Right, w, 10), Observation::Missed);
        assert_eq!(t.observe("V", Side::Left, w, 21), Observation::Unknown);
        assert_eq!(t.observe("W", Side::Left, w, 10), Observation::Unknown);
    }

    #[test]
    fn rejects_bad_rows() {
        let d = tempfile::tempdir().unwrap();
        let cases = [
            (
                "video_id,frame,side,x,y\nV,3,middle,0.5,0.5\n",
                "field `side`",
            ),
            (
                "video_id,frame,side,x,y\nV,3,left,nan,0.5\n",
                "field `x`: not finite",
            ),
            (
                "video_id,frame,side,x,y\nV,3,left,0.5\n",
                "expected 5 columns",
            ),
            (
                "video_id,frame,side,x\nV,3,left,0.5\n",
                "missing column `y`",
            ),
            ("video_id,frame,side,x,y\nV,0,left,0.5,0.5\n", "1-based"),
            (
                "video_id,frame,side,x,y,contact\nV,3,left,0.5,0.5,2\n",
                "contact must be 0 or 1",
            ),
            (
                "video_id,frame,side,x,y\nV,3,left,0.5,0.5\nV,3,left,0.6,0.5\n",
                "duplicate row",
            ),
        ];
        for (k, (text, want)) in cases.iter().enumerate() {
            let p = file(d.path(), &format!("h{k}.csv"), text);
            let e = HandTracks::read(&p, None).unwrap_err().to_string();
            assert!(
                e.contains(want) && e.contains(&format!("h{k}.csv")),
                "case {k}: {e}"
            );
        }
    }
}
