//! [`Shards`] on PostgreSQL: shard rows claimed with `FOR UPDATE SKIP LOCKED`; the job's
//! row is locked first when a shard completes, so shards ending together merge in turn.

use super::{DB_NOW, PgBackend, json};
use crate::store::{JobStatus, MergeShards, PlanShards, ShardRow, Shards, StoreResult, now};

impl Shards for PgBackend {
    fn plan_evaluation(&self, models: &[String], plan: &mut PlanShards) -> StoreResult<bool> {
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

    fn claim_shard(&self, owner: &str, models: &[String], lease_s: f64) -> StoreResult<Option<ShardRow>> {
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

    fn heartbeat_shard(&self, job: &str, k: i32, owner: &str, lease_s: f64) -> StoreResult<bool> {
        let sql = format!("UPDATE shards SET lease_until={DB_NOW} + $4 WHERE job=$1 AND k=$2 AND lease_owner=$3 AND status='running'");
        Ok(self.with(|c| c.execute(&sql, &[&job, &k, &owner, &lease_s]))? == 1)
    }

    fn release_shard(&self, job: &str, k: i32, owner: &str) -> StoreResult<()> {
        self.with(|c| {
            c.execute(
                "UPDATE shards SET status='queued', lease_owner=NULL, lease_until=NULL WHERE job=$1 AND k=$2 AND lease_owner=$3 AND status='running'",
                &[&job, &k, &owner],
            )
        })?;
        Ok(())
    }

    fn complete_shard(&self, job: &str, k: i32, owner: &str, result: &str, merge: &mut MergeShards) -> StoreResult<bool> {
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
