//! The registry of the processes that claim jobs: each enters itself, renews `seen` while it
//! runs, and removes its entry when it stops.

use super::{DB_NOW, PgBackend};
use crate::store::StoreResult;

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
    /// Seconds since its last heartbeat (the database's clock).
    pub seen_s_ago: f64,
    /// Whether it renewed within three leases; a lost one's rows go when it is seen again
    /// or restarted.
    pub alive: bool,
}

impl PgBackend {
    /// Enters this process in the registry (again, if it was there).
    pub fn register_worker(&self, w: &WorkerRow) -> StoreResult<()> {
        let sql = format!(
            "INSERT INTO workers(id, host, pid, threads, models, started, seen) VALUES ($1, $2, $3, $4, $5, $6, {DB_NOW})
             ON CONFLICT (id) DO UPDATE SET seen = EXCLUDED.seen, models = EXCLUDED.models"
        );
        self.with(|c| c.execute(&sql, &[&w.id, &w.host, &(w.pid as i32), &(w.threads as i32), &w.models, &w.started]))?;
        Ok(())
    }

    /// A registered process's heartbeat; false when its entry is gone (enter it again).
    pub fn worker_seen(&self, id: &str) -> StoreResult<bool> {
        Ok(self.with(|c| c.execute(&format!("UPDATE workers SET seen = {DB_NOW} WHERE id = $1"), &[&id]))? == 1)
    }

    /// A process leaves the registry (it stopped).
    pub fn remove_worker(&self, id: &str) -> StoreResult<()> {
        self.with(|c| c.execute("DELETE FROM workers WHERE id = $1", &[&id]))?;
        Ok(())
    }

    /// Every registered process, alive if it renewed within `3 · lease_s`; those silent
    /// for a day are dropped.
    pub fn workers(&self, lease_s: f64) -> StoreResult<Vec<WorkerRow>> {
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
