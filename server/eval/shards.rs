//! An evaluation split into shards that any process may run: a shard is one planned row
//! and one seed over a range of maps (or the central CNN over a range), its result the
//! counts of that part. Every map has its own seeded random stream, keyed by its index in
//! the split, so a map's outcome does not depend on the shard it ran in, and counts add:
//! the report assembled from every shard's counts ([`add_shard`], then
//! [`super::assemble_report`]) equals the one [`super::run_eval`] computes in one process.

use anyhow::{Context, bail};
use burn::prelude::*;
use serde::{Deserialize, Serialize};

use super::{EvalControl, EvalModels, EvalPlan, EvalRequest, EvalTallies, Experiment, MapSource, Parallelism, Tally};
use super::{central_correct, run_settings, run_team};
use crate::brain::central_scale;
use crate::world::Dataset;

/// What a shard runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "part")]
pub enum ShardPart {
    /// Planned row `run` with seed number `seed` (an index into the request's seeds).
    Team { run: usize, seed: usize },
    /// The central CNN (accuracy experiment).
    Central,
}

/// One shard: a part over maps `start .. start + len`, counted from the request's offset.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    #[serde(flatten)]
    pub part: ShardPart,
    pub start: usize,
    pub len: usize,
}

/// A shard's counts.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ShardResult {
    Team(Tally),
    Central { correct: usize },
}

/// Every shard of a plan, `maps_per_shard` maps each (the last of a part may hold fewer):
/// rows × seeds × map ranges, then the central CNN's ranges. Rows that copy another run none.
pub fn eval_shards(plan: &EvalPlan, req: &EvalRequest, central: bool, maps_per_shard: usize) -> Vec<Shard> {
    let per = maps_per_shard.max(1);
    let ranges = || (0..plan.count).step_by(per).map(move |start| (start, per.min(plan.count - start)));
    let mut shards = Vec::new();
    for (run, planned) in plan.runs.iter().enumerate() {
        if planned.copy_of.is_some() {
            continue;
        }
        for seed in 0..req.seeds.len() {
            shards.extend(ranges().map(|(start, len)| Shard {
                part: ShardPart::Team { run, seed },
                start,
                len,
            }));
        }
    }
    if central && req.experiment == Experiment::Accuracy {
        shards.extend(ranges().map(|(start, len)| Shard {
            part: ShardPart::Central,
            start,
            len,
        }));
    }
    shards
}

/// Runs one shard on `threads` cores.
pub fn run_shard(
    models: EvalModels,
    ds: &dyn Dataset,
    req: &EvalRequest,
    plan: &EvalPlan,
    shard: &Shard,
    ctl: &EvalControl,
    threads: usize,
) -> anyhow::Result<ShardResult> {
    if shard.len == 0 || shard.start + shard.len > plan.count {
        bail!(
            "shard of maps {}..{} is outside the plan's {} maps",
            shard.start,
            shard.start + shard.len,
            plan.count
        );
    }
    let device = Device::flex();
    let offset = req.offset + shard.start;
    match shard.part {
        ShardPart::Team { run, seed } => {
            let planned = plan.runs.get(run).context("no such row in the plan")?;
            let seed = *req.seeds.get(seed).context("no such seed in the request")?;
            let m = models.get(planned.model);
            let src = MapSource::new(ds, offset, shard.len, &[m.card.team.view.scale()])?;
            let s = run_settings(models, req, planned, seed);
            let brain = m.host().context("not a team model")?;
            let grid = m.card.brain.as_ref().context("team model card")?.goal_grid;
            let par = Parallelism {
                threads: threads.max(1),
                ..Parallelism::default()
            };
            let curve = req.experiment == Experiment::Horizon;
            Ok(ShardResult::Team(run_team(
                brain,
                grid,
                &src,
                &s,
                curve,
                ctl,
                &device,
                &|| {},
                par,
            )?))
        }
        ShardPart::Central => {
            let c = models.central.context("the plan has no central model")?;
            let src = MapSource::new(ds, offset, shard.len, &[central_scale(c.card.team.map_size[0])])?;
            Ok(ShardResult::Central {
                correct: central_correct(c, &src, &device)?,
            })
        }
    }
}

/// Adds a shard's counts to an evaluation's.
pub fn add_shard(tallies: &mut EvalTallies, shard: &Shard, result: &ShardResult) -> anyhow::Result<()> {
    match (shard.part, result) {
        (ShardPart::Team { run, seed }, ShardResult::Team(t)) => tallies.team.entry((run, seed)).or_default().add(t),
        (ShardPart::Central, ShardResult::Central { correct }) => *tallies.central_correct.get_or_insert(0) += correct,
        _ => bail!("a shard's result is not of its part"),
    }
    Ok(())
}
