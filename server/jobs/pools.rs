//! The worker pools of one machine: plain threads (models never run on the async runtime),
//! one set each for missions, evaluations and trainings (`training.rs`), each taking from its own
//! bounded queue so that a long evaluation or training never holds up a mission. A mission is the one mission loop
//! ([`crate::mission::run_one`]) with two consumers on its step stream: the step file
//! (which live event streams and replays both read) and the Rerun recorder. Also here:
//! repairing what a crash left behind, the disk quota, and shutdown.

use std::io::Write;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;

use super::mission::{fly_mission, mission_header, mission_map};
use super::{CancelReason, EvalSpec, INTERRUPTED, Job, JobKind, JobStatus, LiveJob, MissionSpec, end_event};
use super::{Engine, EngineInner, EngineOptions, QueueReceivers};
use crate::brain::LoadedModel;
use crate::eval::{EvalControl, run_eval};
use crate::mission::Step;
use crate::record::Recorder;

/// How long shutdown waits for running jobs to reach their next step.
const SHUTDOWN_JOIN: Duration = Duration::from_secs(6);

/// Starts the engine's threads — claiming ones on a shared store, else a pool per kind —
/// after repairing what a crash left behind.
pub fn start(state: &Engine, opts: &EngineOptions, receivers: QueueReceivers) -> anyhow::Result<()> {
    for id in state.store.take_interrupted_missions() {
        repair_interrupted_mission(state, &id);
    }
    // With a shared store every job is claimed from it (`cluster`), by `--workers` threads
    // (none at `--workers 0`); on one machine each kind has its own pool.
    let shared = state.store.shared().is_some();
    let local = |n: usize| if shared { 0 } else { n };
    let claiming = if shared { opts.workers } else { 0 };
    let pools = [
        ("mission", local(state.missions.workers), receivers.missions),
        ("evaluation", local(state.evaluations.workers), receivers.evaluations),
        ("training", local(state.trainings.workers), receivers.trainings),
    ];
    let mut handles = super::cluster::spawn(state, claiming)?;
    if shared {
        handles.push(super::artifacts::spawn_catalogue(state)?);
        if let Some(url) = state.live_url.clone() {
            handles.push(super::relay::spawn_relay(state, url)?);
        }
    }
    for (name, count, rx) in pools {
        let rx = Arc::new(Mutex::new(rx));
        for k in 0..count {
            let (state, rx) = (state.clone(), rx.clone());
            handles.push(
                std::thread::Builder::new()
                    .name(format!("mapswarm-{name}-{k}"))
                    .spawn(move || worker(state, rx))?,
            );
        }
    }
    *state.workers.lock().unwrap_or_else(|p| p.into_inner()) = handles;
    if !shared {
        super::training::resume_interrupted(state);
    }
    Ok(())
}

fn worker(state: Engine, rx: Arc<Mutex<Receiver<Job>>>) {
    while !state.is_stopping() {
        let job = rx
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .recv_timeout(Duration::from_millis(100));
        match job {
            Ok(job) => {
                // A panic in a job fails that job, not the worker or the server.
                let id = job.id().to_string();
                let run = std::panic::AssertUnwindSafe(|| run_job(&state, job));
                if std::panic::catch_unwind(run).is_err() {
                    let live = state.live_job(&id).unwrap_or_default();
                    let error = "internal error (panic) while running the job";
                    finish_job(&state, &id, &live, JobStatus::Failed, None, Some(error));
                }
            }
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => return,
        }
    }
}

/// Ends a job: its row, its live event streams, and its live state (dropped).
fn finish_job(state: &EngineInner, id: &str, live: &LiveJob, status: JobStatus, result: Option<&serde_json::Value>, error: Option<&str>) {
    if let Err(e) = state.store.finish(id, status, result, error, live.steps()) {
        tracing::error!(job = id, "could not store the job's end: {e}");
    }
    live.finish(end_event(status, error, result));
    state.remove_live(id);
    // A finished job holds no memory: what it freed goes back to the kernel too.
    crate::release_freed_memory();
}

