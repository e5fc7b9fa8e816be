//! The job engine's state, as data: the models (the shipped ones and those trainings made,
//! added while it runs), the datasets (built-in and uploaded, each opened once), the store
//! (whose jobs table is the queue, on every deployment), the live view of the jobs this
//! process runs, the limits and budgets. The threads that claim jobs are in `pools.rs` and
//! `cluster.rs`; nothing here runs a job.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, OnceLock, RwLock};

use burn::prelude::Device;

use super::{JobKind, LiveJob};
use crate::brain::{LoadedModel, load_model};
use crate::store::{DatabaseUrl, Store};
use crate::train::TrainingDevice;
use crate::world::upload::UploadLimits;
use crate::world::{Dataset, DatasetSpec, Split, WorldError, open_dataset};

/// Budgets that keep one client from exhausting the server.
#[derive(Clone, Debug)]
pub struct Limits {
    /// Most robot-steps (maps × seeds × robots × horizon) one job may ask for.
    pub max_job_robot_steps: u64,
    /// Bytes of recordings, step logs and uploaded maps kept on disk; past it the oldest
    /// finished missions' recordings and step logs are evicted, and uploads answer 507.
    pub disk_quota_bytes: u64,
    /// Decoded pixels all concurrent uploads may hold at once.
    pub upload_pixel_budget: u32,
    /// Jobs of each kind that may wait in the queue; one more answers 429.
    pub queue: usize,
    /// What an uploaded dataset may hold once inflated.
    pub dataset_upload: UploadLimits,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_job_robot_steps: 200_000_000,
            disk_quota_bytes: 4 << 30,
            upload_pixel_budget: 64 << 20,
            queue: 32,
            dataset_upload: UploadLimits::default(),
        }
    }
}

/// How to build an engine.
#[derive(Clone, Debug)]
pub struct EngineOptions {
    pub data: PathBuf,
    pub models: PathBuf,
    pub assets: PathBuf,
    /// Claiming threads: for missions on one machine (none at 0: the node runs no job of
    /// any kind), for every kind on a shared store.
    pub workers: usize,
    /// On one machine: threads for evaluation shards.
    pub eval_workers: usize,
    /// On one machine: trainings run at the same time.
    pub training_workers: usize,
    /// On one machine: cores an evaluation shard runs on (on a shared store, one: every
    /// claiming thread is a core).
    pub shard_threads: usize,
    pub limits: Limits,
    /// Where the rows live: the data folder's SQLite file when `None`.
    pub database: Option<DatabaseUrl>,
    /// With a shared store: bytes of fetched artifacts (models, datasets, checkpoints) the
    /// local cache keeps.
    pub cache_bytes: u64,
    /// How long a claim on a job or shard lasts without a heartbeat before another thread
    /// or worker may take it over.
    pub lease_s: f64,
    /// Maps per evaluation shard.
    pub shard_maps: usize,
    /// The bytes of one stored chunk of a recording or artifact.
    pub store_chunk_bytes: usize,
    /// Where trainings' tensors live (`serve --training-device`).
    pub training_device: TrainingDevice,
}

impl EngineOptions {
    /// Defaults for everything but where the data and the models are.
    pub fn new(data: PathBuf, models: PathBuf) -> Self {
        Self {
            data,
            models,
            assets: crate::assets::assets_dir(),
            workers: 2,
            eval_workers: 1,
            training_workers: 1,
            shard_threads: crate::machine::threads(),
            limits: Limits::default(),
            database: None,
            cache_bytes: 2 << 30,
            lease_s: 30.0,
            shard_maps: 1000,
            store_chunk_bytes: 8 << 20,
            training_device: TrainingDevice::Flex,
        }
    }
}

/// One kind of job's share of the queue: how many may wait, and this process's threads
/// that claim it.
pub struct JobQueue {
    pub capacity: usize,
    pub workers: usize,
}

type DatasetCell = Arc<OnceLock<Result<Arc<dyn Dataset>, WorldError>>>;

