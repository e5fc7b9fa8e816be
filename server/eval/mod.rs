//! The paper's experiments (section VI) as reports: accuracy vs number of robots with the
//! centralized model beside it (Table I), Star-⟨δ⟩ vs Complete-⟨N⟩ on 5…80 robots without
//! retraining (Table II), accuracy after removing k of 20 robots mid-mission (Fig. 7b), and
//! the horizon T needed to reach a target accuracy per team size, with N·T (Fig. 7a); and,
//! beyond the paper, accuracy as links fail (`links`: messages lost with probability p, or a
//! step late, [`Links`]).
//!
//! Accuracy is every active robot's final prediction `argmax q(i,T)` against the truth,
//! averaged over robots, maps and seeds; a report carries the exact settings and seeds.
//! Every number comes from [`crate::mission::run_batch_until`], the same loop the server runs.

use std::time::Instant;

use anyhow::{Context, bail};
use burn::prelude::*;
use serde::{Deserialize, Serialize};

use crate::brain::{HostBrain, LoadedModel, ModelKind, Net};
use crate::brain::{central_predict, central_scale};
use crate::mission::{Comm, Exec, MissionMap, MissionSettings, Policy, Removal, argmax, run_batch_until};
use crate::world::{Dataset, Links, MapImage, SensedMap, Split, load_maps_with};

mod report;
mod shards;
mod tally;
use report::pct;
pub use report::{CentralRow, Report, Row, assemble_report};
pub use shards::{Shard, ShardPart, ShardResult, add_shard, eval_shards, run_shard};
pub use tally::Tally;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Experiment {
    Accuracy,
    Scale,
    Removal,
    Horizon,
    /// Accuracy vs the drop rate p and late messages, for each team size and model.
    Links,
}

impl std::str::FromStr for Experiment {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "accuracy" => Ok(Self::Accuracy),
            "scale" => Ok(Self::Scale),
            "removal" => Ok(Self::Removal),
            "horizon" => Ok(Self::Horizon),
            "links" => Ok(Self::Links),
            _ => Err(format!("unknown experiment '{s}' (accuracy, scale, removal, horizon or links)")),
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
    /// How every row's links fail (for `links`, the jitter of its rows).
    #[serde(default, skip_serializing_if = "Links::is_perfect")]
    pub links: Links,
    /// `links`: the drop rates p, a row each (default 0, 0.1, 0.3, 0.5).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub drop_rates: Vec<f64>,
    /// `links`: messages on time (false) and/or a step late (true), rows each (default both).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub late: Vec<bool>,
}

/// The `links` experiment's drop rates when a request names none.
pub const DEFAULT_DROP_RATES: [f64; 4] = [0.0, 0.1, 0.3, 0.5];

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
            links: Links::default(),
            drop_rates: vec![],
            late: vec![],
        }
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

