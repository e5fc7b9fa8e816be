//! The integer counts an evaluation adds up, per (row, seed): robots right at T, teams
//! right, maps, robot-steps and the per-step curve. Counts add exactly, so a report summed
//! from shards run anywhere equals the one-process report.

use serde::{Deserialize, Serialize};

use crate::mission::{BatchOutcome, MissionMap, MissionSettings, argmax, team_belief};

/// Counts of one (model, settings) run over some maps; two runs over disjoint maps add up
/// to the run over both.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Tally {
    pub correct: usize,
    pub total: usize,
    pub team_correct: usize,
    pub maps: usize,
    /// correct/total after each step
    pub curve: Vec<(usize, usize)>,
    pub robot_steps: u64,
}

impl Tally {
    pub(super) fn empty(horizon: usize) -> Self {
        Tally {
            curve: vec![(0, 0); horizon],
            ..Default::default()
        }
    }

    /// Adds the counts of a run over other maps.
    pub fn add(&mut self, other: &Tally) {
        self.correct += other.correct;
        self.total += other.total;
        self.team_correct += other.team_correct;
        self.maps += other.maps;
        self.robot_steps += other.robot_steps;
        if self.curve.len() < other.curve.len() {
            self.curve.resize(other.curve.len(), (0, 0));
        }
        for (t, p) in self.curve.iter_mut().zip(&other.curve) {
            t.0 += p.0;
            t.1 += p.1;
        }
    }
}

impl Tally {
    /// Adds a batch's outcome: each active robot's final prediction, the team's, and the
    /// per-step counts `(correct, counted)` of the curve.
    pub(super) fn add_batch(&mut self, maps: &[MissionMap], out: &BatchOutcome, per_step: &[(usize, usize)], s: &MissionSettings) {
        for (k, v) in per_step.iter().enumerate() {
            self.curve[k].0 += v.0;
            self.curve[k].1 += v.1;
        }
        for (bi, map) in maps.iter().enumerate() {
            for (q, a) in out.final_beliefs[bi].iter().zip(&out.active[bi]) {
                if *a {
                    self.total += 1;
                    self.correct += (argmax(q) == map.label) as usize;
                }
            }
            self.team_correct += (argmax(&team_belief(&out.final_beliefs[bi], &out.active[bi])) == map.label) as usize;
            self.maps += 1;
        }
        self.robot_steps += (maps.len() * s.robots * s.horizon) as u64;
    }
}
