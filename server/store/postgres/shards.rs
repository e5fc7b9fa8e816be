//! Evaluation shards in the shared store: planned in the transaction that starts the
//! evaluation, claimed under leases like missions, and summed by the one that ends last.

use super::{DB_NOW, PgBackend, json};
use crate::store::JobStatus;
use crate::store::{StoreResult, now};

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

impl PgBackend {
    /// Takes the oldest queued evaluation this worker can run and splits it: `plan` gets
    /// its request and answers its shards' specs (or why it cannot run), stored in the
    /// same transaction as the job's move to running. Whether there was one.
    pub fn plan_evaluation(&self, models: &[String], plan: &mut PlanShards) -> StoreResult<bool> {
        self.with(|c| {
            let mut tx = c.transaction()?;
            let Some(row) = tx.query_opt(
                "SELECT id, request FROM jobs WHERE kind='evaluation' AND status='queued' AND NOT cancel AND needs <@ $1
                 ORDER BY created LIMIT 1 FOR UPDATE SKIP LOCKED",
                &[&models],
            )?
            else {
                return Ok(false);
            };
            let id: String = row.get(0);
            match plan(&id, &json(row.get(1))) {
                Ok(specs) => {
                    for (k, spec) in specs.iter().enumerate() {
                        tx.execute("INSERT INTO shards(job, k, spec) VALUES ($1, $2, $3)", &[&id, &(k as i32), spec])?;
                    }
                    tx.execute(
                        "UPDATE jobs SET status='running', shards=$2, shards_done=0, updated=$3 WHERE id=$1",
                        &[&id, &(specs.len() as i32), &now()],
                    )?;
                }
                Err(error) => {
                    tx.execute(
                        "UPDATE jobs SET status='failed', error=$2, updated=$3 WHERE id=$1",
                        &[&id, &error, &now()],
                    )?;
                }
            }
            tx.commit()?;
            Ok(true)
        })
    }

    /// The first shard this worker can run that is queued or whose lease ran out, leased
    /// to `owner`.
    pub fn claim_shard(&self, owner: &str, models: &[String], lease_s: f64) -> StoreResult<Option<ShardRow>> {
        let sql = format!(
            "UPDATE shards s SET status='running', lease_owner=$1, lease_until={DB_NOW} + $2, attempts=s.attempts + 1
             FROM jobs j
             WHERE j.id = s.job AND (s.job, s.k) = (
                 SELECT s2.job, s2.k FROM shards s2 JOIN jobs j2 ON j2.id = s2.job
                 WHERE j2.status='running' AND NOT j2.cancel AND j2.needs <@ $3
                   AND (s2.status='queued' OR (s2.status='running' AND s2.lease_until < {DB_NOW}))
                 ORDER BY j2.created, s2.k LIMIT 1 FOR UPDATE OF s2 SKIP LOCKED)
             RETURNING s.job, s.k, s.spec, j.request, j.created"
        );
        let row = self.with(|c| c.query_opt(&sql, &[&owner, &lease_s, &models]))?;
        Ok(row.map(|r| ShardRow {
            job: r.get(0),
            k: r.get(1),
            spec: r.get(2),
            request: json(r.get(3)),
            created: r.get(4),
        }))
    }

    /// Renews a shard's lease; false when `owner` lost it (taken over, or the evaluation
    /// was cancelled or deleted).
    pub fn heartbeat_shard(&self, job: &str, k: i32, owner: &str, lease_s: f64) -> StoreResult<bool> {
        let sql = format!("UPDATE shards SET lease_until={DB_NOW} + $4 WHERE job=$1 AND k=$2 AND lease_owner=$3 AND status='running'");
        Ok(self.with(|c| c.execute(&sql, &[&job, &k, &owner, &lease_s]))? == 1)
    }

    pub fn release_shard(&self, job: &str, k: i32, owner: &str) -> StoreResult<()> {
        self.with(|c| {
            c.execute(
                "UPDATE shards SET status='queued', lease_owner=NULL, lease_until=NULL WHERE job=$1 AND k=$2 AND lease_owner=$3 AND status='running'",
                &[&job, &k, &owner],
            )
        })?;
        Ok(())
    }

    /// Stores a shard's result. If it was the evaluation's last, `merge` gets every
    /// shard's (spec, result) in order and the job ends with what it answers, in the same
    /// transaction. False when `owner` had lost the shard (nothing is written).
    pub fn complete_shard(&self, job: &str, k: i32, owner: &str, result: &str, merge: &mut MergeShards) -> StoreResult<bool> {
        self.with(|c| {
            let mut tx = c.transaction()?;
            // The job's row first: shards finishing together merge one after the other.
            let Some(row) = tx.query_opt("SELECT shards FROM jobs WHERE id=$1 AND status='running' FOR UPDATE", &[&job])? else {
                return Ok(false);
            };
            let total: i32 = row.get(0);
            let n = tx.execute(
                "UPDATE shards SET status='done', result=$4, lease_owner=NULL, lease_until=NULL
                 WHERE job=$1 AND k=$2 AND lease_owner=$3 AND status='running'",
                &[&job, &k, &owner, &result],
            )?;
            if n == 0 {
                return Ok(false);
            }
            let done: i32 = tx
                .query_one(
                    "UPDATE jobs SET shards_done = shards_done + 1, progress = (shards_done + 1)::float8 / greatest(shards, 1), updated=$2
                     WHERE id=$1 RETURNING shards_done",
                    &[&job, &now()],
                )?
                .get(0);
            if done >= total {
                let parts: Vec<(String, String)> = tx
                    .query("SELECT spec, result FROM shards WHERE job=$1 ORDER BY k", &[&job])?
                    .into_iter()
                    .map(|r| (r.get(0), r.get::<_, Option<String>>(1).unwrap_or_default()))
                    .collect();
                let (status, result, error) = match merge(&parts) {
                    Ok(report) => (JobStatus::Done, Some(report.to_string()), None),
                    Err(e) => (JobStatus::Failed, None, Some(e)),
                };
                tx.execute(
                    "UPDATE jobs SET status=$2, result=$3, error=$4, progress=CASE WHEN $2='done' THEN 1 ELSE progress END, updated=$5 WHERE id=$1",
                    &[&job, &status.as_str(), &result, &error, &now()],
                )?;
                tx.execute("DELETE FROM shards WHERE job=$1", &[&job])?;
            }
            tx.commit()?;
            Ok(true)
        })
    }
}
