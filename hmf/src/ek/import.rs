//! One detections pickle -> rows of `hands.csv` and `hand_objects.csv` on the 30 fps grid, and a
//! folder of them -> a data root's hand files, resumable per video.

use super::proto::{Detections, HandDetection, HandSide, HandState};
use super::{read_video_info, Fps, ImportError};
use prost::Message;
use rayon::prelude::*;
use serde::de::{DeserializeSeed, SeqAccess, Visitor};
use std::collections::BTreeMap;
use std::fmt;
use std::io::{BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

pub const HANDS_HEADER: &str = "video_id,frame,side,x,y,score,contact";
pub const OBJECTS_HEADER: &str = "video_id,frame,side,x,y,score";
const COVERAGE_HEADER: &str = "video_id,start_frame,end_frame";
/// Where finished videos wait for the merge; a rerun skips them.
const PARTS_DIR: &str = ".hands_import";

/// What decides the imported rows; written to `hands_import.json` and to every finished part.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct ImportConfig {
    /// A hand box counts when its score is at least this (the release recommends 0.5).
    pub hand_threshold: f32,
    /// An object box can be a hand's object when its score is at least this (release: 0.5).
    pub object_threshold: f32,
    /// The frame rate of the grid the rows are written on (RU-LSTM's CSVs and keys: 30).
    pub grid_fps: u32,
}

impl Default for ImportConfig {
    fn default() -> Self {
        ImportConfig {
            hand_threshold: 0.5,
            object_threshold: 0.5,
            grid_fps: 30,
        }
    }
}

/// Counts of one video's import.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VideoSummary {
    pub video: String,
    pub fps: f64,
    /// Messages in the pickle (native frames 1..=native_frames).
    pub native_frames: u64,
    /// Grid frames written (1..=grid_frames), the extent of `hands_coverage.csv`.
    pub grid_frames: u64,
    /// Grid rows kept per side (the best box of that side at or above the hand threshold).
    pub left_rows: u64,
    pub right_rows: u64,
    /// Grid frames with no hand of either side kept.
    pub grid_frames_without_hand: u64,
    /// Kept rows in contact with an object (portable or stationary), and those given an object.
    pub rows_in_contact: u64,
    pub rows_with_object: u64,
    /// Hand boxes in the whole file, and those below the hand threshold.
    pub native_hand_boxes: u64,
    pub native_hand_boxes_below_threshold: u64,
    /// Byte length of the pickle the counts came from (with the config: the resume key).
    pub source_bytes: u64,
}

/// A hand kept at one native frame.
#[derive(Debug, Clone, Copy)]
struct KeptHand {
    x: f32,
    y: f32,
    score: f32,
    contact: bool,
    object: Option<(f32, f32, f32)>,
}

/// `contact` of `hands.csv`: touching an object. SELF_CONTACT and ANOTHER_PERSON touch no object,
/// so they are 0 as NO_CONTACT is.
fn in_contact(state: HandState) -> bool {
    matches!(
        state,
        HandState::PortableObject | HandState::StationaryObject
    )
}

