//! The small MNIST runs the training tests share: a tiny brain, test maps seen through 4×4
//! views, a team of 4 that samples its goals and talks in stars, and the options of a short
//! training.

use burn::prelude::*;
use mapswarm::brain::{Brain, BrainConfig, FusionKind};
use mapswarm::mission::{Comm, MissionSettings, Policy};
use mapswarm::train::{TrainOptions, TrainingConfig, TrainingDevice, TrainingSettings};
use mapswarm::world::{DatasetSpec, MapImage, MnistDataset, SensedMap, Split, ViewSpec, load_maps_with};

/// MNIST's 4×4 views.
pub const VIEW: ViewSpec = ViewSpec { size: 4, encoder_size: 4 };

/// A brain for MNIST's views with 32 hidden units, its weights seeded (7) on `device`.
pub fn tiny_brain(device: &Device, fusion: FusionKind) -> Brain {
    device.seed(7);
    BrainConfig::new(4, 1, 10, 4, [7, 7], fusion)
        .with_hidden(32)
        .with_goal_hidden(8)
        .init(device)
}

/// A matrix's values on the host.
pub fn host(t: Tensor<2>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec().unwrap()
}

/// The first `n` MNIST test maps, sensed through [`VIEW`], with their labels.
pub fn mnist_test_maps(n: usize) -> Vec<(SensedMap, usize)> {
    let ds = MnistDataset::open(&mapswarm::assets::assets_dir().join("mnist"), Split::Test).unwrap();
    load_maps_with(&ds, 0..n, &|img: MapImage| SensedMap::new(&img, VIEW)).unwrap()
}

/// 4 robots, δ = 4, sampled goals (as training rolls out), star communication, `horizon` steps.
pub fn star_rollout(horizon: usize) -> MissionSettings {
    MissionSettings {
        links: Default::default(),
        robots: 4,
        horizon,
        delta: 4,
        range: 10.0,
        speed: 6.0,
        view: VIEW,
        policy: Policy::Sample,
        comm: Comm::Star,
        removals: vec![],
        seed: 3,
    }
}

/// The small MNIST runs of these tests: 3 robots, δ = 2, 6 steps, 6,000 maps + 500 held out.
pub fn small_options(out: &std::path::Path, epochs: usize, resume: bool) -> TrainOptions {
    TrainOptions {
        dataset: DatasetSpec::Mnist,
        out: out.to_path_buf(),
        settings: TrainingSettings {
            central: false,
            robots: 3,
            delta: 2,
            horizon: 6,
            obs: 4,
            encoder_size: 4,
            range: 10.0,
            speed: 6.0,
            goal_grid: [7, 7],
            fusion: FusionKind::Star,
            training: TrainingConfig::new()
                .with_epochs(epochs)
                .with_phase1_epochs(2)
                .with_batch(32)
                .with_lr(3e-3)
                .with_seed(11),
            validation_team_sizes: vec![],
            limit: Some(6500),
            validation: 500,
        },
        resume,
        until_epoch: None,
        time_limit_s: None,
        stop_at_validation: None,
        shards: 2,
        device: TrainingDevice::Flex,
        command: "test".into(),
    }
}
