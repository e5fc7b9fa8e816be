//! Training on cubecl's wgpu backend (`cargo test --release --features wgpu --test
//! gpu_backend`): the same gradients as on the CPU up to float rounding, a `train --device
//! wgpu` run whose model the CPU's host networks read back, and the service's trainings on
//! `--training-device wgpu`. On a machine without a GPU the adapter is Mesa's lavapipe
//! (software Vulkan, Debian's `mesa-vulkan-drivers`, which `.ci/run` installs), so CI runs
//! the code a GPU runs, not its speed.
#![cfg(feature = "wgpu")]

mod common;

use burn::prelude::*;
use common::rollouts::{host, mnist_test_maps, small_options, star_rollout, tiny_brain};
use mapswarm::brain::*;
use mapswarm::mission::{Comm, MissionMap, MissionSettings};
use mapswarm::train::{BatchGradients, Quiet, TrainOptions, TrainingConfig, TrainingDevice, TrainingSettings, batch_gradients, train_team};

fn wgpu() -> Device {
    TrainingDevice::Wgpu.device().expect("a wgpu build")
}

/// [`small_options`] shrunk to what software Vulkan runs in seconds: 4 batches of the same
/// 64 maps an epoch, the last epoch with communication, 4 steps, one shard.
fn options(out: &std::path::Path, device: TrainingDevice) -> TrainOptions {
    let small = small_options(out, 3, false);
    TrainOptions {
        settings: TrainingSettings {
            horizon: 4,
            training: TrainingConfig::new()
                .with_epochs(3)
                .with_phase1_epochs(2)
                .with_batch(16)
                .with_lr(3e-3)
                .with_seed(5),
            limit: Some(164),
            validation: 100,
            ..small.settings.clone()
        },
        shards: 1,
        device,
        ..small
    }
}

type Weight = burn::module::Param<Tensor<2>>;

/// The two batches' losses, and each named weight's gradients, agree up to rounding.
fn same_up_to_rounding(a: &BatchGradients, b: &BatchGradients, params: &[(&str, &Weight, &Weight)]) {
    assert!(
        (a.loss - b.loss).abs() < 1e-4 * a.loss.abs().max(1.0),
        "loss {} on flex, {} on wgpu",
        a.loss,
        b.loss
    );
    for (name, cpu, gpu) in params {
        let x = host(a.grads.get::<2>(cpu.id).expect("a gradient on flex"));
        let y = host(b.grads.get::<2>(gpu.id).expect("a gradient on wgpu"));
        let scale = x.iter().fold(0f32, |m, v| m.max(v.abs()));
        assert!(scale > 0.0, "{name}: a gradient flows");
        let worst = x.iter().zip(&y).fold(0f32, |m, (p, q)| m.max((p - q).abs()));
        assert!(worst <= 1e-3 * scale, "{name}: flex and wgpu differ by {worst} (scale {scale})");
    }
}

/// One batch's loss and gradients on wgpu equal flex's up to rounding: burn's `sigmoid` and
/// `tanh` there (the vectorized kernels are flex's), and the GPU's own summation orders.
#[test]
fn a_batch_gradient_on_wgpu_equals_the_cpus_up_to_rounding() {
    let flex = Device::flex().autodiff();
    let gpu = wgpu().autodiff();
    let on_cpu = tiny_brain(&flex, FusionKind::Star);
    // `fork`: moved with its parameters tracked on the new device (`to_device` between two
    // backends leaves them untracked)
    let on_gpu = on_cpu.clone().fork(&gpu);
    let samples = mnist_test_maps(8);
    let maps = MissionMap::keyed_by_index(&samples);
    let s = star_rollout(4);
    let opts = options(&std::env::temp_dir(), TrainingDevice::Flex);
    let (a, b) = (
        batch_gradients(&on_cpu, &opts, &maps, &s, &flex),
        batch_gradients(&on_gpu, &opts, &maps, &s, &gpu),
    );
    let params = [
        ("F", &on_cpu.memory.input.weight, &on_gpu.memory.input.weight),
        (
            "H̄_2",
            &on_cpu.stars.processors[1].fuse.weight,
            &on_gpu.stars.processors[1].fuse.weight,
        ),
        ("G2", &on_cpu.g2.fc1.weight, &on_gpu.g2.fc1.weight),
    ];
    same_up_to_rounding(&a, &b, &params);
}

