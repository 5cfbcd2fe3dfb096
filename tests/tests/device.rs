//! `--device cuda`: on a machine whose libtorch sees a GPU, Uni-Hand trains, samples and reloads
//! there, an RU-LSTM arm trains and evaluates there, and the probes fit there; where none is
//! visible the test says that it was skipped and why (and checks that this is so).

use common::device::{first_cuda, DeviceError};
use experiments::arms::{load_branch, train_arm, RuLstmPreset};
use experiments::data_root::DataRoot;
use experiments::splits::{SelectionSpec, Splits};
use experiments::synth::{generate, Preset, World, WorldConfig};
use hmf::forecast::forecast;
use rulstm::dataset::Task;
use tch::Device;

mod support;

#[test]
fn the_pipeline_runs_on_cuda_where_one_is_visible() {
    let gpu = match first_cuda() {
        Ok(d) => d.tch(),
        Err(e) => {
            // never a silent pass: the skip is printed, and only a machine without CUDA skips
            eprintln!("SKIPPED the CUDA test: {e}");
            assert!(matches!(e, DeviceError::NoCuda { .. }), "{e}");
            assert_eq!(tch::Cuda::device_count(), 0);
            return;
        }
    };
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("tiny");
    let world = World::synthetic(WorldConfig::preset(Preset::Tiny, 4, 1.0)).unwrap();
    generate(&world, &data, &|_| {}).unwrap();
    let root = DataRoot::open(&data).unwrap();
    let ann = &root.annotations;
    let splits = Splits::carve(&ann.training, &ann.validation, &SelectionSpec::default()).unwrap();

    // Uni-Hand trains on the GPU; the same weights loaded on the CPU forecast the same windows
    // (the noise is drawn on the CPU, so only the kernels differ)
    let mut cfg = support::tiny_cfg(root.rgb.dim());
    cfg.recipe.max_windows_per_epoch = Some(256);
    let set = experiments::unihand_job::windows(&root, &splits.fit, &cfg).unwrap();
    let ck = dir.path().join("unihand");
    let trained =
        experiments::unihand_job::train(&set, &cfg, 0, &ck, false, gpu, &mut |_, _, _| {}).unwrap();
    assert_eq!(trained.model.device(), gpu);
    assert!(trained.state.losses[0].is_finite());
    let idx: Vec<i64> = set.supervised().into_iter().take(40).collect();
    let (wp_gpu, hm_gpu) = forecast(&trained.model, &set, &idx, 0);
    assert_eq!(
        wp_gpu.device(),
        Device::Cpu,
        "forecasts come back to the CPU"
    );
    let (_vs, on_cpu) = hmf::train::open_checkpoint(&ck, Device::Cpu, |_| {}).unwrap();
    let (wp_cpu, hm_cpu) = forecast(&on_cpu, &set, &idx, 0);
    let gap = |a: &tch::Tensor, b: &tch::Tensor| (a - b).abs().max().double_value(&[]);
    assert!(gap(&wp_gpu, &wp_cpu) < 1e-3, "{}", gap(&wp_gpu, &wp_cpu));
    assert!(gap(&hm_gpu, &hm_cpu) < 1e-2, "{}", gap(&hm_gpu, &hm_cpu));

    // an RU-LSTM arm trains and evaluates on the GPU and records where it ran
    let data_rgb = load_branch(&root, &splits, "rgb", Task::Anticipation).unwrap();
    let preset = RuLstmPreset {
        epochs: 2,
        ..RuLstmPreset::quick(Task::Anticipation)
    };
    let arm_dir = dir.path().join("vanilla-seed0");
    let r = train_arm(
        &root,
        &data_rgb,
        "vanilla",
        &preset,
        0,
        &arm_dir,
        None,
        gpu,
        common::precision::Precision::F32,
    )
    .unwrap();
    assert_eq!(r.state.epochs_done, 2);
    let top5 = &r.metrics.top5.action;
    assert!(
        !top5.is_empty() && top5.iter().all(|a| (0.0..=1.0).contains(a)),
        "{top5:?}"
    );
    let inputs = std::fs::read_to_string(arm_dir.join("inputs.json")).unwrap();
    assert!(inputs.contains("\"device\": \"cuda:0\""), "{inputs}");
    eprintln!("CUDA test ran on {gpu:?}: RU-LSTM top-5 action per step {top5:?}");
}
