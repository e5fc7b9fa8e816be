//! Algorithm 2 of the paper, written once: a batch of maps, `robots` robots on each, `horizon`
//! steps. Each step every robot observes (V, G1), updates its memory (F), hears the
//! neighbours of its star after the δ cap — less the messages its links lose — and fuses them
//! (Algorithm 1), forms a belief (C),
//! picks a goal (G2) and moves toward it. The loop yields one [`Step`] per map per time step
//! to an observer — recording, live streaming, evaluation and persistence all consume that
//! stream and none reaches back in — and, when training, keeps the tensors the losses need.
//!
//! Every network runs once per step over all `maps × robots` rows; `H_k` once per star degree.
//! Each map has its own random stream, seeded by (`seed`, the map's key), so a mission's
//! outcome does not depend on which batch it ran in.

use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::ops::Range;

mod hearing;
mod one;
mod settings;

pub use crate::brain::{Exec, argmax};
use crate::brain::{Mind, Thoughts, TrainTensors};
use crate::world::{Links, crop_into, move_toward, start_positions, valid_box};
use hearing::{Radio, listen};
pub use one::{MissionResult, run_one, team_belief};
pub use settings::{Comm, MissionMap, MissionSettings, Policy, Removal};

/// What a mission looked like at one time step, on one map.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Step {
    pub t: usize,
    /// Centre of each robot's view when it observed at `t`, pixels.
    pub positions: Vec<[f32; 2]>,
    /// False once a robot was removed.
    pub active: Vec<bool>,
    /// Side of the square view (footprint), pixels.
    pub view: usize,
    /// Links after the δ cap, `[from, to]`: `to` listens to `from`.
    pub links: Vec<[usize; 2]>,
    /// Each robot's star: the robots it listens to whose message arrived.
    pub stars: Vec<Vec<usize>>,
    /// Links whose message was lost this step, `[from, to]` (none when links are perfect).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub dropped: Vec<[usize; 2]>,
    /// The goal each robot heads to after `t`, pixels.
    pub goals: Vec<[f32; 2]>,
    /// q(i, t) for each robot.
    pub beliefs: Vec<Vec<f32>>,
}

/// What the loop returns for the whole batch.
pub struct BatchOutcome {
    /// Final beliefs q(i, T), `[maps][robots][classes]`.
    pub final_beliefs: Vec<Vec<Vec<f32>>>,
    /// Which robots were still in the mission at the end, `[maps][robots]`.
    pub active: Vec<Vec<bool>>,
    /// Steps run (less than the horizon if the observer stopped the mission).
    pub steps: usize,
    /// Star degree of each active robot at each step, counted 0..=δ.
    pub degree_histogram: Vec<u64>,
    /// Present when the loop ran in training mode.
    pub train: Option<TrainTensors>,
}

/// Observer of the step stream: `(map index in the batch, step)`; return `false` to stop.
pub type Observer<'o> = &'o mut dyn FnMut(usize, &Step) -> bool;

fn goal_of_cell(cell: usize, grid: [usize; 2], bounds: (f32, f32, f32, f32)) -> [f32; 2] {
    let (cx, cy) = (cell % grid[0], cell / grid[0]);
    [
        bounds.0 + (cx as f32 + 0.5) * (bounds.2 - bounds.0) / grid[0] as f32,
        bounds.1 + (cy as f32 + 0.5) * (bounds.3 - bounds.1) / grid[1] as f32,
    ]
}

/// Runs the missions of a batch: [`Exec::Train`] keeps the tensors for the losses,
/// [`Exec::Infer`] may split each step's rows over threads.
pub fn run_batch(
    exec: Exec,
    goal_grid: [usize; 2],
    maps: &[MissionMap],
    s: &MissionSettings,
    device: &Device,
    observer: Option<Observer>,
) -> BatchOutcome {
    run_batch_until(exec, goal_grid, maps, s, device, observer, &|| false)
}

/// Where the robots of a batch are and what their world has drawn so far.
struct Team {
    /// One random stream a map, seeded by (`seed`, the map's key).
    rngs: Vec<ChaCha8Rng>,
    /// The links' stream of each map ([`crate::world::Links::stream`]).
    link_rngs: Vec<ChaCha8Rng>,
    /// Each map's box of valid view centres.
    bounds: Vec<(f32, f32, f32, f32)>,
    pos: Vec<Vec<[f32; 2]>>,
    active: Vec<Vec<bool>>,
    /// Star degrees heard, counted 0..=δ.
    hist: Vec<u64>,
}

