//! What a training makes and how, as one type: the world the team is trained in (team size,
//! δ, horizon, view, range, speed, goal grid), the network kind (team with a fusion, or the
//! centralized CNN), every optimisation setting ([`TrainingConfig`]) and the maps it uses.
//! `mapswarm train` and `POST /api/trainings` both build it with [`TrainingSettings::new`]
//! and change what their user set; the service stores it as the job's request.

use serde::{Deserialize, Serialize};

use crate::brain::{FusionKind, TrainingConfig};
use crate::world::DatasetSpec;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainingSettings {
    /// The centralized full-image CNN instead of a team.
    pub central: bool,
    pub fusion: FusionKind,
    pub robots: usize,
    pub delta: usize,
    pub horizon: usize,
    /// View side p in map pixels.
    pub obs: usize,
    /// Side the view is resized to for the encoders.
    pub encoder_size: usize,
    pub range: f32,
    pub speed: f32,
    pub goal_grid: [usize; 2],
    pub training: TrainingConfig,
    /// Held-out maps at the end of the training split.
    pub validation: usize,
    /// Use only the first `limit` training maps (smoke tests).
    pub limit: Option<usize>,
    /// Team sizes scored on the validation maps after each epoch; the epoch's validation
    /// accuracy is their mean. Empty: `robots`.
    #[serde(default)]
    pub validation_team_sizes: Vec<usize>,
}

impl TrainingSettings {
    /// A star team of `robots` on `dataset`'s maps with δ = 4, T = 12, the dataset's view,
    /// range, speed and goal grid ([`DatasetSpec::world_defaults`]), the default training
    /// and 5,000 validation maps.
    pub fn new(dataset: &DatasetSpec, robots: usize) -> Self {
        let (obs, encoder_size, range, speed, goal_grid) = dataset.world_defaults();
        TrainingSettings {
            central: false,
            fusion: FusionKind::Star,
            robots,
            delta: 4,
            horizon: 12,
            obs,
            encoder_size: encoder_size.min(obs),
            range,
            speed,
            goal_grid,
            training: TrainingConfig::new(),
            validation: 5000,
            limit: None,
            validation_team_sizes: Vec::new(),
        }
    }

    /// The team sizes validation scores (`validation_team_sizes`, or `robots`).
    pub fn validation_sizes(&self) -> Vec<usize> {
        if self.validation_team_sizes.is_empty() {
            vec![self.robots]
        } else {
            self.validation_team_sizes.clone()
        }
    }
}
