//! End to end from EPIC-KITCHENS' formats: the tiny world's hand tracks written as EK100
//! hand-object detections (one pickle per video, native frames at 60 fps), imported with
//! `data import-hands`, then `train-hmf` and `cache build` on the imported tracks.

use hmf::ek::proto::{BBox, Detections, HandDetection, HandSide, HandState, ObjectDetection};
use hmf::{HandTracks, Side};
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

fn ok(args: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_experiments"))
        .args(args)
        .output()
        .expect("the experiments binary runs");
    assert!(
        o.status.success(),
        "experiments {} failed:\n{}",
        args.join(" "),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 temp path")
}

/// The world's centre tracks as detections: grid frame g at native frame 2g - 1, a decoy box
/// below the threshold at every native frame, and the even native frames (between grid frames)
/// holding a box that must never be read.
fn write_detections(
    tracks: &HandTracks,
    det: &Path,
    info: &Path,
    last_frame: &BTreeMap<String, u32>,
) {
    let mut rows = String::from("video_id,duration,fps,resolution\n");
    for (video, &last) in last_frame {
        rows.push_str(&format!("{video},100.0,60.0,1920x1080\n"));
        let mut frames = Vec::new();
        for native in 1..=2 * last {
            let mut hands = vec![hand(HandSide::Left, (0.9, 0.1), 0.2, HandState::NoContact)];
            if native % 2 == 0 {
                hands.push(hand(
                    HandSide::Right,
                    (0.01, 0.01),
                    0.99,
                    HandState::NoContact,
                ));
            } else {
                let g = native.div_ceil(2);
                for side in Side::BOTH {
                    for (_, d) in tracks.detections(video, side, 0, g, g) {
                        let state = if d.contact == Some(true) {
                            HandState::PortableObject
                        } else {
                            HandState::NoContact
                        };
                        let pb = if side == Side::Left {
                            HandSide::Left
                        } else {
                            HandSide::Right
                        };
                        hands.push(hand(pb, (d.x, d.y), 0.9, state));
                    }
                }
            }
            frames.push(Detections {
                video_id: video.clone(),
                frame_number: native as i32,
                hands,
                objects: vec![ObjectDetection {
                    bbox: bbox((0.5, 0.5)),
                    score: 0.9,
                }],
            });
        }
        hmf::ek::write_detections(&det.join(format!("{video}.pkl")), &frames).unwrap();
    }
    std::fs::write(info, rows).unwrap();
}

fn bbox((x, y): (f32, f32)) -> Option<BBox> {
    // a degenerate box keeps the centre exact
    Some(BBox {
        left: x,
        top: y,
        right: x,
        bottom: y,
    })
}

fn hand(side: HandSide, at: (f32, f32), score: f32, state: HandState) -> HandDetection {
    HandDetection {
        bbox: bbox(at),
        score,
        state: state as i32,
        object_offset: None,
        side: side as i32,
    }
}

#[test]
fn imported_detections_drive_train_hmf_and_cache_build() {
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
    let world = HandTracks::read(data.join("hands.csv"), None).unwrap();
    assert_eq!(world.joints(), ["center"]);
    let mut last = BTreeMap::new();
    for v in world.videos() {
        let l = Side::BOTH
            .iter()
            .flat_map(|&side| world.detections(v, side, 0, 1, u32::MAX))
            .map(|(f, _)| f)
            .max()
            .unwrap_or(1);
        last.insert(v.to_string(), l);
    }
    let det = dir.path().join("hand-objects");
    std::fs::create_dir(&det).unwrap();
    let info = dir.path().join("EPIC_100_video_info.csv");
    write_detections(&world, &det, &info, &last);
    let msg = ok(&[
        "data",
        "import-hands",
        "--detections",
        s(&det),
        "--video-info",
        s(&info),
        "--data",
        s(&data),
        "--overwrite",
    ]);
    assert!(
        msg.contains(&format!("{} videos (0 resumed)", last.len())),
        "{msg}"
    );
    let imported = HandTracks::read(
        data.join("hands.csv"),
        Some(&data.join("hands_coverage.csv")),
    )
    .unwrap();
    // every world row comes back, at its grid frame, from the odd native frame only
    assert_eq!(imported.len(), world.len());
    for v in world.videos() {
        for side in Side::BOTH {
            let (a, b) = (
                world.detections(v, side, 0, 1, u32::MAX),
                imported.detections(v, side, 0, 1, u32::MAX),
            );
            assert_eq!(a.len(), b.len(), "{v} {side:?}");
            for ((fa, da), (fb, db)) in a.iter().zip(&b) {
                assert_eq!(fa, fb);
                assert_eq!((da.x, da.y), (db.x, db.y), "{v} {side:?} frame {fa}");
                assert_eq!(da.contact.unwrap_or(false), db.contact.unwrap_or(false));
            }
        }
    }
    ok(&["data", "check", "--data", s(&data)]);
    let hm = dir.path().join("hm");
    ok(&[
        "train-hmf",
        "--data",
        s(&data),
        "--out",
        s(&hm),
        "--epochs",
        "1",
        "--eval-windows",
        "32",
    ]);
    let cache = dir.path().join("cache");
    ok(&[
        "cache",
        "build",
        "--data",
        s(&data),
        "--checkpoint",
        s(&hm.join("unihand")),
        "--out",
        s(&cache),
        "--split",
        "validation",
    ]);
    let c = feature_cache::hm_cache::HmCache::open(&cache).unwrap();
    assert!(!c.is_empty());
}
