//! HM-cache build speed and memory: `experiments cache build` run as a fresh process on the
//! built-in `small` world for 1x, 2x and 4x the clips, reporting clips per second and the
//! process's peak memory (which should stay flat: a build holds one shard at a time). The
//! checkpoints are untrained (speed does not depend on the weights). Run:
//! `cargo bench -p experiments --bench cache` or `experiments bench cache`.

use crate::synth::{generate, Preset, World, WorldConfig};
use common::device::ComputeDevice;
use common::precision::Precision;
use hmf::model::{UniHand, UniHandConfig};
use std::path::{Path, PathBuf};
use std::process::Command;

fn checkpoint(cfg: &UniHandConfig, dir: &Path) {
    tch::manual_seed(0);
    let vs = tch::nn::VarStore::new(tch::Device::Cpu);
    let _m = UniHand::new(&vs.root(), cfg);
    hmf::train::save_checkpoint(&vs, cfg, dir).expect("checkpoint written");
}

fn run(
    exe: &Path,
    data: &Path,
    ck: &Path,
    out: &Path,
    clips: usize,
    per_shard: usize,
    device: ComputeDevice,
    precision: Precision,
) -> Built {
    let _ = std::fs::remove_dir_all(out);
    let st = Command::new(exe)
        .args(["cache", "build", "--data"])
        .arg(data)
        .arg("--checkpoint")
        .arg(ck)
        .arg("--out")
        .arg(out)
        .args([
            "--split",
            "training",
            "--max-clips",
            &clips.to_string(),
            "--clips-per-shard",
            &per_shard.to_string(),
            "--device",
            &device.to_string(),
            "--precision",
            precision.name(),
        ])
        .status()
        .expect("experiments runs");
    assert!(st.success());
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("build.json")).unwrap()).unwrap();
    Built {
        clips_per_s: j["clips_per_s"].as_f64().unwrap(),
        peak_gb: j["peak_rss_gb"].as_f64().unwrap(),
        seconds: j["summary"]["seconds"].as_f64().unwrap(),
        usable_windows: j["summary"]["usable_windows"].as_f64().unwrap(),
    }
}

/// What one cache build measured.
struct Built {
    clips_per_s: f64,
    peak_gb: f64,
    seconds: f64,
    usable_windows: f64,
}

/// Matmul FLOPs of one window's sampling run at `cfg` (padding and unusable windows excluded).
fn window_flops(cfg: &UniHandConfig) -> f64 {
    let s = hmf::diffusion::Schedule::sqrt_spaced(cfg.diffusion_steps);
    let visits = |gap| s.gap_indices(gap).len();
    hmf::flops::sampling_run(cfg, 1, visits(cfg.emf_gap), visits(cfg.hmf_gap))
}

/// Builds caches of `base`, 2 `base` and 4 `base` clips with the quick preset (and, with
/// `paper`, of the listed clip counts at the paper preset), each in a fresh `exe cache build`
/// process under `ws`, each building on `device` at each of `precisions`; prints each result
/// line and returns them.
pub fn cache(
    exe: &Path,
    ws: &Path,
    base: usize,
    paper: Option<Vec<usize>>,
    device: ComputeDevice,
    precisions: &[Precision],
) -> Vec<String> {
    let mut lines = Vec::new();
    macro_rules! say { ($($t:tt)*) => {{ let l = format!($($t)*); println!("{l}"); lines.push(l); }} }
    let data = ws.join(".cache/worlds/small-seed0-hs1");
    generate(
        &World::synthetic(WorldConfig::preset(Preset::Small, 0, 1.0)).unwrap(),
        &data,
        &|_| {},
    )
    .unwrap();
    let feat = crate::data_root::DataRoot::open(&data).unwrap().rgb.dim();
    let tmp = tempfile::tempdir().unwrap();
    let mut presets: Vec<(&str, UniHandConfig, Vec<usize>, usize)> = vec![(
        "quick",
        UniHandConfig::quick(feat),
        vec![base, 2 * base, 4 * base],
        32,
    )];
    if let Some(sizes) = paper {
        presets.push((
            "paper",
            UniHandConfig::paper(feat),
            if sizes.is_empty() { vec![1] } else { sizes },
            32,
        ));
    }
    say!(
        "world: small ({}), {} threads, device {device}",
        data.display(),
        tch::get_num_threads()
    );
    for &precision in precisions {
        let peak =
            common::machine::matmul_rate_gflops(device.tch(), precision.operand_kind(), 1024);
        say!("precision {precision}: matmul peak (1024^3) {peak:.1} GFLOP/s");
        for (name, cfg, sizes, per_shard) in &presets {
            let ck: PathBuf = tmp.path().join(name);
            if !ck.join("model.safetensors").exists() {
                checkpoint(cfg, &ck);
            }
            let per_window = window_flops(cfg);
            for &n in sizes {
                let b = run(
                    exe,
                    &data,
                    &ck,
                    &tmp.path().join(format!("{name}-{n}")),
                    n,
                    *per_shard,
                    device,
                    precision,
                );
                let flops = per_window * b.usable_windows;
                say!("{name} ({precision}): {n} clips ({per_shard} per shard, 44 windows each, {} usable): {:.1} s, {:.4} clips/s = {:.2} s a clip, peak memory {:.3} GB; {:.1} GFLOP counted ({:.1} GFLOP/s, {:.0} % of peak; at the peak {:.2} s a clip)",
                b.usable_windows, b.seconds, b.clips_per_s, 1.0 / b.clips_per_s, b.peak_gb, flops / 1e9, flops / b.seconds / 1e9, 100.0 * flops / b.seconds / 1e9 / peak, flops / 1e9 / peak / n as f64);
            }
        }
    }
    lines
}
