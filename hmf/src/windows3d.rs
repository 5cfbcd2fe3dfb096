//! 3D windows: waypoints in metres on the canvas = the first past camera frame, egomotion
//! as camera motions to the canvas, and the voxelised past point clouds.
//!
//! Files of a 3D data root (docs/universal.md):
//! - `hands.csv` with a `z` column: `x,y,z` in metres in that frame's camera coordinates;
//! - `camera_poses.csv`: `video_id,frame,r00,r01,r02,r10,r11,r12,r20,r21,r22,tx,ty,tz`, the
//!   camera-to-world rigid transform of each frame (row-major rotation);
//! - `clouds/<video_id>/<frame>.npy`: point clouds (see `voxel`), optional.
//!
//! A frame without a pose gives an invalid waypoint and a zero egomotion row (counted); a past
//! frame without a cloud file is left out of the fusion (counted); the same causal tolerance
//! rule as in 2D applies to detections.

use crate::csvutil::NamedCsv;
use crate::error::InputError;
use crate::model::{Conditions, WindowBatch};
use crate::tracks::{HandTracks, Observation, Side};
use crate::voxel::{read_cloud, voxelise, Rigid, VoxelConfig, VoxelError};
use crate::windows::{observe_causal, WindowConfig, WindowKey};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::Tensor;

/// Camera-to-world poses per (video, frame).
#[derive(Debug, Clone, Default)]
pub struct CameraPoses {
    poses: HashMap<(String, u32), Rigid>,
}

const POSE_FIELDS: [&str; 12] = [
    "r00", "r01", "r02", "r10", "r11", "r12", "r20", "r21", "r22", "tx", "ty", "tz",
];

impl CameraPoses {
    /// Reads `camera_poses.csv`; a rotation that is not orthonormal (tolerance 1e-3) or a
    /// non-finite value names the line.
    pub fn read(path: &Path) -> Result<Self, InputError> {
        let mut csv = NamedCsv::open(path)?;
        let (cv, cf) = (csv.column("video_id")?, csv.column("frame")?);
        let cols = POSE_FIELDS
            .iter()
            .map(|f| csv.column(f))
            .collect::<Result<Vec<_>, _>>()?;
        let mut rows = Vec::new();
        csv.for_each(|line, rec| {
            rows.push((line, rec.clone()));
            Ok(())
        })?;
        let mut poses = HashMap::new();
        for (line, rec) in rows {
            let frame: u32 = csv.parse(line, "frame", &rec[cf])?;
            let mut v = [0f64; 12];
            for (k, &c) in cols.iter().enumerate() {
                v[k] = csv.finite(line, POSE_FIELDS[k], &rec[c])?;
            }
            let pose = Rigid {
                r: [[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]],
                t: [v[9], v[10], v[11]],
            };
            let rrt = pose.compose(&Rigid {
                t: [0.0; 3],
                ..pose.inverse()
            });
            let off = (0..3)
                .flat_map(|i| (0..3).map(move |j| (i, j)))
                .map(|(i, j)| (rrt.r[i][j] - if i == j { 1.0 } else { 0.0 }).abs())
                .fold(0.0, f64::max);
            if off > 1e-3 {
                return Err(csv.field_err(
                    line,
                    "r00",
                    &rec[cols[0]],
                    &format!("the rotation is not orthonormal (|R R^T - I| = {off:.2e})"),
                ));
            }
            poses.insert((rec[cv].to_string(), frame), pose);
        }
        Ok(CameraPoses { poses })
    }

    pub fn insert(&mut self, video: &str, frame: u32, pose: Rigid) {
        self.poses.insert((video.to_string(), frame), pose);
    }

    pub fn get(&self, video: &str, frame: u32) -> Option<&Rigid> {
        self.poses.get(&(video.to_string(), frame))
    }
}

