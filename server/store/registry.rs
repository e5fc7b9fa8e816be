//! The registry of the processes that claim jobs: each enters itself, renews its `seen`
//! while it runs, and removes its entry when it stops.

use super::StoreResult;

/// A process claiming jobs, as the registry knows it.
#[derive(Clone, Debug, serde::Serialize, utoipa::ToSchema)]
pub struct WorkerRow {
    pub id: String,
    pub host: String,
    pub pid: u32,
    /// Jobs it runs at once.
    pub threads: usize,
    /// The models it holds (it claims only jobs that need no other).
    pub models: Vec<String>,
    pub started: f64,
    /// The jobs it runs now (a mission, a training, or an evaluation one of whose shards it
    /// holds).
    #[serde(default)]
    pub running: Vec<String>,
    /// Seconds since its last heartbeat (the store's clock).
    pub seen_s_ago: f64,
    /// Whether it renewed within three leases; a lost one's entry goes after a day.
    pub alive: bool,
}

pub trait Registry {
    /// Enters a process in the registry (again, if it was there).
    fn register_worker(&self, w: &WorkerRow) -> StoreResult<()>;
    /// A registered process's heartbeat; false when its entry is gone (enter it again).
    fn worker_seen(&self, id: &str) -> StoreResult<bool>;
    /// A process leaves the registry (it stopped).
    fn remove_worker(&self, id: &str) -> StoreResult<()>;
    /// Every registered process, alive if it renewed within `3 · lease_s`; those silent
    /// for a day are dropped.
    fn workers(&self, lease_s: f64) -> StoreResult<Vec<WorkerRow>>;
}

/// How the lease owners (threads) of process `pid` on `host` are named: `HOST-PID-…`.
pub fn owner_prefix(host: &str, pid: u32) -> String {
    format!("{host}-{pid}-")
}

/// Whether a lease owner's name is one of `w`'s threads.
pub fn owned_by(owner: &str, w: &WorkerRow) -> bool {
    owner.starts_with(&owner_prefix(&w.host, w.pid))
}