/// The best-scoring hand per side (left, right) at or above the threshold, the first one in the
/// file on a tie, with its object where it is in contact. Every hand is checked, kept or not.
fn reduce_frame(
    d: &Detections,
    cfg: &ImportConfig,
    counts: &mut VideoSummary,
) -> Result<[Option<KeptHand>; 2], String> {
    let mut best: [Option<(usize, &HandDetection)>; 2] = [None, None];
    for (k, h) in d.hands.iter().enumerate() {
        let side = HandSide::try_from(h.side)
            .map_err(|_| format!("hands[{k}].side = {} is not a HandSide", h.side))?;
        HandState::try_from(h.state)
            .map_err(|_| format!("hands[{k}].state = {} is not a HandState", h.state))?;
        if h.bbox.is_none() {
            return Err(format!("hands[{k}] has no bbox"));
        }
        if !h.score.is_finite() {
            return Err(format!("hands[{k}].score is {}", h.score));
        }
        counts.native_hand_boxes += 1;
        if h.score < cfg.hand_threshold {
            counts.native_hand_boxes_below_threshold += 1;
            continue;
        }
        let slot = &mut best[side as usize];
        match slot {
            Some((_, b)) if b.score >= h.score => {}
            _ => *slot = Some((k, h)),
        }
    }
    let objects: Vec<((f32, f32), f32)> = d
        .objects
        .iter()
        .filter(|o| o.score >= cfg.object_threshold)
        .filter_map(|o| o.bbox.map(|b| (b.center(), o.score)))
        .collect();
    Ok(best.map(|slot| {
        slot.map(|(_, h)| {
            let (x, y) = h.bbox.map(|b| b.center()).unwrap_or_default();
            let state = HandState::try_from(h.state).unwrap_or(HandState::NoContact);
            let contact = in_contact(state);
            // the object whose centre is nearest to the hand centre plus its offset
            let object = contact.then_some(()).and_then(|_| {
                let off = h.object_offset.unwrap_or_default();
                let (px, py) = (x + off.x, y + off.y);
                objects
                    .iter()
                    .map(|&((ox, oy), s)| ((ox - px).powi(2) + (oy - py).powi(2), ox, oy, s))
                    .fold(None, |acc: Option<(f32, f32, f32, f32)>, c| match acc {
                        Some(a) if a.0 <= c.0 => Some(a),
                        _ => Some(c),
                    })
                    .map(|(_, ox, oy, s)| (ox, oy, s))
            });
            KeptHand {
                x,
                y,
                score: h.score,
                contact,
                object,
            }
        })
    }))
}

/// Drives the pickle's list element by element into `on_element`; the typed error of the first
/// failing element is kept in `failure`.
struct Elements<'a, F> {
    on_element: F,
    failure: &'a mut Option<ImportError>,
    file: &'a Path,
}

impl<'de, F: FnMut(usize, &[u8]) -> Result<(), ImportError>> DeserializeSeed<'de>
    for Elements<'_, F>
{
    type Value = usize;
    fn deserialize<D: serde::Deserializer<'de>>(self, d: D) -> Result<usize, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de, F: FnMut(usize, &[u8]) -> Result<(), ImportError>> Visitor<'de> for Elements<'_, F> {
    type Value = usize;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a list of bytes")
    }
    fn visit_seq<A: SeqAccess<'de>>(mut self, mut seq: A) -> Result<usize, A::Error> {
        let mut i = 0;
        loop {
            match seq.next_element::<serde_bytes::ByteBuf>() {
                Ok(Some(b)) => {
                    if let Err(e) = (self.on_element)(i, &b) {
                        *self.failure = Some(e);
                        return Err(serde::de::Error::custom("stopped"));
                    }
                }
                Ok(None) => return Ok(i),
                Err(e) => {
                    *self.failure = Some(ImportError::Message {
                        file: self.file.to_path_buf(),
                        element: i,
                        message: format!("not bytes: {e}"),
                    });
                    return Err(e);
                }
            }
            i += 1;
        }
    }
}

/// Imports one video's detections pickle, writing its rows (no header) to `hands` and `objects`:
/// for each 30 fps grid frame g, the hands of native frame `fps.native_frame(g)` (see
/// [`Fps::native_frame`]), up to the last grid frame whose native frame is in the file.
pub fn import_video(
    pkl: &Path,
    video: &str,
    fps: Fps,
    cfg: &ImportConfig,
    hands: &mut impl Write,
    objects: &mut impl Write,
) -> Result<VideoSummary, ImportError> {
    let source_bytes = std::fs::metadata(pkl)
        .map_err(|source| ImportError::Io {
            file: pkl.to_path_buf(),
            source,
        })?
        .len();
    let mut counts = VideoSummary {
        video: video.to_string(),
        fps: fps.as_f64(),
        source_bytes,
        ..Default::default()
    };
    let write_err = |source| ImportError::Write {
        file: PathBuf::from(format!("rows of {video}")),
        source,
    };
    let mut grid = 1u64;
    let mut grid_native = fps.native_frame(grid, cfg.grid_fps);
    for_each_frame(pkl, video, |i, d| {
        let at = |message: String| ImportError::Message {
            file: pkl.to_path_buf(),
            element: i,
            message,
        };
        let native = i as u64 + 1;
        let kept = reduce_frame(&d, cfg, &mut counts).map_err(at)?;
        counts.native_frames = native;
        while grid_native == native {
            if kept.iter().all(Option::is_none) {
                counts.grid_frames_without_hand += 1;
            }
            for (side, k) in ["left", "right"].iter().zip(kept.iter()) {
                let Some(k) = k else { continue };
                if *side == "left" {
                    counts.left_rows += 1
                } else {
                    counts.right_rows += 1
                }
                writeln!(
                    hands,
                    "{video},{grid},{side},{},{},{},{}",
                    k.x, k.y, k.score, k.contact as u8
                )
                .map_err(write_err)?;
                if k.contact {
                    counts.rows_in_contact += 1;
                }
                if let Some((ox, oy, os)) = k.object {
                    counts.rows_with_object += 1;
                    writeln!(objects, "{video},{grid},{side},{ox},{oy},{os}").map_err(write_err)?;
                }
            }
            counts.grid_frames = grid;
            grid += 1;
            grid_native = fps.native_frame(grid, cfg.grid_fps);
        }
        Ok(())
    })?;
    Ok(counts)
}