impl Team {
    fn start(maps: &[MissionMap], s: &MissionSettings) -> Team {
        let map_seeds: Vec<u64> = maps.iter().map(|m| crate::mix_seed(s.seed, m.key)).collect();
        let mut rngs: Vec<ChaCha8Rng> = map_seeds.iter().map(|&seed| ChaCha8Rng::seed_from_u64(seed)).collect();
        let link_rngs = map_seeds.iter().map(|&seed| Links::stream(seed)).collect();
        let bounds = maps
            .iter()
            .map(|m| valid_box(m.sensed.width, m.sensed.height, s.view.size))
            .collect();
        let pos = maps
            .iter()
            .zip(rngs.iter_mut())
            .map(|(m, rng)| start_positions(s.robots, m.sensed.width, m.sensed.height, s.view.size, rng))
            .collect();
        Team {
            rngs,
            link_rngs,
            bounds,
            pos,
            active: vec![vec![true; s.robots]; maps.len()],
            hist: vec![0u64; s.delta + 1],
        }
    }

    /// The removals due at step `t`: each takes robots at random (one always stays).
    fn remove_robots(&mut self, s: &MissionSettings, t: usize) {
        for r in s.removals.iter().filter(|r| r.step == t) {
            for (bi, rng) in self.rngs.iter_mut().enumerate() {
                let mut alive: Vec<usize> = (0..s.robots).filter(|&i| self.active[bi][i]).collect();
                for _ in 0..r.count.min(alive.len().saturating_sub(1)) {
                    let k = rng.gen_range(0..alive.len());
                    self.active[bi][alive.swap_remove(k)] = false;
                }
            }
        }
    }

    /// O(i,t) and l(i,t) of every row, as `[view pixels; position in [-1, 1]²]` rows.
    fn observe_into(&self, maps: &[MissionMap], s: &MissionSettings, patch: usize, obs: &mut [f32]) {
        let stride = patch + 2;
        for (bi, map) in maps.iter().enumerate() {
            let (bx0, by0, bx1, by1) = self.bounds[bi];
            for (i, p) in self.pos[bi].iter().enumerate() {
                let row = &mut obs[(bi * s.robots + i) * stride..(bi * s.robots + i + 1) * stride];
                crop_into(map.sensed, *p, s.view, &mut row[..patch]);
                row[patch] = 2.0 * (p[0] - bx0) / (bx1 - bx0).max(1.0) - 1.0;
                row[patch + 1] = 2.0 * (p[1] - by0) / (by1 - by0).max(1.0) - 1.0;
            }
        }
    }
}

/// Each row's goal cell: G2's most likely or sampled from its distribution (`probs`), or
/// uniform when the policy is random (`probs` is `None`).
fn choose_goals(probs: Option<&[f32]>, policy: Policy, rows: usize, n: usize, cells: usize, rngs: &mut [ChaCha8Rng]) -> Vec<usize> {
    let Some(probs) = probs else {
        return (0..rows).map(|r| rngs[r / n].gen_range(0..cells)).collect();
    };
    (0..rows)
        .map(|r| {
            let p = &probs[r * cells..(r + 1) * cells];
            if policy == Policy::Greedy {
                p.iter().enumerate().fold(0, |best, (k, v)| if *v > p[best] { k } else { best })
            } else {
                let mut u: f32 = rngs[r / n].r#gen();
                p.iter()
                    .position(|v| {
                        u -= v;
                        u <= 0.0
                    })
                    .unwrap_or(cells - 1)
            }
        })
        .collect()
}

/// The step of map `bi` as its observers see it.
fn step_of(t: usize, bi: usize, team: &Team, s: &MissionSettings, thoughts: &Thoughts, goals: &[[f32; 2]], classes: usize) -> Step {
    let n = s.robots;
    let stars = &thoughts.stars[bi];
    Step {
        t,
        positions: team.pos[bi].clone(),
        active: team.active[bi].clone(),
        view: s.view.size,
        links: stars
            .iter()
            .enumerate()
            .flat_map(|(to, leaves)| leaves.iter().map(move |&from| [from, to]))
            .collect(),
        stars: stars.clone(),
        dropped: thoughts.dropped.get(bi).map_or_else(Vec::new, |lost| {
            lost.iter()
                .enumerate()
                .flat_map(|(to, from)| from.iter().map(move |&from| [from, to]))
                .collect()
        }),
        goals: goals.to_vec(),
        beliefs: (0..n)
            .map(|i| {
                thoughts
                    .beliefs
                    .as_ref()
                    .map(|q| q[(bi * n + i) * classes..(bi * n + i + 1) * classes].to_vec())
                    .unwrap_or_default()
            })
            .collect(),
    }
}

/// [`run_batch`] that also ends before any step at which `stop()` is true (an evaluation
/// being cancelled: its outcome is then incomplete and thrown away).
#[allow(clippy::too_many_arguments)]
pub fn run_batch_until(
    exec: Exec,
    goal_grid: [usize; 2],
    maps: &[MissionMap],
    s: &MissionSettings,
    device: &Device,
    observer: Option<Observer>,
    stop: &dyn Fn() -> bool,
) -> BatchOutcome {
    let rows = maps.len() * s.robots;
    exec.with_mind(rows, device, |mind| run_steps(mind, goal_grid, maps, s, observer, stop))
}

