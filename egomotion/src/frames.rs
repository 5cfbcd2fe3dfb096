//! EPIC-KITCHENS' RGB frames on disk: `DIR/<video_id>/frame_%010d.jpg`, one per native frame.

use super::FramesError;
use opencv::core::Mat;
use opencv::imgcodecs;
use opencv::prelude::*;
use std::path::{Path, PathBuf};

/// `DIR/<video>/frame_%010d.jpg` of a native frame.
pub fn frame_file(dir: &Path, video: &str, native: u64) -> PathBuf {
    dir.join(video).join(format!("frame_{native:010}.jpg"))
}

/// The native frame numbers of the `frame_%010d.jpg` files in `DIR/<video>`, ascending.
pub fn list_frames(dir: &Path, video: &str) -> Result<Vec<u64>, FramesError> {
    let d = dir.join(video);
    let entries = std::fs::read_dir(&d).map_err(|source| FramesError::Io {
        file: d.clone(),
        source,
    })?;
    let mut out: Vec<u64> = entries
        .flatten()
        .filter_map(|e| {
            let name = e.file_name();
            let n = name
                .to_str()?
                .strip_prefix("frame_")?
                .strip_suffix(".jpg")?;
            n.parse().ok()
        })
        .collect();
    out.sort_unstable();
    if out.is_empty() {
        return Err(FramesError::NoFrames { dir: d });
    }
    Ok(out)
}

/// Reads one video's frames as greyscale, checking that every frame has the first one's size.
pub struct FrameReader<'a> {
    dir: &'a Path,
    video: &'a str,
    first: Option<(PathBuf, i32, i32)>,
}

impl<'a> FrameReader<'a> {
    pub fn new(dir: &'a Path, video: &'a str) -> Self {
        FrameReader {
            dir,
            video,
            first: None,
        }
    }

    pub fn read(&mut self, native: u64) -> Result<Mat, FramesError> {
        let file = frame_file(self.dir, self.video, native);
        if !file.is_file() {
            return Err(FramesError::Missing {
                file,
                video: self.video.to_string(),
                frame: native,
            });
        }
        let path = file
            .to_str()
            .ok_or_else(|| FramesError::Unreadable { file: file.clone() })?;
        let img = imgcodecs::imread(path, imgcodecs::IMREAD_GRAYSCALE).map_err(|source| {
            FramesError::OpenCv {
                context: file.display().to_string(),
                source,
            }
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
