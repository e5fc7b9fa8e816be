//! One mission on one map — the batch loop with a batch of one, on all cores — and the
//! team's answer: the mean belief of the robots still in the mission.

use burn::prelude::Device;
use serde::{Deserialize, Serialize};

use super::{Exec, MissionMap, MissionSettings, Step, run_batch};
use crate::brain::{HostBrain, argmax};
use crate::world::{MapImage, SensedMap};

/// Mean belief of the active robots: the team's answer.
pub fn team_belief(beliefs: &[Vec<f32>], active: &[bool]) -> Vec<f32> {
    let classes = beliefs.iter().map(|b| b.len()).max().unwrap_or(0);
    let mut mean = vec![0.0; classes];
    let mut count = 0.0;
    for (q, _) in beliefs.iter().zip(active).filter(|(q, a)| **a && q.len() == classes) {
        for (m, v) in mean.iter_mut().zip(q) {
            *m += v;
        }
        count += 1.0;
    }
    if count > 0.0 {
        mean.iter_mut().for_each(|m| *m /= count);
    }
    mean
}

/// The outcome of one mission, as the CLI prints it and the API returns it. The truth is
/// unknown on a user's own map, and so then is everything measured against it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MissionResult {
    pub steps: usize,
    /// q(i, T) of every robot (empty for a removed robot).
    pub final_beliefs: Vec<Vec<f32>>,
    pub active: Vec<bool>,
    /// Each active robot's own prediction argmax q(i, T).
    pub predictions: Vec<Option<usize>>,
    pub team_belief: Vec<f32>,
    pub prediction: usize,
    pub truth: Option<usize>,
    pub correct: Option<bool>,
    /// Share of active robots whose own prediction is right.
    pub robot_accuracy: Option<f64>,
}

/// One mission on one map: the batch loop with a batch of one. `observer` sees each step
/// and may stop the mission by returning `false` (cancellation).
#[allow(clippy::too_many_arguments)]
pub fn run_one(
    brain: &HostBrain,
    goal_grid: [usize; 2],
    map: &MapImage,
    truth: Option<usize>,
    key: u64,
    s: &MissionSettings,
    device: &Device,
    observer: &mut dyn FnMut(&Step) -> bool,
) -> MissionResult {
    let sensed = SensedMap::new(map, s.view);
    let maps = [MissionMap {
        sensed: &sensed,
        label: truth.unwrap_or(0),
        key,
    }];
    let mut obs = |_: usize, step: &Step| observer(step);
    let out = run_batch(Exec::all_cores(brain), goal_grid, &maps, s, device, Some(&mut obs));
    let beliefs = out.final_beliefs.into_iter().next().unwrap_or_default();
    let active = out.active.into_iter().next().unwrap_or_default();
    let predictions: Vec<Option<usize>> = beliefs
        .iter()
        .zip(&active)
        .map(|(q, a)| (*a && !q.is_empty()).then(|| argmax(q)))
        .collect();
    let live = predictions.iter().flatten().count();
    let team = team_belief(&beliefs, &active);
    let prediction = argmax(&team);
    MissionResult {
        steps: out.steps,
        final_beliefs: beliefs,
        predictions: predictions.clone(),
        active,
        prediction,
        truth,
        correct: truth.map(|t| prediction == t && !team.is_empty()),
        team_belief: team,
        robot_accuracy: truth.map(|t| predictions.iter().flatten().filter(|p| **p == t).count() as f64 / live.max(1) as f64),
    }
}