#[derive(Debug, thiserror::Error)]
pub enum Window3dError {
    #[error("{file}: a 3D window needs a `z` column (3D tracks)")]
    Not3d { file: PathBuf },
    #[error("{0}")]
    Joint(String),
    #[error(transparent)]
    Store(#[from] feature_cache::StoreError),
    #[error(transparent)]
    Cloud(#[from] VoxelError),
}

/// What a 3D window counts.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Window3dStats {
    pub missed: usize,
    pub unknown: usize,
    pub pose_gaps: usize,
    pub missing_clouds: usize,
}

/// One 3D window of one hand.
#[derive(Debug, Clone)]
pub struct Window3d {
    pub key: WindowKey,
    /// N_p x (x, y, z, valid), backward-filled as in 2D.
    pub past_waypoints: Vec<f32>,
    /// (N_p + N_f) x 12.
    pub egomotion: Vec<f32>,
    pub visual: Vec<f32>,
    pub future_waypoints: Vec<f32>,
    pub future_valid: Vec<f32>,
    /// Future interaction states where labelled (0 elsewhere; see `future_valid`).
    pub future_contact: Vec<f32>,
    /// G^3 occupancy (with a voxel config).
    pub voxels: Option<Vec<f32>>,
    pub usable: bool,
    pub stats: Window3dStats,
}

/// The inputs 3D windows are built from.
pub struct Source3d<'a> {
    pub tracks: &'a HandTracks,
    /// The track file's path, for errors.
    pub tracks_file: &'a Path,
    pub poses: &'a CameraPoses,
    /// The `clouds/` folder, with a voxel config and the number of last past frames fused.
    pub clouds: Option<(&'a Path, VoxelConfig, usize)>,
    pub visual: &'a feature_cache::FeatureStore,
}

impl Source3d<'_> {
    /// Builds the window of one hand with the given past (N_p) and future (N_f) frames.
    pub fn build(
        &self,
        cfg: &WindowConfig,
        video: &str,
        side: Side,
        past: &[u32],
        future: &[u32],
    ) -> Result<Window3d, Window3dError> {
        let joint = self
            .tracks
            .joint_id(&cfg.joint)
            .map_err(Window3dError::Joint)?;
        let mut stats = Window3dStats::default();
        let canvas_inv = self.poses.get(video, past[0]).map(|p| p.inverse());
        let to_canvas = |frame: u32, stats: &mut Window3dStats| -> Option<Rigid> {
            match (canvas_inv.as_ref(), self.poses.get(video, frame)) {
                (Some(ci), Some(p)) => Some(ci.compose(p)),
                _ => {
                    stats.pose_gaps += 1;
                    None
                }
            }
        };
        let d = self.visual.dim();
        let n = past.len() + future.len();
        let (mut egomotion, mut visual) = (vec![0f32; n * 12], vec![0f32; n * d]);
        let point = |frame: u32,
                     m: &Option<Rigid>,
                     stats: &mut Window3dStats,
                     count: bool|
         -> Result<Option<([f32; 3], Option<bool>)>, Window3dError> {
            match (
                observe_causal(self.tracks, video, side, joint, frame, cfg.track_tolerance),
                m,
            ) {
                (Observation::Detected(det), Some(m)) => {
                    let z = det.z.ok_or_else(|| Window3dError::Not3d {
                        file: self.tracks_file.into(),
                    })?;
                    let q = m.apply([det.x as f64, det.y as f64, z as f64]);
                    Ok(Some(([q[0] as f32, q[1] as f32, q[2] as f32], det.contact)))
                }
                (Observation::Unknown, _) => {
                    stats.unknown += count as usize;
                    Ok(None)
                }
                _ => {
                    stats.missed += count as usize;
                    Ok(None)
                }
            }
        };
        let mut past_waypoints = vec![0f32; past.len() * 4];
        let (mut last, mut usable) = (None, false);
        let mut transforms = Vec::new();
        for (j, &fr) in past.iter().enumerate() {
            let m = to_canvas(fr, &mut stats);
            if let Some(m) = &m {
                egomotion[j * 12..(j + 1) * 12].copy_from_slice(&m.flat());
            }
            transforms.push(m);
            self.visual
                .get_many(&[(video, fr)], &mut visual[j * d..(j + 1) * d])?;
            let row = match point(fr, &m, &mut stats, true)? {
                Some((p, _)) => {
                    last = Some(p);
                    usable = true;
                    [p[0], p[1], p[2], 1.0]
                }
                None => last.map(|p| [p[0], p[1], p[2], 0.0]).unwrap_or([0.0; 4]),
            };
            past_waypoints[j * 4..(j + 1) * 4].copy_from_slice(&row);
        }
        let (mut future_waypoints, mut future_valid, mut future_contact) = (
            vec![0f32; future.len() * 3],
            vec![0f32; future.len()],
            vec![0f32; future.len()],
        );
        for (k, &fr) in future.iter().enumerate() {
            let j = past.len() + k;
            let m = to_canvas(fr, &mut stats);
            if let Some(m) = &m {
                egomotion[j * 12..(j + 1) * 12].copy_from_slice(&m.flat());
            }
            let _ = self
                .visual
                .get_many(&[(video, fr)], &mut visual[j * d..(j + 1) * d]);
            if let Some((p, contact)) = point(fr, &m, &mut stats, false)? {
                future_waypoints[k * 3..(k + 1) * 3].copy_from_slice(&p);
                future_valid[k] = 1.0;
                future_contact[k] = contact.map(|c| c as u8 as f32).unwrap_or(0.0);
            }
        }
        let voxels = match &self.clouds {
            None => None,
            Some((dir, vcfg, fused)) => {
                let mut clouds = Vec::new();
                for (j, &fr) in past
                    .iter()
                    .enumerate()
                    .skip(past.len().saturating_sub(*fused))
                {
                    let file = dir.join(video).join(format!("{fr}.npy"));
                    match (&transforms[j], file.exists()) {
                        (Some(m), true) => clouds.push((*m, read_cloud(&file)?)),
                        _ => stats.missing_clouds += 1,
                    }
                }
                let refs: Vec<(Rigid, &[[f64; 3]])> =
                    clouds.iter().map(|(m, p)| (*m, p.as_slice())).collect();
                let centre = last
                    .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64])
                    .unwrap_or([0.0; 3]);
                Some(voxelise(&refs, centre, vcfg))
            }
        };
        let end = *past.last().expect("a window has past frames");
        Ok(Window3d {
            key: WindowKey {
                video: video.into(),
                end_frame: end,
                side,
            },
            past_waypoints,
            egomotion,
            visual,
            future_waypoints,
            future_valid,
            future_contact,
            voxels,
            usable,
            stats,
        })
    }
}

