//! `mapswarm training-time`: Table III from the Complete-⟨N⟩ runs' `training.csv`.

use std::path::PathBuf;

use clap::Args;

#[derive(Args)]
pub struct TrainingTimeArgs {
    /// The star model whose training time is the reference.
    #[arg(long)]
    pub star: PathBuf,
    /// Its `eval --experiment scale` report on the runs' validation maps (the targets).
    #[arg(long)]
    pub targets: PathBuf,
    /// Output JSON.
    #[arg(long)]
    pub out: PathBuf,
    /// The Complete-⟨N⟩ run folders (`train --stop-at-validation … --time-limit-min …`).
    pub runs: Vec<PathBuf>,
}

/// `mapswarm training-time`: writes Table III and prints a line per team size.
pub fn run(a: TrainingTimeArgs) -> anyhow::Result<()> {
    let report = mapswarm::train::time_to_target(&a.star, &a.targets, &a.runs)?;
    std::fs::write(&a.out, serde_json::to_string(&report)? + "\n")?;
    for r in &report.rows {
        let cap = r.cap_seconds.map(|c| format!(" (cap {c:.0} s)")).unwrap_or_default();
        let reached = match r.seconds_to_target {
            Some(s) => format!("{s:.0} s"),
            None => format!("> {:.0} s, not reached{cap}", r.seconds_trained),
        };
        println!(
            "{} robots: target {:.2}%, best {:.2}%, {reached}",
            r.robots, r.target, r.best_validation
        );
    }
    Ok(())
}
