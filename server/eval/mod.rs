//! The paper's experiments (section VI) as reports: accuracy vs number of robots with the
//! centralized model beside it (Table I), Star-⟨δ⟩ vs Complete-⟨N⟩ on 5…80 robots without
//! retraining (Table II), accuracy after removing k of 20 robots mid-mission (Fig. 7b), and
//! the horizon T needed to reach a target accuracy per team size, with N·T (Fig. 7a).
//!
//! Accuracy is every active robot's final prediction `argmax q(i,T)` against the truth,
//! averaged over robots, maps and seeds; a report carries the exact settings and seeds.
//! Every number comes from [`crate::mission::run_batch_until`], the same loop the server runs.

use std::time::Instant;

use anyhow::{Context, bail};
use burn::prelude::*;
use serde::{Deserialize, Serialize};

use crate::brain::{Brain, LoadedModel, ModelKind, Net};
use crate::brain::{central_predict, central_scale};
use crate::mission::{Comm, Exec, MissionMap, MissionSettings, Policy, Removal, argmax, run_batch_until, team_belief};
use crate::world::{CompleteHearing, Dataset, MapImage, SensedMap, Split, load_maps_with};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Experiment {
    Accuracy,
    Scale,
    Removal,
    Horizon,
}

impl std::str::FromStr for Experiment {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "accuracy" => Ok(Self::Accuracy),
            "scale" => Ok(Self::Scale),
            "removal" => Ok(Self::Removal),
            "horizon" => Ok(Self::Horizon),
            _ => Err(format!("unknown experiment '{s}' (accuracy, scale, removal or horizon)")),
        }
    }
}

/// The settings of an evaluation, exactly as the report records them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalRequest {
    pub experiment: Experiment,
    pub dataset: String,
    pub split: Split,
    /// Team sizes (accuracy, scale, horizon) or the one team size (removal).
    pub robots: Vec<usize>,
    /// Horizon T (for `horizon`, the longest one tried).
    pub horizon: usize,
    /// One run of every row per seed.
    pub seeds: Vec<u64>,
    /// `samples` maps of the split from `offset` on (all when absent).
    pub samples: Option<usize>,
    /// First map index used (e.g. 55000 for the training split's held-out validation maps).
    #[serde(default)]
    pub offset: usize,
    pub policy: Policy,
    /// Overrides of the model's own δ, range and speed.
    pub delta: Option<usize>,
    pub range: Option<f32>,
    pub speed: Option<f32>,
    /// `removal`: how many robots to remove, one row each.
    pub removed: Vec<usize>,
    /// `removal`: the step at which they leave (default T/2).
    pub removal_step: Option<usize>,
    /// `horizon`: the target accuracy, percent.
    pub target: f64,
}

impl EvalRequest {
    /// An accuracy evaluation (Table I) of every map of `split`: the learned policy, the
    /// model's own δ, range and speed. Set `samples`, `offset` and the rest as needed.
    pub fn accuracy(dataset: &str, split: Split, robots: Vec<usize>, horizon: usize, seeds: Vec<u64>) -> Self {
        EvalRequest {
            experiment: Experiment::Accuracy,
            dataset: dataset.to_string(),
            split,
            robots,
            horizon,
            seeds,
            samples: None,
            offset: 0,
            policy: Policy::Learned,
            delta: None,
            range: None,
            speed: None,
            removed: vec![],
            removal_step: None,
            target: 97.0,
        }
    }
}

