//! Persistence behind one interface, [`Backend`], that two implementations chosen by
//! `--database` implement whole: `sqlite://PATH` (the default, one file in the data
//! folder: one machine) and `postgres://…` (a server every node of a deployment shares).
//! Both hold jobs (missions, evaluations, trainings: request, status, result or report),
//! uploaded maps and datasets, and apply numbered migrations (`migrations/`,
//! `migrations/postgres/`) at open; both hold what lets any worker run any job and any
//! node serve any result, each part its own trait: [`Claims`] (leases on jobs), [`Logs`]
//! (step lines, recordings in chunks, map PNGs), [`Shards`] (evaluations split and merged),
//! [`Artifacts`] (files by content hash: models, datasets, checkpoints) and [`Registry`]
//! (the processes that claim). Which of them a single node uses today is the engine's
//! choice (`jobs::pools`), not the store's. Every call blocks: handlers make them through
//! `AppState::blocking`, off the async threads.

use std::path::{Path, PathBuf};

use serde::Serialize;

pub mod artifacts;
mod claims;
mod job;
mod logs;
mod postgres;
mod registry;
mod shards;
mod sqlite;

pub use artifacts::{ArtifactFile, Artifacts, StoredModel, file_hash};
pub use claims::{Claimed, Claims};
pub use job::{INTERRUPTED, JobKind, JobStatus};
pub use logs::Logs;
pub use postgres::PgBackend;
pub use registry::{Registry, WorkerRow, owned_by, owner_prefix};
pub use shards::{MergeShards, PlanShards, ShardRow, Shards};

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct JobRow {
    pub id: String,
    pub kind: JobKind,
    pub status: JobStatus,
    pub request: serde_json::Value,
    pub result: Option<serde_json::Value>,
    pub error: Option<String>,
    pub progress: f64,
    pub steps: i64,
    pub created: f64,
    pub updated: f64,
}

/// A store call that failed.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{0}")]
    Sqlite(#[from] rusqlite::Error),
    #[error("{0}")]
    Postgres(#[from] ::postgres::Error),
    #[error("{0}")]
    Data(String),
}

impl StoreError {
    /// Whether the database could not be reached (down, restarting, the network away)
    /// rather than refusing the call: the request may succeed once it is back.
    pub fn is_unavailable(&self) -> bool {
        match self {
            StoreError::Postgres(e) => {
                use ::postgres::error::SqlState;
                e.is_closed()
                    || match e.code() {
                        None => true,
                        Some(code) => [SqlState::ADMIN_SHUTDOWN, SqlState::CANNOT_CONNECT_NOW, SqlState::CRASH_SHUTDOWN].contains(code),
                    }
            }
            StoreError::Sqlite(_) | StoreError::Data(_) => false,
        }
    }
}

pub type StoreResult<T> = Result<T, StoreError>;

/// Where a store keeps its rows.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum DatabaseUrl {
    /// A SQLite file (`sqlite://PATH`).
    Sqlite(PathBuf),
    /// A PostgreSQL server (`postgres://…` or `postgresql://…`, libpq's URL form).
    Postgres(String),
}

impl std::str::FromStr for DatabaseUrl {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if let Some(path) = s.strip_prefix("sqlite://") {
            if path.is_empty() {
                return Err("sqlite:// needs a file path (sqlite://data/mapswarm.db)".into());
            }
            Ok(DatabaseUrl::Sqlite(PathBuf::from(path)))
        } else if s.starts_with("postgres://") || s.starts_with("postgresql://") {
            Ok(DatabaseUrl::Postgres(s.to_string()))
        } else {
            Err(format!(
                "'{}' is not a database URL: sqlite://PATH or postgres://USER@HOST/DB",
                s.chars().take(80).collect::<String>()
            ))
        }
    }
}