/// The steps of [`run_batch_until`]: sense, think, choose goals, report, move.
fn run_steps(
    mind: &mut dyn Mind,
    goal_grid: [usize; 2],
    maps: &[MissionMap],
    s: &MissionSettings,
    mut observer: Option<Observer>,
    stop: &dyn Fn() -> bool,
) -> BatchOutcome {
    let (b, n) = (maps.len(), s.robots);
    let rows = b * n;
    let e = s.view.encoder_size;
    let ch = maps.first().map(|m| m.sensed.image.channels).unwrap_or(1);
    let (view_shape, patch) = ([ch, e, e], ch * e * e);
    let cells = goal_grid[0] * goal_grid[1];
    let policy = s.policy.resolved();
    let mut team = Team::start(maps, s);
    let (classes, slots) = (mind.classes(), mind.complete_slots());
    let mut obs = vec![0.0f32; rows * (patch + 2)];
    let mut final_beliefs = vec![vec![Vec::new(); n]; b];
    let mut steps_run = 0;

    for t in 0..s.horizon {
        if stop() {
            break;
        }
        team.remove_robots(s, t);
        team.observe_into(maps, s, patch, &mut obs);
        // Beliefs every step when someone watches or learns from them, else only at T; goals
        // unless this is the last step and nobody sees where the robots would head.
        let last = t + 1 == s.horizon;
        let watched = observer.is_some();
        let want_beliefs = last || watched || mind.learning();
        let move_on = !last || watched;
        let Team {
            pos,
            active,
            rngs,
            link_rngs,
            hist,
            ..
        } = &mut team;
        let mut heard = |parts: &[Range<usize>]| {
            let radio = Radio {
                t,
                pos,
                active,
                rngs,
                link_rngs,
                hist,
            };
            listen(slots, s, radio, parts, watched)
        };
        let thoughts = mind.think(&obs, view_shape, &mut heard, want_beliefs, move_on && policy != Policy::Random);
        let chosen = if move_on {
            choose_goals(thoughts.probs.as_deref(), policy, rows, n, cells, &mut team.rngs)
        } else {
            vec![0; rows]
        };
        if !last {
            mind.chose(&chosen);
        }
        let goals: Vec<[f32; 2]> = (0..rows).map(|r| goal_of_cell(chosen[r], goal_grid, team.bounds[r / n])).collect();
        steps_run = t + 1;
        let step = StepDone {
            t,
            thoughts: &thoughts,
            goals: &goals,
            classes,
            last,
            move_on,
        };
        if !report_and_move(&step, &mut team, s, &mut observer, &mut final_beliefs) {
            break;
        }
        mind.recycle(thoughts);
    }
    BatchOutcome {
        final_beliefs,
        active: team.active,
        steps: steps_run,
        degree_histogram: team.hist,
        train: mind.train_tensors(),
    }
}

/// A step the networks have thought through and the goals chosen from it.
struct StepDone<'a> {
    t: usize,
    thoughts: &'a Thoughts,
    /// Every row's goal, pixels.
    goals: &'a [[f32; 2]],
    classes: usize,
    last: bool,
    /// Whether the robots move after this step.
    move_on: bool,
}

/// Hands each map's step to the observer and moves its robots toward their goals; keeps the
/// final beliefs at T. False when the observer stopped the mission: every map's final
/// beliefs are then this step's.
fn report_and_move(
    step: &StepDone,
    team: &mut Team,
    s: &MissionSettings,
    observer: &mut Option<Observer>,
    final_beliefs: &mut [Vec<Vec<f32>>],
) -> bool {
    let n = s.robots;
    let (beliefs, classes) = (&step.thoughts.beliefs, step.classes);
    for bi in 0..final_beliefs.len() {
        let goals = &step.goals[bi * n..(bi + 1) * n];
        if let Some(obs) = observer.as_mut()
            && !obs(bi, &step_of(step.t, bi, team, s, step.thoughts, goals, classes))
        {
            if let Some(q) = beliefs {
                fill_final(final_beliefs, q, n, classes);
            }
            return false;
        }
        if let (true, Some(q)) = (step.last, beliefs) {
            for (i, belief) in final_beliefs[bi].iter_mut().enumerate() {
                *belief = q[(bi * n + i) * classes..(bi * n + i + 1) * classes].to_vec();
            }
        }
        if step.move_on {
            let bounds = team.bounds[bi];
            for ((p, goal), _) in team.pos[bi].iter_mut().zip(goals).zip(&team.active[bi]).filter(|(_, a)| **a) {
                *p = move_toward(*p, *goal, s.speed, bounds);
            }
        }
    }
    true
}

fn fill_final(out: &mut [Vec<Vec<f32>>], q: &[f32], n: usize, classes: usize) {
    for (bi, robots) in out.iter_mut().enumerate() {
        for (i, belief) in robots.iter_mut().enumerate() {
            *belief = q[(bi * n + i) * classes..(bi * n + i + 1) * classes].to_vec();
        }
    }
}
