//! The one way a job runs, on every deployment: a thread (of `mapswarm serve` over SQLite
//! or PostgreSQL, or of `mapswarm worker`) claims a mission, an evaluation shard or a
//! training from the store under a lease that a heartbeat renews, runs it, and ends its
//! row. A process killed with -9 stops renewing: its lease runs out and the next claimant
//! takes the job over — a mission runs again from step 0 (the same steps, since a mission
//! is deterministic), a shard again whole, a training from its last checkpoint in the
//! state.store. One that is stopped (SIGTERM) gives its work back to the queue at once. A
//! mission's steps are the store's rows and its recording goes there in chunks when it
//! ends, so any node streams and serves it.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;

use super::mission::fly_mission;
use super::pools::Lane;
use super::{CancelReason, EvalSpec, JobKind, JobStatus, LiveJob, MissionSpec};
use super::{Engine, EngineInner};
use crate::brain::LoadedModel;
use crate::eval::{
    EvalControl, EvalModels, EvalTallies, Shard, ShardResult, add_shard, assemble_report, eval_shards, plan_eval, run_shard,
};
use crate::store::{Claimed, ShardRow, WorkerRow};

/// How long an idle thread waits before it looks at the queue again (a submission to
/// this process wakes it at once).
const IDLE: Duration = Duration::from_millis(200);

/// Starts a claiming thread per lane, and (with any) this process's entry in the registry
/// of workers, renewed while it runs and removed when it stops.
pub fn spawn(state: &Engine, lanes: &[Lane]) -> anyhow::Result<Vec<std::thread::JoinHandle<()>>> {
    let count = lanes.len();
    if count == 0 {
        return Ok(vec![]);
    }
    let host = super::host_name();
    let prefix = crate::store::owner_prefix(&host, std::process::id());
    let process = format!("{prefix}{}", super::new_id("w"));
    let mut handles: Vec<std::thread::JoinHandle<()>> = lanes
        .iter()
        .enumerate()
        .map(|(k, &lane)| {
            let state = state.clone();
            let owner = format!("{prefix}{k}-{}", super::new_id("w"));
            std::thread::Builder::new()
                .name(format!("mapswarm-claim-{k}"))
                .spawn(move || claim_loop(state, owner, lane))
        })
        .collect::<std::io::Result<_>>()?;
    let entry = WorkerRow {
        id: process,
        host,
        pid: std::process::id(),
        threads: count,
        models: state.models().keys().cloned().collect(),
        started: crate::store::now(),
        running: vec![],
        seen_s_ago: 0.0,
        alive: true,
    };
    // Entered before the first request can ask; the thread renews (or enters it, if the
    // store was away).
    let registered = state.store.register_worker(&entry).is_ok();
    let state = state.clone();
    handles.push(
        std::thread::Builder::new()
            .name("mapswarm-registry".into())
            .spawn(move || stay_registered(state, entry, registered))?,
    );
    Ok(handles)
}

/// Keeps this process in the registry of workers until it stops.
fn stay_registered(state: Engine, entry: WorkerRow, mut registered: bool) {
    let every = Duration::from_secs_f64(state.lease_s / 3.0);
    let mut last = registered.then(Instant::now);
    while !state.is_stopping() {
        if last.is_none_or(|t| t.elapsed() >= every) {
            last = Some(Instant::now());
            let renewed = if registered {
                state.store.worker_seen(&entry.id)
            } else {
                state.store.register_worker(&entry).map(|()| true)
            };
            registered = matches!(renewed, Ok(true));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = state.store.remove_worker(&entry.id);
}

fn claim_loop(state: Engine, owner: String, lane: Lane) {
    tracing::debug!(worker = owner, ?lane, "claiming jobs");
    while !state.is_stopping() {
        match claim_one(&state, &owner, lane) {
            Ok(true) => {}
            Ok(false) => state.wait_for_work(IDLE),
            Err(e) => {
                tracing::warn!(worker = owner, "store: {e:#}");
                std::thread::sleep(IDLE * 5);
            }
        }
    }
}

/// One unit of work of the first of `lane`'s kinds that has one: whether there was one.
fn claim_one(state: &EngineInner, owner: &str, lane: Lane) -> anyhow::Result<bool> {
    let models: Vec<String> = state.models().keys().cloned().collect();
    for &kind in lane {
        if claim_and_run(state, owner, kind, &models)? {
            return Ok(true);
        }
    }
    Ok(false)
}

/// One unit of work of `kind` that needs only `models`: whether there was one.
fn claim_and_run(state: &EngineInner, owner: &str, kind: JobKind, models: &[String]) -> anyhow::Result<bool> {
    let lease = state.lease_s;
    match kind {
        JobKind::Mission | JobKind::Training => {
            let Some(claimed) = state.store.claim_job(kind, owner, models, lease)? else {
                return Ok(false);
            };
            let work: &ClaimedWork = match kind {
                JobKind::Mission => &fly_claimed_mission,
                _ => &super::training::train_claimed,
            };
            run_claimed(state, owner, claimed, work)?;
            Ok(true)
        }
        JobKind::Evaluation => {
            if state
                .store
                .plan_evaluation(models, &mut |_, request| plan_shards(state, request).map_err(|e| format!("{e:#}")))?
            {
                return Ok(true);
            }
            let Some(shard) = state.store.claim_shard(owner, models, lease)? else {
                return Ok(false);
            };
            let job = shard.job.clone();
            if std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run_claimed_shard(state, owner, shard))).is_err() {
                state.store.fail_job(&job, "internal error (panic) while running a shard")?;
            }
            Ok(true)
        }
    }
}