/// Decodes every element of a detections pickle in order, checking that it is a `Detections`
/// message of native frame element + 1 for `video`, and hands it to `on_frame`.
pub fn for_each_frame(
    pkl: &Path,
    video: &str,
    mut on_frame: impl FnMut(usize, Detections) -> Result<(), ImportError>,
) -> Result<(), ImportError> {
    let file = std::fs::File::open(pkl).map_err(|source| ImportError::Io {
        file: pkl.to_path_buf(),
        source,
    })?;
    let mut failure = None;
    let on_element = |i: usize, bytes: &[u8]| -> Result<(), ImportError> {
        let at = |message: String| ImportError::Message {
            file: pkl.to_path_buf(),
            element: i,
            message,
        };
        let d = Detections::decode(bytes)
            .map_err(|e| at(format!("not a valid Detections message: {e}")))?;
        let native = i as u64 + 1;
        if d.frame_number as i64 != native as i64 {
            return Err(at(format!(
                "frame_number {} where the list position gives {native}",
                d.frame_number
            )));
        }
        if !d.video_id.is_empty() && d.video_id != video {
            return Err(at(format!(
                "video_id {:?} in the file for video {video:?}",
                d.video_id
            )));
        }
        on_frame(i, d)
    };
    let mut de =
        serde_pickle::Deserializer::new(BufReader::new(file), serde_pickle::DeOptions::new());
    let seed = Elements {
        on_element,
        failure: &mut failure,
        file: pkl,
    };
    let result = seed.deserialize(&mut de).and_then(|_| de.end());
    if let Some(e) = failure {
        return Err(e);
    }
    match result {
        Ok(_) => Ok(()),
        Err(e @ serde_pickle::Error::Syntax(serde_pickle::ErrorCode::Structure(_))) => {
            Err(ImportError::NotListOfBytes {
                file: pkl.to_path_buf(),
                message: e.to_string(),
            })
        }
        Err(e) => Err(ImportError::Pickle {
            file: pkl.to_path_buf(),
            message: e.to_string(),
        }),
    }
}

/// The hand boxes at or above `hand_threshold` and object boxes at or above `object_threshold`
/// of every native frame (index = native frame - 1), `[left, top, right, bottom]` normalised:
/// what homography estimation masks out.
pub fn frame_boxes(
    pkl: &Path,
    video: &str,
    hand_threshold: f32,
    object_threshold: f32,
) -> Result<Vec<Vec<[f32; 4]>>, ImportError> {
    let mut out = Vec::new();
    for_each_frame(pkl, video, |_, d| {
        let hands = d
            .hands
            .iter()
            .filter(|h| h.score >= hand_threshold)
            .filter_map(|h| h.bbox);
        let objects = d
            .objects
            .iter()
            .filter(|o| o.score >= object_threshold)
            .filter_map(|o| o.bbox);
        out.push(
            hands
                .chain(objects)
                .map(|b| [b.left, b.top, b.right, b.bottom])
                .collect(),
        );
        Ok(())
    })?;
    Ok(out)
}

