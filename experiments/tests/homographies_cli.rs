//! `data homographies` on a data root: the tiny world's video P01_01 filmed as a real
//! EPIC-KITCHENS frame panning by a known amount at 60 fps; the rows land on the frames the
//! windows read, numbered on the 30 fps grid, and recover the pan.

use opencv::core::{self, Mat, Scalar, Vector};
use opencv::prelude::*;
use std::path::Path;
use std::process::Command;

fn run(args: &[&str]) -> (bool, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_experiments"))
        .args(args)
        .output()
        .expect("the experiments binary runs");
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn ok(args: &[&str]) -> String {
    let (good, err) = run(args);
    assert!(good, "experiments {} failed:\n{err}", args.join(" "));
    err
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 temp path")
}

const W: f64 = 228.0;

/// The horizontal pan of native frame n, in pixels.
fn pan(n: u64) -> f64 {
    8.0 * (n as f64 / 40.0).sin()
}

#[test]
fn homographies_of_a_data_root_land_on_window_frames_and_recover_the_pan() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("tiny");
    ok(&[
        "data",
        "synth",
        "--preset",
        "tiny",
        "--seed",
        "6",
        "--out",
        s(&data),
    ]);
    let last_grid: u64 = std::fs::read_to_string(data.join("validation.csv"))
        .unwrap()
        .lines()
        .chain(
            std::fs::read_to_string(data.join("training.csv"))
                .unwrap()
                .lines(),
        )
        .filter(|l| l.contains("P01_01"))
        .map(|l| l.split(',').nth(3).unwrap().trim().parse::<u64>().unwrap())
        .max()
        .unwrap();
    let base_file = testkit::fixture_data("ek_frames").join("P01_01/frame_0000016827.jpg");
    let full = opencv::imgcodecs::imread(s(&base_file), opencv::imgcodecs::IMREAD_COLOR).unwrap();
    // half size keeps the test quick
    let mut base = Mat::default();
    opencv::imgproc::resize(
        &full,
        &mut base,
        core::Size::new(W as i32, 128),
        0.0,
        0.0,
        opencv::imgproc::INTER_AREA,
    )
    .unwrap();
    let frames = dir.path().join("rgb_frames");
    std::fs::create_dir_all(frames.join("P01_01")).unwrap();
    // every native frame up to 5 s past the last action's end (the windows' future steps), two
    // native frames per grid frame
    for n in 1..=2 * (last_grid + 150) {
        let m = Mat::from_slice_2d(&[[1.0, 0.0, pan(n)], [0.0, 1.0, 0.0]]).unwrap();
        let mut img = Mat::default();
        opencv::imgproc::warp_affine(
            &base,
            &mut img,
            &m,
            base.size().unwrap(),
            opencv::imgproc::INTER_LINEAR,
            core::BORDER_REFLECT,
            Scalar::default(),
        )
        .unwrap();
        let f = frames.join(format!("P01_01/frame_{n:010}.jpg"));
        opencv::imgcodecs::imwrite(s(&f), &img, &Vector::new()).unwrap();
    }
    let info = dir.path().join("EPIC_100_video_info.csv");
    std::fs::write(
        &info,
        "video_id,duration,fps,resolution\nP01_01,60.0,60.0,228x128\n",
    )
    .unwrap();
    let args = [
        "data",
        "homographies",
        "--frames",
        s(&frames),
        "--data",
        s(&data),
        "--video-info",
        s(&info),
        "--videos",
        "P01_01",
    ];
    let (good, err) = run(&args);
    assert!(
        !good && err.contains("homographies.csv exists; pass --overwrite"),
        "{err}"
    );
    let msg = ok(&[&args[..], &["--overwrite"]].concat());
    println!("{msg}");
    let text = std::fs::read_to_string(data.join("homographies.csv")).unwrap();
    let rows: Vec<Vec<f64>> = text
        .lines()
        .skip(1)
        .map(|l| {
            assert!(l.starts_with("P01_01,"), "{l}");
            l.split(',').skip(1).map(|x| x.parse().unwrap()).collect()
        })
        .collect();
    assert!(rows.len() > 20, "{msg}");
    let mut errs = Vec::new();
    for r in &rows {
        let (frame, reference) = (r[0] as u64, r[1] as u64);
        assert!(
            reference < frame && frame - reference <= 15,
            "pair {frame} -> {reference}"
        );
        // grid frame g shows native frame 2g - 1 at 60 fps; content moved by the pan
        let shift = (pan(2 * reference - 1) - pan(2 * frame - 1)) / W;
        let truth = [1.0, 0.0, shift, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let h: [f64; 9] = r[2..11].try_into().unwrap();
        errs.push(egomotion::corner_error_px(&h, &truth, W, 128.0));
    }
    let mean = errs.iter().sum::<f64>() / errs.len() as f64;
    let worst = errs.iter().cloned().fold(0.0, f64::max);
    println!(
        "{} rows; corner error against the pan: mean {mean:.3} px, worst {worst:.3} px",
        rows.len()
    );
    assert!(mean < 0.3, "mean corner error {mean:.3} px");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("homographies.json")).unwrap())
            .unwrap();
    assert_eq!(
        json["videos"][0]["rows"].as_u64().unwrap() as usize,
        rows.len()
    );
    // the data root takes the rows
    ok(&["data", "check", "--data", s(&data)]);
    // a missing video-info row is named
    std::fs::write(
        &info,
        "video_id,duration,fps,resolution\nP02_01,60.0,60.0,456x256\n",
    )
    .unwrap();
    let (good, err) = run(&[&args[..], &["--overwrite"]].concat());
    assert!(!good && err.contains("no row for video P01_01"), "{err}");
}
