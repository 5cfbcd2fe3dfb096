//! EPIC-KITCHENS' RGB frames on disk, one JPEG per native frame, either extracted
//! (`DIR/<video_id>/frame_%010d.jpg`) or as EK ships them, one tar per video
//! (`DIR/<video_id>.tar` holding `./frame_%010d.jpg`), read in place through an index of its
//! entries.

use super::FramesError;
use opencv::core::{Mat, Vector};
use opencv::imgcodecs;
use opencv::prelude::*;
use std::collections::BTreeMap;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// `DIR/<video>/frame_%010d.jpg` of a native frame.
pub fn frame_file(dir: &Path, video: &str, native: u64) -> PathBuf {
    dir.join(video).join(frame_name(native))
}

fn frame_name(native: u64) -> String {
    format!("frame_{native:010}.jpg")
}

fn frame_number(name: &str) -> Option<u64> {
    let base = name.rsplit('/').next()?;
    base.strip_prefix("frame_")?
        .strip_suffix(".jpg")?
        .parse()
        .ok()
}

/// Where one video's frames are: a folder, or a tar with the byte range of every frame.
enum Source {
    Folder(PathBuf),
    Tar {
        file: PathBuf,
        entries: BTreeMap<u64, (u64, u64)>,
    },
}

fn io(file: &Path) -> impl Fn(std::io::Error) -> FramesError + '_ {
    move |source| FramesError::Io {
        file: file.to_path_buf(),
        source,
    }
}

impl Source {
    /// `DIR/<video>/` when it is a folder, else `DIR/<video>.tar`.
    fn open(dir: &Path, video: &str) -> Result<Source, FramesError> {
        let folder = dir.join(video);
        if folder.is_dir() {
            return Ok(Source::Folder(folder));
        }
        let file = dir.join(format!("{video}.tar"));
        if !file.is_file() {
            return Err(FramesError::NoFrames { dir: folder });
        }
        let f = std::fs::File::open(&file).map_err(io(&file))?;
        let mut archive = tar::Archive::new(f);
        let mut entries = BTreeMap::new();
        for e in archive.entries_with_seek().map_err(io(&file))? {
            let e = e.map_err(io(&file))?;
            let path = e.path().map_err(io(&file))?.to_string_lossy().into_owned();
            if let Some(n) = frame_number(&path) {
                entries.insert(n, (e.raw_file_position(), e.size()));
            }
        }
        Ok(Source::Tar { file, entries })
    }

    fn frames(&self) -> Result<Vec<u64>, FramesError> {
        match self {
            Source::Folder(d) => {
                let mut out: Vec<u64> = std::fs::read_dir(d)
                    .map_err(io(d))?
                    .flatten()
                    .filter_map(|e| frame_number(e.file_name().to_str()?))
                    .collect();
                out.sort_unstable();
                Ok(out)
            }
            Source::Tar { entries, .. } => Ok(entries.keys().copied().collect()),
        }
    }
}

/// The native frame numbers of a video's `frame_%010d.jpg` files (folder or tar), ascending.
pub fn list_frames(dir: &Path, video: &str) -> Result<Vec<u64>, FramesError> {
    let out = Source::open(dir, video)?.frames()?;
    if out.is_empty() {
        return Err(FramesError::NoFrames {
            dir: dir.join(video),
        });
    }
    Ok(out)
}

/// Reads one video's frames as greyscale, checking that every frame has the first one's size.
pub struct FrameReader<'a> {
    video: &'a str,
    source: Source,
    tar: Option<std::fs::File>,
    first: Option<(PathBuf, i32, i32)>,
}

impl<'a> FrameReader<'a> {
    /// The video's frames in `dir`: the folder `dir/<video>/` or the tar `dir/<video>.tar`.
    pub fn open(dir: &Path, video: &'a str) -> Result<Self, FramesError> {
        Ok(FrameReader {
            video,
            source: Source::open(dir, video)?,
            tar: None,
            first: None,
        })
    }

    /// The frame's bytes and the name errors use (the file, or `<tar>:<entry>`).
    fn bytes(&mut self, native: u64) -> Result<(Vec<u8>, PathBuf), FramesError> {
        let missing = |file: PathBuf| FramesError::Missing {
            file,
            video: self.video.to_string(),
            frame: native,
        };
        match &self.source {
            Source::Folder(d) => {
                let file = d.join(frame_name(native));
                if !file.is_file() {
                    return Err(missing(file));
                }
                let b = std::fs::read(&file).map_err(io(&file))?;
                Ok((b, file))
            }
            Source::Tar { file, entries } => {
                let name = PathBuf::from(format!("{}:{}", file.display(), frame_name(native)));
                let &(at, len) = entries.get(&native).ok_or_else(|| missing(name.clone()))?;
                if self.tar.is_none() {
                    self.tar = Some(std::fs::File::open(file).map_err(io(file))?);
                }
                let f = self.tar.as_mut().expect("opened above");
                let mut b = vec![0u8; len as usize];
                f.seek(SeekFrom::Start(at))
                    .and_then(|_| f.read_exact(&mut b))
                    .map_err(io(file))?;
                Ok((b, name))
            }
        }
    }

    pub fn read(&mut self, native: u64) -> Result<Mat, FramesError> {
        let (bytes, file) = self.bytes(native)?;
        let img = imgcodecs::imdecode(
            &Vector::<u8>::from_slice(&bytes),
            imgcodecs::IMREAD_GRAYSCALE,
        )
        .map_err(|source| FramesError::OpenCv {
            context: file.display().to_string(),
            source,
        })?;
        if img.empty() {
            return Err(FramesError::Unreadable { file });
        }
        let (w, h) = (img.cols(), img.rows());
        match &self.first {
            None => self.first = Some((file, w, h)),
            Some((first, fw, fh)) if (*fw, *fh) != (w, h) => {
                return Err(FramesError::Size {
                    file,
                    video: self.video.to_string(),
                    width: w,
                    height: h,
                    first: first.clone(),
                    first_width: *fw,
                    first_height: *fh,
                })
            }
            Some(_) => {}
        }
        Ok(img)
    }
}
