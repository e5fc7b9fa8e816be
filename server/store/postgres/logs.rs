//! [`Logs`] on PostgreSQL: step lines, recording chunks and map PNGs as rows.

use super::{PgBackend, insert_chunks, json};
use crate::store::{Logs, StoreError, StoreResult};

impl Logs for PgBackend {
    fn add_step(&self, id: &str, t: usize, line: &str) -> StoreResult<()> {
        self.with(|c| {
            c.execute(
                "WITH added AS (INSERT INTO steps(job, t, line) VALUES ($1, $2, $3) ON CONFLICT DO NOTHING)
                 UPDATE jobs SET steps = greatest(steps, $2::bigint + 1) WHERE id = $1",
                &[&id, &(t as i32), &line],
            )
        })?;
        Ok(())
    }

    fn steps_from(&self, id: &str, from: usize, limit: usize) -> StoreResult<Vec<String>> {
        let rows = self.with(|c| {
            c.query(
                "SELECT line FROM steps WHERE job=$1 AND t >= $2 ORDER BY t LIMIT $3",
                &[&id, &(from as i32), &(limit as i64)],
            )
        })?;
        Ok(rows.into_iter().map(|r| r.get(0)).collect())
    }

    fn running_missions(&self) -> StoreResult<Vec<(String, serde_json::Value, Option<String>)>> {
        let rows = self.with(|c| {
            c.query(
                "SELECT id, request, lease_owner FROM jobs WHERE kind='mission' AND status='running' ORDER BY created",
                &[],
            )
        })?;
        Ok(rows.into_iter().map(|r| (r.get(0), json(r.get(1)), r.get(2))).collect())
    }

    fn put_recording_file(&self, id: &str, path: &std::path::Path, chunk_bytes: usize) -> StoreResult<u64> {
        let mut file = std::fs::File::open(path).map_err(|e| StoreError::Data(format!("{}: {e}", path.display())))?;
        let mut buf = vec![0u8; chunk_bytes.max(1)];
        let mut read_error = None;
        let mut total = 0u64;
        self.with(|c| {
            let mut tx = c.transaction()?;
            tx.execute("DELETE FROM recording_chunks WHERE job=$1", &[&id])?;
            let insert = tx.prepare("INSERT INTO recording_chunks(job, k, bytes) VALUES ($1, $2, $3)")?;
            match insert_chunks(&mut tx, &insert, id, &mut file, &mut buf)? {
                Ok(n) => {
                    total = n;
                    tx.commit()
                }
                Err(e) => {
                    read_error = Some(e);
                    tx.rollback()
                }
            }
        })?;
        match read_error {
            Some(e) => Err(StoreError::Data(format!("reading {}: {e}", path.display()))),
            None => Ok(total),
        }
    }

    fn recording_chunks(&self, id: &str) -> StoreResult<usize> {
        let row = self.with(|c| c.query_one("SELECT count(*) FROM recording_chunks WHERE job=$1", &[&id]))?;
        Ok(row.get::<_, i64>(0).max(0) as usize)
    }

    fn recording_chunk(&self, id: &str, k: usize) -> StoreResult<Option<Vec<u8>>> {
        let row = self.with(|c| c.query_opt("SELECT bytes FROM recording_chunks WHERE job=$1 AND k=$2", &[&id, &(k as i32)]))?;
        Ok(row.map(|r| r.get(0)))
    }

    fn mission_bytes(&self) -> StoreResult<(i64, i64)> {
        let row = self.with(|c| {
            c.query_one(
                "SELECT (SELECT coalesce(sum(octet_length(bytes)), 0)::bigint FROM recording_chunks),
                        (SELECT coalesce(sum(octet_length(line)), 0)::bigint FROM steps)",
                &[],
            )
        })?;
        Ok((row.get(0), row.get(1)))
    }

    fn evict_mission(&self, id: &str) -> StoreResult<()> {
        self.with(|c| {
            let mut tx = c.transaction()?;
            tx.execute("DELETE FROM recording_chunks WHERE job=$1", &[&id])?;
            tx.execute("DELETE FROM steps WHERE job=$1", &[&id])?;
            tx.commit()
        })?;
        Ok(())
    }

    fn map_png(&self, id: &str) -> StoreResult<Option<Vec<u8>>> {
        let row = self.with(|c| c.query_opt("SELECT png FROM maps WHERE id=$1", &[&id]))?;
        Ok(row.map(|r| r.get(0)))
    }

    fn truncate_steps(&self, id: &str, t: usize) -> StoreResult<()> {
        self.with(|c| {
            c.execute(
                "WITH gone AS (DELETE FROM steps WHERE job=$1 AND t >= $2) UPDATE jobs SET steps = $2::bigint WHERE id=$1",
                &[&id, &(t as i32)],
            )
        })?;
        Ok(())
    }
}
