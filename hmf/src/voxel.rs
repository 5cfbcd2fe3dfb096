//! Voxel context (3D): past point clouds are moved onto the canvas (the first past camera
//! frame), fused, voxelised (paper: 20^3 cells of 0.05 m) and encoded by 3D convolutions into
//! voxel patches (paper: 27 x 1024), the key/value of the structure-aware Transformer.
//!
//! A point cloud is one NPY file per frame, `float32` or `float64`, shape `[n, 3]`, in metres in
//! that frame's camera coordinates (x right, y down, z forward). Arm points are expected to be
//! removed upstream, as in the paper.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

#[derive(Debug, thiserror::Error)]
pub enum VoxelError {
    #[error("{file}: cannot read the point cloud: {why}")]
    Read { file: PathBuf, why: String },
    #[error("{file}: a point cloud must have shape [n, 3], found {shape:?}")]
    Shape { file: PathBuf, shape: Vec<i64> },
    #[error("{file}: point {row} is not finite")]
    NotFinite { file: PathBuf, row: usize },
}

/// One 3D convolution of the voxel encoder.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Conv3dSpec {
    pub channels: usize,
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
}

/// The voxel grid and its encoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VoxelConfig {
    /// Cells per side (paper 20).
    pub grid: usize,
    /// Cell size in metres (paper 0.05).
    pub cell_m: f64,
    /// Hidden convolutions; a last one to the latent width follows (kernel 3, stride 1, no padding).
    pub convs: Vec<Conv3dSpec>,
}

impl VoxelConfig {
    /// 20^3 at 0.05 m; 20 -> 10 -> 5 -> 3 cells per side, so 27 patches.
    pub fn paper() -> Self {
        VoxelConfig {
            grid: 20,
            cell_m: 0.05,
            convs: vec![
                Conv3dSpec {
                    channels: 32,
                    kernel: 4,
                    stride: 2,
                    padding: 1,
                },
                Conv3dSpec {
                    channels: 64,
                    kernel: 4,
                    stride: 2,
                    padding: 1,
                },
            ],
        }
    }

    /// Small channels for tests and the quick preset (same grid and patch count).
    pub fn quick() -> Self {
        VoxelConfig {
            convs: vec![
                Conv3dSpec {
                    channels: 8,
                    kernel: 4,
                    stride: 2,
                    padding: 1,
                },
                Conv3dSpec {
                    channels: 16,
                    kernel: 4,
                    stride: 2,
                    padding: 1,
                },
            ],
            ..Self::paper()
        }
    }

    fn last(&self) -> Conv3dSpec {
        Conv3dSpec {
            channels: 0,
            kernel: 3,
            stride: 1,
            padding: 0,
        }
    }

    /// Cells per side after every convolution: floor((n + 2p - k) / s) + 1.
    pub fn patch_side(&self) -> usize {
        self.convs
            .iter()
            .chain([&self.last()])
            .fold(self.grid, |n, c| {
                (n + 2 * c.padding - c.kernel) / c.stride + 1
            })
    }

    /// Voxel patches (tokens of the structure-aware Transformer's key/value).
    pub fn patches(&self) -> usize {
        self.patch_side().pow(3)
    }

    /// Side length of the grid in metres.
    pub fn extent_m(&self) -> f64 {
        self.grid as f64 * self.cell_m
    }
}

/// A rigid transform p' = R p + t, row-major R.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rigid {
    pub r: [[f64; 3]; 3],
    pub t: [f64; 3],
}

impl Rigid {
    pub const IDENTITY: Rigid = Rigid {
        r: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        t: [0.0; 3],
    };
    /// The inverse transform: (R^T, -R^T t).
    pub fn inverse(&self) -> Rigid {
        let mut r = [[0.0; 3]; 3];
        for (i, row) in r.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = self.r[j][i];
            }
        }
        let t = Rigid { r, t: [0.0; 3] }.apply(self.t);
        Rigid {
            r,
            t: [-t[0], -t[1], -t[2]],
        }
    }
    /// `self` after `other`: p -> self(other(p)).
    pub fn compose(&self, other: &Rigid) -> Rigid {
        let mut r = [[0.0; 3]; 3];
        for (i, row) in r.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = (0..3).map(|k| self.r[i][k] * other.r[k][j]).sum();
            }
        }
        Rigid {
            r,
            t: self.apply(other.t),
        }
    }
    /// Row-major 3x4 [R | t], the egomotion row of a 3D window.
    pub fn flat(&self) -> [f32; 12] {
        let mut o = [0f32; 12];
        for i in 0..3 {
            for j in 0..3 {
                o[i * 4 + j] = self.r[i][j] as f32;
            }
            o[i * 4 + 3] = self.t[i] as f32;
        }
        o
    }
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let mut o = self.t;
        for (i, oi) in o.iter_mut().enumerate() {
            *oi += self.r[i][0] * p[0] + self.r[i][1] * p[1] + self.r[i][2] * p[2];
        }
        o
    }
}

/// Reads one frame's point cloud, checking shape and finiteness.
pub fn read_cloud(file: &Path) -> Result<Vec<[f64; 3]>, VoxelError> {
    let t = Tensor::read_npy(file).map_err(|e| VoxelError::Read {
        file: file.into(),
        why: e.to_string(),
    })?;
    let shape = t.size();
    if shape.len() != 2 || shape[1] != 3 {
        return Err(VoxelError::Shape {
            file: file.into(),
            shape,
        });
    }
    let v = Vec::<f64>::try_from(t.to_kind(Kind::Double).flatten(0, -1)).map_err(|e| {
        VoxelError::Read {
            file: file.into(),
            why: e.to_string(),
        }
    })?;
    v.chunks(3)
        .enumerate()
        .map(|(row, p)| {
            if p.iter().all(|x| x.is_finite()) {
                Ok([p[0], p[1], p[2]])
            } else {
                Err(VoxelError::NotFinite {
                    file: file.into(),
                    row,
                })
            }
        })
        .collect()
}