/// One line of a report's table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub model: String,
    pub robots: usize,
    pub horizon: usize,
    pub removed: usize,
    /// Mean over seeds of the robot-averaged accuracy, percent.
    pub accuracy: f64,
    /// Standard deviation over seeds.
    pub std: f64,
    /// Accuracy of the team's mean belief, percent.
    pub team_accuracy: f64,
    pub per_seed: Vec<f64>,
    /// A Complete-⟨N⟩ model's rows: whom each robot heard.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub hearing: Option<CompleteHearing>,
    /// `horizon`: smallest T reaching the target (None: not within the longest T).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub horizon_needed: Option<usize>,
    /// `horizon`: N·T at that T.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub robot_steps_needed: Option<usize>,
    /// `horizon`: accuracy after each step 1..=T (mean over seeds).
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub curve: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CentralRow {
    pub model: String,
    pub accuracy: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Report {
    pub experiment: Experiment,
    pub model: String,
    pub compared: Vec<String>,
    pub dataset: String,
    pub split: Split,
    pub samples: usize,
    pub seeds: Vec<u64>,
    /// Each view's share of the map, percent.
    pub observation_percent: f64,
    pub delta: usize,
    pub range: f32,
    pub speed: f32,
    pub request: EvalRequest,
    pub rows: Vec<Row>,
    /// Table I form of `rows` (accuracy experiment).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub accuracy_vs_robots: Option<Vec<Row>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub centralized: Option<CentralRow>,
    pub robot_steps: u64,
    pub elapsed_s: f64,
    pub robot_steps_per_s: f64,
    pub created_unix: u64,
}

impl Report {
    /// The table as CSV.
    pub fn to_csv(&self) -> String {
        let mut out = String::from("model,robots,horizon,removed,accuracy,std,team_accuracy,horizon_needed,robot_steps_needed,hearing\n");
        for r in &self.rows {
            let opt = |v: Option<usize>| v.map(|v| v.to_string()).unwrap_or_default();
            let hearing = match r.hearing {
                Some(CompleteHearing::AllOthers) => "all_others",
                Some(CompleteHearing::FirstSlots) => "first_slots",
                None => "",
            };
            out.push_str(&format!(
                "{},{},{},{},{:.3},{:.3},{:.3},{},{},{hearing}\n",
                r.model,
                r.robots,
                r.horizon,
                r.removed,
                r.accuracy,
                r.std,
                r.team_accuracy,
                opt(r.horizon_needed),
                opt(r.robot_steps_needed)
            ));
        }
        if let Some(c) = &self.centralized {
            out.push_str(&format!("{},full image,,,{:.3},,,,,\n", c.model, c.accuracy));
        }
        out
    }
}

/// Progress and cancellation hooks of a running evaluation.
pub struct EvalControl<'a> {
    pub progress: &'a (dyn Fn(f64) + Sync),
    /// Polled between chunks; `true` stops the evaluation.
    pub cancel: &'a (dyn Fn() -> bool + Sync),
}

/// Maps with their labels, owned or borrowed.
type LabelledMaps<'a> = std::borrow::Cow<'a, [(SensedMap, usize)]>;

/// The maps of an evaluation, rendered once and kept as each model's cameras (or the central
/// CNN) sample them: one copy per scale (a campus map at scale 4 is 147 KB, not 2.4 MB).
struct MapSource<'a> {
    offset: usize,
    count: usize,
    by_scale: Vec<(usize, LabelledMaps<'a>)>,
}

impl<'a> MapSource<'a> {
    fn new(ds: &dyn Dataset, offset: usize, count: usize, scales: &[usize]) -> anyhow::Result<Self> {
        let mut scales = scales.to_vec();
        scales.sort_unstable();
        scales.dedup();
        let keep = |img: MapImage| scales.iter().map(|&f| SensedMap::at_scale(&img, f)).collect::<Vec<_>>();
        let mut per_scale: Vec<Vec<(SensedMap, usize)>> = scales.iter().map(|_| Vec::with_capacity(count)).collect();
        for (sensed, label) in load_maps_with(ds, offset..offset + count, &keep)? {
            for (maps, map) in per_scale.iter_mut().zip(sensed) {
                maps.push((map, label));
            }
        }
        let by_scale = scales
            .into_iter()
            .zip(per_scale)
            .map(|(f, maps)| (f, std::borrow::Cow::Owned(maps)))
            .collect();
        Ok(Self { offset, count, by_scale })
    }

    /// Maps already in memory; their keys are their positions in the slice.
    fn borrowed(maps: &'a [(SensedMap, usize)]) -> Self {
        let scale = maps.first().map(|m| m.0.scale).unwrap_or(1);
        Self {
            offset: 0,
            count: maps.len(),
            by_scale: vec![(scale, std::borrow::Cow::Borrowed(maps))],
        }
    }

    fn chunk(&self, scale: usize, start: usize, len: usize) -> anyhow::Result<&[(SensedMap, usize)]> {
        let end = (start + len).min(self.count);
        let (_, maps) = self
            .by_scale
            .iter()
            .find(|(f, _)| *f == scale)
            .ok_or_else(|| anyhow::anyhow!("no maps at scale {scale} were prepared"))?;
        Ok(&maps[start..end])
    }
}

/// Tallies of one (model, settings) run over all maps.
#[derive(Default)]
struct Tally {
    correct: usize,
    total: usize,
    team_correct: usize,
    maps: usize,
    /// correct/total after each step
    curve: Vec<(usize, usize)>,
    robot_steps: u64,
}

