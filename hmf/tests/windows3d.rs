//! 3D windows from files: 3D tracks (`z` column), camera poses and per-frame point clouds become
//! canvas waypoints, camera-motion egomotion and a voxel grid; bad files are named.

use hmf::tracks::{HandTracks, Side};
use hmf::voxel::{write_cloud, VoxelConfig};
use hmf::windows::WindowConfig;
use hmf::windows3d::{batch, CameraPoses, Source3d};
use std::fmt::Write as _;
use std::path::Path;

/// A camera moving 1 cm per frame along +x (rotation identity); the right hand fixed in the world
/// at (0.1, 0.05, 0.5) until frame 10, then moving +2 cm per frame in z; a row of points from (0.255, -0.01, 0.5).
fn root(dir: &Path, with_z: bool) {
    let (mut hands, mut poses) = (
        String::new(),
        String::from("video_id,frame,r00,r01,r02,r10,r11,r12,r20,r21,r22,tx,ty,tz\n"),
    );
    hands.push_str(if with_z {
        "video_id,frame,side,x,y,z,contact\n"
    } else {
        "video_id,frame,side,x,y\n"
    });
    let cam = |f: u32| 0.01 * f as f64;
    let world = |f: u32| [0.1, 0.05, 0.5 + 0.02 * f.saturating_sub(10) as f64];
    let _ = std::fs::remove_dir_all(dir.join("rgb"));
    let mut store = feature_cache::FeatureStoreWriter::create(dir.join("rgb"), 4).unwrap();
    for f in 1..=14u32 {
        let w = world(f);
        // camera coordinates: p_cam = p_world - camera position
        let (x, y, z) = (w[0] - cam(f), w[1], w[2]);
        if with_z {
            writeln!(hands, "v,{f},right,{x},{y},{z},{}", (f >= 12) as u8).unwrap();
        } else {
            writeln!(hands, "v,{f},right,{x},{y}").unwrap();
        }
        writeln!(poses, "v,{f},1,0,0,0,1,0,0,0,1,{},0,0", cam(f)).unwrap();
        store.put("v", f, &[f as f32; 4]).unwrap();
        std::fs::create_dir_all(dir.join("clouds/v")).unwrap();
        let pts: Vec<[f64; 3]> = (0..20)
            .map(|k| [0.255 - cam(f) + 0.002 * k as f64, -0.01, 0.5])
            .collect();
        write_cloud(&dir.join(format!("clouds/v/{f}.npy")), &pts).unwrap();
    }
    store.finish().unwrap();
    std::fs::write(dir.join("hands.csv"), hands).unwrap();
    std::fs::write(dir.join("camera_poses.csv"), poses).unwrap();
}

