//! Claims: how a worker takes a job from the store. A worker claims the oldest job of a
//! kind that it can run (it holds every model the job needs) that is queued or whose
//! lease ran out, under a lease that its heartbeat renews; a worker that stops renewing
//! (killed with -9) loses the job to the next claimant, and one that stops cleanly gives
//! it back. The store's clock decides when a lease ran out.

use super::{JobKind, JobStatus, StoreResult};

/// A job a worker claimed.
#[derive(Clone, Debug)]
pub struct Claimed {
    pub id: String,
    pub request: serde_json::Value,
    /// Cancelled while it was queued: the claimant ends it `cancelled` without running it.
    pub cancel: bool,
}

pub trait Claims {
    /// The oldest mission or training (`kind`) that a worker holding `models` can run,
    /// queued or with its lease run out, now leased to `owner` for `lease_s`.
    fn claim_job(&self, kind: JobKind, owner: &str, models: &[String], lease_s: f64) -> StoreResult<Option<Claimed>>;
    /// Renews a claimed job's lease and stores its progress; `None` when `owner` lost it
    /// (taken over, deleted, or cancelled while queued), else whether it is cancelled.
    fn heartbeat_job(&self, id: &str, owner: &str, lease_s: f64, progress: f64, steps: usize) -> StoreResult<Option<bool>>;
    /// Ends a job `owner` holds; false when it no longer held it (nothing is written).
    fn finish_owned(
        &self,
        id: &str,
        owner: &str,
        status: JobStatus,
        result: Option<&serde_json::Value>,
        error: Option<&str>,
        steps: usize,
    ) -> StoreResult<bool>;
    /// Gives a job back to the queue (its worker is stopping): another worker runs it.
    fn release_job(&self, id: &str, owner: &str) -> StoreResult<()>;
    /// Asks a job to stop. A queued one ends `cancelled` at once; so does a running
    /// evaluation (its shards are dropped: there is nothing partial to keep); a running
    /// mission or training stops at its worker's next heartbeat. The status now, or `None`
    /// if it had finished.
    fn cancel(&self, id: &str) -> StoreResult<Option<JobStatus>>;
    /// Ends an evaluation whose shard failed for good (an error, not a lost lease).
    fn fail_job(&self, id: &str, error: &str) -> StoreResult<()>;
    /// Gives back to the queue every job and shard whose lease owner's name starts with
    /// `owner_prefix` (a process known to be dead): how many.
    fn release_leases_of(&self, owner_prefix: &str) -> StoreResult<usize>;
}
