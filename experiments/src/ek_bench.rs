//! The EPIC-KITCHENS inputs' costs. `experiments bench import`: `data import-hands` run as a
//! fresh process on a generated full-length detections file (EK's schema, one video at 59.94 fps,
//! 0-4 hand and 0-6 object boxes a frame as the detector's 0.1 / 0.01 thresholds leave them),
//! against a one-frame file for the process's baseline memory. `experiments bench homographies`:
//! homography estimation on real RGB frames (the fixtures' 11 EPIC-KITCHENS frames by default).

use hmf::ek::proto::{BBox, Detections, FloatVector, HandDetection, ObjectDetection};
use rand::{Rng, SeedableRng};
use std::path::Path;
use std::process::Command;
use std::time::Instant;

fn random_box(rng: &mut impl Rng) -> Option<BBox> {
    let (cx, cy, w, h) = (
        rng.gen_range(0.05..0.95f32),
        rng.gen_range(0.05..0.95f32),
        rng.gen_range(0.03..0.2f32),
        rng.gen_range(0.03..0.3f32),
    );
    Some(BBox {
        left: cx - w / 2.0,
        top: cy - h / 2.0,
        right: cx + w / 2.0,
        bottom: cy + h / 2.0,
    })
}

/// `frames` native frames of random detections, seeded.
pub fn synthetic_detections(video: &str, frames: usize, seed: u64) -> Vec<Detections> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..frames)
        .map(|i| Detections {
            video_id: video.to_string(),
            frame_number: i as i32 + 1,
            hands: (0..rng.gen_range(0..=4))
                .map(|_| HandDetection {
                    bbox: random_box(&mut rng),
                    score: rng.gen_range(0.1..1.0),
                    state: rng.gen_range(0..=4),
                    object_offset: Some(FloatVector {
                        x: rng.gen_range(-0.2..0.2),
                        y: rng.gen_range(-0.2..0.2),
                    }),
                    side: rng.gen_range(0..=1),
                })
                .collect(),
            objects: (0..rng.gen_range(0..=6))
                .map(|_| ObjectDetection {
                    bbox: random_box(&mut rng),
                    score: rng.gen_range(0.01..1.0),
                })
                .collect(),
        })
        .collect()
}

/// Runs `exe data import-hands` on `frames` generated frames and on one frame, each in a fresh
/// process under `ws`; returns the result lines (also printed).
pub fn import(exe: &Path, ws: &Path, frames: usize) -> Vec<String> {
    let tmp = tempfile::tempdir_in(ws).expect("a scratch folder");
    let run = |n: usize| -> (f64, f64, u64) {
        let dir = tmp.path().join(format!("n{n}"));
        let (det, data) = (dir.join("detections"), dir.join("root"));
        std::fs::create_dir_all(&det).unwrap();
        std::fs::create_dir_all(&data).unwrap();
        let pkl = det.join("P01_01.pkl");
        hmf::ek::write_detections(&pkl, &synthetic_detections("P01_01", n, 0))
            .expect("detections written");
        let info = dir.join("info.csv");
        std::fs::write(
            &info,
            "video_id,duration,fps,resolution\nP01_01,1668.3,59.9400599400599,1920x1080\n",
        )
        .unwrap();
        let st = Instant::now();
        let out = Command::new(exe)
            .args(["data", "import-hands", "--detections"])
            .arg(&det)
            .arg("--video-info")
            .arg(&info)
            .arg("--data")
            .arg(&data)
            .output()
            .expect("experiments runs");
        let secs = st.elapsed().as_secs_f64();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "import-hands failed: {err}");
        let peak = err
            .split("peak memory ")
            .nth(1)
            .and_then(|t| t.split_whitespace().next())
            .and_then(|v| v.parse::<f64>().ok())
            .expect("import-hands reports its peak memory");
        (secs, peak, std::fs::metadata(&pkl).unwrap().len())
    };
    let (_, base, _) = run(1);
    let (secs, peak, bytes) = run(frames);
    let lines = vec![format!(
        "import-hands: {frames} native frames ({:.1} MB pickle, 1 video) in {secs:.2} s wall (process start included): {:.0} native frames/s; peak memory {peak:.3} GB ({base:.3} GB for a 1-frame file)",
        bytes as f64 / 1e6,
        frames as f64 / secs
    )];
    for l in &lines {
        println!("{l}");
    }
    lines
}

/// Homographies between every consecutive pair of the frames in `frames/<video>/` (one video,
/// OpenCV on one thread), `reps` times; returns the result lines (also printed).
pub fn homographies(frames: &Path, video: &str, reps: usize) -> Vec<String> {
    let tmp = tempfile::tempdir().expect("a scratch folder");
    let cfg = egomotion::EstimatorConfig::default();
    let plans = [(video.to_string(), egomotion::VideoPlan::AllFrames)];
    let mut rates = Vec::new();
    let mut last = None;
    for r in 0..reps.max(1) + 1 {
        let out = tmp.path().join("h.csv");
        let s = egomotion::estimate_folder(frames, &plans, &cfg, None, &out, true, &|_| {})
            .expect("homographies estimated");
        if r > 0 {
            rates.push(s.frames_per_s);
        }
        last = Some(s);
    }
    let s = last.expect("one run");
    let v = &s.videos[0];
    let mean = rates.iter().sum::<f64>() / rates.len() as f64;
    let line = format!(
        "homographies: {} frames of {} ({}), {} pairs -> {} rows, mean {:.0} inliers; {mean:.1} frames/s (mean of {} runs after a warm-up; SIFT + ratio test + RANSAC + refinement, OpenCV {} on one thread)",
        v.frames_read,
        video,
        frames.display(),
        v.pairs,
        v.rows,
        v.mean_inliers,
        rates.len(),
        opencv::core::get_version_string().unwrap_or_default()
    );
    println!("{line}");
    vec![line]
}
