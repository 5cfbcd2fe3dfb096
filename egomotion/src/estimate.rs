//! One pair of frames -> the homography of the later into the earlier.

use super::FramesError;
use opencv::calib3d;
use opencv::core::{self, DMatch, KeyPoint, Mat, Point2f, Rect, Scalar, Vector};
use opencv::features2d::{BFMatcher, SIFT};
use opencv::prelude::*;

/// The settings of hoi-forecast and Diff-IP2D (SIFT, ratio 0.7, RANSAC at 4 px), plus what makes
/// a pair fail.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct EstimatorConfig {
    /// Lowe's ratio test: keep a match when its distance is below this times the second best's.
    pub ratio: f32,
    /// RANSAC reprojection threshold in pixels.
    pub ransac_px: f64,
    pub ransac_iterations: i32,
    pub ransac_confidence: f64,
    /// A pair with fewer RANSAC inliers fails.
    pub min_inliers: usize,
    /// OpenCV's RNG is seeded with this before each pair, so a rerun gives the same rows.
    pub seed: u64,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        EstimatorConfig {
            ratio: 0.7,
            ransac_px: 4.0,
            ransac_iterations: 2000,
            ransac_confidence: 0.995,
            min_inliers: 15,
            seed: 0,
        }
    }
}

/// SIFT keypoints and descriptors of one frame.
pub struct Features {
    keypoints: Vector<KeyPoint>,
    descriptors: Mat,
    pub width: i32,
    pub height: i32,
}

impl Features {
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }
    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }
    /// Keypoint positions in pixels.
    pub fn points(&self) -> Vec<(f32, f32)> {
        self.keypoints
            .iter()
            .map(|k| (k.pt().x, k.pt().y))
            .collect()
    }
}

fn cv<T>(context: &str, r: opencv::Result<T>) -> Result<T, FramesError> {
    r.map_err(|source| FramesError::OpenCv {
        context: context.to_string(),
        source,
    })
}

/// SIFT (OpenCV's defaults) on a greyscale frame; keypoints inside any of `masked` (boxes
/// `[left, top, right, bottom]`, normalised) are not detected.
pub fn features(gray: &Mat, masked: &[[f32; 4]]) -> Result<Features, FramesError> {
    let size = cv("frame size", gray.size())?;
    let mask = if masked.is_empty() {
        Mat::default()
    } else {
        let mut m = cv(
            "mask",
            Mat::new_rows_cols_with_default(
                size.height,
                size.width,
                core::CV_8U,
                Scalar::all(255.0),
            ),
        )?;
        for b in masked {
            let (x0, y0) = (
                (b[0] * size.width as f32).floor() as i32,
                (b[1] * size.height as f32).floor() as i32,
            );
            let (x1, y1) = (
                (b[2] * size.width as f32).ceil() as i32,
                (b[3] * size.height as f32).ceil() as i32,
            );
            let r = Rect::new(x0, y0, x1 - x0, y1 - y0) & Rect::new(0, 0, size.width, size.height);
            if r.width > 0 && r.height > 0 {
                let mut roi = cv("mask", Mat::roi_mut(&mut m, r))?;
                cv("mask", roi.set_to(&Scalar::all(0.0), &core::no_array()))?;
            }
        }
        m
    };
    let mut sift = cv("SIFT", SIFT::create_def())?;
    let mut keypoints = Vector::new();
    let mut descriptors = Mat::default();
    cv(
        "SIFT",
        sift.detect_and_compute(gray, &mask, &mut keypoints, &mut descriptors, false),
    )?;
    Ok(Features {
        keypoints,
        descriptors,
        width: size.width,
        height: size.height,
    })
}

/// Why a pair has no homography.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Failure {
    /// Fewer than 4 matches passed the ratio test.
    TooFewMatches(usize),
    /// RANSAC found no model, or fewer inliers than `min_inliers`.
    TooFewInliers(usize),
    /// Not finite, not invertible, or it folds the image (a corner maps behind the camera or
    /// the corners' order flips).
    Degenerate(String),
}

impl Failure {
    pub fn kind(&self) -> &'static str {
        match self {
            Failure::TooFewMatches(_) => "too_few_matches",
            Failure::TooFewInliers(_) => "too_few_inliers",
            Failure::Degenerate(_) => "degenerate",
        }
    }
}

/// A pair's homography (row-major, h22 = 1) in normalised coordinates, later frame into earlier.
#[derive(Debug, Clone, PartialEq)]
pub struct PairEstimate {
    pub h: [f64; 9],
    pub matches: usize,
    pub inliers: usize,
}

/// `S^-1 H S` with S = diag(width, height, 1): a pixel homography in normalised coordinates.
pub fn normalised(h_px: &[f64; 9], width: f64, height: f64) -> [f64; 9] {
    let (w, hh) = (width, height);
    let m = [
        h_px[0],
        h_px[1] * hh / w,
        h_px[2] / w,
        h_px[3] * w / hh,
        h_px[4],
        h_px[5] / hh,
        h_px[6] * w,
        h_px[7] * hh,
        h_px[8],
    ];
    m.map(|v| v / m[8])
}

