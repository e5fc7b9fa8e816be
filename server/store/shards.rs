//! Evaluation shards: an evaluation is split into shards in the transaction that starts
//! it, each shard is claimed under a lease like a mission, and the worker that completes
//! the last one merges them all in the transaction that ends the evaluation.

use super::StoreResult;

/// Splits an evaluation (id, request) into its shards' specs, or says why it cannot run.
pub type PlanShards<'a> = dyn FnMut(&str, &serde_json::Value) -> Result<Vec<String>, String> + 'a;

/// Merges every shard's (spec, result) into the evaluation's report, or says why not.
pub type MergeShards<'a> = dyn FnMut(&[(String, String)]) -> Result<serde_json::Value, String> + 'a;

/// An evaluation shard a worker claimed: its spec (`eval::Shard`), its job's request.
#[derive(Clone, Debug)]
pub struct ShardRow {
    pub job: String,
    pub k: i32,
    pub spec: String,
    pub request: serde_json::Value,
    /// When the evaluation was submitted (its report's elapsed time counts from there).
    pub created: f64,
}

pub trait Shards {
    /// Takes the oldest queued evaluation a worker holding `models` can run and splits it:
    /// `plan` gets its request and answers its shards' specs (or why it cannot run),
    /// stored in the same transaction as the job's move to running. Whether there was one.
    fn plan_evaluation(&self, models: &[String], plan: &mut PlanShards) -> StoreResult<bool>;
    /// The first shard a worker holding `models` can run that is queued or whose lease
    /// ran out, leased to `owner`.
    fn claim_shard(&self, owner: &str, models: &[String], lease_s: f64) -> StoreResult<Option<ShardRow>>;
    /// Renews a shard's lease; false when `owner` lost it (taken over, or the evaluation
    /// was cancelled or deleted).
    fn heartbeat_shard(&self, job: &str, k: i32, owner: &str, lease_s: f64) -> StoreResult<bool>;
    /// Gives a shard back to the queue (its worker is stopping).
    fn release_shard(&self, job: &str, k: i32, owner: &str) -> StoreResult<()>;
    /// Stores a shard's result. If it was the evaluation's last, `merge` gets every
    /// shard's (spec, result) in order and the job ends with what it answers, in the same
    /// transaction. False when `owner` had lost the shard (nothing is written).
    fn complete_shard(&self, job: &str, k: i32, owner: &str, result: &str, merge: &mut MergeShards) -> StoreResult<bool>;
}