/// The mission settings an evaluation uses for a model and team size.
pub fn settings_for(model: &LoadedModel, req: &EvalRequest, robots: usize, horizon: usize, seed: u64) -> MissionSettings {
    let team = &model.card.team;
    let comm = Comm::of_model(model);
    MissionSettings {
        robots,
        horizon,
        delta: req.delta.unwrap_or(team.delta),
        range: req.range.unwrap_or(team.range),
        speed: req.speed.unwrap_or(team.speed),
        view: team.view,
        policy: req.policy,
        comm,
        removals: vec![],
        seed,
    }
}

/// How an evaluation spreads over the machine: robot rows per batch of the mission loop
/// (whole maps, at least one) and threads running batches. The default, ~256 rows on
/// every core, is the fastest measured (`mapswarm bench`'s sweep, docs/PERFORMANCE.md).
#[derive(Clone, Copy, Debug)]
pub struct Parallelism {
    pub rows_per_batch: usize,
    pub threads: usize,
}

impl Default for Parallelism {
    fn default() -> Self {
        Self {
            rows_per_batch: 256,
            threads: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        }
    }
}

/// Runs every chunk of maps through the mission loop, on all cores: chunks are independent
/// (each map has its own random stream), so the tallies do not depend on the order.
#[allow(clippy::too_many_arguments)]
fn run_team(
    brain: &Brain,
    grid: [usize; 2],
    src: &MapSource,
    s: &MissionSettings,
    curve: bool,
    ctl: &EvalControl,
    device: &Device,
    tick: &(dyn Fn() + Sync),
    par: Parallelism,
) -> anyhow::Result<Tally> {
    let chunk = (par.rows_per_batch / s.robots.max(1)).max(1);
    let chunks = src.count.div_ceil(chunk);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let threads = par.threads.min(chunks).max(1);
    let run_chunks = || -> anyhow::Result<Tally> {
        let mut tally = Tally {
            curve: vec![(0, 0); s.horizon],
            ..Default::default()
        };
        loop {
            let c = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            if c >= chunks {
                return Ok(tally);
            }
            if (ctl.cancel)() {
                bail!("cancelled");
            }
            let start = c * chunk;
            let maps = src.chunk(s.view.scale(), start, chunk)?;
            let mm: Vec<MissionMap> = maps
                .iter()
                .enumerate()
                .map(|(k, (sensed, label))| MissionMap {
                    sensed,
                    label: *label,
                    key: (src.offset + start + k) as u64,
                })
                .collect();
            let mut per_step = vec![(0usize, 0usize); s.horizon];
            let mut observer = |bi: usize, step: &crate::mission::Step| {
                let label = mm[bi].label;
                for (q, a) in step.beliefs.iter().zip(&step.active) {
                    if *a && !q.is_empty() {
                        per_step[step.t].1 += 1;
                        per_step[step.t].0 += (argmax(q) == label) as usize;
                    }
                }
                true
            };
            let out = run_batch_until(
                brain,
                grid,
                &mm,
                s,
                device,
                Exec::INFER,
                if curve { Some(&mut observer) } else { None },
                ctl.cancel,
            );
            if (ctl.cancel)() {
                bail!("cancelled");
            }
            for (k, v) in per_step.iter().enumerate() {
                tally.curve[k].0 += v.0;
                tally.curve[k].1 += v.1;
            }
            for (bi, map) in mm.iter().enumerate() {
                for (q, a) in out.final_beliefs[bi].iter().zip(&out.active[bi]) {
                    if *a {
                        tally.total += 1;
                        tally.correct += (argmax(q) == map.label) as usize;
                    }
                }
                tally.team_correct += (argmax(&team_belief(&out.final_beliefs[bi], &out.active[bi])) == map.label) as usize;
                tally.maps += 1;
            }
            tally.robot_steps += (mm.len() * s.robots * s.horizon) as u64;
            tick();
        }
    };
    let parts: Vec<anyhow::Result<Tally>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads).map(|_| scope.spawn(run_chunks)).collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|_| Err(anyhow::anyhow!("an evaluation thread panicked"))))
            .collect()
    });
    let mut total = Tally {
        curve: vec![(0, 0); s.horizon],
        ..Default::default()
    };
    for part in parts {
        let part = part?;
        total.correct += part.correct;
        total.total += part.total;
        total.team_correct += part.team_correct;
        total.maps += part.maps;
        total.robot_steps += part.robot_steps;
        for (t, p) in total.curve.iter_mut().zip(&part.curve) {
            t.0 += p.0;
            t.1 += p.1;
        }
    }
    Ok(total)
}

