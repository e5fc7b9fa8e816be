//! Shared state of a running server: the models, datasets, store, the bounded job queue
//! and its worker threads, and the live view of running jobs (steps so far, progress,
//! cancellation). Workers run off the async runtime, on plain threads.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use burn::prelude::Device;

use super::jobs::{Job, run_job};
use super::store::Store;
use crate::brain::{LoadedModel, load_model};
use crate::world::{Dataset, DatasetSpec, Split, WorldError, open_dataset};

/// Why a job was asked to stop.
pub const CANCEL_NONE: u8 = 0;
pub const CANCEL_USER: u8 = 1;
pub const CANCEL_SHUTDOWN: u8 = 2;

/// A job while it is queued or running (and a mission's step log once it ran).
pub struct LiveJob {
    pub cancel: AtomicU8,
    /// f64 bits of progress 0..1.
    progress: AtomicU64,
    /// Each step as JSON, in order (missions).
    pub steps: Mutex<Vec<Arc<str>>>,
    /// The final SSE event's data once the job ended.
    pub end: Mutex<Option<String>>,
    pub done: AtomicBool,
    pub tx: tokio::sync::watch::Sender<usize>,
}

impl LiveJob {
    pub fn new() -> Self {
        Self {
            cancel: AtomicU8::new(CANCEL_NONE),
            progress: AtomicU64::new(0f64.to_bits()),
            steps: Mutex::new(Vec::new()),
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
    pub fn push_step(&self, json: String) {
        let n = {
            let mut steps = self.steps.lock().unwrap_or_else(|p| p.into_inner());
            steps.push(json.into());
            steps.len()
        };
        self.tx.send_replace(n);
    }
    pub fn finish(&self, end: String) {
        *self.end.lock().unwrap_or_else(|p| p.into_inner()) = Some(end);
        self.done.store(true, Ordering::SeqCst);
        self.tx.send_modify(|_| {}); // wake the event streams: the count is unchanged, `done` is new
    }
    pub fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed) != CANCEL_NONE
    }
}

impl Default for LiveJob {
    fn default() -> Self {
        Self::new()
    }
}

pub struct Inner {
    pub store: Store,
    pub models: BTreeMap<String, Arc<LoadedModel>>,
    pub token: Option<String>,
    pub assets: PathBuf,
    pub device: Device,
    datasets: Mutex<HashMap<(String, Split), Arc<dyn Dataset>>>,
    pub live: Mutex<HashMap<String, Arc<LiveJob>>>,
    queue: SyncSender<Job>,
    pub shutting_down: AtomicBool,
    pub shutdown_tx: tokio::sync::watch::Sender<bool>,
    workers: Mutex<Vec<std::thread::JoinHandle<()>>>,
    pub worker_count: usize,
    pub queue_capacity: usize,
}

/// The state handlers share; cheap to clone.
#[derive(Clone)]
pub struct AppState(pub Arc<Inner>);

impl std::ops::Deref for AppState {
    type Target = Inner;
    fn deref(&self) -> &Inner {
        &self.0
    }
}

/// How to build a server's state.
#[derive(Clone, Debug)]
pub struct StateOptions {
    pub data: PathBuf,
    pub models: PathBuf,
    pub assets: PathBuf,
    pub token: Option<String>,
    pub workers: usize,
    pub queue: usize,
}

/// Loads every model directory under `dir` (those with a config.json); a broken one is
/// reported and skipped, so one bad upload cannot keep the server from starting.
pub fn load_models(dir: &std::path::Path, device: &Device) -> BTreeMap<String, Arc<LoadedModel>> {
    let mut models = BTreeMap::new();
    let Ok(entries) = std::fs::read_dir(dir) else {
        eprintln!("warning: no models folder at {}", dir.display());
        return models;
    };
    let mut dirs: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("config.json").is_file())
        .collect();
    dirs.sort();
    for d in dirs {
        match load_model(&d, device) {
            Ok(m) => {
                models.insert(m.name.clone(), Arc::new(m));
            }
            Err(e) => eprintln!("warning: skipping model: {e}"),
        }
    }
    models
}