fn apply(h: &[f64; 9], x: f64, y: f64) -> (f64, f64, f64) {
    let w = h[6] * x + h[7] * y + h[8];
    (
        (h[0] * x + h[1] * y + h[2]) / w,
        (h[3] * x + h[4] * y + h[5]) / w,
        w,
    )
}

/// The mean distance in pixels between where two normalised homographies put the four image
/// corners of a `width` x `height` frame (the agreement measure of the golden homographies).
pub fn corner_error_px(a: &[f64; 9], b: &[f64; 9], width: f64, height: f64) -> f64 {
    [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]
        .iter()
        .map(|&(x, y)| {
            let (p, q) = (apply(a, x, y), apply(b, x, y));
            (((p.0 - q.0) * width).powi(2) + ((p.1 - q.1) * height).powi(2)).sqrt()
        })
        .sum::<f64>()
        / 4.0
}

fn check(h: &[f64; 9]) -> Result<(), String> {
    if h.iter().any(|v| !v.is_finite()) {
        return Err("not finite".into());
    }
    let [a, b, c, d, e, f, g, hh, i] = *h;
    let det = a * (e * i - f * hh) - b * (d * i - f * g) + c * (d * hh - e * g);
    if det.abs() < 1e-6 {
        return Err(format!("determinant {det:.3e}"));
    }
    let corners = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)].map(|(x, y)| apply(h, x, y));
    if corners.iter().any(|c| c.2 <= 0.0) {
        return Err("a corner maps behind the camera".into());
    }
    // the image's corners keep their order (no fold): every turn has the sign of the first
    let turn = |k: usize| {
        let (p, q, r) = (corners[k], corners[(k + 1) % 4], corners[(k + 2) % 4]);
        (q.0 - p.0) * (r.1 - q.1) - (q.1 - p.1) * (r.0 - q.0)
    };
    let s0 = turn(0).signum();
    if (1..4).any(|k| turn(k).signum() != s0) || s0 <= 0.0 {
        return Err("it folds the image".into());
    }
    Ok(())
}

/// The homography of `cur` into `prev`: ratio-test matches, RANSAC, then least squares (with
/// OpenCV's Levenberg-Marquardt) on the inliers. `Ok(Err(_))` is a failed pair.
pub fn estimate_pair(
    prev: &Features,
    cur: &Features,
    cfg: &EstimatorConfig,
) -> Result<Result<PairEstimate, Failure>, FramesError> {
    if prev.len() < 2 || cur.len() < 2 {
        return Ok(Err(Failure::TooFewMatches(0)));
    }
    let matcher = cv("matcher", BFMatcher::create(core::NORM_L2, false))?;
    let mut knn: Vector<Vector<DMatch>> = Vector::new();
    cv(
        "matching",
        matcher.knn_train_match(
            &cur.descriptors,
            &prev.descriptors,
            &mut knn,
            2,
            &core::no_array(),
            false,
        ),
    )?;
    let (mut src, mut dst) = (Vector::<Point2f>::new(), Vector::<Point2f>::new());
    for pair in knn.iter() {
        if pair.len() < 2 {
            continue;
        }
        let (a, b) = (cv("matching", pair.get(0))?, cv("matching", pair.get(1))?);
        if a.distance < cfg.ratio * b.distance {
            src.push(cv("matching", cur.keypoints.get(a.query_idx as usize))?.pt());
            dst.push(cv("matching", prev.keypoints.get(a.train_idx as usize))?.pt());
        }
    }
    let matches = src.len();
    if matches < 4 {
        return Ok(Err(Failure::TooFewMatches(matches)));
    }
    cv("RNG", core::set_rng_seed(cfg.seed as i32))?;
    let mut mask = Mat::default();
    let h = cv(
        "RANSAC",
        calib3d::find_homography_ext(
            &src,
            &dst,
            calib3d::RANSAC,
            cfg.ransac_px,
            &mut mask,
            cfg.ransac_iterations,
            cfg.ransac_confidence,
        ),
    )?;
    if h.empty() {
        return Ok(Err(Failure::TooFewInliers(0)));
    }
    let (mut si, mut di) = (Vector::<Point2f>::new(), Vector::<Point2f>::new());
    for k in 0..matches {
        if *cv("inliers", mask.at::<u8>(k as i32))? != 0 {
            si.push(cv("inliers", src.get(k))?);
            di.push(cv("inliers", dst.get(k))?);
        }
    }
    let inliers = si.len();
    if inliers < cfg.min_inliers.max(4) {
        return Ok(Err(Failure::TooFewInliers(inliers)));
    }
    let refined = cv(
        "refinement",
        calib3d::find_homography(&si, &di, &mut core::no_array(), 0, cfg.ransac_px),
    )?;
    let h = if refined.empty() { h } else { refined };
    let mut px = [0f64; 9];
    for (k, v) in px.iter_mut().enumerate() {
        *v = *cv("homography", h.at_2d::<f64>(k as i32 / 3, k as i32 % 3))?;
    }
    let hn = normalised(&px, cur.width as f64, cur.height as f64);
    if let Err(why) = check(&hn) {
        return Ok(Err(Failure::Degenerate(why)));
    }
    Ok(Ok(PairEstimate {
        h: hn,
        matches,
        inliers,
    }))
}
