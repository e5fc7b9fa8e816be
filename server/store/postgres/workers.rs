//! [`Registry`] on PostgreSQL; what each process runs is read from the leases its threads
//! hold (their owners are named `HOST-PID-…`).

use super::{DB_NOW, PgBackend};
use crate::store::{Registry, StoreResult, WorkerRow};

impl Registry for PgBackend {
    fn register_worker(&self, w: &WorkerRow) -> StoreResult<()> {
        let sql = format!(
            "INSERT INTO workers(id, host, pid, threads, models, started, seen) VALUES ($1, $2, $3, $4, $5, $6, {DB_NOW})
             ON CONFLICT (id) DO UPDATE SET seen = EXCLUDED.seen, models = EXCLUDED.models"
        );
        self.with(|c| c.execute(&sql, &[&w.id, &w.host, &(w.pid as i32), &(w.threads as i32), &w.models, &w.started]))?;
        Ok(())
    }

    fn worker_seen(&self, id: &str) -> StoreResult<bool> {
        Ok(self.with(|c| c.execute(&format!("UPDATE workers SET seen = {DB_NOW} WHERE id = $1"), &[&id]))? == 1)
    }

    fn remove_worker(&self, id: &str) -> StoreResult<()> {
        self.with(|c| c.execute("DELETE FROM workers WHERE id = $1", &[&id]))?;
        Ok(())
    }

    fn workers(&self, lease_s: f64) -> StoreResult<Vec<WorkerRow>> {
        let rows = self.with(|c| {
            c.execute(&format!("DELETE FROM workers WHERE seen < {DB_NOW} - 86400"), &[])?;
            c.query(
                &format!(
                    "SELECT w.id, w.host, w.pid, w.threads, w.models, w.started, {DB_NOW} - w.seen,
                        ARRAY(SELECT j.id FROM jobs j WHERE j.status = 'running' AND j.lease_owner LIKE w.host || '-' || w.pid::text || '-%'
                              UNION SELECT s.job FROM shards s WHERE s.status = 'running' AND s.lease_owner LIKE w.host || '-' || w.pid::text || '-%')
                     FROM workers w ORDER BY w.started, w.id"
                ),
                &[],
            )
        })?;
        Ok(rows
            .into_iter()
            .map(|r| {
                let ago: f64 = r.get(6);
                WorkerRow {
                    id: r.get(0),
                    host: r.get(1),
                    pid: r.get::<_, i32>(2).max(0) as u32,
                    threads: r.get::<_, i32>(3).max(0) as usize,
                    models: r.get(4),
                    started: r.get(5),
                    running: r.get(7),
                    seen_s_ago: ago.max(0.0),
                    alive: ago <= 3.0 * lease_s,
                }
            })
            .collect())
    }
}