impl AppState {
    pub fn new(opts: &StateOptions) -> anyhow::Result<Self> {
        let device = Device::flex();
        let store = Store::open(&opts.data)?;
        let models = load_models(&opts.models, &device);
        let (queue, rx) = std::sync::mpsc::sync_channel::<Job>(opts.queue.max(1));
        let inner = Arc::new(Inner {
            store,
            models,
            token: opts.token.clone(),
            assets: opts.assets.clone(),
            device,
            datasets: Mutex::new(HashMap::new()),
            live: Mutex::new(HashMap::new()),
            queue,
            shutting_down: AtomicBool::new(false),
            shutdown_tx: tokio::sync::watch::channel(false).0,
            workers: Mutex::new(Vec::new()),
            worker_count: opts.workers.max(1),
            queue_capacity: opts.queue.max(1),
        });
        let rx = Arc::new(Mutex::new(rx));
        let mut handles = Vec::new();
        for k in 0..inner.worker_count {
            let (inner, rx) = (inner.clone(), rx.clone());
            handles.push(
                std::thread::Builder::new()
                    .name(format!("mapswarm-worker-{k}"))
                    .spawn(move || worker(inner, rx))?,
            );
        }
        *inner.workers.lock().unwrap_or_else(|p| p.into_inner()) = handles;
        Ok(Self(inner))
    }

    /// A dataset split, opened once and kept.
    pub fn dataset(&self, name: &str, split: Split) -> Result<Arc<dyn Dataset>, WorldError> {
        let spec: DatasetSpec = name.parse()?;
        if matches!(spec, DatasetSpec::Folder(_)) {
            return Err(WorldError::UnknownDataset(format!("{name} (folders are not served over the API)")));
        }
        let key = (spec.to_string(), split);
        if let Some(ds) = self.datasets.lock().unwrap_or_else(|p| p.into_inner()).get(&key) {
            return Ok(ds.clone());
        }
        let ds: Arc<dyn Dataset> = Arc::from(open_dataset(&spec, split, &self.assets)?);
        self.datasets.lock().unwrap_or_else(|p| p.into_inner()).insert(key, ds.clone());
        Ok(ds)
    }

    /// Queues a job, or gives it back when the queue is full.
    #[allow(clippy::result_large_err)]
    pub fn enqueue(&self, job: Job) -> Result<(), Job> {
        match self.queue.try_send(job) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(job)) | Err(TrySendError::Disconnected(job)) => Err(job),
        }
    }

    pub fn live_job(&self, id: &str) -> Option<Arc<LiveJob>> {
        self.live.lock().unwrap_or_else(|p| p.into_inner()).get(id).cloned()
    }

    /// Stops taking jobs, asks running ones to stop (they finish writing their recordings),
    /// waits for the workers and marks whatever did not finish as interrupted.
    pub fn shutdown(&self) {
        if self.shutting_down.swap(true, Ordering::SeqCst) {
            return;
        }
        self.shutdown_tx.send_replace(true);
        for job in self.live.lock().unwrap_or_else(|p| p.into_inner()).values() {
            if !job.done.load(Ordering::SeqCst) {
                job.cancel.store(CANCEL_SHUTDOWN, Ordering::SeqCst);
            }
        }
        let handles: Vec<_> = std::mem::take(&mut *self.workers.lock().unwrap_or_else(|p| p.into_inner()));
        for h in handles {
            let _ = h.join();
        }
        if let Err(e) = self.store.interrupt_unfinished() {
            eprintln!("warning: could not mark unfinished jobs: {e}");
        }
    }
}

fn worker(inner: Arc<Inner>, rx: Arc<Mutex<Receiver<Job>>>) {
    let state = AppState(inner);
    loop {
        if state.shutting_down.load(Ordering::SeqCst) {
            return;
        }
        let job = {
            let rx = rx.lock().unwrap_or_else(|p| p.into_inner());
            rx.recv_timeout(Duration::from_millis(100))
        };
        match job {
            Ok(job) => {
                // A panic in a job fails that job, not the worker or the server.
                let id = job.id().to_string();
                let st = state.clone();
                if std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run_job(&st, job))).is_err() {
                    let _ = state
                        .store
                        .finish(&id, "failed", None, Some("internal error (panic) while running the job"), 0);
                    if let Some(live) = state.live_job(&id) {
                        live.finish(serde_json::json!({"status": "failed", "error": "internal error"}).to_string());
                    }
                }
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => continue,
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => return,
        }
    }
}