/// Complete-⟨N⟩'s pair op on wgpu (burn's ops: the trait's default bodies, forward and
/// backward) gives flex's fused kernel's loss and gradients up to rounding. W starts at
/// zero in a fresh model, which would stop every gradient at it: it is drawn here.
#[test]
fn a_complete_batch_gradient_on_wgpu_equals_the_cpus_up_to_rounding() {
    use burn::module::Param;
    let flex = Device::flex().autodiff();
    let gpu = wgpu().autodiff();
    let mut on_cpu = tiny_brain(&flex, FusionKind::Complete);
    let fusion = on_cpu.complete.as_mut().expect("a Complete-⟨N⟩ brain");
    let shape = fusion.fuse.weight.dims();
    fusion.fuse.weight = Param::from_tensor(Tensor::random(shape, burn::tensor::Distribution::Normal(0.0, 0.1), &flex).require_grad());
    let on_gpu = on_cpu.clone().fork(&gpu);
    let samples = mnist_test_maps(8);
    let maps = MissionMap::keyed_by_index(&samples);
    let s = MissionSettings {
        comm: Comm::fused(FusionKind::Complete),
        ..star_rollout(4)
    };
    let opts = options(&std::env::temp_dir(), TrainingDevice::Flex);
    let (a, b) = (
        batch_gradients(&on_cpu, &opts, &maps, &s, &flex),
        batch_gradients(&on_gpu, &opts, &maps, &s, &gpu),
    );
    let (cpu, gpu) = (on_cpu.complete.as_ref().unwrap(), on_gpu.complete.as_ref().unwrap());
    let params = [
        ("W", &cpu.fuse.weight, &gpu.fuse.weight),
        ("H input", &cpu.cell.input.weight, &gpu.cell.input.weight),
        ("H recurrent", &cpu.cell.recurrent.weight, &gpu.cell.recurrent.weight),
        ("F", &on_cpu.memory.input.weight, &on_gpu.memory.input.weight),
    ];
    same_up_to_rounding(&a, &b, &params);
}

/// `train --device wgpu` end to end: its loss falls epoch after epoch on the same maps, it
/// records its device in config.json, and its model loads onto the CPU's host networks.
#[test]
fn a_training_run_on_wgpu_learns_and_records_its_device() {
    let dir = tempfile::tempdir().unwrap();
    let card = train_team(&options(dir.path(), TrainingDevice::Wgpu), &mut Quiet).unwrap();
    assert_eq!(card.training.device, TrainingDevice::Wgpu);
    assert_eq!(card.training.epochs_done, 3);
    let csv = std::fs::read_to_string(dir.path().join("training.csv")).unwrap();
    let loss: Vec<f64> = csv.lines().skip(1).map(|l| l.split(',').nth(2).unwrap().parse().unwrap()).collect();
    assert!(loss[2] < loss[1] && loss[1] < loss[0], "the loss does not fall: {loss:?}\n{csv}");
    let on_disk = read_card(dir.path()).unwrap();
    assert_eq!(on_disk.training.device, TrainingDevice::Wgpu);
    let model = load_model(dir.path(), &Device::flex()).unwrap();
    assert!(model.host().is_some(), "the host networks read the model back");
}

/// `serve --training-device wgpu`: a training posted to the service runs on wgpu, its
/// `config.json` says so, and the new model flies a mission on the CPU at once.
#[test]
fn the_service_trains_on_its_training_device() {
    use common::patterns::{pattern_dataset, zip_of};
    use common::{Server, post_json, upload, wait_job};
    use serde_json::json;
    use std::time::Duration;

    let data = tempfile::tempdir().unwrap();
    let mut opts = Server::options(data.path());
    opts.training_device = TrainingDevice::Wgpu;
    let s = Server::start_with(opts);
    let (code, up) = upload(&s, "patterns", &zip_of(&pattern_dataset(20)));
    assert_eq!(code, 201, "{up}");
    let request = json!({"dataset": "patterns", "name": "patterns-gpu", "robots": 2, "delta": 1, "horizon": 3,
        "epochs": 2, "phase1": 1, "batch": 16, "lr": 0.01, "seed": 3, "validation": 12});
    let (code, accepted) = post_json(&s, "/api/trainings", &request);
    assert_eq!(code, 202, "{accepted}");
    let id = accepted["id"].as_str().unwrap();
    let done = wait_job(&s, &format!("/api/trainings/{id}"), Duration::from_secs(300));
    assert_eq!(done["status"], "done", "{done}");
    let card = read_card(&data.path().join("models/patterns-gpu")).unwrap();
    assert_eq!(card.training.device, TrainingDevice::Wgpu);
    let (code, m) = post_json(&s, "/api/missions", &json!({"model": "patterns-gpu", "index": 0, "seed": 1}));
    assert_eq!(code, 202, "{m}");
    let m = wait_job(&s, m["url"].as_str().unwrap(), Duration::from_secs(60));
    assert_eq!(m["status"], "done", "{m}");
}
