//! `hmf::ek`: EPIC-KITCHENS hand-object detections onto the 30 fps grid, checked row by row against
//! the decoded sample file, on a small case built here, and on every kind of bad input.

use hmf::ek::proto::{BBox, Detections, FloatVector, HandDetection, ObjectDetection};
use hmf::ek::{import_folder, Fps, ImportConfig, ImportError, HANDS_HEADER, OBJECTS_HEADER};
use prost::Message;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

fn sample() -> PathBuf {
    testkit::fixture_data("hand_objects")
}

fn video_info() -> PathBuf {
    testkit::fixture_data("ek_video_info").join("EPIC_100_video_info.csv")
}

fn read_rows(path: &Path) -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(path).unwrap();
    text.lines()
        .skip(1)
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect()
}

fn import(det: &Path, info: &Path, data: &Path) -> Result<hmf::ek::FolderImport, ImportError> {
    import_folder(
        det,
        info,
        data,
        &ImportConfig::default(),
        None,
        true,
        &|_| {},
    )
}

#[test]
fn sample_detections_give_the_best_box_per_side_at_the_mapped_native_frame() {
    // the decoded truth: every hand box of the sample, by native frame
    let csv = sample().join("P01_01_detections.csv");
    let mut truth: HashMap<u64, Vec<(String, f32, f32, f32, i32)>> = HashMap::new();
    for r in read_rows(&csv) {
        truth.entry(r[0].parse().unwrap()).or_default().push((
            r[1].clone(),
            r[2].parse().unwrap(),
            r[3].parse().unwrap(),
            r[4].parse().unwrap(),
            r[5].parse().unwrap(),
        ));
    }
    let det = tempfile::tempdir().unwrap();
    std::fs::copy(sample().join("P01_01.pkl"), det.path().join("P01_01.pkl")).unwrap();
    let data = tempfile::tempdir().unwrap();
    let out = import(det.path(), &video_info(), data.path()).unwrap();
    let s = &out.videos[0];
    let fps = Fps::parse("59.9400599400599").unwrap();
    assert_eq!(s.native_frames, 1200);
    // the last grid frame whose native frame is in the file
    assert!(
        fps.native_frame(s.grid_frames, 30) <= 1200
            && fps.native_frame(s.grid_frames + 1, 30) > 1200
    );
    let rows = read_rows(&data.path().join("hands.csv"));
    let mut kept: HashMap<(u64, String), Vec<String>> = HashMap::new();
    for r in &rows {
        assert_eq!(r.len(), HANDS_HEADER.split(',').count());
        kept.insert((r[1].parse().unwrap(), r[2].clone()), r.clone());
    }
    let (mut checked, mut absent) = (0, 0);
    for g in 1..=s.grid_frames {
        let native = fps.native_frame(g, 30);
        for side in ["left", "right"] {
            let best = truth
                .get(&native)
                .into_iter()
                .flatten()
                .filter(|h| h.0 == side && h.3 >= 0.5)
                .fold(None::<&(String, f32, f32, f32, i32)>, |b, h| match b {
                    Some(b) if b.3 >= h.3 => Some(b),
                    _ => Some(h),
                });
            match (best, kept.get(&(g, side.to_string()))) {
                (None, None) => absent += 1,
                (Some(b), Some(r)) => {
                    let (x, y, score): (f32, f32, f32) = (
                        r[3].parse().unwrap(),
                        r[4].parse().unwrap(),
                        r[5].parse().unwrap(),
                    );
                    // the CSV prints 6 decimals (half a unit of the last, plus float32 rounding)
                    for (got, want) in [(x, b.1), (y, b.2), (score, b.3)] {
                        assert!(
                            (got - want).abs() <= 1e-6,
                            "grid {g} {side}: {got} vs {want}"
                        );
                    }
                    assert_eq!(
                        r[6],
                        if b.4 == 3 || b.4 == 4 { "1" } else { "0" },
                        "grid {g} {side}"
                    );
                    checked += 1;
                }
                (b, r) => panic!("grid {g} (native {native}) {side}: expected {b:?}, wrote {r:?}"),
            }
        }
    }
    assert_eq!(checked, rows.len());
    assert_eq!(checked as u64, s.left_rows + s.right_rows);
    println!("P01_01: {} grid frames, {checked} rows checked against the decoded detections, {absent} (frame, side) without a box at or above 0.5", s.grid_frames);
    assert!(checked > 0 && absent > 0);
    // coverage spans the grid frames; the tracks reader takes the files as written
    let cov = std::fs::read_to_string(data.path().join("hands_coverage.csv")).unwrap();
    assert_eq!(
        cov,
        format!(
            "video_id,start_frame,end_frame\nP01_01,1,{}\n",
            s.grid_frames
        )
    );
    let tracks = hmf::HandTracks::read(
        data.path().join("hands.csv"),
        Some(&data.path().join("hands_coverage.csv")),
    )
    .unwrap();
    assert_eq!(tracks.len(), rows.len());
    assert!(!data.path().join(".hands_import").exists());
}

