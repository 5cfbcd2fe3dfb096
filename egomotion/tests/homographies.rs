//! Homographies on the real EPIC-KITCHENS frames of the fixtures: agreement with the golden
//! OpenCV homographies, recovery of known warps, failed pairs, resuming, and bad frames.

use egomotion::{
    corner_error_px, estimate_folder, estimate_pair, features, frame_file, normalised,
    EstimatorConfig, FrameReader, VideoPlan, HOMOGRAPHY_HEADER,
};
use opencv::core::{self, Mat, Scalar};
use opencv::prelude::*;
use std::path::{Path, PathBuf};

fn frames_dir() -> PathBuf {
    testkit::fixture_data("ek_frames")
}

fn golden_rows() -> Vec<(u64, u64, [f64; 9])> {
    read_rows(&testkit::golden_dir("frames").join("homographies.csv"))
}

fn image_size() -> (f64, f64) {
    let m = testkit::golden_manifest("frames");
    (
        m["image_size"][0].as_f64().unwrap(),
        m["image_size"][1].as_f64().unwrap(),
    )
}

fn read_rows(path: &Path) -> Vec<(u64, u64, [f64; 9])> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            let h: Vec<f64> = v[3..].iter().map(|x| x.parse().unwrap()).collect();
            (
                v[1].parse().unwrap(),
                v[2].parse().unwrap(),
                h.try_into().unwrap(),
            )
        })
        .collect()
}

#[test]
fn real_frames_agree_with_the_golden_homographies() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("all.csv");
    let s = estimate_folder(
        &frames_dir(),
        &[("P01_01".to_string(), VideoPlan::AllFrames)],
        &EstimatorConfig::default(),
        None,
        &out,
        false,
        &|_| {},
    )
    .unwrap();
    let rows = read_rows(&out);
    let gold = golden_rows();
    assert_eq!(rows.len(), gold.len(), "{:?}", s.videos);
    let (w, h) = image_size();
    let errs: Vec<f64> = rows
        .iter()
        .zip(&gold)
        .map(|(r, g)| {
            assert_eq!((r.0, r.1), (g.0, g.1));
            corner_error_px(&r.2, &g.2, w, h)
        })
        .collect();
    let per: Vec<String> = errs.iter().map(|e| format!("{e:.4}")).collect();
    println!(
        "real frames vs golden (OpenCV {} there, {} here): mean corner error per pair {} px; mean inliers {:.0}",
        testkit::golden_manifest("frames")["opencv"],
        opencv::core::get_version_string().unwrap(),
        per.join(" "),
        s.videos[0].mean_inliers
    );
    for (e, r) in errs.iter().zip(&rows) {
        assert!(*e <= 2.0, "pair {} -> {}: {e:.3} px", r.0, r.1);
    }
}

/// A small seeded generator (xorshift), so the warps are the same on every machine.
struct Rng(u64);
impl Rng {
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        lo + (hi - lo) * ((self.0 >> 11) as f64 / (1u64 << 53) as f64)
    }
}

fn invert(m: &[f64; 9]) -> [f64; 9] {
    let [a, b, c, d, e, f, g, h, i] = *m;
    let det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g);
    let r = [
        e * i - f * h,
        c * h - b * i,
        b * f - c * e,
        f * g - d * i,
        a * i - c * g,
        c * d - a * f,
        d * h - e * g,
        b * g - a * h,
        a * e - b * d,
    ];
    let o = r.map(|v| v / det);
    o.map(|v| v / o[8])
}

