//! [`Claims`] on SQLite: the same statements as PostgreSQL's, on this machine's clock.

use rusqlite::{OptionalExtension, params};

use super::{SqliteBackend, UNFINISHED, json_list, json_value, needs_within};
use crate::store::{Claimed, Claims, JobKind, JobStatus, StoreResult, now};

impl Claims for SqliteBackend {
    fn claim_job(&self, kind: JobKind, owner: &str, models: &[String], lease_s: f64) -> StoreResult<Option<Claimed>> {
        let t = now();
        let sql = format!(
            "UPDATE jobs SET status='running', lease_owner=?1, lease_until=?4 + ?2, updated=?4
             WHERE id = (SELECT id FROM jobs WHERE kind=?5 AND {}
                           AND (status='queued' OR (status='running' AND lease_until < ?4))
                         ORDER BY created LIMIT 1)
             RETURNING id, request, cancel",
            needs_within(3)
        );
        let row = self
            .conn()
            .query_row(&sql, params![owner, lease_s, json_list(models), t, kind.as_str()], |r| {
                Ok(Claimed {
                    id: r.get(0)?,
                    request: json_value(r.get(1)?),
                    cancel: r.get(2)?,
                })
            })
            .optional()?;
        Ok(row)
    }

    fn heartbeat_job(&self, id: &str, owner: &str, lease_s: f64, progress: f64, steps: usize) -> StoreResult<Option<bool>> {
        let t = now();
        Ok(self
            .conn()
            .query_row(
                "UPDATE jobs SET lease_until=?6 + ?3, progress=?4, steps=?5, updated=?6
                 WHERE id=?1 AND lease_owner=?2 AND status='running' RETURNING cancel",
                params![id, owner, lease_s, progress, steps as i64, t],
                |r| r.get(0),
            )
            .optional()?)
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
        let n = self.conn().execute(
            "UPDATE jobs SET status=?3, result=?4, error=?5, steps=?6, lease_owner=NULL, lease_until=NULL,
                 progress=CASE WHEN ?3='done' THEN 1 ELSE progress END, updated=?7
             WHERE id=?1 AND lease_owner=?2 AND status='running'",
            params![
                id,
                owner,
                status.as_str(),
                result.map(|r| r.to_string()),
                error,
                steps as i64,
                now()
            ],
        )?;
        Ok(n == 1)
    }

    fn release_job(&self, id: &str, owner: &str) -> StoreResult<()> {
        self.conn().execute(
            "UPDATE jobs SET status='queued', lease_owner=NULL, lease_until=NULL, updated=?3 WHERE id=?1 AND lease_owner=?2 AND status='running'",
            params![id, owner, now()],
        )?;
        Ok(())
    }

    fn cancel(&self, id: &str) -> StoreResult<Option<JobStatus>> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let status: Option<String> = tx
            .query_row(
                &format!(
                    "UPDATE jobs SET cancel=1, updated=?2,
                         status=CASE WHEN status='queued' OR kind='evaluation' THEN 'cancelled' ELSE status END,
                         lease_owner=CASE WHEN kind='evaluation' THEN NULL ELSE lease_owner END
                     WHERE id=?1 AND {UNFINISHED} RETURNING status"
                ),
                params![id, now()],
                |r| r.get(0),
            )
            .optional()?;
        tx.execute("DELETE FROM shards WHERE job=?1 AND status <> 'done'", params![id])?;
        tx.commit()?;
        status.map(|s| s.parse().map_err(crate::store::StoreError::Data)).transpose()
    }

    fn release_leases_of(&self, owner_prefix: &str) -> StoreResult<usize> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let like = format!("{}%", owner_prefix.replace('%', "").replace('_', "\\_"));
        let jobs = tx.execute(
            "UPDATE jobs SET status='queued', lease_owner=NULL, lease_until=NULL, updated=?2
             WHERE status='running' AND lease_owner LIKE ?1 ESCAPE '\\'",
            params![like, now()],
        )?;
        let shards = tx.execute(
            "UPDATE shards SET status='queued', lease_owner=NULL, lease_until=NULL
             WHERE status='running' AND lease_owner LIKE ?1 ESCAPE '\\'",
            params![like],
        )?;
        tx.commit()?;
        Ok(jobs + shards)
    }

    fn fail_job(&self, id: &str, error: &str) -> StoreResult<()> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        tx.execute(
            &format!("UPDATE jobs SET status='failed', error=?2, updated=?3 WHERE id=?1 AND {UNFINISHED}"),
            params![id, error, now()],
        )?;
        tx.execute("DELETE FROM shards WHERE job=?1", params![id])?;
        tx.commit()?;
        Ok(())
    }
}
