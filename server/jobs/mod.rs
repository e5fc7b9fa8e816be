//! The job engine, below the HTTP API and above the store: what a job is, as data (the
//! validated specs stored in the `request` column, why one was stopped, the live view of
//! one this process runs), the engine's state (`engine`), this process's threads
//! (`pools`), how a claimed job runs (`cluster`), trainings (`training`), artifacts in the
//! shared store (`artifacts`), the live relay (`relay`) and what the process counts
//! (`metrics`). Its kind and status are the store's (`store::job`).

mod artifacts;
mod cluster;
mod engine;
pub mod metrics;
mod mission;
mod pools;
mod relay;
mod training;

pub use crate::store::{INTERRUPTED, JobKind, JobStatus};
pub use artifacts::{publish_dataset_part, sync_models};
pub use engine::{Engine, EngineInner, EngineOptions, JobQueue, Limits, load_models};
pub use mission::{StepSink, fly_mission, mission_header, mission_map};
pub use pools::start;
pub use training::{LineSink, OnCheckpoint};

use std::sync::atomic::{AtomicU8, AtomicU64, AtomicUsize, Ordering};

use serde::{Deserialize, Serialize};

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

/// A job while this process runs it. Its steps are the store's rows, not here: this holds
/// a count, so a running mission's memory does not grow with its length, and the whole
/// thing is dropped once the job ends.
pub struct LiveJob {
    cancel: AtomicU8,
    /// f64 bits of progress 0..1.
    progress: AtomicU64,
    /// Steps written to the store so far.
    steps: AtomicUsize,
}

impl LiveJob {
    pub fn new() -> Self {
        Self {
            cancel: AtomicU8::new(CancelReason::None as u8),
            progress: AtomicU64::new(0f64.to_bits()),
            steps: AtomicUsize::new(0),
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
    /// A resumed job already has `n` steps.
    pub fn set_steps(&self, n: usize) {
        self.steps.store(n, Ordering::SeqCst);
    }
    /// One more step is in the store.
    pub fn step_written(&self) {
        self.steps.fetch_add(1, Ordering::SeqCst);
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