#[test]
fn known_warps_of_the_real_frames_are_recovered() {
    let dir = frames_dir();
    let mut reader = FrameReader::open(&dir, "P01_01").unwrap();
    let natives = egomotion::list_frames(&dir, "P01_01").unwrap();
    let mut rng = Rng(20261217);
    let cfg = EstimatorConfig::default();
    let mut errs = Vec::new();
    for round in 0..2 {
        for &n in &natives {
            let img = reader.read(n).unwrap();
            let (w, h) = (img.cols() as f64, img.rows() as f64);
            // rotation about the centre in +-3 degrees, scale 0.97..1.03, shift +-20 / +-12 px,
            // perspective terms up to 2e-5 per pixel
            let a = rng.uniform(-3.0, 3.0).to_radians();
            let s = rng.uniform(0.97, 1.03);
            let (tx, ty) = (rng.uniform(-20.0, 20.0), rng.uniform(-12.0, 12.0));
            let (p, q) = (rng.uniform(-2e-5, 2e-5), rng.uniform(-2e-5, 2e-5));
            let (c, sn) = (s * a.cos(), s * a.sin());
            let (cx, cy) = (w / 2.0, h / 2.0);
            let g = [
                c,
                -sn,
                cx + tx - c * cx + sn * cy,
                sn,
                c,
                cy + ty - sn * cx - c * cy,
                p,
                q,
                1.0,
            ];
            let gm =
                Mat::from_slice_2d(&[[g[0], g[1], g[2]], [g[3], g[4], g[5]], [g[6], g[7], g[8]]])
                    .unwrap();
            let mut warped = Mat::default();
            opencv::imgproc::warp_perspective(
                &img,
                &mut warped,
                &gm,
                img.size().unwrap(),
                opencv::imgproc::INTER_LINEAR,
                core::BORDER_CONSTANT,
                Scalar::default(),
            )
            .unwrap();
            let (fa, fb) = (
                features(&img, &[]).unwrap(),
                features(&warped, &[]).unwrap(),
            );
            let e = estimate_pair(&fa, &fb, &cfg).unwrap().unwrap();
            // the warped frame's pixel x shows the original's G^-1 x
            let truth = normalised(&invert(&g), w, h);
            errs.push(corner_error_px(&e.h, &truth, w, h));
            let _ = round;
        }
    }
    let mean = errs.iter().sum::<f64>() / errs.len() as f64;
    let max = errs.iter().cloned().fold(0.0, f64::max);
    println!(
        "{} seeded warps of the real frames: mean corner error {mean:.3} px, max {max:.3} px",
        errs.len()
    );
    assert!(mean <= 0.3, "mean corner error {mean:.3} px");
}

fn copy_frames(to: &Path) -> Vec<u64> {
    let natives = egomotion::list_frames(&frames_dir(), "P01_01").unwrap();
    std::fs::create_dir_all(to.join("P01_01")).unwrap();
    for &n in &natives {
        std::fs::copy(
            frame_file(&frames_dir(), "P01_01", n),
            frame_file(to, "P01_01", n),
        )
        .unwrap();
    }
    natives
}

#[test]
fn a_pair_that_fails_gets_no_row_and_the_chain_breaks_there() {
    let dir = tempfile::tempdir().unwrap();
    let natives = copy_frames(dir.path());
    // a blank frame in the middle: no keypoints, both of its pairs fail
    let blank =
        Mat::new_rows_cols_with_default(256, 456, core::CV_8UC3, Scalar::all(128.0)).unwrap();
    let file = frame_file(dir.path(), "P01_01", natives[5]);
    opencv::imgcodecs::imwrite(file.to_str().unwrap(), &blank, &core::Vector::new()).unwrap();
    // a data-root plan: grid frames 1, 4, 7, ... shown by the native frames, with a gap
    let frames: Vec<u32> = (0..natives.len() as u32)
        .map(|i| 1 + 3 * i + if i >= 8 { 30 } else { 0 })
        .collect();
    let plan = VideoPlan::Grid {
        frames: frames.clone(),
        native: natives.clone(),
        max_gap: 15,
    };
    let out = dir.path().join("homographies.csv");
    let s = estimate_folder(
        dir.path(),
        &[("P01_01".into(), plan)],
        &EstimatorConfig::default(),
        None,
        &out,
        false,
        &|_| {},
    )
    .unwrap();
    let v = &s.videos[0];
    assert_eq!((v.pairs, v.rows, v.gaps_skipped), (9, 7, 1), "{v:?}");
    assert_eq!(
        v.too_few_matches + v.too_few_inliers + v.degenerate,
        2,
        "{v:?}"
    );
    let rows = read_rows(&out);
    assert!(rows
        .iter()
        .all(|r| r.0 != frames[5] as u64 && r.1 != frames[5] as u64));
    assert!(
        rows.iter().all(|r| r.0 != frames[8] as u64),
        "no pair across the gap"
    );
    assert_eq!(
        std::fs::read_to_string(&out).unwrap().lines().next(),
        Some(HOMOGRAPHY_HEADER)
    );
    // every row is well formed
    let h = rows_are_finite(&out);
    assert_eq!(h, rows.len());
    // a rerun without --overwrite refuses
    let e = estimate_folder(
        dir.path(),
        &[("P01_01".into(), VideoPlan::AllFrames)],
        &EstimatorConfig::default(),
        None,
        &out,
        false,
        &|_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("homographies.csv exists"), "{e}");
}

/// Every row is finite with h22 = 1.
fn rows_are_finite(path: &Path) -> usize {
    let rows = read_rows(path);
    for r in &rows {
        assert!(r.2.iter().all(|v| v.is_finite()) && (r.2[8] - 1.0).abs() < 1e-12);
    }
    rows.len()
}

