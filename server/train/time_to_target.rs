//! Table III of the paper: how long a Complete-⟨N⟩ model, trained with N robots, trains
//! before its validation accuracy at N reaches Star-⟨5⟩'s on the same maps. Read from each
//! run's `config.json` and `training.csv` (seconds per epoch, validation included, summed
//! from the first epoch: the runs start from scratch); the targets from an
//! `eval --experiment scale` report of the star model on those validation maps. A run
//! that stopped (at its `--time-limit-min`, its `--epochs` or by hand) without reaching the
//! target reports `None`, read as "> the minutes it trained, not reached".

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::brain::read_card;
use crate::eval::Report;

/// One entry of Table III.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TimeToTargetRow {
    pub robots: usize,
    /// The run's folder name.
    pub model: String,
    /// Star-⟨5⟩'s validation accuracy (%) at `robots`.
    pub target: f64,
    /// The run's wall-time cap (`--time-limit-min`), seconds.
    pub cap_seconds: Option<f64>,
    /// Training seconds until the first epoch at or above `target`; `None`: not reached.
    pub seconds_to_target: Option<f64>,
    pub seconds_trained: f64,
    pub epochs_trained: usize,
    pub best_validation: f64,
    /// `(seconds so far, validation %)` after each epoch.
    #[schema(value_type = Vec<Vec<f64>>)]
    pub curve: Vec<(f64, f64)>,
    pub command: String,
    /// The machines the run trained on, from its card (empty: not recorded).
    #[serde(default)]
    pub machines: Vec<String>,
}

#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
pub struct TimeToTargetReport {
    /// The star model the targets are from, and its own training time, seconds.
    pub star_model: String,
    pub star_training_seconds: f64,
    /// The split and maps the targets were measured on.
    pub validation: String,
    pub rows: Vec<TimeToTargetRow>,
}

/// Table III from the star model's validation report and the Complete-⟨N⟩ run folders.
pub fn time_to_target(star_model: &Path, targets: &Path, runs: &[PathBuf]) -> anyhow::Result<TimeToTargetReport> {
    let star = read_card(star_model)?;
    let targets: Report =
        serde_json::from_str(&std::fs::read_to_string(targets).with_context(|| format!("reading {}", targets.display()))?)?;
    let rows = runs.iter().map(|run| run_row(run, &targets)).collect::<anyhow::Result<Vec<_>>>()?;
    Ok(TimeToTargetReport {
        star_model: targets.model.clone(),
        star_training_seconds: star.training.wall_seconds,
        validation: format!(
            "{} split, {} maps from {} (held out by every model), seed {}",
            targets.split,
            targets.samples,
            targets.request.offset,
            targets.seeds.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", ")
        ),
        rows,
    })
}

fn run_row(run: &Path, targets: &Report) -> anyhow::Result<TimeToTargetRow> {
    let card = read_card(run)?;
    let robots = card.team.robots;
    let Some(target) = targets.rows.iter().find(|r| r.robots == robots).map(|r| r.accuracy) else {
        bail!("the target report has no row at {robots} robots");
    };
    let curve = validation_curve(&std::fs::read_to_string(run.join("training.csv"))?)?;
    let command = card.training.command.clone();
    Ok(TimeToTargetRow {
        robots,
        model: run.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        target,
        cap_seconds: flag_value(&command, "--time-limit-min").map(|m| m * 60.0),
        seconds_to_target: curve.iter().find(|(_, a)| *a >= target).map(|(s, _)| *s),
        seconds_trained: curve.last().map(|c| c.0).unwrap_or(0.0),
        epochs_trained: curve.len(),
        best_validation: curve.iter().map(|c| c.1).fold(0.0, f64::max),
        curve,
        command,
        machines: card.training.machines,
    })
}

/// `(seconds so far, validation %)` after each epoch of a training.csv.
fn validation_curve(csv: &str) -> anyhow::Result<Vec<(f64, f64)>> {
    let mut total = 0.0;
    let mut curve = Vec::new();
    for line in csv.lines().skip(1).filter(|l| !l.trim().is_empty()) {
        let cols: Vec<&str> = line.split(',').collect();
        let (Some(validation), Some(seconds)) = (cols.get(4), cols.get(5)) else {
            bail!("training.csv line '{line}' has too few columns");
        };
        total += seconds.parse::<f64>()?;
        curve.push((total, validation.parse::<f64>()?));
    }
    Ok(curve)
}

/// The number after `flag` in a recorded command line.
fn flag_value(command: &str, flag: &str) -> Option<f64> {
    let mut words = command.split_whitespace();
    words.by_ref().find(|w| *w == flag)?;
    words.next()?.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_curve_sums_epoch_seconds_and_reads_validation() {
        let csv = "epoch,phase,loss,train_accuracy,validation_accuracy,seconds,validation_by_robots\n\
                   1,1,2.3,10.0,12.0,1.5,5=12.0\n2,2,1.0,50.0,60.5,2.5,5=60.5\n";
        assert_eq!(validation_curve(csv).unwrap(), vec![(1.5, 12.0), (4.0, 60.5)]);
    }

    #[test]
    fn the_cap_is_read_from_the_recorded_command() {
        let cmd = "mapswarm train --robots 5 --time-limit-min 15 --out x";
        assert_eq!(flag_value(cmd, "--time-limit-min"), Some(15.0));
        assert_eq!(flag_value(cmd, "--stop-at-validation"), None);
    }
}
