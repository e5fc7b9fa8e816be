//! Algorithm 2 of the paper, written once: a batch of maps, `robots` robots on each, `horizon`
//! steps. Each step every robot observes (V, G1), updates its memory (F), hears the
//! neighbours of its star after the δ cap and fuses them (Algorithm 1), forms a belief (C),
//! picks a goal (G2) and moves toward it. The loop yields one [`Step`] per map per time step
//! to an observer — recording, live streaming, evaluation and persistence all consume that
//! stream and none reaches back in — and, when training, keeps the tensors the losses need.
//!
//! Every network runs once per step over all `maps × robots` rows; `H_k` once per star degree.
//! Each map has its own random stream, seeded by (`seed`, the map's key), so a mission's
//! outcome does not depend on which batch it ran in.

use burn::prelude::*;
use burn::tensor::activation::{log_softmax, softmax};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::ops::Range;

use crate::brain::{Brain, DegreeGroup, FusionKind, HostBrain, LoadedModel, Scratch};
use crate::crew::{Crew, with_crew};
use crate::world::{
    CommGraph, CompleteHearing, MapImage, SensedMap, ViewSpec, complete_slots, complete_width, crop_into, move_toward, start_positions,
    valid_box,
};

/// How robots choose their goals.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Policy {
    /// G2's most likely goal cell.
    Greedy,
    /// A uniformly random goal cell each step (the paper's "random actions" baseline).
    Random,
    /// A goal cell sampled from G2's distribution with the map's seeded stream, as in training.
    Sample,
    /// The policy missions and evaluations use by default (see [`Policy::LEARNED`]).
    Learned,
}

impl Policy {
    /// What `learned` means: sampling, as trained. Chosen on the 5,000 held-out validation
    /// maps of the training split (docs/reports/validation-policy-*.json): sampled goals gave
    /// 90.6 / 97.8 / 98.2 % for 1 / 5 / 10 robots, greedy ones 74.0 / 78.3 / 78.6 % — a greedy
    /// robot keeps choosing the same cell and re-observes one patch.
    pub const LEARNED: Policy = Policy::Sample;

    fn resolved(self) -> Policy {
        if self == Policy::Learned { Self::LEARNED } else { self }
    }
}

impl std::str::FromStr for Policy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "learned" => Ok(Policy::Learned),
            "greedy" => Ok(Policy::Greedy),
            "sample" => Ok(Policy::Sample),
            "random" => Ok(Policy::Random),
            other => Err(format!("'{other}' is not learned, greedy, sample or random")),
        }
    }
}

/// Who hears whom.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Comm {
    /// No communication (training phase 1, or a lone robot).
    Off,
    /// In-range neighbours, δ cap, star processors (the paper's method).
    Star,
    /// Complete-⟨N⟩ baseline: every other robot heard, any range, folded onto the N−1
    /// slots (the paper's complete graph).
    Complete,
    /// Complete-⟨N⟩ baseline hearing only the first N−1 other robots, any range.
    #[serde(rename = "complete_first")]
    CompleteFirst,
}

impl Comm {
    /// How a model with this fusion communicates once communication is on.
    pub fn fused(fusion: FusionKind) -> Comm {
        match fusion {
            FusionKind::Star => Comm::Star,
            FusionKind::Complete => Comm::Complete,
        }
    }

    /// How a team model communicates in missions and evaluations (star for a card
    /// without a team brain).
    pub fn of_model(model: &LoadedModel) -> Comm {
        model.card.brain.as_ref().map_or(Comm::Star, |b| Comm::fused(b.fusion))
    }

    /// Whom a Complete-⟨N⟩ robot hears; `None` for the other kinds.
    pub fn complete_hearing(self) -> Option<CompleteHearing> {
        match self {
            Comm::Complete => Some(CompleteHearing::AllOthers),
            Comm::CompleteFirst => Some(CompleteHearing::FirstSlots),
            Comm::Off | Comm::Star => None,
        }
    }
}

