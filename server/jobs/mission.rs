//! One mission as a job: the map it flies over, and the one mission loop
//! ([`crate::mission::run_one`]) with its two consumers on the step stream — each step's
//! JSON line to a sink (the job's step rows) and the Rerun recorder (the `.rrd`, and live
//! to the proxy). Every claimed mission flies through here; the relay reuses its map and
//! header.

use anyhow::Context;

use super::{EngineInner, JobKind, LiveJob, MissionOutcome, MissionSpec};
use crate::brain::LoadedModel;
use crate::mission::{Step, run_one};
use crate::record::{MissionHeader, Recorder};
use crate::world::MapImage;

/// The map a mission flies over, at the model's map size, and its truth if known.
pub fn mission_map(state: &EngineInner, spec: &MissionSpec) -> anyhow::Result<(MapImage, Option<usize>)> {
    let [w, h] = spec.map_size;
    if let Some(map_id) = &spec.map_id {
        let bytes = state.store.map_png(map_id).context("reading the uploaded map")?;
        let channels = state
            .models()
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

/// Where a mission's step lines go: the job's step rows.
pub type StepSink<'a> = dyn FnMut(&Step, &str) -> anyhow::Result<()> + 'a;

/// The one mission loop with its two consumers: each step's JSON line to `sink` (a step is
/// counted once it is there: the event streams read it from there) and the recording
/// (`recordings/<id>.rrd` until it goes to the store, streamed live to `proxy` too).
pub fn fly_mission(
    state: &EngineInner,
    id: &str,
    spec: &MissionSpec,
    model: &LoadedModel,
    live: &LiveJob,
    proxy: Option<&str>,
    sink: &mut StepSink,
) -> anyhow::Result<serde_json::Value> {
    let brain = model.host().context("not a team model")?;
    let grid = model.card.brain.as_ref().context("team model card")?.goal_grid;
    let (map, truth) = mission_map(state, spec)?;
    let mut recorder = Recorder::create(&state.store.recording_path(id), &mission_header(id, spec), &map, truth, proxy)?;
    let horizon = spec.settings.horizon.max(1);
    let mut io_error: Option<anyhow::Error> = None;
    let result = run_one(
        brain,
        grid,
        &map,
        truth,
        spec.map_key(),
        &spec.settings,
        &state.device,
        &mut |step| {
            let written = serde_json::to_string(step)
                .map_err(anyhow::Error::from)
                .and_then(|json| sink(step, &json))
                .and_then(|_| recorder.step(step));
            state.metrics.robot_steps(JobKind::Mission, spec.settings.robots as u64);
            match written {
                Ok(()) => live.step_written(),
                Err(e) => {
                    io_error.get_or_insert(e);
                }
            }
            live.set_progress((step.t + 1) as f64 / horizon as f64);
            !live.cancelled() && io_error.is_none()
        },
    );
    recorder.finish()?;
    if let Some(e) = io_error {
        return Err(e.context("writing the mission's recording"));
    }
    let name = |k: usize| spec.class_names.get(k).cloned().unwrap_or_else(|| k.to_string());
    let outcome = MissionOutcome {
        prediction_name: name(result.prediction),
        truth_name: truth.map(name),
        result,
    };
    Ok(serde_json::to_value(&outcome)?)
}

/// What a mission's recording says about it.
pub fn mission_header(id: &str, spec: &MissionSpec) -> MissionHeader {
    let map = match (&spec.map_id, spec.index) {
        (Some(map_id), _) => format!("uploaded map {map_id}"),
        (None, index) => format!("{} {} #{}", spec.dataset, spec.split, index.unwrap_or(0)),
    };
    MissionHeader {
        id: id.to_string(),
        model: spec.model.clone(),
        map,
        settings: spec.settings.clone(),
    }
}