fn run_job(state: &EngineInner, job: Job) {
    let id = job.id().to_string();
    let live = state.live_job(&id).unwrap_or_default();
    if live.cancelled() {
        let (status, error) = live.cancel_reason().end_status();
        finish_job(state, &id, &live, status, None, error);
        return;
    }
    if let Err(e) = state.store.set_status(&id, JobStatus::Running) {
        tracing::error!(job = id, "could not mark the job running: {e}");
    }
    let outcome = match &job {
        Job::Mission { spec, model, .. } => run_mission(state, &id, spec, model, &live),
        Job::Evaluation {
            spec,
            model,
            compare,
            central,
            ..
        } => run_evaluation(state, spec, model, compare, central.as_deref(), &live),
        Job::Training { spec, .. } => super::training::run_training(state, &id, spec, &live),
    };
    let reason = live.cancel_reason();
    match outcome {
        Ok(value) => {
            let (status, error) = reason.end_status();
            finish_job(state, &id, &live, status, Some(&value), error);
        }
        Err(e) => {
            let error = match reason {
                CancelReason::None => format!("{e:#}"),
                CancelReason::User => "cancelled".into(),
                CancelReason::Shutdown => INTERRUPTED.into(),
            };
            let status = if reason == CancelReason::User {
                JobStatus::Cancelled
            } else {
                JobStatus::Failed
            };
            finish_job(state, &id, &live, status, None, Some(&error));
        }
    }
}

/// A mission of this node's queue: its steps to the step file, its files counted against
/// the disk quota.
fn run_mission(
    state: &EngineInner,
    id: &str,
    spec: &MissionSpec,
    model: &LoadedModel,
    live: &LiveJob,
) -> anyhow::Result<serde_json::Value> {
    let mut steps_file = std::io::BufWriter::new(std::fs::File::create(state.store.steps_path(id))?);
    let mut to_file = |_: &Step, json: &str| -> anyhow::Result<()> {
        writeln!(steps_file, "{json}")?;
        Ok(steps_file.flush()?)
    };
    let outcome = fly_mission(state, id, spec, model, live, state.live_url.as_deref(), &mut to_file);
    account_files(state, id);
    outcome
}

fn run_evaluation(
    state: &EngineInner,
    spec: &EvalSpec,
    model: &LoadedModel,
    compare: &[Arc<LoadedModel>],
    central: Option<&LoadedModel>,
    live: &LiveJob,
) -> anyhow::Result<serde_json::Value> {
    let ds = state.dataset(&spec.request.dataset, spec.request.split)?;
    let compare: Vec<LoadedModel> = compare.iter().map(|m| (**m).clone()).collect();
    let progress = |p: f64| live.set_progress(p);
    let cancel = || live.cancelled();
    let control = EvalControl {
        progress: &progress,
        cancel: &cancel,
    };
    let report = run_eval(model, &compare, central, ds.as_ref(), &spec.request, &control)?;
    state.metrics.robot_steps(JobKind::Evaluation, report.robot_steps);
    Ok(serde_json::to_value(&report)?)
}

fn file_len(path: &std::path::Path) -> u64 {
    std::fs::metadata(path).map(|m| m.len()).unwrap_or(0)
}

/// Counts a finished mission's files against the disk quota, then evicts the oldest
/// finished missions' recordings and step logs (never this one's) until it is met.
fn account_files(state: &EngineInner, id: &str) {
    let bytes = file_len(&state.store.recording_path(id)) + file_len(&state.store.steps_path(id));
    let used = state.disk_used.fetch_add(bytes, Ordering::SeqCst) + bytes;
    if used <= state.limits.disk_quota_bytes {
        return;
    }
    let oldest = match state.store.finished_missions_oldest_first() {
        Ok(ids) => ids,
        Err(e) => {
            tracing::error!("disk quota: cannot list missions: {e}");
            return;
        }
    };
    for old in oldest.iter().filter(|o| *o != id) {
        if state.disk_used.load(Ordering::SeqCst) <= state.limits.disk_quota_bytes {
            break;
        }
        for path in [state.store.recording_path(old), state.store.steps_path(old)] {
            let len = file_len(&path);
            if len > 0 && std::fs::remove_file(&path).is_ok() {
                state.release_disk(len);
                tracing::info!(mission = old, "evicted {} to keep the disk quota", path.display());
            }
        }
    }
}