/// What both backends store, the same way: jobs, datasets and maps here, the rest in the
/// traits it is made of.
pub trait Backend: Claims + Logs + Shards + Artifacts + Registry + Send + Sync {
    fn insert_job(&self, id: &str, kind: JobKind, request: &serde_json::Value, needs: &[String]) -> StoreResult<()>;
    fn delete_job(&self, id: &str) -> StoreResult<()>;
    fn job(&self, id: &str) -> StoreResult<Option<JobRow>>;
    /// Jobs of a kind, newest first.
    fn jobs(&self, kind: JobKind, limit: usize) -> StoreResult<Vec<JobRow>>;
    /// Jobs of a kind waiting for a worker.
    fn queued(&self, kind: JobKind) -> StoreResult<usize>;
    /// How many jobs there are of each (kind, status).
    fn job_counts(&self) -> StoreResult<Vec<(String, String, u64)>>;
    /// The newest `limit` finished jobs' (kind, seconds from submission to end).
    fn finished_durations(&self, limit: usize) -> StoreResult<Vec<(String, f64)>>;
    /// Finished missions, oldest first (the order recordings are evicted in).
    fn finished_missions_oldest_first(&self) -> StoreResult<Vec<String>>;
    /// Whether an unfinished training's request has `field` (a fixed key) equal to `value`.
    fn unfinished_training_with(&self, field: &'static str, value: &str) -> StoreResult<bool>;
    fn insert_dataset(&self, name: &str, summary: &serde_json::Value) -> StoreResult<()>;
    /// A dataset's summary after it grew.
    fn update_dataset(&self, name: &str, summary: &serde_json::Value) -> StoreResult<()>;
    /// Uploaded datasets, oldest first: (name, summary, created).
    fn datasets(&self) -> StoreResult<Vec<(String, serde_json::Value, f64)>>;
    fn has_dataset(&self, name: &str) -> bool;
    fn delete_dataset(&self, name: &str) -> StoreResult<bool>;
    fn insert_map(&self, id: &str, width: usize, height: usize, png: &[u8]) -> StoreResult<()>;
    fn map_exists(&self, id: &str) -> StoreResult<bool>;
    /// Whether the database answers (health's check).
    fn ping(&self) -> StoreResult<()>;
    /// Whether the processes of a deployment share this store (PostgreSQL), so that a job
    /// submitted to one node may run on another.
    fn is_shared(&self) -> bool;
}

pub fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

pub struct Store {
    backend: Box<dyn Backend>,
    pub dir: PathBuf,
}

impl std::ops::Deref for Store {
    type Target = dyn Backend;
    fn deref(&self) -> &(dyn Backend + 'static) {
        self.backend.as_ref()
    }
}

impl Store {
    /// The store of a data folder: its SQLite file (`mapswarm.db`) unless `database` names
    /// another file or a PostgreSQL server. The folder holds this process's files either
    /// way: recordings while they are written, uploads being checked, datasets unpacked,
    /// trainings between checkpoints, the models they made, the cache.
    pub fn open(dir: &Path, database: Option<&DatabaseUrl>) -> anyhow::Result<Self> {
        for sub in ["recordings", "datasets", "trainings", "models"] {
            std::fs::create_dir_all(dir.join(sub))?;
        }
        let default = DatabaseUrl::Sqlite(dir.join("mapswarm.db"));
        let backend: Box<dyn Backend> = match database.unwrap_or(&default) {
            DatabaseUrl::Sqlite(path) => Box::new(sqlite::SqliteBackend::open(path)?),
            DatabaseUrl::Postgres(url) => Box::new(PgBackend::open(url)?),
        };
        Ok(Self {
            backend,
            dir: dir.to_path_buf(),
        })
    }

    /// Whether an unfinished training will make a model called `name`.
    pub fn training_makes(&self, name: &str) -> StoreResult<bool> {
        self.unfinished_training_with("name", name)
    }

    /// Whether an unfinished training reads dataset `name`.
    pub fn training_reads(&self, name: &str) -> StoreResult<bool> {
        self.unfinished_training_with("dataset", name)
    }

    pub fn recording_path(&self, id: &str) -> PathBuf {
        self.dir.join("recordings").join(format!("{id}.rrd"))
    }
    pub fn map_path(&self, id: &str) -> PathBuf {
        self.dir.join("maps").join(format!("{id}.png"))
    }
    /// An uploaded dataset's ImageFolder tree (names are checked before they get here).
    pub fn dataset_dir(&self, name: &str) -> PathBuf {
        self.dir.join("datasets").join(name)
    }
    /// Where a training writes its model and checkpoint while it runs.
    pub fn training_dir(&self, id: &str) -> PathBuf {
        self.dir.join("trainings").join(id)
    }
    /// The models trainings made, one folder each, loaded at start.
    pub fn trained_models_dir(&self) -> PathBuf {
        self.dir.join("models")
    }

    /// An uploaded map's PNG: its row, or (a map uploaded before maps were rows in
    /// SQLite) its file.
    pub fn map_png(&self, id: &str) -> anyhow::Result<Vec<u8>> {
        match self.backend.map_png(id)? {
            Some(png) => Ok(png),
            None if !self.is_shared() => Ok(std::fs::read(self.map_path(id))?),
            None => anyhow::bail!("no uploaded map '{id}'"),
        }
    }

    /// Bytes of every file the store keeps beside the database (recordings, steps, maps).
    pub fn files_bytes(&self) -> u64 {
        ["recordings", "steps", "maps"]
            .iter()
            .filter_map(|sub| std::fs::read_dir(self.dir.join(sub)).ok())
            .flat_map(|entries| entries.filter_map(|e| e.ok()?.metadata().ok()))
            .map(|m| m.len())
            .sum()
    }
}