/// Accuracy (%) of a team on maps in memory, every active robot's final prediction
/// counted: the parallel path of `run_eval`, used by training's validation and the bench.
pub fn team_accuracy(brain: &Brain, grid: [usize; 2], maps: &[(SensedMap, usize)], s: &MissionSettings, device: &Device) -> f64 {
    team_accuracy_with(brain, grid, maps, s, device, Parallelism::default())
}

/// [`team_accuracy`] with a given batch size and thread count (the bench's sweep).
pub fn team_accuracy_with(
    brain: &Brain,
    grid: [usize; 2],
    maps: &[(SensedMap, usize)],
    s: &MissionSettings,
    device: &Device,
    par: Parallelism,
) -> f64 {
    let ctl = EvalControl {
        progress: &|_| {},
        cancel: &|| false,
    };
    let tally =
        run_team(brain, grid, &MapSource::borrowed(maps), s, false, &ctl, device, &|| {}, par).expect("maps in memory cannot fail to load");
    pct(tally.correct, tally.total)
}

fn pct(a: usize, b: usize) -> f64 {
    100.0 * a as f64 / b.max(1) as f64
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let m = v.iter().sum::<f64>() / v.len().max(1) as f64;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len().max(1) as f64;
    (m, var.sqrt())
}

/// Runs an evaluation. `compare` models get the same rows (scale experiment); `central`
/// adds the full-image row (accuracy experiment).
pub fn run_eval(
    model: &LoadedModel,
    compare: &[LoadedModel],
    central: Option<&LoadedModel>,
    ds: &dyn Dataset,
    req: &EvalRequest,
    ctl: &EvalControl,
) -> anyhow::Result<Report> {
    let started = Instant::now();
    if model.card.kind != ModelKind::Team {
        bail!(
            "model '{}' is a {:?} model; evaluations run robot teams",
            model.name,
            model.card.kind
        );
    }
    if req.seeds.is_empty() || req.robots.is_empty() || req.horizon == 0 {
        bail!("an evaluation needs at least one seed, one team size and a horizon of at least 1");
    }
    let device = Device::flex();
    if req.offset >= ds.len() {
        bail!("offset {} is past the {} maps of the split", req.offset, ds.len());
    }
    let count = req.samples.unwrap_or(ds.len()).min(ds.len() - req.offset);
    if count == 0 {
        bail!("no maps to evaluate");
    }
    let mut scales: Vec<usize> = std::iter::once(model).chain(compare).map(|m| m.card.team.view.scale()).collect();
    if let Some(c) = central {
        scales.push(central_scale(c.card.team.map_size[0]));
    }
    let src = MapSource::new(ds, req.offset, count, &scales)?;
    let rows = Parallelism::default().rows_per_batch;
    let chunks_of = |robots: usize| count.div_ceil((rows / robots.max(1)).max(1));
    let mut models: Vec<&LoadedModel> = vec![model];
    models.extend(compare.iter());
    // Plan the runs: (model, robots, removed, comm) × seeds.
    let own = Comm::of_model;
    let mut plan: Vec<(&LoadedModel, usize, usize, Comm)> = Vec::new();
    match req.experiment {
        Experiment::Accuracy | Experiment::Horizon => plan.extend(req.robots.iter().map(|&n| (model, n, 0, own(model)))),
        Experiment::Scale => {
            for m in &models {
                plan.extend(req.robots.iter().map(|&n| (*m, n, 0, own(m))));
                // Table II's second reading of Complete-⟨N⟩: the first N−1 others only.
                if own(m) == Comm::Complete {
                    plan.extend(req.robots.iter().map(|&n| (*m, n, 0, Comm::CompleteFirst)));
                }
            }
        }
        Experiment::Removal => {
            let n = req.robots[0];
            let removed = if req.removed.is_empty() {
                (0..n).step_by(2).collect()
            } else {
                req.removed.clone()
            };
            if let Some(bad) = removed.iter().find(|&&k| k >= n) {
                bail!("cannot remove {bad} of {n} robots: at least one must stay");
            }
            plan.extend(removed.into_iter().map(|k| (model, n, k, own(model))));
        }
    }
    let total_units: usize = plan.iter().map(|p| chunks_of(p.1) * req.seeds.len()).sum::<usize>().max(1);
    let done_units = std::sync::atomic::AtomicUsize::new(0);
    let mut rows = Vec::new();
    let mut robot_steps = 0u64;
    for (m, n, removed, comm) in plan {
        if let Some(same) = same_row_as_all_others(&rows, m, n, comm) {
            rows.push(same);
            continue;
        }
        let mut per_seed = Vec::new();
        let mut team = Vec::new();
        let mut curve_sum = vec![0.0; req.horizon];
        for &seed in &req.seeds {
            let mut s = MissionSettings {
                comm,
                ..settings_for(m, req, n, req.horizon, seed)
            };
            if removed > 0 {
                s.removals = vec![Removal {
                    step: req.removal_step.unwrap_or(req.horizon / 2).min(req.horizon - 1),
                    count: removed,
                }];
            }
            let want_curve = req.experiment == Experiment::Horizon;
            let tick = || {
                let done = done_units.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                (ctl.progress)(done as f64 / total_units as f64);
            };
            let brain = m.brain().context("not a team model")?;
            let grid = m.card.brain.as_ref().expect("team model").goal_grid;
            let tally = run_team(brain, grid, &src, &s, want_curve, ctl, &device, &tick, Parallelism::default())?;
            per_seed.push(pct(tally.correct, tally.total));
            team.push(pct(tally.team_correct, tally.maps));
            for (c, (k, t)) in curve_sum.iter_mut().zip(&tally.curve) {
                *c += pct(*k, *t);
            }
            robot_steps += tally.robot_steps;
        }
        let (accuracy, std) = mean_std(&per_seed);
        let curve: Vec<f64> = if req.experiment == Experiment::Horizon {
            curve_sum.iter().map(|c| c / req.seeds.len() as f64).collect()
        } else {
            vec![]
        };
        let horizon_needed = curve.iter().position(|a| *a >= req.target).map(|t| t + 1);
        rows.push(Row {
            model: m.name.clone(),
            robots: n,
            horizon: req.horizon,
            removed,
            accuracy,
            std,
            team_accuracy: mean_std(&team).0,
            per_seed,
            hearing: comm.complete_hearing(),
            horizon_needed,
            robot_steps_needed: horizon_needed.map(|t| t * n),
            curve,
        });
    }
    let centralized = match (req.experiment, central) {
        (Experiment::Accuracy, Some(c)) => Some(CentralRow {
            model: c.name.clone(),
            accuracy: central_accuracy(c, &src, &device)?,
        }),
        _ => None,
    };
    let team = &model.card.team;
    let elapsed = started.elapsed().as_secs_f64();
    let (mw, mh) = ds.map_size();
    Ok(Report {
        experiment: req.experiment,
        model: model.name.clone(),
        compared: compare.iter().map(|m| m.name.clone()).collect(),
        dataset: req.dataset.clone(),
        split: req.split,
        samples: count,
        seeds: req.seeds.clone(),
        observation_percent: team.view.percent_of(mw, mh),
        delta: req.delta.unwrap_or(team.delta),
        range: req.range.unwrap_or(team.range),
        speed: req.speed.unwrap_or(team.speed),
        request: req.clone(),
        accuracy_vs_robots: (req.experiment == Experiment::Accuracy).then(|| rows.clone()),
        rows,
        centralized,
        robot_steps,
        elapsed_s: elapsed,
        robot_steps_per_s: robot_steps as f64 / elapsed.max(1e-9),
        created_unix: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0),
    })
}

