//! Homography egomotion (`homographies.csv`).
//!
//! Columns by name: `video_id,frame,ref_frame,h00..h22`. A row maps normalised image coordinates
//! of `frame` into those of `ref_frame` (usually the previous sampled frame). Composing chains onto
//! any canvas frame is done here. When the file is absent, egomotion is the identity.

use crate::csvutil::NamedCsv;
use crate::error::InputError;
use nalgebra::{Matrix3, Vector3};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Below this |det| (after scaling h22-free normalisation by the Frobenius norm) a homography is
/// treated as singular.
const SINGULAR_DET: f64 = 1e-9;

const H_FIELDS: [&str; 9] = [
    "h00", "h01", "h02", "h10", "h11", "h12", "h20", "h21", "h22",
];

/// One row: `frame` -> `ref_frame`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameHomography {
    pub ref_frame: u32,
    pub h: Matrix3<f64>,
}

/// The homographies of a data root, per video and frame.
#[derive(Debug, Clone, Default)]
pub struct Homographies {
    videos: HashMap<String, BTreeMap<u32, FrameHomography>>,
}

impl Homographies {
    /// Reads and validates `homographies.csv`: finite entries, non-singular, `ref_frame != frame`,
    /// one row per (video, frame).
    pub fn read(path: impl AsRef<Path>) -> Result<Self, InputError> {
        let mut csv = NamedCsv::open(path.as_ref())?;
        let (cv, cf, cr) = (
            csv.column("video_id")?,
            csv.column("frame")?,
            csv.column("ref_frame")?,
        );
        let mut ch = [0usize; 9];
        for (k, name) in H_FIELDS.iter().enumerate() {
            ch[k] = csv.column(name)?;
        }
        let mut rows = Vec::new();
        csv.for_each(|line, rec| {
            rows.push((line, rec.clone()));
            Ok(())
        })?;
        let mut videos: HashMap<String, BTreeMap<u32, FrameHomography>> = HashMap::new();
        let mut first: HashMap<(String, u32), u64> = HashMap::new();
        for (line, rec) in rows {
            let video = rec[cv].to_string();
            let frame: u32 = csv.parse(line, "frame", &rec[cf])?;
            let ref_frame: u32 = csv.parse(line, "ref_frame", &rec[cr])?;
            let mut m = [0f64; 9];
            for k in 0..9 {
                m[k] = csv.finite(line, H_FIELDS[k], &rec[ch[k]])?;
            }
            let h = Matrix3::from_row_slice(&m);
            let bad = |reason: String| InputError::BadHomography {
                file: csv.file.clone(),
                line,
                video: video.clone(),
                frame,
                ref_frame,
                reason,
            };
            if ref_frame == frame {
                return Err(bad("ref_frame equals frame".into()));
            }
            let norm = h.norm();
            let det = (h / norm).determinant();
            // a NaN determinant counts as singular
            if det.is_nan() || det.abs() <= SINGULAR_DET {
                return Err(bad(format!("singular (normalised determinant {det:.3e})")));
            }
            if let Some(f) = first.insert((video.clone(), frame), line) {
                return Err(InputError::Duplicate {
                    file: csv.file.clone(),
                    line,
                    what: format!("{video} frame {frame}"),
                    first_line: f,
                });
            }
            videos
                .entry(video)
                .or_default()
                .insert(frame, FrameHomography { ref_frame, h });
        }
        Ok(Homographies { videos })
    }

    /// Builds from rows in memory (used by the synthetic world and tests).
    pub fn from_rows(rows: impl IntoIterator<Item = (String, u32, FrameHomography)>) -> Self {
        let mut videos: HashMap<String, BTreeMap<u32, FrameHomography>> = HashMap::new();
        for (v, f, h) in rows {
            videos.entry(v).or_default().insert(f, h);
        }
        Homographies { videos }
    }

    pub fn get(&self, video: &str, frame: u32) -> Option<&FrameHomography> {
        self.videos.get(video).and_then(|v| v.get(&frame))
    }