pub struct EngineInner {
    pub store: Store,
    /// Read through [`EngineInner::models`]; a finished training adds its model.
    model_table: RwLock<BTreeMap<String, Arc<LoadedModel>>>,
    pub limits: Limits,
    pub assets: PathBuf,
    pub device: Device,
    datasets: Mutex<HashMap<(String, Split), DatasetCell>>,
    /// Datasets actually opened (read from disk or generated) since the start.
    pub dataset_opens: AtomicUsize,
    /// The jobs this process runs now; a job leaves when it ends.
    pub live: Mutex<HashMap<String, Arc<LiveJob>>>,
    /// Counts submissions, to wake the claiming threads at once.
    work_posted: (Mutex<u64>, Condvar),
    pub missions: JobQueue,
    pub evaluations: JobQueue,
    pub trainings: JobQueue,
    pub shutting_down: AtomicBool,
    pub shutdown_tx: tokio::sync::watch::Sender<bool>,
    pub workers: Mutex<Vec<std::thread::JoinHandle<()>>>,
    /// Bytes of the store's files (recordings, step logs, maps).
    pub disk_used: AtomicU64,
    /// Where missions stream live (the proxy's writers' URL on this machine).
    pub live_url: Option<String>,
    pub lease_s: f64,
    /// When this process started (epoch seconds).
    pub started: f64,
    /// What `/metrics` counts in this process.
    pub metrics: super::metrics::ProcessMetrics,
    pub shard_maps: usize,
    pub shard_threads: usize,
    pub store_chunk_bytes: usize,
    pub training_device: TrainingDevice,
    /// With a shared store: what this node fetched of its artifacts.
    pub artifacts: super::artifacts::ArtifactCache,
    /// One dataset brought up to date with the shared store at a time.
    dataset_sync: Mutex<()>,
}

/// The engine its threads share; cheap to clone.
#[derive(Clone)]
pub struct Engine(pub Arc<EngineInner>);

impl std::ops::Deref for Engine {
    type Target = EngineInner;
    fn deref(&self) -> &EngineInner {
        &self.0
    }
}

/// Loads every model directory under `dir` (those with a config.json); a broken one is
/// reported and skipped, so one bad upload cannot keep the server from starting.
pub fn load_models(dir: &std::path::Path, device: &Device) -> BTreeMap<String, Arc<LoadedModel>> {
    let mut models = BTreeMap::new();
    let Ok(entries) = std::fs::read_dir(dir) else {
        tracing::warn!("no models folder at {}", dir.display());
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
            Err(e) => tracing::warn!("skipping model: {e}"),
        }
    }
    models
}

impl Engine {
    /// The engine (`pools::start` starts its threads); running missions stream live to
    /// `live_url`.
    pub fn new(opts: &EngineOptions, live_url: Option<String>) -> anyhow::Result<Self> {
        // A device this build lacks is refused here, not by a training job later.
        opts.training_device.device()?;
        let device = Device::flex();
        let store = Store::open(&opts.data, opts.database.as_ref())?;
        let mut models = load_models(&opts.models, &device);
        // Trained here: they never replace a shipped model of the same name.
        for (name, m) in load_models(&store.trained_models_dir(), &device) {
            models.entry(name).or_insert(m);
        }
        let capacity = opts.limits.queue.max(1);
        // With a shared store, `workers` threads claim every kind; on one machine each kind
        // has its own, and `--workers 0` leaves none.
        let store_shared = store.is_shared();
        let (mission_workers, eval_workers, training_workers) = match (store_shared, opts.workers) {
            (true, n) => (n, n, n),
            (false, 0) => (0, 0, 0),
            (false, n) => (n, opts.eval_workers.max(1), opts.training_workers.max(1)),
        };
        let disk_used = AtomicU64::new(store.files_bytes());
        let inner = EngineInner {
            store,
            model_table: RwLock::new(models),
            limits: opts.limits.clone(),
            assets: opts.assets.clone(),
            device,
            datasets: Mutex::new(HashMap::new()),
            dataset_opens: AtomicUsize::new(0),
            live: Mutex::new(HashMap::new()),
            work_posted: (Mutex::new(0), Condvar::new()),
            missions: JobQueue {
                capacity,
                workers: mission_workers,
            },
            evaluations: JobQueue {
                capacity,
                workers: eval_workers,
            },
            trainings: JobQueue {
                capacity,
                workers: training_workers,
            },
            shutting_down: AtomicBool::new(false),
            shutdown_tx: tokio::sync::watch::channel(false).0,
            workers: Mutex::new(Vec::new()),
            disk_used,
            live_url,
            lease_s: opts.lease_s.clamp(1.0, 3600.0),
            started: crate::store::now(),
            metrics: Default::default(),
            shard_maps: opts.shard_maps.clamp(1, 1_000_000),
            shard_threads: if store_shared { 1 } else { opts.shard_threads.clamp(1, 1024) },
            store_chunk_bytes: opts.store_chunk_bytes.clamp(1, 256 << 20),
            training_device: opts.training_device,
            artifacts: super::artifacts::ArtifactCache::new(opts.data.join("cache").join("blobs"), opts.cache_bytes),
            dataset_sync: Mutex::new(()),
        };
        Ok(Self(Arc::new(inner)))
    }
}

