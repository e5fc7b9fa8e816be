//! [`Shards`] on SQLite. Planning and merging call back into the engine, which reads the
//! store through the same connection, so neither runs under it: each reads, calls back
//! with the connection free, then writes in one `IMMEDIATE` transaction (the file's write
//! lock) that first checks nothing changed meanwhile — and plans or merges again if it did.

use rusqlite::{OptionalExtension, TransactionBehavior, params};

use super::{SqliteBackend, json_list, json_value, needs_within};
use crate::store::{JobStatus, MergeShards, PlanShards, ShardRow, Shards, StoreResult, now};

/// A running evaluation's shards: how many, how many are done, and each one's (spec,
/// result).
struct ShardParts {
    total: i64,
    done: i64,
    parts: Vec<(String, String)>,
}

impl SqliteBackend {
    /// A running evaluation's shards, shard `k`'s result taken as `result`.
    fn shard_parts(&self, job: &str, k: i32, result: &str) -> StoreResult<Option<ShardParts>> {
        let conn = self.conn();
        let Some((total, done)) = conn
            .query_row(
                "SELECT shards, shards_done FROM jobs WHERE id=?1 AND status='running'",
                params![job],
                |r| Ok((r.get::<_, i64>(0)?, r.get::<_, i64>(1)?)),
            )
            .optional()?
        else {
            return Ok(None);
        };
        let mut stmt = conn.prepare("SELECT k, spec, result FROM shards WHERE job=?1 ORDER BY k")?;
        let rows = stmt.query_map(params![job], |r| {
            let (kk, spec, stored): (i32, String, Option<String>) = (r.get(0)?, r.get(1)?, r.get(2)?);
            Ok((spec, if kk == k { result.to_string() } else { stored.unwrap_or_default() }))
        })?;
        let parts = rows.collect::<rusqlite::Result<_>>()?;
        Ok(Some(ShardParts { total, done, parts }))
    }
}

impl Shards for SqliteBackend {
    fn plan_evaluation(&self, models: &[String], plan: &mut PlanShards) -> StoreResult<bool> {
        let sql = format!(
            "SELECT id, request FROM jobs WHERE kind='evaluation' AND status='queued' AND NOT cancel AND {}
             ORDER BY created LIMIT 1",
            needs_within(1)
        );
        let candidate = self
            .conn()
            .query_row(&sql, params![json_list(models)], |r| {
                Ok((r.get::<_, String>(0)?, r.get::<_, String>(1)?))
            })
            .optional()?;
        let Some((id, request)) = candidate else {
            return Ok(false);
        };
        let planned = plan(&id, &json_value(request));
        let mut conn = self.conn();
        let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
        // Taken by another planner, or cancelled, meanwhile: nothing to write.
        let (status, shards, error) = match &planned {
            Ok(specs) => ("running", specs.len() as i64, None),
            Err(error) => ("failed", 0, Some(error.as_str())),
        };
        let n = tx.execute(
            "UPDATE jobs SET status=?2, shards=?3, shards_done=0, error=?4, updated=?5 WHERE id=?1 AND status='queued' AND NOT cancel",
            params![id, status, shards, error, now()],
        )?;
        if n == 1
            && let Ok(specs) = &planned
        {
            for (k, spec) in specs.iter().enumerate() {
                tx.execute("INSERT INTO shards(job, k, spec) VALUES (?1, ?2, ?3)", params![id, k as i64, spec])?;
            }
        }
        tx.commit()?;
        Ok(true)
    }

    fn claim_shard(&self, owner: &str, models: &[String], lease_s: f64) -> StoreResult<Option<ShardRow>> {
        let t = now();
        let mut conn = self.conn();
        let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
        let sql = format!(
            "SELECT s.job, s.k, s.spec, jobs.request, jobs.created FROM shards s JOIN jobs ON jobs.id = s.job
             WHERE jobs.status='running' AND NOT jobs.cancel AND {}
               AND (s.status='queued' OR (s.status='running' AND s.lease_until < ?2))
             ORDER BY jobs.created, s.k LIMIT 1",
            needs_within(1)
        );
        let row = tx
            .query_row(&sql, params![json_list(models), t], |r| {
                Ok(ShardRow {
                    job: r.get(0)?,
                    k: r.get(1)?,
                    spec: r.get(2)?,
                    request: json_value(r.get(3)?),
                    created: r.get(4)?,
                })
            })
            .optional()?;
        if let Some(row) = &row {
            tx.execute(
                "UPDATE shards SET status='running', lease_owner=?3, lease_until=?4 + ?5, attempts=attempts + 1 WHERE job=?1 AND k=?2",
                params![row.job, row.k, owner, t, lease_s],
            )?;
        }
        tx.commit()?;
        Ok(row)
    }

    fn heartbeat_shard(&self, job: &str, k: i32, owner: &str, lease_s: f64) -> StoreResult<bool> {
        let n = self.conn().execute(
            "UPDATE shards SET lease_until=?5 + ?4 WHERE job=?1 AND k=?2 AND lease_owner=?3 AND status='running'",
            params![job, k, owner, lease_s, now()],
        )?;
        Ok(n == 1)
    }

    fn release_shard(&self, job: &str, k: i32, owner: &str) -> StoreResult<()> {
        self.conn().execute(
            "UPDATE shards SET status='queued', lease_owner=NULL, lease_until=NULL WHERE job=?1 AND k=?2 AND lease_owner=?3 AND status='running'",
            params![job, k, owner],
        )?;
        Ok(())
    }

    fn complete_shard(&self, job: &str, k: i32, owner: &str, result: &str, merge: &mut MergeShards) -> StoreResult<bool> {
        loop {
            let Some(ShardParts { total, done, parts }) = self.shard_parts(job, k, result)? else {
                return Ok(false);
            };
            let last = done + 1 >= total;
            let merged = last.then(|| merge(&parts));
            let mut conn = self.conn();
            let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
            let done_now: Option<i64> = tx
                .query_row("SELECT shards_done FROM jobs WHERE id=?1 AND status='running'", params![job], |r| {
                    r.get(0)
                })
                .optional()?;
            let Some(done_now) = done_now else { return Ok(false) };
            if (done_now + 1 >= total) != last {
                // Another shard ended meanwhile: whether this one is the last changed.
                continue;
            }
            let n = tx.execute(
                "UPDATE shards SET status='done', result=?4, lease_owner=NULL, lease_until=NULL
                 WHERE job=?1 AND k=?2 AND lease_owner=?3 AND status='running'",
                params![job, k, owner, result],
            )?;
            if n == 0 {
                return Ok(false);
            }
            tx.execute(
                "UPDATE jobs SET shards_done = shards_done + 1, progress = (shards_done + 1) * 1.0 / max(shards, 1), updated=?2 WHERE id=?1",
                params![job, now()],
            )?;
            if let Some(merged) = merged {
                let (status, report, error) = match merged {
                    Ok(report) => (JobStatus::Done, Some(report.to_string()), None),
                    Err(e) => (JobStatus::Failed, None, Some(e)),
                };
                tx.execute(
                    "UPDATE jobs SET status=?2, result=?3, error=?4, progress=CASE WHEN ?2='done' THEN 1 ELSE progress END, updated=?5 WHERE id=?1",
                    params![job, status.as_str(), report, error, now()],
                )?;
                tx.execute("DELETE FROM shards WHERE job=?1", params![job])?;
            }
            tx.commit()?;
            return Ok(true);
        }
    }
}
