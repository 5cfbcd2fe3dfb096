//! RU-LSTM's frame samplers, with the reference's float64 arithmetic copied operation by
//! operation: the released "small" LMDBs hold only these frames, so one floor off means a
//! missing key.

/// Sampler configuration (the reference's `alpha`, `S_enc`, `S_ant`, `fps`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SamplerConfig {
    /// Spacing of the sampled frames, seconds (reference: 0.25).
    pub alpha: f64,
    /// Encoding steps (reference: 6).
    pub s_enc: usize,
    /// Anticipation steps (reference: 8).
    pub s_ant: usize,
    /// Frame rate of the frame grid (30 on Epic-Kitchens).
    pub fps: f64,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        SamplerConfig {
            alpha: 0.25,
            s_enc: 6,
            s_ant: 8,
            fps: 30.0,
        }
    }
}

impl SamplerConfig {
    /// Sequence length L = S_enc + S_ant.
    pub fn seq_len(&self) -> usize {
        self.s_enc + self.s_ant
    }

    /// Time offsets before the start, oldest first: `np.arange(alpha, alpha*(L+1), alpha)[::-1]`.
    pub fn time_stamps(&self) -> Vec<f64> {
        time_offsets(self.alpha, self.seq_len())
    }

    /// Anticipation time of output step `t` (0-based): (L - t) * alpha seconds before the start.
    pub fn anticipation_times(&self) -> Vec<f64> {
        self.time_stamps()[self.s_enc..].to_vec()
    }
}

/// `np.arange(alpha, alpha*(n+1), alpha)[::-1]`, as NumPy fills it: the first two values are
/// `start` and `start + step`, the rest `start + i * delta` with `delta` their difference.
pub fn time_offsets(alpha: f64, n: usize) -> Vec<f64> {
    let delta = (alpha + alpha) - alpha;
    let mut v: Vec<f64> = (0..n)
        .map(|i| match i {
            0 => alpha,
            1 => alpha + alpha,
            _ => alpha + i as f64 * delta,
        })
        .collect();
    v.reverse();
    v
}

/// The frames of an anticipation window and whether the reference keeps the sample.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SampledFrames {
    /// Oldest first. For a valid sample, frames below 1 are padded with the smallest frame >= 1;
    /// for an invalid one, the raw frames (0 or negative) are kept.
    pub frames: Vec<i64>,
    /// The reference discards the action when false (every frame below 1).
    pub valid: bool,
}

/// The reference's `__sample_frames_past(point)`: frames `floor((point/fps - ts) * fps)` for the
/// offsets `ts` (oldest first), padded with the first valid frame.
pub fn sample_frames_past(point: u32, offsets: &[f64], fps: f64) -> SampledFrames {
    let end_time_stamp = point as f64 / fps;
    let mut frames: Vec<i64> = offsets
        .iter()
        .map(|ts| ((end_time_stamp - ts) * fps).floor() as i64)
        .collect();
    let min_valid = frames.iter().copied().filter(|&f| f >= 1).min();
    if let Some(m) = min_valid {
        for f in frames.iter_mut() {
            if *f < 1 {
                *f = m;
            }
        }
    }
    let valid = frames.iter().all(|&f| f >= 1);
    SampledFrames { frames, valid }
}

/// The anticipation window of an action starting at `start_frame`.
pub fn anticipation_frames(start_frame: u32, cfg: &SamplerConfig) -> SampledFrames {
    sample_frames_past(start_frame, &cfg.time_stamps(), cfg.fps)
}

/// Early-recognition frames: `np.linspace(start, end, n + 1, dtype=int)[1:]`. NumPy computes
/// `start + i * ((end - start) / n)` in float64, truncates, and sets the last value to `end`.
pub fn early_recognition_frames(start_frame: u32, end_frame: u32, n: usize) -> Vec<u32> {
    let (s, e) = (start_frame as f64, end_frame as f64);
    let step = (e - s) / n as f64;
    (1..=n)
        .map(|i| {
            if i == n {
                end_frame
            } else {
                (i as f64 * step + s) as u32
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_offsets_and_anticipation_times() {
        let c = SamplerConfig::default();
        assert_eq!(c.time_stamps().first(), Some(&3.5));
        assert_eq!(c.time_stamps().last(), Some(&0.25));
        assert_eq!(
            c.anticipation_times(),
            vec![2.0, 1.75, 1.5, 1.25, 1.0, 0.75, 0.5, 0.25]
        );
    }

    #[test]
    fn pads_with_the_first_valid_frame() {
        let s = anticipation_frames(60, &SamplerConfig::default());
        assert!(s.valid);
        assert!(s.frames.iter().all(|&f| f >= 1));
        assert_eq!(*s.frames.last().unwrap(), 52);
        let s = anticipation_frames(3, &SamplerConfig::default());
        assert!(!s.valid);
    }

    #[test]
    fn early_recognition_ends_at_end() {
        assert_eq!(early_recognition_frames(10, 10, 8), vec![10; 8]);
        let f = early_recognition_frames(100, 180, 8);
        assert_eq!(f, vec![110, 120, 130, 140, 150, 160, 170, 180]);
    }
}
