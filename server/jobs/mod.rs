//! The job engine, below the HTTP API and above the store: what a job is, as data (the
//! validated specs stored in the `request` column, why one was stopped, the live view of
//! one queued or running), the engine's state (`engine`), the pools of one machine
//! (`pools`), the claims of a deployment past one (`cluster`), trainings (`training`),
//! artifacts in the shared store (`artifacts`), the live relay (`relay`) and what the
//! process counts (`metrics`). Its kind and status are the store's (`store::job`).

mod artifacts;
mod cluster;
mod engine;
pub mod metrics;
mod mission;
mod pools;
mod relay;
mod training;

pub use crate::store::{INTERRUPTED, JobKind, JobStatus};
pub use artifacts::{PARTS_STAMP, dataset_part, sync_models};
pub use engine::{Engine, EngineInner, EngineOptions, JobQueue, Limits, QueueReceivers, load_models};
pub use mission::{StepSink, fly_mission, mission_header, mission_map};
pub use pools::start;
pub use training::{LineSink, OnCheckpoint};

use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU64, AtomicUsize, Ordering};

use serde::{Deserialize, Serialize};

use crate::brain::LoadedModel;
use crate::eval::EvalRequest;
use crate::mission::MissionSettings;
use crate::world::Split;

/// Why a job was asked to stop.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum CancelReason {
    None = 0,
    /// `DELETE` on the job.
    User = 1,
    /// The server is stopping (SIGTERM).
    Shutdown = 2,
}

impl CancelReason {
    fn from_u8(v: u8) -> Self {
        match v {
            1 => CancelReason::User,
            2 => CancelReason::Shutdown,
            _ => CancelReason::None,
        }
    }

    /// The status and error a job ends with after being stopped for this reason.
    pub fn end_status(self) -> (JobStatus, Option<&'static str>) {
        match self {
            CancelReason::None => (JobStatus::Done, None),
            CancelReason::User => (JobStatus::Cancelled, None),
            CancelReason::Shutdown => (JobStatus::Failed, Some(INTERRUPTED)),
        }
    }
}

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

impl MissionSpec {
    /// The key of the mission's random stream: the dataset index, or a hash of the map id.
    pub fn map_key(&self) -> u64 {
        self.index.map(|i| i as u64).unwrap_or_else(|| {
            crate::mix_seed(
                0,
                self.map_id
                    .as_deref()
                    .unwrap_or("")
                    .bytes()
                    .fold(0u64, |h, b| h.wrapping_mul(131).wrapping_add(b as u64)),
            )
        })
    }
}

/// A validated evaluation, as stored in the `request` column.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EvalSpec {
    pub model: String,
    pub compare: Vec<String>,
    pub central: Option<String>,
    pub request: EvalRequest,
}

/// A validated training, as stored in the `request` column: the model it makes and every
/// setting of `mapswarm train`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainingSpec {
    /// The model's name once trained (`/api/models`).
    pub name: String,
    /// The service's name of the dataset (built-in or uploaded).
    pub dataset: String,
    #[serde(flatten)]
    pub settings: crate::train::TrainingSettings,
    /// Robot-steps of the whole run (what the job-size budget was checked against).
    pub robot_steps: u64,
}

/// A job as a worker receives it: the spec and the models it needs, already loaded.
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
    Training {
        id: String,
        spec: Box<TrainingSpec>,
    },
}

