//! `mapswarm mission`: one mission on one map, printed (or as JSON), optionally recorded.

use std::path::PathBuf;

use anyhow::{Context, bail};
use burn::prelude::Device;
use clap::Args;

use mapswarm::brain::{LoadedModel, load_model};
use mapswarm::eval::{EvalRequest, Experiment};
use mapswarm::mission::{MissionResult, MissionSettings, Policy, Removal, Step, run_one};
use mapswarm::record::{MissionHeader, Recorder};
use mapswarm::world::{DatasetSpec, Split, open_dataset};

#[derive(Args)]
pub struct MissionArgs {
    #[arg(long)]
    pub model: PathBuf,
    #[arg(long, default_value = "mnist")]
    pub dataset: DatasetSpec,
    #[arg(long, value_enum, default_value_t = Split::Test)]
    pub split: Split,
    #[arg(long, default_value_t = 0)]
    pub index: usize,
    #[arg(long)]
    pub robots: Option<usize>,
    #[arg(long)]
    pub horizon: Option<usize>,
    #[arg(long)]
    pub delta: Option<usize>,
    #[arg(long)]
    pub range: Option<f32>,
    #[arg(long)]
    pub speed: Option<f32>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, value_enum, default_value_t = Policy::Learned)]
    pub policy: Policy,
    /// Remove robots mid-mission: STEP:COUNT, comma separated.
    #[arg(long, default_value = "")]
    pub remove: String,
    /// Write a Rerun recording.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Print the result as JSON.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub links: super::LinkArgs,
}

pub fn run(a: MissionArgs) -> anyhow::Result<()> {
    let device = Device::flex();
    let model = load_model(&a.model, &device)?;
    let brain = model.host().context("a mission needs a team model, not a central one")?;
    let card = &model.card;
    let ds = open_dataset(&a.dataset, a.split, &mapswarm::assets::assets_dir())?;
    let sample = ds.get(a.index)?;
    if ds.map_size() != (card.team.map_size[0], card.team.map_size[1]) {
        bail!(
            "model {} flies over {:?} maps, dataset {} has {:?}",
            model.name,
            card.team.map_size,
            a.dataset,
            ds.map_size()
        );
    }
    let s = settings(&a, &model)?;
    let grid = card.brain.as_ref().expect("team").goal_grid;
    let mut recorder = match &a.record {
        Some(p) => {
            let header = MissionHeader {
                id: format!("cli-{}", a.index),
                model: model.name.clone(),
                map: format!("{} {} #{}", a.dataset, a.split, a.index),
                settings: s.clone(),
            };
            Some(Recorder::create(p, &header, &sample.image, Some(sample.label), None)?)
        }
        None => None,
    };
    let mut record_err = None;
    let mut observe = |step: &Step| {
        if let Some(r) = recorder.as_mut()
            && let Err(e) = r.step(step)
        {
            record_err = Some(e);
            return false;
        }
        true
    };
    let result = run_one(
        brain,
        grid,
        &sample.image,
        Some(sample.label),
        a.index as u64,
        &s,
        &device,
        &mut observe,
    );
    if let Some(e) = record_err {
        return Err(e);
    }
    if let Some(r) = recorder {
        r.finish()?;
    }
    if a.json {
        let out =
            serde_json::json!({ "model": model.name, "dataset": a.dataset.to_string(), "index": a.index, "settings": s, "result": result });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        print_outcome(&result, &ds.class_names()[result.prediction], sample.label);
    }
    if let Some(p) = &a.record {
        eprintln!("recording written to {} (open it with: rerun {})", p.display(), p.display());
    }
    Ok(())
}

/// The mission's settings: the model's team unless the arguments say otherwise, as an
/// evaluation would fly it.
fn settings(a: &MissionArgs, model: &LoadedModel) -> anyhow::Result<MissionSettings> {
    let mut removals = Vec::new();
    for part in a.remove.split(',').filter(|p| !p.is_empty()) {
        let (step, count) = part.split_once(':').context("--remove takes STEP:COUNT")?;
        removals.push(Removal {
            step: step.parse()?,
            count: count.parse()?,
        });
    }
    let req_like = EvalRequest {
        experiment: Experiment::Accuracy,
        dataset: a.dataset.to_string(),
        split: a.split,
        robots: vec![],
        horizon: 0,
        seeds: vec![],
        samples: None,
        offset: 0,
        policy: a.policy,
        delta: a.delta,
        range: a.range,
        speed: a.speed,
        removed: vec![],
        removal_step: None,
        target: 0.0,
        links: a.links.links()?,
        drop_rates: vec![],
        late: vec![],
    };
    let team = &model.card.team;
    let robots = a.robots.unwrap_or(team.robots);
    let mut s = mapswarm::eval::settings_for(model, &req_like, robots, a.horizon.unwrap_or(team.horizon), a.seed);
    s.removals = removals;
    s.links = req_like.links;
    Ok(s)
}

fn print_outcome(result: &MissionResult, class_name: &str, truth: usize) {
    for (i, q) in result.final_beliefs.iter().enumerate() {
        match result.predictions[i] {
            Some(p) => println!("robot {i:>3}: predicts {p} ({:.1}%)", 100.0 * q[p]),
            None => println!("robot {i:>3}: removed"),
        }
    }
    let verdict = if result.correct == Some(true) { "correct" } else { "wrong" };
    println!("team predicts {} ({class_name}), truth {truth}: {verdict}", result.prediction);
}
