//! [`Registry`] on SQLite; what each process runs is read from the leases its threads hold.

use rusqlite::params;

use super::{SqliteBackend, json_list};
use crate::store::{Registry, StoreResult, WorkerRow, now, owned_by};

impl Registry for SqliteBackend {
    fn register_worker(&self, w: &WorkerRow) -> StoreResult<()> {
        self.conn().execute(
            "INSERT INTO workers(id, host, pid, threads, models, started, seen) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)
             ON CONFLICT (id) DO UPDATE SET seen = excluded.seen, models = excluded.models",
            params![w.id, w.host, w.pid, w.threads as i64, json_list(&w.models), w.started, now()],
        )?;
        Ok(())
    }

    fn worker_seen(&self, id: &str) -> StoreResult<bool> {
        Ok(self
            .conn()
            .execute("UPDATE workers SET seen = ?2 WHERE id = ?1", params![id, now()])?
            == 1)
    }

    fn remove_worker(&self, id: &str) -> StoreResult<()> {
        self.conn().execute("DELETE FROM workers WHERE id = ?1", params![id])?;
        Ok(())
    }

    fn workers(&self, lease_s: f64) -> StoreResult<Vec<WorkerRow>> {
        let t = now();
        let conn = self.conn();
        conn.execute("DELETE FROM workers WHERE seen < ?1", params![t - 86400.0])?;
        let leases: Vec<(String, String)> = {
            let mut stmt = conn.prepare(
                "SELECT id, lease_owner FROM jobs WHERE status = 'running' AND lease_owner IS NOT NULL
                 UNION SELECT job, lease_owner FROM shards WHERE status = 'running' AND lease_owner IS NOT NULL",
            )?;
            let rows = stmt.query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?;
            rows.collect::<rusqlite::Result<_>>()?
        };
        let mut stmt = conn.prepare("SELECT id, host, pid, threads, models, started, seen FROM workers ORDER BY started, id")?;
        let rows = stmt.query_map([], |r| {
            let models: String = r.get(4)?;
            let ago = (t - r.get::<_, f64>(6)?).max(0.0);
            Ok(WorkerRow {
                id: r.get(0)?,
                host: r.get(1)?,
                pid: r.get::<_, i64>(2)?.max(0) as u32,
                threads: r.get::<_, i64>(3)?.max(0) as usize,
                models: serde_json::from_str(&models).unwrap_or_default(),
                started: r.get(5)?,
                running: vec![],
                seen_s_ago: ago,
                alive: ago <= 3.0 * lease_s,
            })
        })?;
        let mut workers: Vec<WorkerRow> = rows.collect::<rusqlite::Result<_>>()?;
        for w in &mut workers {
            let mut running: Vec<String> = leases.iter().filter(|(_, o)| owned_by(o, w)).map(|(j, _)| j.clone()).collect();
            running.dedup();
            w.running = running;
        }
        Ok(workers)
    }
}