#[test]
fn canvas_waypoints_egomotion_and_voxels() {
    let d = tempfile::tempdir().unwrap();
    root(d.path(), true);
    let tracks = HandTracks::read(d.path().join("hands.csv"), None).unwrap();
    let poses = CameraPoses::read(&d.path().join("camera_poses.csv")).unwrap();
    let visual = feature_cache::FeatureStore::open(d.path().join("rgb")).unwrap();
    let vox = VoxelConfig::quick();
    let clouds = d.path().join("clouds");
    let src = Source3d {
        tracks: &tracks,
        tracks_file: &d.path().join("hands.csv"),
        poses: &poses,
        clouds: Some((&clouds, vox.clone(), 3)),
        visual: &visual,
    };
    let cfg = WindowConfig::default();
    let past: Vec<u32> = (1..=10).collect();
    let future: Vec<u32> = (11..=14).collect();
    let w = src.build(&cfg, "v", Side::Right, &past, &future).unwrap();
    // canvas = camera of frame 1 (at x = 0.01): the fixed hand sits at (0.09, 0.05, 0.5) in every past frame
    for j in 0..10 {
        let p = &w.past_waypoints[j * 4..j * 4 + 4];
        assert!(
            (p[0] - 0.09).abs() < 1e-5
                && (p[1] - 0.05).abs() < 1e-6
                && (p[2] - 0.5).abs() < 1e-6
                && p[3] == 1.0,
            "past {j}: {p:?}"
        );
    }
    // the future moves 2 cm per frame in z, whatever the camera does
    for k in 0..4 {
        let p = &w.future_waypoints[k * 3..k * 3 + 3];
        assert!(
            (p[2] - (0.5 + 0.02 * (k + 1) as f32)).abs() < 1e-5 && (p[0] - 0.09).abs() < 1e-5,
            "future {k}: {p:?}"
        );
    }
    assert_eq!(w.future_contact, vec![0.0, 1.0, 1.0, 1.0]);
    // egomotion of past frame j: camera j+1 relative to camera 1, translation 0.01 j in x
    assert!((w.egomotion[5 * 12 + 3] - 0.05).abs() < 1e-6 && w.egomotion[5 * 12] == 1.0);
    // the box, from 0.255 in the world = 0.245 on the canvas, starts 0.155 ahead of the anchor in x
    let vx = w.voxels.as_ref().unwrap();
    let g = vox.grid;
    let cell = |x: f64| ((x + vox.extent_m() / 2.0) / vox.cell_m).floor() as usize;
    assert_eq!(vx[(cell(0.16) * g + cell(-0.06)) * g + cell(0.0)], 1.0);
    assert_eq!(vx[(cell(0.1) * g + cell(-0.06)) * g + cell(0.0)], 0.0);
    assert_eq!(w.stats.missing_clouds, 0);
    let b = batch(&[w.clone(), w], &cfg, 4);
    assert_eq!(b.past_waypoints.size(), vec![2, 10, 4]);
    assert_eq!(
        b.conditions.voxels.as_ref().unwrap().size(),
        vec![2, 1, 20, 20, 20]
    );
    assert_eq!(b.egomotion.size(), vec![2, 14, 12]);
}

#[test]
fn bad_3d_inputs_are_named() {
    let d = tempfile::tempdir().unwrap();
    root(d.path(), false);
    let tracks = HandTracks::read(d.path().join("hands.csv"), None).unwrap();
    let poses = CameraPoses::read(&d.path().join("camera_poses.csv")).unwrap();
    let visual = feature_cache::FeatureStore::open(d.path().join("rgb")).unwrap();
    let src = Source3d {
        tracks: &tracks,
        tracks_file: &d.path().join("hands.csv"),
        poses: &poses,
        clouds: None,
        visual: &visual,
    };
    let past: Vec<u32> = (1..=10).collect();
    let e = src
        .build(
            &WindowConfig::default(),
            "v",
            Side::Right,
            &past,
            &[11, 12, 13, 14],
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("hands.csv") && e.contains("`z` column"), "{e}");
    // a joint no row provides
    let cfg = WindowConfig {
        joint: "thumb".into(),
        ..Default::default()
    };
    let e = src
        .build(&cfg, "v", Side::Right, &past, &[11, 12, 13, 14])
        .unwrap_err()
        .to_string();
    assert!(e.contains("thumb"), "{e}");
    // a rotation that is not one
    std::fs::write(d.path().join("bad_poses.csv"), "video_id,frame,r00,r01,r02,r10,r11,r12,r20,r21,r22,tx,ty,tz\nv,1,1,0,0,0,1,0,0,0,1,0,0,0\nv,2,2,0,0,0,1,0,0,0,1,0,0,0\n").unwrap();
    let e = CameraPoses::read(&d.path().join("bad_poses.csv"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("bad_poses.csv:3") && e.contains("not orthonormal"),
        "{e}"
    );
    // a point cloud of the wrong shape
    root(d.path(), true);
    let tracks = HandTracks::read(d.path().join("hands.csv"), None).unwrap();
    tch::Tensor::zeros([5, 2], (tch::Kind::Float, tch::Device::Cpu))
        .write_npy(d.path().join("clouds/v/9.npy"))
        .unwrap();
    let clouds = d.path().join("clouds");
    let src = Source3d {
        tracks: &tracks,
        tracks_file: &d.path().join("hands.csv"),
        poses: &poses,
        clouds: Some((&clouds, VoxelConfig::quick(), 3)),
        visual: &visual,
    };
    let e = src
        .build(
            &WindowConfig::default(),
            "v",
            Side::Right,
            &past,
            &[11, 12, 13, 14],
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("9.npy") && e.contains("[5, 2]"), "{e}");
}
