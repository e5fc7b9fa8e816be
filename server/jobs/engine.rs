//! The job engine's state, as data: the models (the shipped ones and those trainings made,
//! added while it runs), the datasets (built-in and uploaded, each opened once), the store,
//! the three job queues of one machine, the live view of unfinished jobs, the limits and
//! budgets. The threads that take from the queues are in `pools.rs`; nothing here runs a
//! job.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex, OnceLock, RwLock};

use burn::prelude::Device;

use super::{Job, JobKind, LiveJob};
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
    /// Jobs each queue may hold waiting; one more answers 429.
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
    /// Worker threads for missions.
    pub workers: usize,
    /// Worker threads for evaluations.
    pub eval_workers: usize,
    /// Trainings run at the same time.
    pub training_workers: usize,
    pub limits: Limits,
    /// Where the rows live: the data folder's SQLite file when `None`.
    pub database: Option<DatabaseUrl>,
    /// With a shared store: bytes of fetched artifacts (models, datasets, checkpoints) the
    /// local cache keeps.
    pub cache_bytes: u64,
    /// With a shared store: how long a worker's claim on a mission or shard lasts without a
    /// heartbeat before another worker may take it over.
    pub lease_s: f64,
    /// With a shared store: maps per evaluation shard.
    pub shard_maps: usize,
    /// With a shared store: the bytes of one stored chunk of a recording.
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

/// A bounded queue of one kind of job.
pub struct JobQueue {
    sender: SyncSender<Job>,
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
    /// Jobs that are queued or running; a job leaves when it ends.
    pub live: Mutex<HashMap<String, Arc<LiveJob>>>,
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
    /// With a shared store: the lease and shard size its workers use.
    pub lease_s: f64,
    /// When this process started (epoch seconds).
    pub started: f64,
    /// What `/metrics` counts in this process.
    pub metrics: super::metrics::ProcessMetrics,
    pub shard_maps: usize,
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

/// The receiving ends of the queues, for the workers.
pub struct QueueReceivers {
    pub missions: Receiver<Job>,
    pub evaluations: Receiver<Job>,
    pub trainings: Receiver<Job>,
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
    /// The engine and its queues' receiving ends (`pools::start` gives those to threads);
    /// running missions stream live to `live_url`.
    pub fn new(opts: &EngineOptions, live_url: Option<String>) -> anyhow::Result<(Self, QueueReceivers)> {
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
        // With a shared store, `workers` threads claim missions and evaluations alike.
        let shared = store.shared().is_some();
        let (mission_workers, eval_workers) = if shared {
            (opts.workers, opts.workers)
        } else {
            (opts.workers.max(1), opts.eval_workers.max(1))
        };
        let (mission_tx, mission_rx) = std::sync::mpsc::sync_channel::<Job>(capacity);
        let (eval_tx, eval_rx) = std::sync::mpsc::sync_channel::<Job>(capacity);
        let (training_tx, training_rx) = std::sync::mpsc::sync_channel::<Job>(capacity);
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
            missions: JobQueue {
                sender: mission_tx,
                capacity,
                workers: mission_workers,
            },
            evaluations: JobQueue {
                sender: eval_tx,
                capacity,
                workers: eval_workers,
            },
            trainings: JobQueue {
                sender: training_tx,
                capacity,
                workers: opts.training_workers.max(1),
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
            store_chunk_bytes: opts.store_chunk_bytes.clamp(1, 256 << 20),
            training_device: opts.training_device,
            artifacts: super::artifacts::ArtifactCache::new(opts.data.join("cache").join("blobs"), opts.cache_bytes),
            dataset_sync: Mutex::new(()),
        };
        let receivers = QueueReceivers {
            missions: mission_rx,
            evaluations: eval_rx,
            trainings: training_rx,
        };
        Ok((Self(Arc::new(inner)), receivers))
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
        let (Some(pg), true) = (self.store.shared(), self.store.has_dataset(name)) else {
            return Ok(());
        };
        let _one = self.dataset_sync.lock().unwrap_or_else(|p| p.into_inner());
        let changed = super::artifacts::sync_dataset(self, pg, name, &self.store.dataset_dir(name))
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

    /// Queues a job, or gives it back when its queue is full.
    #[allow(clippy::result_large_err)]
    pub fn enqueue(&self, job: Job) -> Result<(), Job> {
        match self.queue(job.kind()).sender.try_send(job) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(job)) | Err(TrySendError::Disconnected(job)) => Err(job),
        }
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
