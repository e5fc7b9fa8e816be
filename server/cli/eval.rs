//! `mapswarm eval`: runs an experiment of the paper and writes its report (JSON, CSV beside it).

use std::path::PathBuf;

use anyhow::Context;
use burn::prelude::Device;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use mapswarm::brain::load_model;
use mapswarm::eval::{EvalControl, EvalRequest, Experiment, run_eval};
use mapswarm::mission::Policy;
use mapswarm::world::{DatasetSpec, Split, open_dataset};

#[derive(Args)]
pub struct EvalArgs {
    #[arg(long)]
    pub model: PathBuf,
    #[arg(long, default_value = "mnist")]
    pub dataset: DatasetSpec,
    #[arg(long, value_enum, default_value_t = Split::Test)]
    pub split: Split,
    #[arg(long, value_enum, default_value_t = Experiment::Accuracy)]
    pub experiment: Experiment,
    /// Team sizes, comma separated.
    #[arg(long, default_value = "1,5,10")]
    pub robots: String,
    #[arg(long, default_value_t = 12)]
    pub horizon: usize,
    /// Number of seeds (seed-base, seed-base+1, …).
    #[arg(long, default_value_t = 5)]
    pub seeds: u64,
    #[arg(long, default_value_t = 0)]
    pub seed_base: u64,
    #[arg(long)]
    pub samples: Option<usize>,
    /// First map index (55000 on the training split: its held-out validation maps).
    #[arg(long, default_value_t = 0)]
    pub offset: usize,
    #[arg(long, value_enum, default_value_t = Policy::Learned)]
    pub policy: Policy,
    /// Other team models to run on the same rows (e.g. a Complete-⟨5⟩ model).
    #[arg(long)]
    pub compare: Vec<PathBuf>,
    /// The centralized model for the full-image row.
    #[arg(long)]
    pub central: Option<PathBuf>,
    /// Removal experiment: robots removed, comma separated.
    #[arg(long, default_value = "")]
    pub removed: String,
    #[arg(long)]
    pub removal_step: Option<usize>,
    /// Horizon experiment: target accuracy, percent.
    #[arg(long, default_value_t = 97.0)]
    pub target: f64,
    #[arg(long)]
    pub delta: Option<usize>,
    #[arg(long)]
    pub range: Option<f32>,
    #[arg(long)]
    pub speed: Option<f32>,
    #[arg(long)]
    pub out: PathBuf,
    /// How every row's links fail.
    #[command(flatten)]
    pub links: super::LinkArgs,
    /// Links experiment: drop rates, comma separated (default 0,0.1,0.3,0.5).
    #[arg(long, default_value = "")]
    pub drop_rates: String,
    /// Links experiment: steps late, 0 and/or 1, comma separated (default 0,1).
    #[arg(long, default_value = "")]
    pub delays: String,
}

pub fn run(a: EvalArgs) -> anyhow::Result<()> {
    let device = Device::flex();
    let model = load_model(&a.model, &device)?;
    let compare = a.compare.iter().map(|p| load_model(p, &device)).collect::<Result<Vec<_>, _>>()?;
    let central = a.central.as_ref().map(|p| load_model(p, &device)).transpose()?;
    let split = a.split;
    let spec = a.dataset;
    let ds = open_dataset(&spec, split, &mapswarm::assets::assets_dir())?;
    let req = EvalRequest {
        experiment: a.experiment,
        dataset: spec.to_string(),
        split,
        robots: super::list(&a.robots).map_err(anyhow::Error::msg)?,
        horizon: a.horizon,
        seeds: (a.seed_base..a.seed_base + a.seeds).collect(),
        samples: a.samples,
        offset: a.offset,
        policy: a.policy,
        delta: a.delta,
        range: a.range,
        speed: a.speed,
        removed: super::list(&a.removed).map_err(anyhow::Error::msg)?,
        removal_step: a.removal_step,
        target: a.target,
        links: a.links.links()?,
        drop_rates: super::list(&a.drop_rates).map_err(anyhow::Error::msg)?,
        late: super::list::<u8>(&a.delays)
            .map_err(anyhow::Error::msg)?
            .into_iter()
            .map(|d| match d {
                0 | 1 => Ok(d == 1),
                _ => Err(anyhow::anyhow!("--delays takes 0 or 1 steps, got {d}")),
            })
            .collect::<anyhow::Result<_>>()?,
    };
    let bar = ProgressBar::new(1000);
    bar.set_style(ProgressStyle::with_template("eval [{bar:30}] {percent}% ({elapsed}<{eta})").expect("template"));
    let cancel = || false;
    let progress = |f: f64| bar.set_position((f * 1000.0) as u64);
    let report = run_eval(
        &model,
        &compare,
        central.as_ref(),
        ds.as_ref(),
        &req,
        &EvalControl {
            progress: &progress,
            cancel: &cancel,
        },
    )?;
    bar.finish_and_clear();
    std::fs::write(&a.out, serde_json::to_string_pretty(&report)? + "\n").with_context(|| format!("writing {}", a.out.display()))?;
    let csv = a.out.with_extension("csv");
    std::fs::write(&csv, report.to_csv())?;
    print!("{}", report.to_csv());
    eprintln!(
        "{} robot-steps in {:.1} s ({:.0} robot-steps/s); wrote {} and {}",
        report.robot_steps,
        report.elapsed_s,
        report.robot_steps_per_s,
        a.out.display(),
        csv.display()
    );
    Ok(())
}