/// Renews a lease every third of it while `work` runs; `renew` answers false once the
/// lease is lost (or the job cancelled), which sets `lost`.
fn with_heartbeat<R>(lease_s: f64, lost: &AtomicBool, renew: impl Fn() -> bool + Sync, work: impl FnOnce() -> R) -> R {
    let done = AtomicBool::new(false);
    std::thread::scope(|scope| {
        scope.spawn(|| {
            let every = Duration::from_secs_f64(lease_s / 3.0);
            let mut last = Instant::now();
            while !done.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(50));
                if last.elapsed() >= every {
                    last = Instant::now();
                    if !renew() {
                        lost.store(true, Ordering::SeqCst);
                        return;
                    }
                }
            }
        });
        // Set on the way out, a panic's too: the scope joins the heartbeat before it unwinds.
        let _stop_heartbeat = SetOnDrop(&done);
        work()
    })
}

struct SetOnDrop<'a>(&'a AtomicBool);

/// Drops a job from this process's live view when it ends, however it ends.
struct RemoveLive<'a>(&'a EngineInner, &'a str);

impl Drop for RemoveLive<'_> {
    fn drop(&mut self) {
        self.0.remove_live(self.1);
    }
}

impl Drop for SetOnDrop<'_> {
    fn drop(&mut self) {
        self.0.store(true, Ordering::SeqCst);
    }
}

/// What a claimed job runs: its result, given the claim, its live view, and whether its
/// lease was lost.
pub type ClaimedWork = dyn Fn(&EngineInner, &Claimed, &LiveJob, &AtomicBool) -> anyhow::Result<serde_json::Value> + Sync;

/// Runs a claimed mission or training under its lease's heartbeat and ends its row. A
/// panic fails that job (as on a single node), not this thread: left running, it would be
/// claimed again and again.
fn run_claimed(state: &EngineInner, owner: &str, claimed: Claimed, work: &ClaimedWork) -> anyhow::Result<()> {
    let id = claimed.id.clone();
    let run = std::panic::AssertUnwindSafe(|| run_owned(state, owner, claimed, work));
    if std::panic::catch_unwind(run).is_err() {
        let error = Some("internal error (panic) while running the job");
        state.store.finish_owned(&id, owner, JobStatus::Failed, None, error, 0)?;
    }
    Ok(())
}