fn bbox(cx: f32, cy: f32) -> Option<BBox> {
    Some(BBox {
        left: cx - 0.05,
        top: cy - 0.05,
        right: cx + 0.05,
        bottom: cy + 0.05,
    })
}

fn hand(side: i32, cx: f32, cy: f32, score: f32, state: i32, off: (f32, f32)) -> HandDetection {
    HandDetection {
        bbox: bbox(cx, cy),
        score,
        state,
        object_offset: Some(FloatVector { x: off.0, y: off.1 }),
        side,
    }
}

fn object(cx: f32, cy: f32, score: f32) -> ObjectDetection {
    ObjectDetection {
        bbox: bbox(cx, cy),
        score,
    }
}

fn write_pickle(path: &Path, frames: &[Detections]) {
    let list: Vec<serde_bytes::ByteBuf> = frames
        .iter()
        .map(|d| serde_bytes::ByteBuf::from(d.encode_to_vec()))
        .collect();
    std::fs::write(
        path,
        serde_pickle::to_vec(&list, Default::default()).unwrap(),
    )
    .unwrap();
}

fn frame(n: i32, hands: Vec<HandDetection>, objects: Vec<ObjectDetection>) -> Detections {
    Detections {
        video_id: "V01".into(),
        frame_number: n,
        hands,
        objects,
    }
}

/// A video at 60 fps, so grid frame g reads native frame 2g - 1.
fn small_world(dir: &Path, frames: &[Detections]) -> PathBuf {
    write_pickle(&dir.join("V01.pkl"), frames);
    let info = dir.join("info.csv");
    std::fs::write(
        &info,
        "video,resolution,duration,fps\nV01,1920x1080,1.0,60.0\n",
    )
    .unwrap();
    info
}