impl EngineInner {
    /// Every model by name (a snapshot: cheap, the models are shared).
    pub fn models(&self) -> BTreeMap<String, Arc<LoadedModel>> {
        self.model_table.read().unwrap_or_else(|p| p.into_inner()).clone()
    }

    pub fn model(&self, name: &str) -> Option<Arc<LoadedModel>> {
        self.model_table.read().unwrap_or_else(|p| p.into_inner()).get(name).cloned()
    }

    /// Serves a model from now on (a finished training's).
    pub fn add_model(&self, model: LoadedModel) {
        self.model_table
            .write()
            .unwrap_or_else(|p| p.into_inner())
            .insert(model.name.clone(), Arc::new(model));
    }

    /// How the world opens the dataset the service calls `name`: a built-in one, or an
    /// uploaded one (a folder under the data directory). Paths are never accepted.
    pub fn dataset_spec(&self, name: &str) -> Result<DatasetSpec, WorldError> {
        if self.store.has_dataset(name) {
            return Ok(DatasetSpec::Folder(self.store.dataset_dir(name)));
        }
        match name.parse::<DatasetSpec>()? {
            DatasetSpec::Folder(_) => Err(WorldError::UnknownDataset(format!("{name} (folders are not served over the API)"))),
            spec => Ok(spec),
        }
    }

    /// Forgets the opened splits of a dataset (it was deleted).
    pub fn forget_dataset(&self, name: &str) {
        if let Ok(spec) = self.dataset_spec(name) {
            let key = spec.to_string();
            self.datasets
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .retain(|(k, _), _| *k != key);
        }
    }

    /// Brings an uploaded dataset's folder up to date with the shared store (another node
    /// took the upload, or it grew), forgetting its opened splits when it changed.
    pub fn sync_dataset(&self, name: &str) -> Result<(), WorldError> {
        if !self.store.is_shared() || !self.store.has_dataset(name) {
            return Ok(());
        }
        let _one = self.dataset_sync.lock().unwrap_or_else(|p| p.into_inner());
        let changed = super::artifacts::sync_dataset(self, name, &self.store.dataset_dir(name))
            .map_err(|e| WorldError::Io(format!("dataset '{name}' from the shared store: {e:#}")))?;
        if changed {
            let key = DatasetSpec::Folder(self.store.dataset_dir(name)).to_string();
            self.datasets
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .retain(|(k, _), _| *k != key);
        }
        Ok(())
    }

    /// A dataset split, opened once however many requests ask for it at the same time.
    pub fn dataset(&self, name: &str, split: Split) -> Result<Arc<dyn Dataset>, WorldError> {
        self.sync_dataset(name)?;
        let spec = self.dataset_spec(name)?;
        let cell = self
            .datasets
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .entry((spec.to_string(), split))
            .or_default()
            .clone();
        cell.get_or_init(|| {
            self.dataset_opens.fetch_add(1, Ordering::SeqCst);
            open_dataset(&spec, split, &self.assets).map(Arc::from)
        })
        .clone()
    }

    pub fn queue(&self, kind: JobKind) -> &JobQueue {
        match kind {
            JobKind::Mission => &self.missions,
            JobKind::Evaluation => &self.evaluations,
            JobKind::Training => &self.trainings,
        }
    }

    /// A job was submitted: this process's idle claiming threads look at once.
    pub fn post_work(&self) {
        let (count, posted) = &self.work_posted;
        *count.lock().unwrap_or_else(|p| p.into_inner()) += 1;
        posted.notify_all();
    }

    /// Waits up to `timeout` for a submission (another process's comes at the next look).
    pub fn wait_for_work(&self, timeout: std::time::Duration) {
        let (count, posted) = &self.work_posted;
        let seen = count.lock().unwrap_or_else(|p| p.into_inner());
        let before = *seen;
        let _ = posted.wait_timeout_while(seen, timeout, |n| *n == before && !self.is_stopping());
    }

    pub fn live_job(&self, id: &str) -> Option<Arc<LiveJob>> {
        self.live.lock().unwrap_or_else(|p| p.into_inner()).get(id).cloned()
    }

    pub fn insert_live(&self, id: &str) -> Arc<LiveJob> {
        let live = Arc::new(LiveJob::new());
        self.live
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(id.to_string(), live.clone());
        live
    }

    pub fn remove_live(&self, id: &str) {
        self.live.lock().unwrap_or_else(|p| p.into_inner()).remove(id);
    }

    /// `bytes` of the store's files were removed.
    pub fn release_disk(&self, bytes: u64) {
        let _ = self
            .disk_used
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |used| Some(used.saturating_sub(bytes)));
    }

    pub fn is_stopping(&self) -> bool {
        self.shutting_down.load(Ordering::SeqCst)
    }
}
