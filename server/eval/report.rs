//! An evaluation's report: a row per planned run (accuracy and its spread over seeds, the
//! team's accuracy, the horizon curve) assembled from the integer counts of its tallies,
//! the centralized CNN's row, and the settings and seeds it was measured with; as JSON and
//! CSV. The one-process run and a sharded one both end here, so their reports are equal.

use anyhow::Context;
use serde::{Deserialize, Serialize};

use super::{EvalModels, EvalPlan, EvalRequest, EvalTallies, Experiment, PlannedRun};
use crate::world::{CompleteHearing, Links, Split};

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
    /// How the row's links failed (absent: perfect links).
    #[serde(skip_serializing_if = "Links::is_perfect", default)]
    pub links: Links,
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
        let mut out =
            String::from("model,robots,horizon,removed,accuracy,std,team_accuracy,horizon_needed,robot_steps_needed,hearing,drop,late\n");
        for r in &self.rows {
            let opt = |v: Option<usize>| v.map(|v| v.to_string()).unwrap_or_default();
            let hearing = match r.hearing {
                Some(CompleteHearing::AllOthers) => "all_others",
                Some(CompleteHearing::FirstSlots) => "first_slots",
                None => "",
            };
            out.push_str(&format!(
                "{},{},{},{},{:.3},{:.3},{:.3},{},{},{hearing},{},{}\n",
                r.model,
                r.robots,
                r.horizon,
                r.removed,
                r.accuracy,
                r.std,
                r.team_accuracy,
                opt(r.horizon_needed),
                opt(r.robot_steps_needed),
                r.links.drop,
                r.links.late
            ));
        }
        if let Some(c) = &self.centralized {
            out.push_str(&format!("{},full image,,,{:.3},,,,,,,\n", c.model, c.accuracy));
        }
        out
    }
}

pub(super) fn pct(a: usize, b: usize) -> f64 {
    100.0 * a as f64 / b.max(1) as f64
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let m = v.iter().sum::<f64>() / v.len().max(1) as f64;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len().max(1) as f64;
    (m, var.sqrt())
}

/// A report from its plan and counts (whichever process or processes ran them).
pub fn assemble_report(
    models: EvalModels,
    map_size: (usize, usize),
    req: &EvalRequest,
    plan: &EvalPlan,
    tallies: &EvalTallies,
    elapsed: f64,
) -> anyhow::Result<Report> {
    let model = models.model;
    let mut rows: Vec<Row> = Vec::with_capacity(plan.runs.len());
    let mut robot_steps = 0u64;
    for (i, run) in plan.runs.iter().enumerate() {
        if let Some(j) = run.copy_of {
            let row = Row {
                hearing: run.comm.complete_hearing(),
                ..rows[j].clone()
            };
            rows.push(row);
            continue;
        }
        let (row, steps) = planned_row(i, run, &models, req, tallies)?;
        robot_steps += steps;
        rows.push(row);
    }
    let centralized = match (req.experiment, models.central, tallies.central_correct) {
        (Experiment::Accuracy, Some(c), Some(correct)) => Some(CentralRow {
            model: c.name.clone(),
            accuracy: pct(correct, plan.count),
        }),
        _ => None,
    };
    let team = &model.card.team;
    let (mw, mh) = map_size;
    Ok(Report {
        experiment: req.experiment,
        model: model.name.clone(),
        compared: models.compare.iter().map(|m| m.name.clone()).collect(),
        dataset: req.dataset.clone(),
        split: req.split,
        samples: plan.count,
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

/// The report's row of planned run `i` from its tallies, one a seed, and the robot-steps
/// they counted.
fn planned_row(i: usize, run: &PlannedRun, models: &EvalModels, req: &EvalRequest, tallies: &EvalTallies) -> anyhow::Result<(Row, u64)> {
    let mut per_seed = Vec::new();
    let mut team = Vec::new();
    let mut curve_sum = vec![0.0; req.horizon];
    let mut robot_steps = 0u64;
    for k in 0..req.seeds.len() {
        let tally = tallies
            .team
            .get(&(i, k))
            .with_context(|| format!("row {i}, seed {k} has no counts"))?;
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
    let row = Row {
        model: models.get(run.model).name.clone(),
        robots: run.robots,
        horizon: req.horizon,
        removed: run.removed,
        accuracy,
        std,
        team_accuracy: mean_std(&team).0,
        per_seed,
        links: run.links,
        hearing: run.comm.complete_hearing(),
        horizon_needed,
        robot_steps_needed: horizon_needed.map(|t| t * run.robots),
        curve,
    };
    Ok((row, robot_steps))
}