/// Hearing the first N−1 others is hearing all of them when a robot has at most N−1: the
/// row already computed for [`Comm::Complete`] at `n`, relabelled (the same bits).
fn same_row_as_all_others(rows: &[Row], m: &LoadedModel, n: usize, comm: Comm) -> Option<Row> {
    let slots = m.brain()?.complete.as_ref()?.slots;
    if comm != Comm::CompleteFirst || n.saturating_sub(1) > slots {
        return None;
    }
    let all = rows
        .iter()
        .find(|r| r.model == m.name && r.robots == n && r.hearing == Some(CompleteHearing::AllOthers))?;
    Some(Row {
        hearing: Some(CompleteHearing::FirstSlots),
        ..all.clone()
    })
}

fn central_accuracy(model: &LoadedModel, src: &MapSource, device: &Device) -> anyhow::Result<f64> {
    let Net::Central(cnn) = &model.net else {
        bail!("'{}' is not a central model", model.name)
    };
    let cfg = model.card.central.as_ref().expect("central card");
    let mut correct = 0;
    let mut start = 0;
    while start < src.count {
        let maps = src.chunk(central_scale(model.card.team.map_size[0]), start, 256)?;
        let refs: Vec<&(SensedMap, usize)> = maps.iter().collect();
        correct += central_predict(cnn, cfg, &refs, device)
            .iter()
            .zip(maps.iter())
            .filter(|(p, m)| **p == m.1)
            .count();
        start += 256;
    }
    Ok(pct(correct, src.count))
}
