//! [`Claims`] on PostgreSQL: `SELECT … FOR UPDATE SKIP LOCKED` under leases on the
//! database's clock, so machines need not agree on the time.

use super::{DB_NOW, PgBackend, UNFINISHED, json, parse};
use crate::store::{Claimed, Claims, JobKind, JobStatus, StoreResult, now};

impl Claims for PgBackend {
    fn claim_job(&self, kind: JobKind, owner: &str, models: &[String], lease_s: f64) -> StoreResult<Option<Claimed>> {
        let sql = format!(
            "UPDATE jobs SET status='running', lease_owner=$1, lease_until={DB_NOW} + $2, updated=$4
             WHERE id = (SELECT id FROM jobs WHERE kind=$5 AND needs <@ $3
                           AND (status='queued' OR (status='running' AND lease_until < {DB_NOW}))
                         ORDER BY created LIMIT 1 FOR UPDATE SKIP LOCKED)
             RETURNING id, request, cancel"
        );
        let row = self.with(|c| c.query_opt(&sql, &[&owner, &lease_s, &models, &now(), &kind.as_str()]))?;
        Ok(row.map(|r| Claimed {
            id: r.get(0),
            request: json(r.get(1)),
            cancel: r.get(2),
        }))
    }

    fn heartbeat_job(&self, id: &str, owner: &str, lease_s: f64, progress: f64, steps: usize) -> StoreResult<Option<bool>> {
        let sql = format!(
            "UPDATE jobs SET lease_until={DB_NOW} + $3, progress=$4, steps=$5, updated=$6
             WHERE id=$1 AND lease_owner=$2 AND status='running' RETURNING cancel"
        );
        let row = self.with(|c| c.query_opt(&sql, &[&id, &owner, &lease_s, &progress, &(steps as i64), &now()]))?;
        Ok(row.map(|r| r.get(0)))
    }

    fn finish_owned(
        &self,
        id: &str,
        owner: &str,
        status: JobStatus,
        result: Option<&serde_json::Value>,
        error: Option<&str>,
        steps: usize,
    ) -> StoreResult<bool> {
        let result = result.map(|r| r.to_string());
        let n = self.with(|c| {
            c.execute(
                "UPDATE jobs SET status=$3, result=$4, error=$5, steps=$6, lease_owner=NULL, lease_until=NULL,
                     progress=CASE WHEN $3='done' THEN 1 ELSE progress END, updated=$7
                 WHERE id=$1 AND lease_owner=$2 AND status='running'",
                &[&id, &owner, &status.as_str(), &result, &error, &(steps as i64), &now()],
            )
        })?;
        Ok(n == 1)
    }

    fn release_job(&self, id: &str, owner: &str) -> StoreResult<()> {
        self.with(|c| {
            c.execute(
                "UPDATE jobs SET status='queued', lease_owner=NULL, lease_until=NULL, updated=$3 WHERE id=$1 AND lease_owner=$2 AND status='running'",
                &[&id, &owner, &now()],
            )
        })?;
        Ok(())
    }

    fn cancel(&self, id: &str) -> StoreResult<Option<JobStatus>> {
        let row = self.with(|c| {
            let mut tx = c.transaction()?;
            let row = tx.query_opt(
                &format!(
                    "UPDATE jobs SET cancel=true, updated=$2,
                         status=CASE WHEN status='queued' OR kind='evaluation' THEN 'cancelled' ELSE status END,
                         lease_owner=CASE WHEN kind='evaluation' THEN NULL ELSE lease_owner END
                     WHERE id=$1 AND {UNFINISHED} RETURNING status"
                ),
                &[&id, &now()],
            )?;
            tx.execute("DELETE FROM shards WHERE job=$1 AND status <> 'done'", &[&id])?;
            tx.commit()?;
            Ok(row)
        })?;
        row.map(|r| parse(r.get::<_, &str>(0))).transpose()
    }

    fn release_leases_of(&self, owner_prefix: &str) -> StoreResult<usize> {
        let like = format!("{}%", owner_prefix.replace('%', "").replace('_', "\\_"));
        let n = self.with(|c| {
            let mut tx = c.transaction()?;
            let jobs = tx.execute(
                "UPDATE jobs SET status='queued', lease_owner=NULL, lease_until=NULL, updated=$2
                 WHERE status='running' AND lease_owner LIKE $1",
                &[&like, &now()],
            )?;
            let shards = tx.execute(
                "UPDATE shards SET status='queued', lease_owner=NULL, lease_until=NULL WHERE status='running' AND lease_owner LIKE $1",
                &[&like],
            )?;
            tx.commit()?;
            Ok(jobs + shards)
        })?;
        Ok(n as usize)
    }

    fn fail_job(&self, id: &str, error: &str) -> StoreResult<()> {
        self.with(|c| {
            let mut tx = c.transaction()?;
            tx.execute(
                &format!("UPDATE jobs SET status='failed', error=$2, updated=$3 WHERE id=$1 AND {UNFINISHED}"),
                &[&id, &error, &now()],
            )?;
            tx.execute("DELETE FROM shards WHERE job=$1", &[&id])?;
            tx.commit()
        })?;
        Ok(())
    }
}