fn run_owned(state: &EngineInner, owner: &str, claimed: Claimed, work: &ClaimedWork) {
    let id = claimed.id.as_str();
    // Seen by this process's API: its progress, its steps, a cancel without waiting for a
    // heartbeat.
    let live = state.insert_live(id);
    let _gone = RemoveLive(state, id);
    let lost = AtomicBool::new(false);
    let renew = || {
        if state.is_stopping() {
            live.cancel(CancelReason::Shutdown);
        }
        match state.store.heartbeat_job(id, owner, state.lease_s, live.progress(), live.steps()) {
            Ok(Some(false)) => true,
            Ok(Some(true)) => {
                live.cancel(CancelReason::User);
                true
            }
            Ok(None) => {
                live.cancel(CancelReason::Shutdown);
                false
            }
            // The store is unreachable: keep going; the lease tells the others.
            Err(_) => true,
        }
    };
    let outcome = if claimed.cancel {
        Err(anyhow::anyhow!("cancelled"))
    } else {
        with_heartbeat(state.lease_s, &lost, renew, || work(state, &claimed, &live, &lost))
    };
    if lost.load(Ordering::SeqCst) {
        tracing::warn!(job = id, "lost its lease: another worker has it");
        return;
    }
    let reason = if claimed.cancel { CancelReason::User } else { live.cancel_reason() };
    let (status, result, error) = match (outcome, reason) {
        (_, CancelReason::Shutdown) => {
            let _ = state.store.release_job(id, owner);
            return;
        }
        (Ok(value), reason) => {
            let (status, error) = reason.end_status();
            (status, Some(value), error.map(str::to_string))
        }
        (Err(_), CancelReason::User) => (JobStatus::Cancelled, None, Some("cancelled".to_string())),
        (Err(e), CancelReason::None) => (JobStatus::Failed, None, Some(format!("{e:#}"))),
    };
    if let Err(e) = state
        .store
        .finish_owned(id, owner, status, result.as_ref(), error.as_deref(), live.steps())
    {
        tracing::error!(job = id, "could not store the job's end: {e}");
    }
    crate::release_freed_memory();
}

/// A claimed mission: its steps to the store's rows, then its recording.
fn fly_claimed_mission(state: &EngineInner, claimed: &Claimed, live: &LiveJob, lost: &AtomicBool) -> anyhow::Result<serde_json::Value> {
    let id = claimed.id.as_str();
    let spec: MissionSpec = serde_json::from_value(claimed.request.clone()).context("the mission's request")?;
    let model = state
        .model(&spec.model)
        .with_context(|| format!("no model '{}' on this worker", spec.model))?;
    // Taken over from a lost claimant: it runs again from step 0 (the same steps).
    state.store.truncate_steps(id, 0)?;
    let mut to_rows = |step: &crate::mission::Step, json: &str| -> anyhow::Result<()> {
        if state.is_stopping() {
            live.cancel(CancelReason::Shutdown);
        }
        if lost.load(Ordering::SeqCst) {
            live.cancel(CancelReason::Shutdown);
            anyhow::bail!("lost the lease");
        }
        Ok(state.store.add_step(id, step.t, json)?)
    };
    let value = fly_mission(state, id, &spec, &model, live, state.live_url.as_deref(), &mut to_rows);
    // A mission whose recording cannot be kept has not delivered: it fails, saying why.
    store_recording(state, id)?;
    value
}

/// Moves a finished recording from this machine's disk into the shared store, in chunks;
/// the local copy goes only once the store has it all.
fn store_recording(state: &EngineInner, id: &str) -> anyhow::Result<()> {
    let path = state.store.recording_path(id);
    if !path.exists() {
        tracing::warn!(mission = id, "no recording to store");
        return Ok(());
    }
    let stored = state
        .store
        .put_recording_file(id, &path, state.store_chunk_bytes)
        .with_context(|| format!("the recording could not be stored (its local copy stays at {})", path.display()))?;
    tracing::debug!(mission = id, bytes = stored, "recording stored");
    let _ = std::fs::remove_file(&path);
    if let Err(e) = keep_quota(state, id) {
        tracing::warn!("disk quota: {e}");
    }
    Ok(())
}

/// The database's recordings and step logs under `--disk-quota-mb`: past it, the oldest
/// finished missions' (never `id`'s) are dropped, as a single node drops their files.
fn keep_quota(state: &EngineInner, id: &str) -> anyhow::Result<()> {
    let used = || -> anyhow::Result<u64> {
        let (rrd, steps) = state.store.mission_bytes()?;
        Ok((rrd + steps).max(0) as u64)
    };
    if used()? <= state.limits.disk_quota_bytes {
        return Ok(());
    }
    for old in state.store.finished_missions_oldest_first()?.iter().filter(|o| *o != id) {
        state.store.evict_mission(old)?;
        tracing::info!(mission = old, "evicted its recording and step log to keep the disk quota");
        if used()? <= state.limits.disk_quota_bytes {
            break;
        }
    }
    Ok(())
}

/// The models an evaluation names, from this worker's table.
struct Models {
    model: std::sync::Arc<LoadedModel>,
    compare: Vec<LoadedModel>,
    central: Option<std::sync::Arc<LoadedModel>>,
}