/// What [`import_folder`] wrote.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct FolderImport {
    pub config: ImportConfig,
    pub detections: PathBuf,
    pub video_info: PathBuf,
    pub videos: Vec<VideoSummary>,
    /// Videos finished by an earlier, interrupted import and reused.
    pub resumed: usize,
    pub seconds: f64,
}

fn io_write(file: &Path) -> impl Fn(std::io::Error) -> ImportError + '_ {
    move |source| ImportError::Write {
        file: file.to_path_buf(),
        source,
    }
}

/// Imports every `<video_id>.pkl` of `detections` (or only `videos`) into the data root `data`:
/// `hands.csv`, `hands_coverage.csv`, `hand_objects.csv` and `hands_import.json`, each written
/// whole or not at all. Videos run in parallel; each finished video is kept under
/// `data/.hands_import/` until the merge, so an interrupted import resumes where it stopped.
/// `progress` is called once per video, finished or reused.
pub fn import_folder(
    detections: &Path,
    video_info: &Path,
    data: &Path,
    cfg: &ImportConfig,
    videos: Option<&[String]>,
    overwrite: bool,
    progress: &(dyn Fn(&VideoSummary) + Sync),
) -> Result<FolderImport, ImportError> {
    let started = std::time::Instant::now();
    let outputs = ["hands.csv", "hands_coverage.csv", "hand_objects.csv"].map(|f| data.join(f));
    if !overwrite {
        if let Some(f) = outputs.iter().find(|f| f.exists()) {
            return Err(ImportError::Exists { file: f.clone() });
        }
    }
    let mut found = BTreeMap::new();
    let entries = std::fs::read_dir(detections).map_err(|source| ImportError::Io {
        file: detections.to_path_buf(),
        source,
    })?;
    for e in entries.flatten() {
        let p = e.path();
        if p.extension().is_some_and(|x| x == "pkl") {
            if let Some(stem) = p.file_stem().and_then(|s| s.to_str()) {
                found.insert(stem.to_string(), p.clone());
            }
        }
    }
    let chosen: Vec<(String, PathBuf)> = match videos {
        Some(list) => list
            .iter()
            .map(|v| {
                found.get(v).map(|p| (v.clone(), p.clone())).ok_or_else(|| {
                    ImportError::MissingVideo {
                        folder: detections.to_path_buf(),
                        video: v.clone(),
                    }
                })
            })
            .collect::<Result<_, _>>()?,
        None => found.into_iter().collect(),
    };
    if chosen.is_empty() {
        return Err(ImportError::NoDetections {
            folder: detections.to_path_buf(),
        });
    }
    let rates = read_video_info(video_info)?;
    let jobs: Vec<(String, PathBuf, Fps)> = chosen
        .into_iter()
        .map(|(v, p)| match rates.get(&v) {
            Some(&fps) => Ok((v, p, fps)),
            None => Err(ImportError::UnknownVideo {
                video_info: video_info.to_path_buf(),
                video: v,
                file: p,
            }),
        })
        .collect::<Result<_, _>>()?;
    let parts = data.join(PARTS_DIR);
    std::fs::create_dir_all(&parts).map_err(io_write(&parts))?;
    let done: Vec<Result<(VideoSummary, bool), ImportError>> = jobs
        .par_iter()
        .map(|(video, pkl, fps)| {
            let r = import_part(&parts, video, pkl, *fps, cfg);
            if let Ok((s, _)) = &r {
                progress(s);
            }
            r
        })
        .collect();
    let mut summaries = Vec::with_capacity(done.len());
    let mut resumed = 0;
    for r in done {
        let (s, reused) = r?;
        resumed += reused as usize;
        summaries.push(s);
    }
    merge_parts(&parts, data, &summaries)?;
    let out = FolderImport {
        config: cfg.clone(),
        detections: detections.to_path_buf(),
        video_info: video_info.to_path_buf(),
        videos: summaries,
        resumed,
        seconds: started.elapsed().as_secs_f64(),
    };
    let json = data.join("hands_import.json");
    let text = serde_json::to_string_pretty(&out).expect("summaries serialise");
    write_atomic(&json, text.as_bytes())?;
    std::fs::remove_dir_all(&parts).map_err(io_write(&parts))?;
    Ok(out)
}