#[test]
fn bad_frames_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let natives = copy_frames(dir.path());
    let run = |plan: VideoPlan| {
        let out = dir.path().join("h.csv");
        let e = estimate_folder(
            dir.path(),
            &[("P01_01".into(), plan)],
            &EstimatorConfig::default(),
            None,
            &out,
            true,
            &|_| {},
        )
        .unwrap_err()
        .to_string();
        assert!(!out.exists());
        e
    };
    let grid = |natives: &[u64]| VideoPlan::Grid {
        frames: (1..=natives.len() as u32).collect(),
        native: natives.to_vec(),
        max_gap: 15,
    };
    // a frame the plan needs is missing
    let mut with_missing = natives.clone();
    with_missing[3] = 99_999;
    let e = run(grid(&with_missing));
    assert!(
        e.contains("frame_0000099999.jpg: missing frame (native frame 99999 of video P01_01)"),
        "{e}"
    );
    // an unreadable JPEG
    std::fs::write(frame_file(dir.path(), "P01_01", natives[2]), b"not a jpeg").unwrap();
    let e = run(VideoPlan::AllFrames);
    assert!(
        e.contains(&format!(
            "frame_{:010}.jpg: not a readable image",
            natives[2]
        )),
        "{e}"
    );
    // a frame of another size
    let small = Mat::new_rows_cols_with_default(128, 228, core::CV_8UC3, Scalar::all(0.0)).unwrap();
    let file = frame_file(dir.path(), "P01_01", natives[2]);
    opencv::imgcodecs::imwrite(file.to_str().unwrap(), &small, &core::Vector::new()).unwrap();
    let e = run(VideoPlan::AllFrames);
    assert!(
        e.contains("228x128 where video P01_01's first frame read") && e.contains("456x256"),
        "{e}"
    );
    // a video folder without frames
    std::fs::create_dir_all(dir.path().join("P01_02")).unwrap();
    let out = dir.path().join("h.csv");
    let e = estimate_folder(
        dir.path(),
        &[("P01_02".into(), VideoPlan::AllFrames)],
        &EstimatorConfig::default(),
        None,
        &out,
        true,
        &|_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("P01_02: no frame_%010d.jpg files"), "{e}");
}

#[test]
fn masked_boxes_hold_no_keypoints() {
    let dir = frames_dir();
    let n = egomotion::list_frames(&dir, "P01_01").unwrap()[0];
    let img = FrameReader::open(&dir, "P01_01").unwrap().read(n).unwrap();
    let all = features(&img, &[]).unwrap();
    let left_half = features(&img, &[[0.0, 0.0, 0.5, 1.0]]).unwrap();
    let everything = features(&img, &[[0.0, 0.0, 0.5, 1.0], [0.5, 0.0, 1.0, 1.0]]).unwrap();
    assert!(
        everything.is_empty(),
        "{} keypoints under a full mask",
        everything.len()
    );
    assert!(!left_half.is_empty() && left_half.len() < all.len());
    assert!(left_half
        .points()
        .iter()
        .all(|&(x, _)| x >= 0.5 * img.cols() as f32 - 1.0));
}

#[test]
fn frames_are_read_in_place_from_the_video_tar() {
    let dir = tempfile::tempdir().unwrap();
    let natives = egomotion::list_frames(&frames_dir(), "P01_01").unwrap();
    // as EK ships them: rgb_frames/P01_01.tar holding ./frame_%010d.jpg
    let mut tar = tar::Builder::new(std::fs::File::create(dir.path().join("P01_01.tar")).unwrap());
    for &n in &natives {
        let name = format!("./frame_{n:010}.jpg");
        tar.append_path_with_name(frame_file(&frames_dir(), "P01_01", n), name)
            .unwrap();
    }
    tar.finish().unwrap();
    drop(tar);
    assert_eq!(
        egomotion::list_frames(dir.path(), "P01_01").unwrap(),
        natives
    );
    let run = |frames: &Path, out: &Path| {
        estimate_folder(
            frames,
            &[("P01_01".into(), VideoPlan::AllFrames)],
            &EstimatorConfig::default(),
            None,
            out,
            false,
            &|_| {},
        )
        .unwrap()
    };
    let (a, b) = (
        dir.path().join("from_tar.csv"),
        dir.path().join("from_folder.csv"),
    );
    run(dir.path(), &a);
    run(&frames_dir(), &b);
    assert_eq!(
        std::fs::read_to_string(&a).unwrap(),
        std::fs::read_to_string(&b).unwrap()
    );
    let plan = VideoPlan::Grid {
        frames: vec![1, 4],
        native: vec![natives[0], 99_999],
        max_gap: 15,
    };
    let e = estimate_folder(
        dir.path(),
        &[("P01_01".into(), plan)],
        &EstimatorConfig::default(),
        None,
        &dir.path().join("h.csv"),
        false,
        &|_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains(
            "P01_01.tar:frame_0000099999.jpg: missing frame (native frame 99999 of video P01_01)"
        ),
        "{e}"
    );
}