/// Writes a point cloud as NPY float32 [n, 3] (for the synthetic world and tests).
pub fn write_cloud(file: &Path, points: &[[f64; 3]]) -> Result<(), VoxelError> {
    let flat: Vec<f32> = points
        .iter()
        .flat_map(|p| p.iter().map(|&x| x as f32))
        .collect();
    Tensor::from_slice(&flat)
        .view([points.len() as i64, 3])
        .write_npy(file)
        .map_err(|e| VoxelError::Read {
            file: file.into(),
            why: e.to_string(),
        })
}

/// Past clouds fused on the canvas and voxelised into occupancy [G, G, G] (index [x][y][z]),
/// the grid centred on `centre` (the window's anchor: its last observed 3D waypoint). Each
/// cloud comes with its frame-to-canvas transform. Points outside the grid are dropped.
pub fn voxelise(clouds: &[(Rigid, &[[f64; 3]])], centre: [f64; 3], cfg: &VoxelConfig) -> Vec<f32> {
    let g = cfg.grid;
    let mut occ = vec![0f32; g * g * g];
    let half = cfg.extent_m() / 2.0;
    for (pose, pts) in clouds {
        for &p in pts.iter() {
            let q = pose.apply(p);
            let mut idx = [0usize; 3];
            let inside = (0..3).all(|k| {
                let c = ((q[k] - centre[k] + half) / cfg.cell_m).floor();
                idx[k] = c.max(0.0) as usize;
                c >= 0.0 && c < g as f64
            });
            if inside {
                occ[(idx[0] * g + idx[1]) * g + idx[2]] = 1.0;
            }
        }
    }
    occ
}

/// 3D convolutions (LeakyReLU 0.02, as the public code) from occupancy [B, 1, G, G, G] to voxel
/// patches [B, P, f], plus a learned position per patch (attention alone does not know where a
/// patch is).
#[derive(Debug)]
pub struct VoxelEncoder {
    convs: Vec<nn::Conv3D>,
    position: Tensor,
}

impl VoxelEncoder {
    pub fn new(p: nn::Path, cfg: &VoxelConfig, latent: usize) -> Self {
        let mut convs = Vec::new();
        let mut cin = 1i64;
        let last = Conv3dSpec {
            channels: latent,
            ..cfg.last()
        };
        for (k, c) in cfg.convs.iter().chain([&last]).enumerate() {
            let conv_cfg = nn::ConvConfig {
                stride: c.stride as i64,
                padding: c.padding as i64,
                ..Default::default()
            };
            convs.push(nn::conv3d(
                &p / "conv" / k,
                cin,
                c.channels as i64,
                c.kernel as i64,
                conv_cfg,
            ));
            cin = c.channels as i64;
        }
        let position = p.var(
            "position",
            &[cfg.patches() as i64, latent as i64],
            nn::Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        );
        VoxelEncoder { convs, position }
    }

    /// Voxel patches of occupancy grids [B, 1, G, G, G] -> [B, P, f].
    pub fn forward(&self, occupancy: &Tensor) -> Tensor {
        let n = self.convs.len();
        let mut x = occupancy.shallow_clone();
        for (k, c) in self.convs.iter().enumerate() {
            x = c.forward(&x);
            if k + 1 < n {
                x = x.maximum(&(&x * 0.02));
            }
        }
        x.flatten(2, -1).transpose(1, 2) + &self.position
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clouds_round_trip_fuse_and_refuse_bad_shapes() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("000123.npy");
        write_cloud(&f, &[[0.0, 0.0, 0.5], [0.02, -0.01, 0.51]]).unwrap();
        let pts = read_cloud(&f).unwrap();
        assert_eq!(pts.len(), 2);
        let cfg = VoxelConfig::quick();
        // a camera 0.1 m to the right of the canvas sees the canvas point (0.1, 0, 0.5) at x = 0
        let moved = Rigid {
            t: [0.1, 0.0, 0.0],
            ..Rigid::IDENTITY
        };
        let occ = voxelise(&[(moved, &[[0.0, 0.0, 0.5]])], [0.0, 0.0, 0.5], &cfg);
        let g = cfg.grid;
        let cell = |x: f64| ((x + cfg.extent_m() / 2.0) / cfg.cell_m).floor() as usize;
        assert_eq!(occ[(cell(0.1) * g + cell(0.0)) * g + cell(0.0)], 1.0);
        assert_eq!(occ.iter().sum::<f32>(), 1.0);
        // wrong shape: named with the file
        let bad = dir.path().join("bad.npy");
        Tensor::zeros([4, 2], (Kind::Float, tch::Device::Cpu))
            .write_npy(&bad)
            .unwrap();
        let e = read_cloud(&bad).unwrap_err().to_string();
        assert!(
            e.contains("bad.npy") && e.contains("[n, 3]") && e.contains("[4, 2]"),
            "{e}"
        );
        let nan = dir.path().join("nan.npy");
        write_cloud(&nan, &[[0.0, f64::NAN, 0.0]]).unwrap();
        assert!(read_cloud(&nan)
            .unwrap_err()
            .to_string()
            .contains("point 0 is not finite"));
    }
}