/// Stacks 3D windows into a batch (contact labels included; voxels when every window has them).
pub fn batch(windows: &[Window3d], cfg: &WindowConfig, feat_dim: usize) -> WindowBatch {
    let n = windows.len() as i64;
    let (np, nf, l) = (cfg.n_past as i64, cfg.n_future as i64, cfg.len() as i64);
    let cat = |f: &dyn Fn(&Window3d) -> &[f32]| -> Vec<f32> {
        windows.iter().flat_map(|w| f(w).iter().copied()).collect()
    };
    let voxels = windows
        .iter()
        .map(|w| w.voxels.as_deref())
        .collect::<Option<Vec<&[f32]>>>()
        .filter(|v| !v.is_empty())
        .map(|v| {
            let g = (v[0].len() as f64).cbrt().round() as i64;
            Tensor::from_slice(&v.concat()).view([n, 1, g, g, g])
        });
    WindowBatch {
        past_waypoints: Tensor::from_slice(&cat(&|w| &w.past_waypoints)).view([n, np, 4]),
        egomotion: Tensor::from_slice(&cat(&|w| &w.egomotion)).view([n, l, 12]),
        visual: Tensor::from_slice(&cat(&|w| &w.visual)).view([n, l, feat_dim as i64]),
        future_waypoints: Tensor::from_slice(&cat(&|w| &w.future_waypoints)).view([n, nf, 3]),
        future_valid: Tensor::from_slice(&cat(&|w| &w.future_valid)).view([n, nf]),
        conditions: Conditions {
            voxels,
            future_contact: Some(Tensor::from_slice(&cat(&|w| &w.future_contact)).view([n, nf])),
            ..Default::default()
        },
    }
}