#[test]
fn a_built_case_keeps_the_best_box_and_finds_the_object_along_the_offset() {
    let (left, right) = (0, 1);
    let (none, own, portable, stationary) = (0, 1, 3, 4);
    let frames = vec![
        // grid 1: two right boxes (the better one wins), a left box below the threshold; the
        // right hand holds the object its offset points at, not the nearest to its centre
        frame(
            1,
            vec![
                hand(right, 0.6, 0.6, 0.7, portable, (0.2, 0.0)),
                hand(right, 0.3, 0.3, 0.9, portable, (0.2, 0.1)),
                hand(left, 0.2, 0.8, 0.4, none, (0.0, 0.0)),
            ],
            vec![
                object(0.32, 0.32, 0.9),
                object(0.5, 0.4, 0.8),
                object(0.5, 0.41, 0.3),
            ],
        ),
        // native frame 2 is between grid frames: skipped
        frame(2, vec![hand(left, 0.1, 0.1, 0.99, own, (0.0, 0.0))], vec![]),
        // grid 2: self contact is no contact with an object; a stationary contact with no object
        // above the object threshold gets no object row
        frame(
            3,
            vec![
                hand(left, 0.25, 0.75, 0.8, own, (0.1, 0.0)),
                hand(right, 0.7, 0.7, 0.6, stationary, (0.0, 0.1)),
            ],
            vec![object(0.7, 0.8, 0.2)],
        ),
        frame(4, vec![], vec![]),
        // grid 3: no hands at all
        frame(5, vec![], vec![object(0.5, 0.5, 0.9)]),
    ];
    let dir = tempfile::tempdir().unwrap();
    let info = small_world(dir.path(), &frames);
    let data = dir.path().join("root");
    std::fs::create_dir(&data).unwrap();
    let out = import(dir.path(), &info, &data).unwrap();
    let s = &out.videos[0];
    assert_eq!((s.native_frames, s.grid_frames), (5, 3));
    assert_eq!(
        (s.left_rows, s.right_rows, s.grid_frames_without_hand),
        (1, 2, 1)
    );
    assert_eq!((s.rows_in_contact, s.rows_with_object), (2, 1));
    assert_eq!(
        (s.native_hand_boxes, s.native_hand_boxes_below_threshold),
        (6, 1)
    );
    let hands = std::fs::read_to_string(data.join("hands.csv")).unwrap();
    assert_eq!(
        hands,
        format!("{HANDS_HEADER}\nV01,1,right,0.3,0.3,0.9,1\nV01,2,left,0.25,0.75,0.8,0\nV01,2,right,0.7,0.7,0.6,1\n")
    );
    let objects = std::fs::read_to_string(data.join("hand_objects.csv")).unwrap();
    assert_eq!(
        objects,
        format!("{OBJECTS_HEADER}\nV01,1,right,0.5,0.4,0.8\n")
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("hands_import.json")).unwrap())
            .unwrap();
    assert_eq!(json["config"]["hand_threshold"], 0.5);
}

fn import_err(dir: &Path, info: &Path) -> String {
    let data = dir.join("root");
    std::fs::create_dir_all(&data).unwrap();
    let e = import(dir, info, &data).unwrap_err().to_string();
    for f in [
        "hands.csv",
        "hands_coverage.csv",
        "hand_objects.csv",
        "hands.csv.partial",
    ] {
        assert!(!data.join(f).exists(), "{f} left behind after: {e}");
    }
    e
}