    pub fn len(&self) -> usize {
        self.videos.values().map(|v| v.len()).sum()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The chain of `frame`: (frame reached, homography from `frame` into it), starting with
    /// (frame, I). With `not_after`, stops before a row whose `ref_frame` lies after that frame
    /// (a causal user never reads a future frame's reference).
    /// The walk stops at the first frame at or below `lowest`: a common frame of two chains
    /// lies there or nowhere in the usual layout (references point to earlier frames).
    fn chain(
        &self,
        video: &str,
        frame: u32,
        not_after: Option<u32>,
        lowest: u32,
    ) -> Vec<(u32, Matrix3<f64>)> {
        let mut out = vec![(frame, Matrix3::identity())];
        let Some(rows) = self.videos.get(video) else {
            return out;
        };
        let mut cur = frame;
        let mut acc = Matrix3::identity();
        while cur > lowest {
            let Some(r) = rows.get(&cur) else { break };
            if not_after.is_some_and(|n| r.ref_frame > n)
                || out.iter().any(|(f, _)| *f == r.ref_frame)
            {
                break;
            }
            acc = r.h * acc;
            cur = r.ref_frame;
            out.push((cur, acc));
        }
        out
    }

    /// The homography mapping normalised coordinates of `frame` onto the `canvas` frame, by
    /// composing rows along the two reference chains up to their first common frame:
    /// H_{f->c} = H_{c->a}^{-1} H_{f->a}. Uses no row whose `ref_frame` lies after `not_after`.
    pub fn to_canvas(
        &self,
        video: &str,
        frame: u32,
        canvas: u32,
        not_after: Option<u32>,
    ) -> Result<Matrix3<f64>, InputError> {
        if frame == canvas {
            return Ok(Matrix3::identity());
        }
        let lowest = frame.min(canvas);
        let from = self.chain(video, frame, not_after, lowest);
        let to = self.chain(video, canvas, not_after, lowest);
        for (fa, h_fa) in &from {
            if let Some((_, h_ca)) = to.iter().find(|(ca, _)| ca == fa) {
                let inv = h_ca.try_inverse().ok_or(InputError::NoHomographyPath {
                    video: video.into(),
                    from: frame,
                    to: canvas,
                })?;
                return Ok(inv * h_fa);
            }
        }
        Err(InputError::NoHomographyPath {
            video: video.to_string(),
            from: frame,
            to: canvas,
        })
    }
}

/// Applies a homography to a normalised image point.
pub fn apply(h: &Matrix3<f64>, x: f64, y: f64) -> (f64, f64) {
    let p = h * Vector3::new(x, y, 1.0);
    (p.x / p.z, p.y / p.z)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn translation(dx: f64, dy: f64) -> Matrix3<f64> {
        Matrix3::new(1.0, 0.0, dx, 0.0, 1.0, dy, 0.0, 0.0, 1.0)
    }

    #[test]
    fn composes_chains_onto_any_canvas() {
        let rows = vec![
            (
                "V".to_string(),
                8,
                FrameHomography {
                    ref_frame: 1,
                    h: translation(0.1, 0.0),
                },
            ),
            (
                "V".to_string(),
                15,
                FrameHomography {
                    ref_frame: 8,
                    h: translation(0.0, 0.2),
                },
            ),
            (
                "V".to_string(),
                22,
                FrameHomography {
                    ref_frame: 15,
                    h: translation(0.05, 0.0),
                },
            ),
        ];
        let hs = Homographies::from_rows(rows);
        let h = hs.to_canvas("V", 22, 8, None).unwrap();
        let (x, y) = apply(&h, 0.5, 0.5);
        assert!((x - 0.55).abs() < 1e-12 && (y - 0.7).abs() < 1e-12);
        // canvas after the frame: the inverse chain
        let h = hs.to_canvas("V", 8, 22, None).unwrap();
        let (x, y) = apply(&h, 0.55, 0.7);
        assert!((x - 0.5).abs() < 1e-12 && (y - 0.5).abs() < 1e-12);
        assert!(hs.to_canvas("V", 22, 8, Some(14)).is_err());
        assert!(hs
            .to_canvas("W", 22, 8, None)
            .unwrap_err()
            .to_string()
            .contains("no chain"));
    }

    #[test]
    fn rejects_singular_and_non_finite() {
        let d = tempfile::tempdir().unwrap();
        let head = "video_id,frame,ref_frame,h00,h01,h02,h10,h11,h12,h20,h21,h22\n";
        let cases = [
            (
                "V,8,1,1,0,0,0,1,0,0,0,1\nV,9,8,1,2,0,2,4,0,0,0,1\n",
                "singular",
            ),
            ("V,8,1,1,0,0,0,inf,0,0,0,1\n", "field `h11`: not finite"),
            ("V,8,8,1,0,0,0,1,0,0,0,1\n", "ref_frame equals frame"),
            ("V,8,1,1,0,0,0,1,0,0,0\n", "expected 12 columns"),
        ];
        for (k, (body, want)) in cases.iter().enumerate() {
            let p = d.path().join(format!("h{k}.csv"));
            std::fs::File::create(&p)
                .unwrap()
                .write_all(format!("{head}{body}").as_bytes())
                .unwrap();
            let e = Homographies::read(&p).unwrap_err().to_string();
            assert!(
                e.contains(want) && e.contains(&format!("h{k}.csv")),
                "case {k}: {e}"
            );
        }
    }
}