impl Job {
    pub fn id(&self) -> &str {
        match self {
            Job::Mission { id, .. } | Job::Evaluation { id, .. } | Job::Training { id, .. } => id,
        }
    }
    /// The models a worker must hold to run it.
    pub fn needs(&self) -> Vec<String> {
        match self {
            Job::Mission { model, .. } => vec![model.name.clone()],
            Job::Evaluation {
                model, compare, central, ..
            } => std::iter::once(model)
                .chain(compare)
                .chain(central)
                .map(|m| m.name.clone())
                .collect(),
            Job::Training { .. } => vec![],
        }
    }
    pub fn kind(&self) -> JobKind {
        match self {
            Job::Mission { .. } => JobKind::Mission,
            Job::Evaluation { .. } => JobKind::Evaluation,
            Job::Training { .. } => JobKind::Training,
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

/// The data of a mission's final SSE event, the same text live and in a replay.
pub fn end_event(status: JobStatus, error: Option<&str>, result: Option<&serde_json::Value>) -> String {
    serde_json::json!({"status": status, "error": error, "result": result}).to_string()
}

/// A job while it is queued or running. Its steps are in the step file, not here: this
/// holds a count, so a running mission's memory does not grow with its length, and the
/// whole thing is dropped once the job ends.
pub struct LiveJob {
    cancel: AtomicU8,
    /// f64 bits of progress 0..1.
    progress: AtomicU64,
    /// Steps written (and flushed) to the step file so far.
    steps: AtomicUsize,
    /// The final SSE event's data once the job ended.
    end: Mutex<Option<String>>,
    done: AtomicBool,
    /// Bumped whenever `steps` or `done` change, to wake the event streams.
    pub tx: tokio::sync::watch::Sender<usize>,
}

impl LiveJob {
    pub fn new() -> Self {
        Self {
            cancel: AtomicU8::new(CancelReason::None as u8),
            progress: AtomicU64::new(0f64.to_bits()),
            steps: AtomicUsize::new(0),
            end: Mutex::new(None),
            done: AtomicBool::new(false),
            tx: tokio::sync::watch::channel(0).0,
        }
    }
    pub fn progress(&self) -> f64 {
        f64::from_bits(self.progress.load(Ordering::Relaxed))
    }
    pub fn set_progress(&self, p: f64) {
        self.progress.store(p.to_bits(), Ordering::Relaxed);
    }
    pub fn steps(&self) -> usize {
        self.steps.load(Ordering::SeqCst)
    }
    /// A resumed job's step file already holds `n` lines.
    pub fn set_steps(&self, n: usize) {
        self.steps.store(n, Ordering::SeqCst);
    }
    /// One more step is in the step file.
    pub fn step_written(&self) {
        let n = self.steps.fetch_add(1, Ordering::SeqCst) + 1;
        self.tx.send_replace(n);
    }
    pub fn finish(&self, end: String) {
        *self.end.lock().unwrap_or_else(|p| p.into_inner()) = Some(end);
        self.done.store(true, Ordering::SeqCst);
        self.tx.send_modify(|_| {});
    }
    pub fn is_done(&self) -> bool {
        self.done.load(Ordering::SeqCst)
    }
    pub fn end(&self) -> Option<String> {
        self.end.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }
    pub fn cancel(&self, reason: CancelReason) {
        let _ = self
            .cancel
            .compare_exchange(CancelReason::None as u8, reason as u8, Ordering::SeqCst, Ordering::SeqCst);
    }
    pub fn cancel_reason(&self) -> CancelReason {
        CancelReason::from_u8(self.cancel.load(Ordering::SeqCst))
    }
    pub fn cancelled(&self) -> bool {
        self.cancel_reason() != CancelReason::None
    }
}

impl Default for LiveJob {
    fn default() -> Self {
        Self::new()
    }
}

static COUNTER: AtomicU64 = AtomicU64::new(1);

/// A fresh id: prefix, then 12 hex digits.
pub fn new_id(prefix: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    format!(
        "{prefix}-{:012x}",
        crate::mix_seed(nanos, n ^ std::process::id() as u64) & 0xFFFF_FFFF_FFFF
    )
}

/// Cuts a job's step log to its last whole line (a crash may have cut the last one) and
/// returns what is left.
pub fn whole_lines(path: &std::path::Path) -> std::io::Result<Vec<u8>> {
    let mut text = std::fs::read(path)?;
    let whole = text.iter().rposition(|&b| b == b'\n').map(|k| k + 1).unwrap_or(0);
    if whole < text.len() {
        text.truncate(whole);
        std::fs::write(path, &text)?;
    }
    Ok(text)
}

/// This machine's name (`gethostname`), for the registry and the lease owners.
pub fn host_name() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: the buffer is writable for its length; gethostname NUL-terminates within it.
    let ok = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) } == 0;
    let end = buf.iter().position(|&b| b == 0).unwrap_or(0);
    match std::str::from_utf8(&buf[..end]) {
        Ok(name) if ok && !name.is_empty() => name.to_string(),
        _ => "host".into(),
    }
}