impl Models {
    fn of(state: &EngineInner, spec: &EvalSpec) -> anyhow::Result<Self> {
        let get = |name: &str| state.model(name).with_context(|| format!("no model '{name}' on this worker"));
        Ok(Self {
            model: get(&spec.model)?,
            compare: spec
                .compare
                .iter()
                .map(|n| get(n).map(|m| (*m).clone()))
                .collect::<anyhow::Result<_>>()?,
            central: spec.central.as_deref().map(get).transpose()?,
        })
    }
    fn eval(&self) -> EvalModels<'_> {
        EvalModels {
            model: &self.model,
            compare: &self.compare,
            central: self.central.as_deref(),
        }
    }
}

/// An evaluation's shards (as JSON), from its request: the same plan on every worker.
fn plan_shards(state: &EngineInner, request: &serde_json::Value) -> anyhow::Result<Vec<String>> {
    let spec: EvalSpec = serde_json::from_value(request.clone()).context("the evaluation's request")?;
    let models = Models::of(state, &spec)?;
    let ds = state.dataset(&spec.request.dataset, spec.request.split)?;
    let plan = plan_eval(models.eval(), ds.len(), &spec.request)?;
    let shards = eval_shards(&plan, &spec.request, models.central.is_some(), state.shard_maps);
    shards.iter().map(|s| Ok(serde_json::to_string(s)?)).collect()
}

fn run_claimed_shard(state: &EngineInner, owner: &str, row: ShardRow) {
    let started = Instant::now();
    let lost = AtomicBool::new(false);
    let renew = || state.store.heartbeat_shard(&row.job, row.k, owner, state.lease_s).unwrap_or(true);
    let computed = (|| -> anyhow::Result<(EvalSpec, Models, ShardResult)> {
        let spec: EvalSpec = serde_json::from_value(row.request.clone()).context("the evaluation's request")?;
        let shard: Shard = serde_json::from_str(&row.spec).context("the shard's spec")?;
        let models = Models::of(state, &spec)?;
        let ds = state.dataset(&spec.request.dataset, spec.request.split)?;
        let plan = plan_eval(models.eval(), ds.len(), &spec.request)?;
        let cancel = || lost.load(Ordering::SeqCst) || state.is_stopping();
        let ctl = EvalControl {
            progress: &|_| {},
            cancel: &cancel,
        };
        let result = with_heartbeat(state.lease_s, &lost, renew, || {
            run_shard(models.eval(), ds.as_ref(), &spec.request, &plan, &shard, &ctl, state.shard_threads)
        })?;
        Ok((spec, models, result))
    })();
    if lost.load(Ordering::SeqCst) {
        return;
    }
    if state.is_stopping() {
        let _ = state.store.release_shard(&row.job, row.k, owner);
        return;
    }
    let (spec, models, result) = match computed {
        Ok(c) => c,
        Err(e) => {
            let _ = state.store.fail_job(&row.job, &format!("{e:#}"));
            return;
        }
    };
    let ran_s = started.elapsed().as_secs_f64();
    let mut merge = |parts: &[(String, String)]| merge_report(state, &spec, &models, parts, row.created).map_err(|e| format!("{e:#}"));
    let text = serde_json::to_string(&result).unwrap_or_default();
    if let Err(e) = state.store.complete_shard(&row.job, row.k, owner, &text, &mut merge) {
        tracing::error!(evaluation = row.job, "could not store a shard: {e}");
    }
    tracing::debug!(
        evaluation = row.job,
        shard = row.k,
        ran_s,
        stored_s = started.elapsed().as_secs_f64() - ran_s,
        "shard done"
    );
}

/// The report of an evaluation whose shards are all done: their counts summed, then the
/// same assembly as in one process.
fn merge_report(
    state: &EngineInner,
    spec: &EvalSpec,
    models: &Models,
    parts: &[(String, String)],
    started: f64,
) -> anyhow::Result<serde_json::Value> {
    let ds = state.dataset(&spec.request.dataset, spec.request.split)?;
    let plan = plan_eval(models.eval(), ds.len(), &spec.request)?;
    let mut tallies = EvalTallies::default();
    for (shard, result) in parts {
        let shard: Shard = serde_json::from_str(shard)?;
        let result: ShardResult = serde_json::from_str(result)?;
        add_shard(&mut tallies, &shard, &result)?;
    }
    let elapsed = (crate::store::now() - started).max(0.0);
    let report = assemble_report(models.eval(), ds.map_size(), &spec.request, &plan, &tallies, elapsed)?;
    Ok(serde_json::to_value(&report)?)
}