#[derive(serde::Serialize, serde::Deserialize)]
struct Part {
    config: ImportConfig,
    summary: VideoSummary,
}

/// One video into `parts/<video>.{hands,objects}.csv`, committed by `parts/<video>.json`; a
/// part whose json matches the config and the pickle's length is reused.
fn import_part(
    parts: &Path,
    video: &str,
    pkl: &Path,
    fps: Fps,
    cfg: &ImportConfig,
) -> Result<(VideoSummary, bool), ImportError> {
    let json = parts.join(format!("{video}.json"));
    let bytes = std::fs::metadata(pkl).map(|m| m.len()).unwrap_or(0);
    if let Ok(text) = std::fs::read_to_string(&json) {
        if let Ok(p) = serde_json::from_str::<Part>(&text) {
            if p.config == *cfg && p.summary.source_bytes == bytes {
                return Ok((p.summary, true));
            }
        }
    }
    let hands_path = parts.join(format!("{video}.hands.csv"));
    let objects_path = parts.join(format!("{video}.objects.csv"));
    let tmp = |p: &Path| p.with_extension("csv.partial");
    let (hands_tmp, objects_tmp) = (tmp(&hands_path), tmp(&objects_path));
    let create = |p: &Path| {
        std::fs::File::create(p)
            .map(BufWriter::new)
            .map_err(io_write(p))
    };
    let (mut h, mut o) = (create(&hands_tmp)?, create(&objects_tmp)?);
    let summary = import_video(pkl, video, fps, cfg, &mut h, &mut o);
    let summary = match summary {
        Ok(s) => s,
        Err(e) => {
            drop((h, o));
            let _ = std::fs::remove_file(&hands_tmp);
            let _ = std::fs::remove_file(&objects_tmp);
            return Err(e);
        }
    };
    h.flush().map_err(io_write(&hands_tmp))?;
    o.flush().map_err(io_write(&objects_tmp))?;
    drop((h, o));
    std::fs::rename(&hands_tmp, &hands_path).map_err(io_write(&hands_path))?;
    std::fs::rename(&objects_tmp, &objects_path).map_err(io_write(&objects_path))?;
    let part = Part {
        config: cfg.clone(),
        summary,
    };
    let text = serde_json::to_string_pretty(&part).expect("summaries serialise");
    write_atomic(&json, text.as_bytes())?;
    Ok((part.summary, false))
}

/// Concatenates the parts in video order under one header each, every file renamed into place
/// only once it is complete.
fn merge_parts(parts: &Path, data: &Path, summaries: &[VideoSummary]) -> Result<(), ImportError> {
    let concat = |name: &str, header: &str, part: &str| -> Result<PathBuf, ImportError> {
        let tmp = data.join(format!("{name}.partial"));
        let mut w = BufWriter::new(std::fs::File::create(&tmp).map_err(io_write(&tmp))?);
        writeln!(w, "{header}").map_err(io_write(&tmp))?;
        for s in summaries {
            let p = parts.join(format!("{}.{part}.csv", s.video));
            let mut r = std::fs::File::open(&p).map_err(|source| ImportError::Io {
                file: p.clone(),
                source,
            })?;
            std::io::copy(&mut r, &mut w).map_err(io_write(&tmp))?;
        }
        w.flush().map_err(io_write(&tmp))?;
        Ok(tmp)
    };
    let hands = concat("hands.csv", HANDS_HEADER, "hands")?;
    let objects = concat("hand_objects.csv", OBJECTS_HEADER, "objects")?;
    let mut coverage = format!("{COVERAGE_HEADER}\n");
    for s in summaries.iter().filter(|s| s.grid_frames > 0) {
        coverage.push_str(&format!("{},1,{}\n", s.video, s.grid_frames));
    }
    write_atomic(&data.join("hands_coverage.csv"), coverage.as_bytes())?;
    for (tmp, name) in [(hands, "hands.csv"), (objects, "hand_objects.csv")] {
        let fin = data.join(name);
        std::fs::rename(&tmp, &fin).map_err(io_write(&fin))?;
    }
    Ok(())
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), ImportError> {
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, bytes)
        .and_then(|_| std::fs::rename(&tmp, path))
        .map_err(io_write(path))
}