/// The mission settings an evaluation uses for a model and team size.
pub fn settings_for(model: &LoadedModel, req: &EvalRequest, robots: usize, horizon: usize, seed: u64) -> MissionSettings {
    let team = &model.card.team;
    let comm = Comm::of_model(model);
    MissionSettings {
        links: Default::default(),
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
/// (whole maps, at least one) and threads running batches. The default, ~512 rows on
/// every core, is the fastest measured (`mapswarm bench`'s sweep: ahead of 256 in five of
/// six runs at N = 10, docs/PERFORMANCE.md).
#[derive(Clone, Copy, Debug)]
pub struct Parallelism {
    pub rows_per_batch: usize,
    pub threads: usize,
}

impl Default for Parallelism {
    fn default() -> Self {
        Self {
            rows_per_batch: 512,
            threads: crate::machine::threads(),
        }
    }
}

/// Maps a chunk of [`run_team`]: at most `par.rows_per_batch` robot rows, and the chunks as
/// even as they can be, a whole number of them a thread, so that no core is left waiting
/// at the end for another's last chunk (20 chunks of 512 rows and a last one of 272 left
/// one core idle for half a chunk of a 0.2 s evaluation).
fn chunk_maps(maps: usize, robots: usize, par: Parallelism) -> usize {
    let most = (par.rows_per_batch / robots.max(1)).max(1);
    let chunks = maps.div_ceil(most).next_multiple_of(par.threads.max(1)).min(maps);
    maps.div_ceil(chunks.max(1)).max(1)
}

/// Runs every chunk of maps through the mission loop, on all cores: chunks are independent
/// (each map has its own random stream), so the tallies do not depend on the order.
#[allow(clippy::too_many_arguments)]
fn run_team(
    brain: &HostBrain,
    grid: [usize; 2],
    src: &MapSource,
    s: &MissionSettings,
    curve: bool,
    ctl: &EvalControl,
    device: &Device,
    tick: &(dyn Fn() + Sync),
    par: Parallelism,
) -> anyhow::Result<Tally> {
    let chunk = chunk_maps(src.count, s.robots, par);
    let chunks = src.count.div_ceil(chunk);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let threads = par.threads.min(chunks).max(1);
    let run_chunks = || -> anyhow::Result<Tally> {
        let mut tally = Tally::empty(s.horizon);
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
                Exec::infer(brain),
                grid,
                &mm,
                s,
                device,
                if curve { Some(&mut observer) } else { None },
                ctl.cancel,
            );
            if (ctl.cancel)() {
                bail!("cancelled");
            }
            tally.add_batch(&mm, &out, &per_step, s);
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
    let mut total = Tally::empty(s.horizon);
    for part in parts {
        total.add(&part?);
    }
    Ok(total)
}

/// Accuracy (%) of a team on maps in memory, every active robot's final prediction
/// counted: the parallel path of `run_eval`, used by training's validation and the bench.
pub fn team_accuracy(brain: &HostBrain, grid: [usize; 2], maps: &[(SensedMap, usize)], s: &MissionSettings, device: &Device) -> f64 {
    team_accuracy_with(brain, grid, maps, s, device, Parallelism::default())
}

/// [`team_accuracy`] with a given batch size and thread count (the bench's sweep).
pub fn team_accuracy_with(
    brain: &HostBrain,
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

/// The models of an evaluation: the one evaluated, those compared with it (scale
/// experiment), the central CNN (accuracy experiment). A run names its model by position:
/// 0 the evaluated one, k the k-th compared one.
#[derive(Clone, Copy)]
pub struct EvalModels<'a> {
    pub model: &'a LoadedModel,
    pub compare: &'a [LoadedModel],
    pub central: Option<&'a LoadedModel>,
}

impl<'a> EvalModels<'a> {
    fn get(&self, k: usize) -> &'a LoadedModel {
        if k == 0 { self.model } else { &self.compare[k - 1] }
    }
    fn team_scales(&self) -> Vec<usize> {
        std::iter::once(self.model)
            .chain(self.compare)
            .map(|m| m.card.team.view.scale())
            .collect()
    }
}

/// One row of a report before it runs: a model, a team size, robots removed, whom a robot
/// hears; `copy_of` a row already planned that gives the same bits (see
/// [`same_row_as_all_others`]), which is relabelled instead of run again.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlannedRun {
    pub model: usize,
    pub robots: usize,
    pub removed: usize,
    pub comm: Comm,
    #[serde(default, skip_serializing_if = "Links::is_perfect")]
    pub links: Links,
    pub copy_of: Option<usize>,
}

/// What an evaluation runs: its rows, on `count` maps from the request's offset on. Each
/// (row, seed) runs over every map; the tallies are counts, so any split of the maps gives
/// the same sums.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalPlan {
    pub runs: Vec<PlannedRun>,
    pub count: usize,
}

