//! EPIC-KITCHENS video-info CSVs: each video's native frame rate. Both releases are read, columns
//! by name: EK100's `video_id,duration,fps,resolution` and EK55's `video,resolution,duration,fps`.

use super::ImportError;
use crate::csvutil::NamedCsv;
use crate::error::InputError;
use std::collections::BTreeMap;
use std::path::Path;

/// A native frame rate exactly as the CSV writes it: the decimal `num / den` (`den` a power of
/// ten), so that mapping grid frames to native frames needs no floating point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Fps {
    pub num: u128,
    pub den: u128,
}

impl Fps {
    /// Parses a positive decimal such as `50.0`, `59.9400599400599` or `90`.
    pub fn parse(s: &str) -> Result<Fps, String> {
        let (int, frac) = s.split_once('.').unwrap_or((s, ""));
        let digits_only = |t: &str| t.bytes().all(|b| b.is_ascii_digit());
        if int.is_empty() || !digits_only(int) || !digits_only(frac) || frac.len() > 18 {
            return Err("expected a positive decimal number of frames per second".into());
        }
        let den = 10u128.pow(frac.len() as u32);
        let num = format!("{int}{frac}")
            .parse::<u128>()
            .map_err(|e| e.to_string())?;
        if num == 0 {
            return Err("a frame rate must be above 0".into());
        }
        Ok(Fps { num, den })
    }

    pub fn as_f64(&self) -> f64 {
        self.num as f64 / self.den as f64
    }

    /// The native frame (1-based) shown at the time of 1-based frame `grid` of a `grid_fps`
    /// grid: the latest native frame at or before `(grid - 1) / grid_fps` seconds, i.e.
    /// `floor((grid - 1) * fps / grid_fps) + 1`, computed exactly. Never one that comes later.
    pub fn native_frame(&self, grid: u64, grid_fps: u32) -> u64 {
        let t = (grid.max(1) - 1) as u128 * self.num / (grid_fps as u128 * self.den);
        t as u64 + 1
    }
}

/// Native frame rates by video id.
pub fn read_video_info(path: &Path) -> Result<BTreeMap<String, Fps>, ImportError> {
    let mut csv = NamedCsv::open(path)?;
    let video_col = match (csv.optional("video_id"), csv.optional("video")) {
        (Some(c), _) | (None, Some(c)) => c,
        (None, None) => csv.column("video_id")?,
    };
    let fps_col = csv.column("fps")?;
    let mut out = BTreeMap::new();
    let mut first_line = BTreeMap::new();
    let file = path.to_path_buf();
    csv.for_each(|line, rec| {
        let video = rec[video_col].to_string();
        let fps = Fps::parse(&rec[fps_col]).map_err(|reason| InputError::Field {
            file: file.clone(),
            line,
            field: "fps",
            value: rec[fps_col].to_string(),
            reason,
        })?;
        if let Some(first) = first_line.insert(video.clone(), line) {
            return Err(InputError::Duplicate {
                file: file.clone(),
                line,
                what: format!("video {video}"),
                first_line: first,
            });
        }
        out.insert(video, fps);
        Ok(())
    })?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::Fps;

    #[test]
    fn grid_frames_take_the_latest_native_frame_at_or_before_their_time() {
        let fifty = Fps::parse("50.0").unwrap();
        // 30 fps grid frame g is at (g - 1) / 30 s; native frame n at (n - 1) / 50 s
        let got: Vec<u64> = (1..=7).map(|g| fifty.native_frame(g, 30)).collect();
        assert_eq!(got, [1, 2, 4, 6, 7, 9, 11]);
        let ntsc = Fps::parse("59.9400599400599").unwrap();
        assert_eq!(ntsc.native_frame(1, 30), 1);
        assert_eq!(ntsc.native_frame(2, 30), 2);
        // 1000 grid intervals = 33.333 s; 1998.0019... native intervals
        assert_eq!(ntsc.native_frame(1001, 30), 1999);
        // a rate below the grid's maps two grid frames onto one native frame, never ahead
        let slow = Fps::parse("29.97002997002997").unwrap();
        assert_eq!(slow.native_frame(1001, 30), 1000);
        assert_eq!(slow.native_frame(1002, 30), 1000);
        assert_eq!(Fps::parse("90").unwrap().native_frame(3, 30), 7);
        for bad in ["", "-50", "5e1", "0.0", "fifty", "1.2.3"] {
            assert!(Fps::parse(bad).is_err(), "{bad}");
        }
    }
}