/// Step logs larger than this are not replayed into a new recording after a crash.
const REPAIR_MAX_BYTES: u64 = 256 << 20;

/// After a crash: cuts the mission's step log to its last whole line, sets the mission's
/// step count to the lines left, and rebuilds its recording from them, so it is a valid
/// `.rrd` with the same steps as the replay. If that cannot be done, the recording is
/// removed (the API answers 410) rather than served truncated.
fn repair_interrupted_mission(state: &EngineInner, id: &str) {
    let recording = state.store.recording_path(id);
    match rebuild_from_steps(state, id) {
        Ok(steps) => {
            tracing::info!(mission = id, steps, "interrupted mission: recording rebuilt from its step log");
            let _ = state.store.set_steps(id, steps);
        }
        Err(e) => {
            tracing::warn!(mission = id, "interrupted mission: no recording ({e:#})");
            let _ = std::fs::remove_file(&recording);
            let _ = state.store.set_steps(id, 0);
        }
    }
}

fn rebuild_from_steps(state: &EngineInner, id: &str) -> anyhow::Result<usize> {
    let steps_path = state.store.steps_path(id);
    anyhow::ensure!(file_len(&steps_path) <= REPAIR_MAX_BYTES, "its step log is too large to replay");
    let text = super::whole_lines(&steps_path).context("no step log")?;
    let steps: Vec<Step> = text
        .split(|&b| b == b'\n')
        .filter(|l| !l.is_empty())
        .map(serde_json::from_slice)
        .collect::<Result<_, _>>()
        .context("a step line does not parse")?;
    let row = state.store.job(id)?.context("no such job")?;
    let spec: MissionSpec = serde_json::from_value(row.request)?;
    let (map, truth) = mission_map(state, &spec)?;
    let mut recorder = Recorder::create(&state.store.recording_path(id), &mission_header(id, &spec), &map, truth, None)?;
    for step in &steps {
        recorder.step(step)?;
    }
    recorder.finish()?;
    Ok(steps.len())
}

impl EngineInner {
    /// Stops taking jobs, asks running ones to stop at their next step (their recordings
    /// are finished), waits a few seconds for the workers, then ends every job still
    /// queued — so every event stream ends — and marks whatever did not finish interrupted.
    pub fn shutdown(&self) {
        if self.shutting_down.swap(true, Ordering::SeqCst) {
            return;
        }
        self.shutdown_tx.send_replace(true);
        let unfinished: Vec<Arc<LiveJob>> = self.live.lock().unwrap_or_else(|p| p.into_inner()).values().cloned().collect();
        for job in &unfinished {
            job.cancel(CancelReason::Shutdown);
        }
        let handles: Vec<_> = std::mem::take(&mut *self.workers.lock().unwrap_or_else(|p| p.into_inner()));
        let (done_tx, done_rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for h in handles {
                let _ = h.join();
            }
            let _ = done_tx.send(());
        });
        if done_rx.recv_timeout(SHUTDOWN_JOIN).is_err() {
            tracing::warn!("jobs still running after {SHUTDOWN_JOIN:?}: leaving them");
        }
        let left: Vec<(String, Arc<LiveJob>)> = self.live.lock().unwrap_or_else(|p| p.into_inner()).drain().collect();
        for (id, live) in left {
            finish_job(self, &id, &live, JobStatus::Failed, None, Some(INTERRUPTED));
        }
        if let Err(e) = self.store.interrupt_unfinished() {
            tracing::warn!("could not mark unfinished jobs: {e}");
        }
    }
}