/// `count` robots, chosen at random, leave the mission at the start of step `step`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Removal {
    pub step: usize,
    pub count: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MissionSettings {
    pub robots: usize,
    pub horizon: usize,
    pub delta: usize,
    pub range: f32,
    pub speed: f32,
    pub view: ViewSpec,
    pub policy: Policy,
    pub comm: Comm,
    pub removals: Vec<Removal>,
    pub seed: u64,
}

/// One map of a batch: the map as the cameras sample it, its true label, and the key of its
/// random stream.
#[derive(Clone, Copy)]
pub struct MissionMap<'a> {
    pub sensed: &'a SensedMap,
    pub label: usize,
    pub key: u64,
}

impl<'a> MissionMap<'a> {
    /// A batch of `(sensed map, label)` pairs, each keyed by its position in `maps` (its
    /// dataset index when `maps` starts at the split's first map).
    pub fn keyed_by_index(maps: &'a [(SensedMap, usize)]) -> Vec<MissionMap<'a>> {
        maps.iter()
            .enumerate()
            .map(|(k, (sensed, label))| MissionMap {
                sensed,
                label: *label,
                key: k as u64,
            })
            .collect()
    }
}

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
    /// Each robot's star: the robots it listens to.
    pub stars: Vec<Vec<usize>>,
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

/// The tensors training needs, one entry per step.
pub struct TrainTensors {
    /// `[rows, classes]` class logits at each step.
    pub class_logits: Vec<Tensor<2>>,
    /// `[rows]` log π(goal) of the chosen goal at each step that moved the robots.
    pub log_probs: Vec<Tensor<1>>,
    /// `[rows]` entropy of G2's distribution at those steps.
    pub entropies: Vec<Tensor<1>>,
}

/// Observer of the step stream: `(map index in the batch, step)`; return `false` to stop.
pub type Observer<'o> = &'o mut dyn FnMut(usize, &Step) -> bool;

/// How [`run_batch`] runs, and with which networks.
#[derive(Clone, Copy)]
pub enum Exec<'a> {
    /// Keep the tensors the losses need (the brain must be on an autodiff device).
    Train(&'a Brain),
    /// Inference on host buffers ([`HostBrain`]), each step's rows split over up to
    /// `threads` threads (never fewer than [`Exec::MIN_ROWS_PER_THREAD`] rows each). Every
    /// row's arithmetic is the same whatever the split, so the results are too.
    Infer { brain: &'a HostBrain, threads: usize },
}

impl<'a> Exec<'a> {
    /// Below this a thread costs more than its rows.
    pub const MIN_ROWS_PER_THREAD: usize = 32;

    /// Inference on the calling thread: the evaluation runs one batch per core itself.
    pub fn infer(brain: &'a HostBrain) -> Exec<'a> {
        Exec::Infer { brain, threads: 1 }
    }

    /// One mission on all cores (the server, the CLI).
    pub fn all_cores(brain: &'a HostBrain) -> Exec<'a> {
        Exec::Infer {
            brain,
            threads: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        }
    }

    /// Consecutive row ranges, one a thread.
    fn parts(self, rows: usize) -> Vec<Range<usize>> {
        let threads = match self {
            Exec::Train(_) => 1,
            Exec::Infer { threads, .. } => threads.min(rows / Self::MIN_ROWS_PER_THREAD).max(1),
        };
        let per = rows.div_ceil(threads).max(1);
        (0..threads).map(|k| (k * per).min(rows)..((k + 1) * per).min(rows)).collect()
    }
}

/// Who each robot of a part of the rows hears this step.
enum Hearing {
    Off,
    Star(Vec<DegreeGroup>),
    /// A whole number of folds of the slots a row, neighbour rows, `-1` empty.
    Complete(Vec<i64>),
}

/// Who hears whom this step (Algorithm 1's capped graph and stars, or the Complete-⟨N⟩
/// slots), for each part of the rows; also the degree tally, and each robot's star when
/// `watched` (only an observer reads them; else they are left empty).
#[allow(clippy::type_complexity, clippy::too_many_arguments)]
fn listen(
    complete_fold: Option<usize>,
    s: &MissionSettings,
    pos: &[Vec<[f32; 2]>],
    active: &[Vec<bool>],
    rngs: &mut [ChaCha8Rng],
    hist: &mut [u64],
    parts: &[Range<usize>],
    watched: bool,
) -> (Vec<Hearing>, Vec<Vec<Vec<usize>>>) {
    let (b, n) = (pos.len(), s.robots);
    let rows = b * n;
    let part_of = |row: usize| parts.iter().position(|p| p.contains(&row)).unwrap_or(0);
    let mut star_lists: Vec<Vec<Vec<usize>>> = if watched { vec![vec![Vec::new(); n]; b] } else { Vec::new() };
    // a lone robot's star has no leaves and draws nothing from its random stream: it hears
    // nobody, and no graph need be built
    let comm = if n == 1 && s.comm == Comm::Star { Comm::Off } else { s.comm };
    let hearings: Vec<Hearing> = match comm {
        Comm::Off => {
            hist[0] += active.iter().flatten().filter(|a| **a).count() as u64;
            parts.iter().map(|_| Hearing::Off).collect()
        }
        Comm::Star => {
            let mut groups: Vec<Vec<DegreeGroup>> = parts
                .iter()
                .map(|_| {
                    (1..=s.delta)
                        .map(|degree| DegreeGroup {
                            degree,
                            rows: Vec::new(),
                            neighbours: Vec::new(),
                        })
                        .collect()
                })
                .collect();
            for bi in 0..b {
                let graph = CommGraph::within_range(&pos[bi], &active[bi], s.range);
                for star in graph.stars(s.delta, &mut rngs[bi]) {
                    if active[bi][star.center] {
                        hist[star.degree().min(s.delta)] += 1;
                    }
                    let k = star.degree();
                    if k > 0 {
                        let row = bi * n + star.center;
                        let g = &mut groups[part_of(row)][k - 1];
                        g.rows.push(row as i64);
                        g.neighbours.extend(star.leaves.iter().map(|&j| (bi * n + j) as i64));
                    }
                    if watched {
                        star_lists[bi][star.center] = star.leaves;
                    }
                }
            }
            groups
                .into_iter()
                .map(|mut g| {
                    g.retain(|g| !g.rows.is_empty());
                    Hearing::Star(g)
                })
                .collect()
        }
        Comm::Complete | Comm::CompleteFirst => {
            let slots_a_fold = complete_fold.expect("Comm::Complete needs a Complete-⟨N⟩ model");
            let hearing = s.comm.complete_hearing().expect("a complete kind");
            let per_row = complete_width(n, slots_a_fold, hearing);
            let mut slots = Vec::with_capacity(rows * per_row);
            for bi in 0..b {
                for (i, list) in complete_slots(&active[bi], slots_a_fold, per_row, hearing).into_iter().enumerate() {
                    hist[list.iter().flatten().count().min(s.delta)] += 1;
                    if watched {
                        star_lists[bi][i] = list.iter().flatten().copied().collect();
                    }
                    slots.extend(list.iter().map(|j| j.map(|j| (bi * n + j) as i64).unwrap_or(-1)));
                }
            }
            parts
                .iter()
                .map(|p| Hearing::Complete(slots[p.start * per_row..p.end * per_row].to_vec()))
                .collect()
        }
    };
    (hearings, star_lists)
}

fn goal_of_cell(cell: usize, grid: [usize; 2], bounds: (f32, f32, f32, f32)) -> [f32; 2] {
    let (cx, cy) = (cell % grid[0], cell / grid[0]);
    [
        bounds.0 + (cx as f32 + 0.5) * (bounds.2 - bounds.0) / grid[0] as f32,
        bounds.1 + (cy as f32 + 0.5) * (bounds.3 - bounds.1) / grid[1] as f32,
    ]
}

fn to_vec(t: Tensor<2>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 tensor")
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
    /// Each map's box of valid view centres.
    bounds: Vec<(f32, f32, f32, f32)>,
    pos: Vec<Vec<[f32; 2]>>,
    active: Vec<Vec<bool>>,
    /// Star degrees heard, counted 0..=δ.
    hist: Vec<u64>,
}

impl Team {
    fn start(maps: &[MissionMap], s: &MissionSettings) -> Team {
        let mut rngs: Vec<ChaCha8Rng> = maps
            .iter()
            .map(|m| ChaCha8Rng::seed_from_u64(crate::mix_seed(s.seed, m.key)))
            .collect();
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

/// What the networks made of one step, host rows end to end: q(i,t) `[rows, classes]`
/// and G2's goal distribution `[rows, cells]`, each when asked for.
struct Thoughts {
    beliefs: Option<Vec<f32>>,
    probs: Option<Vec<f32>>,
    /// Each robot's star, `[maps][robots]`.
    stars: Vec<Vec<Vec<usize>>>,
}

/// The networks and the state they carry between steps (one a batch, so the variants'
/// sizes do not matter).
#[allow(clippy::large_enum_variant)]
enum Mind<'a> {
    Learning {
        brain: &'a Brain,
        device: &'a Device,
        /// (m, w) after the last step.
        memory: Option<(Tensor<2>, Tensor<2>)>,
        /// log π of the last step's goals, until they are chosen.
        logp: Option<Tensor<2>>,
        tensors: TrainTensors,
    },
    Inferring(HostMind<'a>),
}

/// [`Mind::Inferring`]: the host networks, (m, w) after the last step, and where a step's
/// parts of rows run.
struct HostMind<'a> {
    brain: &'a HostBrain,
    /// Each step's parts of rows, one a thread ([`Exec::parts`]).
    parts: Vec<Range<usize>>,
    /// The threads a step's parts of rows run on.
    crew: &'a Crew,
    /// (m, w) after the last step, `None` before the first (the zero memory).
    memory: Option<(Vec<f32>, Vec<f32>)>,
    /// The buffers of each part's steps (the part's thread takes and gives back).
    scratch: Vec<Scratch>,
}

impl<'a> Mind<'a> {
    fn new(exec: Exec<'a>, rows: usize, device: &'a Device, crew: &'a Crew) -> Mind<'a> {
        match exec {
            Exec::Train(brain) => Mind::Learning {
                brain,
                device,
                memory: None,
                logp: None,
                tensors: TrainTensors {
                    class_logits: Vec::new(),
                    log_probs: Vec::new(),
                    entropies: Vec::new(),
                },
            },
            Exec::Infer { brain, .. } => {
                let parts = exec.parts(rows);
                Mind::Inferring(HostMind {
                    brain,
                    scratch: (0..parts.len().max(2)).map(|_| Scratch::default()).collect(),
                    parts,
                    crew,
                    memory: None,
                })
            }
        }
    }

    fn learning(&self) -> bool {
        matches!(self, Mind::Learning { .. })
    }

    fn classes(&self) -> usize {
        match self {
            Mind::Learning { brain, .. } => brain.classifier.fc2.weight.dims()[1],
            Mind::Inferring(host) => host.brain.classes,
        }
    }

    fn complete_slots(&self) -> Option<usize> {
        match self {
            Mind::Learning { brain, .. } => brain.complete.as_ref().map(|c| c.slots),
            Mind::Inferring(host) => host.brain.complete.as_ref().map(|c| c.slots),
        }
    }

    /// One step of the networks: observe (eqs. 2–4) while `listen` builds who hears whom
    /// (it needs the positions only), fuse (Algorithm 1), then C and G2 as asked.
    fn think(
        &mut self,
        obs: &[f32],
        view_shape: [usize; 3],
        listen: impl FnOnce(&[Range<usize>]) -> (Vec<Hearing>, Vec<Vec<Vec<usize>>>) + Send,
        want_beliefs: bool,
        want_goals: bool,
    ) -> Thoughts {
        match self {
            Mind::Learning {
                brain,
                device,
                memory,
                logp,
                tensors,
            } => {
                let rows = obs.len() / (view_shape.iter().product::<usize>() + 2);
                let (view_t, loc_t) = observation_tensors(obs, view_shape, rows, device);
                let (m_obs, w_obs) = brain.observe(view_t, loc_t, memory.take());
                let (mut hearings, stars) = listen(std::slice::from_ref(&(0..rows)));
                let m_hat = match hearings.pop().expect("one part") {
                    Hearing::Off => m_obs,
                    Hearing::Star(groups) => brain.stars.fuse(m_obs, w_obs.clone(), &groups),
                    Hearing::Complete(slots) => {
                        let fusion = brain.complete.as_ref().expect("Comm::Complete needs a Complete-⟨N⟩ model");
                        fusion.fuse(m_obs, w_obs.clone(), &slots)
                    }
                };
                let class_logits = brain.class_logits(m_hat.clone()); // [rows, classes]
                let beliefs = want_beliefs.then(|| to_vec(softmax(class_logits.clone().detach(), 1)));
                tensors.class_logits.push(class_logits);
                *logp = want_goals.then(|| log_softmax(brain.goal_logits(m_hat.clone()), 1)); // [rows, cells]
                let probs = logp.as_ref().map(|l| to_vec(l.clone().detach().exp()));
                *memory = Some((m_hat, w_obs));
                Thoughts { beliefs, probs, stars }
            }
            Mind::Inferring(host) => host.think(obs, view_shape, listen, want_beliefs, want_goals),
        }
    }

    /// Training keeps log π of the chosen goals and G2's entropy at each step that moves
    /// the robots.
    fn chose(&mut self, chosen: &[usize]) {
        if let Mind::Learning { device, logp, tensors, .. } = self
            && let Some(logp) = logp.take()
        {
            let rows = chosen.len();
            let idx: Vec<i64> = chosen.iter().map(|&c| c as i64).collect();
            let idx = Tensor::<2, Int>::from_data(TensorData::new(idx, [rows, 1]), *device);
            tensors.log_probs.push(logp.clone().gather(1, idx).reshape([rows]));
            let ent: Tensor<1> = (logp.clone().exp() * logp).sum_dim(1).neg().reshape([rows]);
            tensors.entropies.push(ent);
        }
    }

    fn into_train(self) -> Option<TrainTensors> {
        match self {
            Mind::Learning { tensors, .. } => Some(tensors),
            Mind::Inferring(_) => None,
        }
    }

    /// A step's thoughts are done with: their buffers serve the next step.
    fn recycle(&mut self, thoughts: Thoughts) {
        if let Mind::Inferring(host) = self {
            host.scratch[0].give_all(thoughts.beliefs.into_iter().chain(thoughts.probs));
        }
    }
}

impl HostMind<'_> {
    /// [`Mind::think`] on host buffers: observe on the parts' threads (and who hears whom
    /// beside it), then each part's fusion and heads on its thread.
    fn think(
        &mut self,
        obs: &[f32],
        view_shape: [usize; 3],
        listen: impl FnOnce(&[Range<usize>]) -> (Vec<Hearing>, Vec<Vec<Vec<usize>>>) + Send,
        want_beliefs: bool,
        want_goals: bool,
    ) -> Thoughts {
        let HostMind {
            brain,
            parts,
            crew,
            memory,
            scratch,
        } = self;
        let brain: &HostBrain = brain;
        let rows = parts.last().map_or(0, |part| part.end); // the parts cover 0..rows
        let stride = obs.len() / rows.max(1);
        let hidden = brain.hidden;
        let observe = |part: Range<usize>, scratch: &mut Scratch| {
            let (o, n) = (&obs[part.start * stride..part.end * stride], part.len());
            let state = part.start * hidden..part.end * hidden;
            let memory = memory.as_ref().map(|(m, w)| (&m[state.clone()], &w[state]));
            brain.observe(o, view_shape, n, memory, scratch)
        };
        // Eqs. 2–4 are row by row: two thirds of the rows are observed here, the rest on a
        // crew member, which then builds who hears whom (it needs the positions only), so
        // that both end together (an 80-robot mission, three interleaved runs: 6.7–6.8 ms
        // against 7.2 with half here; building the graph first and then splitting observe
        // was slower still)
        let ((m_obs, w_obs), (hearings, stars)) = if parts.len() > 1 {
            let here = rows * 2 / 3;
            let [first, second, ..] = &mut scratch[..] else {
                unreachable!("two scratches a split step")
            };
            let ((m0, w0), ((m1, w1), heard)) = crew.alongside(|| observe(0..here, first), || (observe(here..rows, second), listen(parts)));
            let joined = (joined(first, &m0, &m1), joined(first, &w0, &w1));
            first.give_all([m0, w0]);
            second.give_all([m1, w1]);
            (joined, heard)
        } else {
            (observe(0..rows, &mut scratch[0]), listen(parts))
        };
        let think = |((part, hearing), scratch): ((Range<usize>, Hearing), &mut Scratch)| {
            let m_hat = match hearing {
                Hearing::Off => joined(scratch, &m_obs[part.start * hidden..part.end * hidden], &[]),
                Hearing::Star(groups) => brain.fuse_star_rows(&m_obs, &w_obs, &groups, part.clone(), scratch),
                Hearing::Complete(slots) => brain.fuse_complete_rows(&m_obs, &w_obs, &slots, part.clone(), scratch),
            };
            let q = want_beliefs.then(|| brain.beliefs(&m_hat, part.len(), scratch));
            let p = want_goals.then(|| brain.goal_probs(&m_hat, part.len(), scratch));
            (m_hat, q, p)
        };
        let items = parts.iter().cloned().zip(hearings).zip(scratch.iter_mut()).collect();
        let thought: Vec<_> = crew.each(items, think);
        let (m_hat, beliefs, probs) = gathered(thought, scratch, rows * hidden, want_beliefs, want_goals);
        let main = &mut scratch[0];
        if let Some((m, w)) = memory.replace((m_hat, w_obs)) {
            main.give_all([m, w]);
        }
        main.give(m_obs);
        Thoughts { beliefs, probs, stars }
    }
}

/// `a` then `b` in one buffer taken from `scratch`.
fn joined(scratch: &mut Scratch, a: &[f32], b: &[f32]) -> Vec<f32> {
    let mut out = scratch.empty(a.len() + b.len());
    out.extend_from_slice(a);
    out.extend_from_slice(b);
    out
}

/// The parts' (m̂, q, π) of a step, each concatenated in row order into a buffer of the first
/// scratch (one part's are the step's as they are); the parts' own buffers go back to the
/// scratch of their part.
#[allow(clippy::type_complexity)]
fn gathered(
    mut thought: Vec<(Vec<f32>, Option<Vec<f32>>, Option<Vec<f32>>)>,
    scratch: &mut [Scratch],
    len: usize,
    want_beliefs: bool,
    want_goals: bool,
) -> (Vec<f32>, Option<Vec<f32>>, Option<Vec<f32>>) {
    if thought.len() == 1 {
        return thought.pop().expect("one part");
    }
    let total = |of: fn(&(Vec<f32>, Option<Vec<f32>>, Option<Vec<f32>>)) -> usize| thought.iter().map(of).sum::<usize>();
    let (q_len, p_len) = (
        total(|t| t.1.as_ref().map_or(0, Vec::len)),
        total(|t| t.2.as_ref().map_or(0, Vec::len)),
    );
    let main = &mut scratch[0];
    let (mut m_hat, mut beliefs, mut probs) = (
        main.empty(len),
        want_beliefs.then(|| main.empty(q_len)),
        want_goals.then(|| main.empty(p_len)),
    );
    for ((m_part, q, p), part_scratch) in thought.into_iter().zip(scratch.iter_mut()) {
        m_hat.extend_from_slice(&m_part);
        for (all, part) in [(&mut beliefs, &q), (&mut probs, &p)] {
            if let (Some(all), Some(part)) = (all.as_mut(), part) {
                all.extend_from_slice(part);
            }
        }
        part_scratch.give_all([m_part].into_iter().chain(q).chain(p));
    }
    (m_hat, beliefs, probs)
}

/// The views `[rows, channels, side, side]` and positions `[rows, 2]` of observation rows.
fn observation_tensors(obs: &[f32], [ch, h, w]: [usize; 3], rows: usize, device: &Device) -> (Tensor<4>, Tensor<2>) {
    let patch = ch * h * w;
    let mut views = Vec::with_capacity(rows * patch);
    let mut locs = Vec::with_capacity(rows * 2);
    for row in obs.chunks_exact(patch + 2).take(rows) {
        views.extend_from_slice(&row[..patch]);
        locs.extend_from_slice(&row[patch..]);
    }
    (
        Tensor::from_data(TensorData::new(views, [rows, ch, h, w]), device),
        Tensor::from_data(TensorData::new(locs, [rows, 2]), device),
    )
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
    // a crew for each step's parts of rows beyond the first, awake for this batch
    with_crew(exec.parts(rows).len() - 1, |crew| {
        run_steps(Mind::new(exec, rows, device, crew), goal_grid, maps, s, observer, stop)
    })
}

/// The steps of [`run_batch_until`]: sense, think, choose goals, report, move.
fn run_steps(
    mut mind: Mind,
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
    let view_shape = [ch, e, e];
    let patch = ch * e * e;
    let cells = goal_grid[0] * goal_grid[1];
    let policy = s.policy.resolved();
    let mut team = Team::start(maps, s);
    let (classes, slots) = (mind.classes(), mind.complete_slots());
    let mut obs = vec![0.0f32; rows * (patch + 2)];
    let mut final_beliefs = vec![vec![Vec::new(); n]; b];
    let mut steps_run = 0;

    'steps: for t in 0..s.horizon {
        if stop() {
            break 'steps;
        }
        team.remove_robots(s, t);
        team.observe_into(maps, s, patch, &mut obs);
        // Beliefs every step when someone watches or learns from them, else only at T; goals
        // unless this is the last step and nobody sees where the robots would head.
        let last = t + 1 == s.horizon;
        let want_beliefs = last || observer.is_some() || mind.learning();
        let move_on = !last || observer.is_some();
        let Team {
            pos, active, rngs, hist, ..
        } = &mut team;
        let watched = observer.is_some();
        let listen = |parts: &[Range<usize>]| listen(slots, s, pos, active, rngs, hist, parts, watched);
        let thoughts = mind.think(&obs, view_shape, listen, want_beliefs, move_on && policy != Policy::Random);
        let chosen = if move_on {
            choose_goals(thoughts.probs.as_deref(), policy, rows, n, cells, &mut team.rngs)
        } else {
            vec![0; rows]
        };
        if !last {
            mind.chose(&chosen);
        }

        let goals: Vec<[f32; 2]> = (0..rows).map(|r| goal_of_cell(chosen[r], goal_grid, team.bounds[r / n])).collect();
        for bi in 0..b {
            let goals = &goals[bi * n..(bi + 1) * n];
            if let Some(obs) = observer.as_mut()
                && !obs(bi, &step_of(t, bi, &team, s, &thoughts, goals, classes))
            {
                steps_run = t + 1;
                if let Some(q) = &thoughts.beliefs {
                    fill_final(&mut final_beliefs, q, n, classes);
                }
                break 'steps;
            }
            if let (true, Some(q)) = (last, &thoughts.beliefs) {
                for (i, belief) in final_beliefs[bi].iter_mut().enumerate() {
                    *belief = q[(bi * n + i) * classes..(bi * n + i + 1) * classes].to_vec();
                }
            }
            if move_on {
                let bounds = team.bounds[bi];
                for ((p, goal), _) in team.pos[bi].iter_mut().zip(goals).zip(&team.active[bi]).filter(|(_, a)| **a) {
                    *p = move_toward(*p, *goal, s.speed, bounds);
                }
            }
        }
        steps_run = t + 1;
        mind.recycle(thoughts);
    }
    BatchOutcome {
        final_beliefs,
        active: team.active,
        steps: steps_run,
        degree_histogram: team.hist,
        train: mind.into_train(),
    }
}

fn fill_final(out: &mut [Vec<Vec<f32>>], q: &[f32], n: usize, classes: usize) {
    for (bi, robots) in out.iter_mut().enumerate() {
        for (i, belief) in robots.iter_mut().enumerate() {
            *belief = q[(bi * n + i) * classes..(bi * n + i + 1) * classes].to_vec();
        }
    }
}

pub use crate::brain::argmax;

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