/// Checks a request against its models and dataset and lists its rows.
pub fn plan_eval(models: EvalModels, ds_len: usize, req: &EvalRequest) -> anyhow::Result<EvalPlan> {
    let model = models.model;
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
    if req.offset >= ds_len {
        bail!("offset {} is past the {} maps of the split", req.offset, ds_len);
    }
    let count = req.samples.unwrap_or(ds_len).min(ds_len - req.offset);
    if count == 0 {
        bail!("no maps to evaluate");
    }
    let own = |k: usize| Comm::of_model(models.get(k));
    let run = |model: usize, robots: usize, removed: usize, comm: Comm| PlannedRun {
        model,
        robots,
        removed,
        comm,
        links: req.links,
        copy_of: None,
    };
    let mut runs: Vec<PlannedRun> = Vec::new();
    match req.experiment {
        Experiment::Accuracy | Experiment::Horizon => runs.extend(req.robots.iter().map(|&n| run(0, n, 0, own(0)))),
        Experiment::Scale => {
            for k in 0..=models.compare.len() {
                runs.extend(req.robots.iter().map(|&n| run(k, n, 0, own(k))));
                // Table II's second reading of Complete-⟨N⟩: the first N−1 others only.
                if own(k) == Comm::Complete {
                    runs.extend(req.robots.iter().map(|&n| run(k, n, 0, Comm::CompleteFirst)));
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
            runs.extend(removed.into_iter().map(|k| run(0, n, k, own(0))));
        }
        Experiment::Links => {
            let drops = if req.drop_rates.is_empty() {
                DEFAULT_DROP_RATES.to_vec()
            } else {
                req.drop_rates.clone()
            };
            let lates = if req.late.is_empty() { vec![false, true] } else { req.late.clone() };
            for k in 0..=models.compare.len() {
                for &n in &req.robots {
                    for &late in &lates {
                        for &drop in &drops {
                            let links = Links { drop, late, ..req.links };
                            links.check().map_err(anyhow::Error::msg)?;
                            runs.push(PlannedRun {
                                links,
                                ..run(k, n, 0, own(k))
                            });
                        }
                    }
                }
            }
        }
    }
    req.links.check().map_err(anyhow::Error::msg)?;
    for i in 0..runs.len() {
        runs[i].copy_of = same_row_as_all_others(&runs[..i], models.get(runs[i].model), &runs[i]);
    }
    Ok(EvalPlan { runs, count })
}

/// The mission settings of one planned row and seed.
fn run_settings(models: EvalModels, req: &EvalRequest, run: &PlannedRun, seed: u64) -> MissionSettings {
    let mut s = MissionSettings {
        comm: run.comm,
        links: run.links,
        ..settings_for(models.get(run.model), req, run.robots, req.horizon, seed)
    };
    if run.removed > 0 {
        s.removals = vec![Removal {
            step: req.removal_step.unwrap_or(req.horizon / 2).min(req.horizon - 1),
            count: run.removed,
        }];
    }
    s
}

/// The counts of an evaluation's runs: a [`Tally`] per (row, seed index), the central
/// CNN's correct maps. Filled by one process over all maps, or summed from shards.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EvalTallies {
    pub team: std::collections::BTreeMap<(usize, usize), Tally>,
    pub central_correct: Option<usize>,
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
    let models = EvalModels { model, compare, central };
    let plan = plan_eval(models, ds.len(), req)?;
    let device = Device::flex();
    let mut scales = models.team_scales();
    if let Some(c) = central {
        scales.push(central_scale(c.card.team.map_size[0]));
    }
    let src = MapSource::new(ds, req.offset, plan.count, &scales)?;
    let rows = Parallelism::default().rows_per_batch;
    let chunks_of = |robots: usize| plan.count.div_ceil((rows / robots.max(1)).max(1));
    let to_run: Vec<(usize, &PlannedRun)> = plan.runs.iter().enumerate().filter(|(_, r)| r.copy_of.is_none()).collect();
    let total_units: usize = to_run
        .iter()
        .map(|(_, r)| chunks_of(r.robots) * req.seeds.len())
        .sum::<usize>()
        .max(1);
    let done_units = std::sync::atomic::AtomicUsize::new(0);
    let tick = || {
        let done = done_units.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        (ctl.progress)(done as f64 / total_units as f64);
    };
    let mut tallies = EvalTallies::default();
    for (i, run) in to_run {
        let m = models.get(run.model);
        let brain = m.host().context("not a team model")?;
        let grid = m.card.brain.as_ref().expect("team model").goal_grid;
        for (k, &seed) in req.seeds.iter().enumerate() {
            let s = run_settings(models, req, run, seed);
            let want_curve = req.experiment == Experiment::Horizon;
            let tally = run_team(brain, grid, &src, &s, want_curve, ctl, &device, &tick, Parallelism::default())?;
            tallies.team.insert((i, k), tally);
        }
    }
    if let (Experiment::Accuracy, Some(c)) = (req.experiment, central) {
        tallies.central_correct = Some(central_correct(c, &src, &device)?);
    }
    assemble_report(models, ds.map_size(), req, &plan, &tallies, started.elapsed().as_secs_f64())
}

/// Hearing the first N−1 others is hearing all of them when a robot has at most N−1: the
/// row already planned for [`Comm::Complete`] at the same size gives the same bits.
fn same_row_as_all_others(planned: &[PlannedRun], m: &LoadedModel, run: &PlannedRun) -> Option<usize> {
    let slots = m.brain()?.complete.as_ref()?.slots;
    if run.comm != Comm::CompleteFirst || run.robots.saturating_sub(1) > slots {
        return None;
    }
    planned
        .iter()
        .position(|r| r.model == run.model && r.robots == run.robots && r.comm == Comm::Complete && r.copy_of.is_none())
}

/// How many of the source's maps the central CNN classifies right.
fn central_correct(model: &LoadedModel, src: &MapSource, device: &Device) -> anyhow::Result<usize> {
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
    Ok(correct)
}

#[cfg(test)]
mod tests {
    use super::{Parallelism, chunk_maps};

    #[test]
    fn chunks_are_even_within_the_batch_size_and_a_whole_number_a_thread() {
        let par = |threads| Parallelism {
            rows_per_batch: 512,
            threads,
        };
        for (maps, robots, threads) in [(10_000, 1, 2), (5_000, 10, 2), (625, 80, 2), (10_000, 10, 16), (7, 5, 4), (1, 1, 2)] {
            let chunk = chunk_maps(maps, robots, par(threads));
            assert!(chunk * robots <= 512 || chunk == 1, "{maps} maps: {chunk} maps of {robots} robots");
        }
        // the bench's one-robot and ten-robot evaluations: 20 chunks of 500 maps, 100 of 50
        assert_eq!(chunk_maps(10_000, 1, par(2)), 500);
        assert_eq!(chunk_maps(5_000, 10, par(2)), 50);
        assert_eq!(chunk_maps(10_000, 10, par(16)), 10_000usize.div_ceil(208));
        assert_eq!(chunk_maps(0, 10, par(2)), 1);
    }
}