#[test]
fn bad_detection_files_are_named_with_the_element() {
    let ok = || frame(1, vec![hand(0, 0.5, 0.5, 0.9, 0, (0.0, 0.0))], vec![]);
    // truncated pickle
    let dir = tempfile::tempdir().unwrap();
    let info = small_world(dir.path(), &[]);
    let bytes = std::fs::read(sample().join("P01_01.pkl")).unwrap();
    std::fs::write(dir.path().join("V01.pkl"), &bytes[..bytes.len() / 2]).unwrap();
    let e = import_err(dir.path(), &info);
    assert!(
        e.contains("V01.pkl") && e.contains("not a complete pickle"),
        "{e}"
    );
    // not a list of bytes: a dict, then a list of integers
    std::fs::write(
        dir.path().join("V01.pkl"),
        serde_pickle::to_vec(&HashMap::from([(1, 2)]), Default::default()).unwrap(),
    )
    .unwrap();
    let e = import_err(dir.path(), &info);
    assert!(
        e.contains("V01.pkl") && e.contains("expected a pickled list of bytes"),
        "{e}"
    );
    std::fs::write(
        dir.path().join("V01.pkl"),
        serde_pickle::to_vec(&vec![1, 2], Default::default()).unwrap(),
    )
    .unwrap();
    let e = import_err(dir.path(), &info);
    assert!(
        e.contains("V01.pkl: element 0 (native frame 1): not bytes"),
        "{e}"
    );
    // an element that is not a message
    let list = vec![
        serde_bytes::ByteBuf::from(ok().encode_to_vec()),
        serde_bytes::ByteBuf::from(vec![0x0a, 0xff, 0xff]),
    ];
    std::fs::write(
        dir.path().join("V01.pkl"),
        serde_pickle::to_vec(&list, Default::default()).unwrap(),
    )
    .unwrap();
    let e = import_err(dir.path(), &info);
    assert!(
        e.contains("V01.pkl: element 1 (native frame 2): not a valid Detections message"),
        "{e}"
    );
    // frame_number not index + 1
    write_pickle(
        &dir.path().join("V01.pkl"),
        &[ok(), frame(3, vec![], vec![])],
    );
    let e = import_err(dir.path(), &info);
    assert!(
        e.contains("element 1 (native frame 2): frame_number 3 where the list position gives 2"),
        "{e}"
    );
    // an enum value outside the schema
    write_pickle(
        &dir.path().join("V01.pkl"),
        &[frame(
            1,
            vec![hand(0, 0.5, 0.5, 0.9, 9, (0.0, 0.0))],
            vec![],
        )],
    );
    let e = import_err(dir.path(), &info);
    assert!(
        e.contains("element 0 (native frame 1): hands[0].state = 9 is not a HandState"),
        "{e}"
    );
    // a video missing from the video-info CSV
    write_pickle(&dir.path().join("V01.pkl"), &[ok()]);
    std::fs::write(
        &info,
        "video_id,duration,fps,resolution\nV02,1.0,50.0,1920x1080\n",
    )
    .unwrap();
    let e = import_err(dir.path(), &info);
    assert!(
        e.contains("info.csv: no row for video V01") && e.contains("V01.pkl"),
        "{e}"
    );
    // an unreadable fps names the line and field
    std::fs::write(
        &info,
        "video_id,duration,fps,resolution\nV01,1.0,fast,1920x1080\n",
    )
    .unwrap();
    let e = import_err(dir.path(), &info);
    assert!(e.contains("info.csv:2: field `fps`"), "{e}");
}

#[test]
fn an_interrupted_import_resumes_with_the_videos_it_finished() {
    let dir = tempfile::tempdir().unwrap();
    let info = small_world(
        dir.path(),
        &[frame(
            1,
            vec![hand(1, 0.5, 0.5, 0.9, 0, (0.0, 0.0))],
            vec![],
        )],
    );
    std::fs::write(
        &info,
        "video,resolution,duration,fps\nV01,1920x1080,1.0,60.0\nV02,1920x1080,1.0,50.0\n",
    )
    .unwrap();
    std::fs::write(dir.path().join("V02.pkl"), b"\x80\x04not a pickle").unwrap();
    let data = dir.path().join("root");
    std::fs::create_dir(&data).unwrap();
    let e = import(dir.path(), &info, &data).unwrap_err().to_string();
    assert!(e.contains("V02.pkl"), "{e}");
    assert!(data.join(".hands_import/V01.json").exists());
    let mut v02 = frame(1, vec![hand(0, 0.4, 0.4, 0.8, 3, (0.0, 0.0))], vec![]);
    v02.video_id = "V02".into();
    write_pickle(&dir.path().join("V02.pkl"), &[v02]);
    let out = import(dir.path(), &info, &data).unwrap();
    assert_eq!(out.resumed, 1);
    let hands = std::fs::read_to_string(data.join("hands.csv")).unwrap();
    assert_eq!(
        hands,
        format!("{HANDS_HEADER}\nV01,1,right,0.5,0.5,0.9,0\nV02,1,left,0.4,0.4,0.8,1\n")
    );
    // without --overwrite the files are kept
    let e = import_folder(
        dir.path(),
        &info,
        &data,
        &ImportConfig::default(),
        None,
        false,
        &|_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("hands.csv exists; pass --overwrite"), "{e}");
}
