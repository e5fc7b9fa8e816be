//! Mission and evaluation jobs as the workers run them. A mission is the one mission loop
//! ([`crate::mission::run_one`]) with three consumers on its step stream: the live log
//! (SSE), the step file (replay after a restart) and the Rerun recorder.

use std::io::Write;
use std::sync::Arc;
use std::sync::atomic::Ordering;

use anyhow::Context;
use serde::{Deserialize, Serialize};

use super::state::{AppState, CANCEL_NONE, CANCEL_SHUTDOWN, CANCEL_USER, LiveJob};
use crate::brain::LoadedModel;
use crate::eval::{EvalControl, EvalRequest, run_eval};
use crate::mission::{MissionSettings, run_one};
use crate::record::Recorder;
use crate::world::{MapImage, Split};

/// A validated mission, as stored in the `request` column.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct MissionSpec {
    pub model: String,
    pub dataset: String,
    pub split: Split,
    pub index: Option<usize>,
    pub map_id: Option<String>,
    pub settings: MissionSettings,
    pub class_names: Vec<String>,
    pub map_size: [usize; 2],
}

/// A validated evaluation, as stored in the `request` column.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EvalSpec {
    pub model: String,
    pub compare: Vec<String>,
    pub central: Option<String>,
    pub request: EvalRequest,
}

pub enum Job {
    Mission {
        id: String,
        spec: MissionSpec,
        model: Arc<LoadedModel>,
    },
    Evaluation {
        id: String,
        spec: EvalSpec,
        model: Arc<LoadedModel>,
        compare: Vec<Arc<LoadedModel>>,
        central: Option<Arc<LoadedModel>>,
    },
}

impl Job {
    pub fn id(&self) -> &str {
        match self {
            Job::Mission { id, .. } | Job::Evaluation { id, .. } => id,
        }
    }
}

/// The mission outcome the API shows: the loop's result with the class names beside it.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct MissionOutcome {
    #[serde(flatten)]
    pub result: crate::mission::MissionResult,
    pub prediction_name: String,
    pub truth_name: Option<String>,
}

fn end_status(live: &LiveJob) -> (&'static str, Option<&'static str>) {
    match live.cancel.load(Ordering::SeqCst) {
        CANCEL_NONE => ("done", None),
        CANCEL_USER => ("cancelled", None),
        CANCEL_SHUTDOWN => ("failed", Some("interrupted")),
        _ => ("failed", Some("stopped")),
    }
}

pub fn run_job(state: &AppState, job: Job) {
    let id = job.id().to_string();
    let live = state.live_job(&id).unwrap_or_default();
    if live.cancelled() {
        let (status, error) = end_status(&live);
        let _ = state.store.finish(&id, status, None, error, 0);
        live.finish(serde_json::json!({"status": status, "error": error}).to_string());
        return;
    }
    let _ = state.store.set_status(&id, "running");
    let outcome = match &job {
        Job::Mission { spec, model, .. } => run_mission(state, &id, spec, model, &live),
        Job::Evaluation {
            spec,
            model,
            compare,
            central,
            ..
        } => run_evaluation(state, spec, model, compare, central.as_deref(), &live),
    };
    match outcome {
        Ok((value, steps)) => {
            let (status, error) = end_status(&live);
            let _ = state.store.finish(&id, status, Some(&value), error, steps as i64);
            live.finish(serde_json::json!({"status": status, "error": error, "result": value}).to_string());
        }
        Err(e) => {
            let (status, error) = match end_status(&live) {
                ("done", _) => ("failed", format!("{e:#}")),
                (s, err) => (s, err.unwrap_or("cancelled").to_string()),
            };
            let _ = state.store.finish(&id, status, None, Some(&error), 0);
            live.finish(serde_json::json!({"status": status, "error": error}).to_string());
        }
    }
}

/// The map a mission flies over, at the model's map size, and its truth if known.
pub fn mission_map(state: &AppState, spec: &MissionSpec) -> anyhow::Result<(MapImage, Option<usize>)> {
    let [w, h] = spec.map_size;
    if let Some(map_id) = &spec.map_id {
        let bytes = std::fs::read(state.store.map_path(map_id)).context("reading the uploaded map")?;
        let channels = state
            .models
            .get(&spec.model)
            .and_then(|m| m.card.brain.as_ref().map(|b| b.channels))
            .unwrap_or(3);
        let img = MapImage::decode(&bytes, channels)?;
        Ok((img.resized(w, h), None))
    } else {
        let ds = state.dataset(&spec.dataset, spec.split)?;
        let sample = ds.get(spec.index.unwrap_or(0))?;
        Ok((sample.image, Some(sample.label)))
    }
}

fn run_mission(
    state: &AppState,
    id: &str,
    spec: &MissionSpec,
    model: &LoadedModel,
    live: &LiveJob,
) -> anyhow::Result<(serde_json::Value, usize)> {
    let brain = model.brain().context("not a team model")?;
    let grid = model.card.brain.as_ref().context("team model card")?.goal_grid;
    let (map, truth) = mission_map(state, spec)?;
    let mut recorder = Recorder::create(&state.store.recording_path(id), id, &map, truth)?;
    let mut steps_file = std::io::BufWriter::new(std::fs::File::create(state.store.steps_path(id))?);
    let key = spec.index.map(|i| i as u64).unwrap_or_else(|| {
        crate::mix_seed(
            0,
            spec.map_id
                .as_deref()
                .unwrap_or("")
                .bytes()
                .fold(0u64, |h, b| h.wrapping_mul(131).wrapping_add(b as u64)),
        )
    });
    let horizon = spec.settings.horizon.max(1);
    let mut io_error: Option<anyhow::Error> = None;
    let result = run_one(brain, grid, &map, truth, key, &spec.settings, &state.device, &mut |step| {
        let json = serde_json::to_string(step).expect("a step serializes");
        if let Err(e) = writeln!(steps_file, "{json}")
            .map_err(anyhow::Error::from)
            .and_then(|_| recorder.step(step))
        {
            io_error.get_or_insert(e);
        }
        live.push_step(json);
        live.set_progress((step.t + 1) as f64 / horizon as f64);
        !live.cancelled() && io_error.is_none()
    });
    steps_file.flush()?;
    recorder.finish()?;
    if let Some(e) = io_error {
        return Err(e.context("writing the mission's recording"));
    }
    let name = |k: usize| spec.class_names.get(k).cloned().unwrap_or_else(|| k.to_string());
    let steps = result.steps;
    let outcome = MissionOutcome {
        prediction_name: name(result.prediction),
        truth_name: truth.map(name),
        result,
    };
    Ok((serde_json::to_value(&outcome)?, steps))
}

fn run_evaluation(
    state: &AppState,
    spec: &EvalSpec,
    model: &LoadedModel,
    compare: &[Arc<LoadedModel>],
    central: Option<&LoadedModel>,
    live: &LiveJob,
) -> anyhow::Result<(serde_json::Value, usize)> {
    let ds = state.dataset(&spec.request.dataset, spec.request.split)?;
    let compare: Vec<LoadedModel> = compare.iter().map(|m| (**m).clone()).collect();
    let progress = |p: f64| live.set_progress(p);
    let cancel = || live.cancelled();
    let report = run_eval(
        model,
        &compare,
        central,
        ds.as_ref(),
        &spec.request,
        &EvalControl {
            progress: &progress,
            cancel: &cancel,
        },
    )?;
    Ok((serde_json::to_value(&report)?, 0))
}
