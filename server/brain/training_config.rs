//! Every setting that shapes a training run, as one burn `Config` written into the model's
//! `config.json` (`training.settings`): the optimizer (Adam with gradient clipping), the
//! schedule, the loss of section VI-B and its weights, the team sizes phase 2 draws from, and
//! the centralized CNN's augmentation. Nothing that changes what a run learns is a bare
//! number inside the training loop.

use burn::config::Config;
use burn::grad_clipping::GradientClippingConfig;
use burn::optim::AdamConfig;

/// How each map's REINFORCE advantage `J_b − baseline` is scaled before it weights the log
/// probabilities of its goals.
#[derive(Config, Debug, PartialEq, Eq, Copy)]
pub enum AdvantageScaling {
    /// Divided by the batch's standard deviation of `J` (plus `advantage_std_floor`).
    BatchStd,
    /// Used as it is.
    None,
}

/// Which epoch's weights a training leaves in its model folder. Its checkpoint always holds
/// the last epoch, so a run resumes from where it stopped whichever is kept.
#[derive(Config, Debug, PartialEq, Eq, Copy, clap::ValueEnum)]
pub enum KeptEpoch {
    /// The last epoch run.
    Last,
    /// The epoch with the best validation accuracy. Phase 1 scores its validation with
    /// communication off, not as the team flies, so any phase-2 epoch comes before it.
    Best,
}

#[derive(Config, Debug)]
pub struct TrainingConfig {
    /// Adam; its gradient clipping is the clip of every step.
    #[config(default = "TrainingConfig::default_optimizer()")]
    pub optimizer: AdamConfig,
    #[config(default = 6)]
    pub epochs: usize,
    /// Epochs of phase 1 (communication off) before phase 2.
    #[config(default = 3)]
    pub phase1_epochs: usize,
    /// Maps per batch.
    #[config(default = 64)]
    pub batch: usize,
    /// Learning rate of the first step.
    #[config(default = 1e-3)]
    pub lr: f64,
    /// Learning rate of the last step, reached by a cosine over all steps; `None` keeps `lr`.
    pub lr_final: Option<f64>,
    /// Seeds the weights, the map order of every epoch, the team sizes and the rollouts.
    #[config(default = 0)]
    pub seed: u64,
    /// Maps an epoch draws from the training maps, shuffled anew each epoch (all when
    /// `None`): shorter epochs, so a slow run is validated and checkpointed more often.
    pub epoch_maps: Option<usize>,
    /// Phase 2 draws each batch's team size from these (seeded per batch), so one model
    /// learns to serve all of them; empty: always the card's `robots`.
    #[config(default = "Vec::new()")]
    pub team_sizes: Vec<usize>,
    /// Weight of the final step's cross-entropy in the classification loss; the mean over all
    /// steps takes the rest (`(1 − w)·mean_t CE + w·CE_T`).
    #[config(default = 0.5)]
    pub final_belief_weight: f32,
    /// Weight of the REINFORCE term for G2's goals.
    #[config(default = 1.0)]
    pub policy_weight: f32,
    /// Weight of the goal distributions' entropy bonus.
    #[config(default = 0.01)]
    pub entropy_weight: f32,
    #[config(default = "AdvantageScaling::BatchStd")]
    pub advantage_scaling: AdvantageScaling,
    /// Added to the batch's standard deviation of `J` before dividing by it.
    #[config(default = 1e-3)]
    pub advantage_std_floor: f32,
    /// A map's rollout key is `epoch × stride + index`: its seeded stream (start positions,
    /// sampled goals) is new each epoch and the same on a rerun.
    #[config(default = 10_000_000)]
    pub map_key_epoch_stride: u64,
    /// Centralized CNN: each training map is shifted by up to this many pixels in x and y
    /// (seeded per map and epoch, zero fill); 0 turns augmentation off.
    #[config(default = 0)]
    pub augment_shift: usize,
    /// Which epoch the model folder holds when the run ends (absent in the cards of models
    /// trained before it was a setting, all of which kept their last).
    #[config(default = "KeptEpoch::Last")]
    pub keep: KeptEpoch,
    /// Decay `d` of a moving average of the weights over optimizer steps,
    /// `ā ← d·ā + (1 − d)·w`: validation scores the average and the model folder keeps it.
    /// `None` scores and keeps the weights themselves.
    pub weight_average: Option<f64>,
}

impl TrainingConfig {
    /// Whether `w` can be [`Self::final_belief_weight`]: a share of the loss, in [0, 1].
    pub fn is_final_belief_weight(w: f32) -> bool {
        (0.0..=1.0).contains(&w)
    }

    /// Whether `d` can be [`Self::weight_average`]'s decay: in (0, 1), so that the average
    /// moves and is not the weights themselves.
    pub fn is_weight_average_decay(d: f64) -> bool {
        d > 0.0 && d < 1.0
    }

    /// Adam as every model so far trained with it: norm clip 5.
    pub fn default_optimizer() -> AdamConfig {
        AdamConfig::new().with_grad_clipping(Some(GradientClippingConfig::Norm(5.0)))
    }

    /// The learning rate of step `step` of `total` (cosine from `lr` to `lr_final`).
    pub fn lr_at(&self, step: usize, total: usize) -> f64 {
        match self.lr_final {
            None => self.lr,
            Some(end) => {
                let t = step as f64 / total.saturating_sub(1).max(1) as f64;
                end + (self.lr - end) * 0.5 * (1.0 + (std::f64::consts::PI * t.min(1.0)).cos())
            }
        }
    }

    /// The team sizes phase 2 trains on, `robots` when none are set.
    pub fn phase2_team_sizes(&self, robots: usize) -> Vec<usize> {
        if self.team_sizes.is_empty() {
            vec![robots]
        } else {
            self.team_sizes.clone()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cosine_runs_from_lr_to_lr_final() {
        let c = TrainingConfig::new().with_lr(1e-2).with_lr_final(Some(1e-4));
        assert!((c.lr_at(0, 101) - 1e-2).abs() < 1e-12);
        assert!((c.lr_at(100, 101) - 1e-4).abs() < 1e-12);
        assert!((c.lr_at(50, 101) - (1e-4 + (1e-2 - 1e-4) * 0.5)).abs() < 1e-12);
        assert_eq!(TrainingConfig::new().lr_at(7, 10), 1e-3);
    }
}
