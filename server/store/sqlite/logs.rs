//! [`Logs`] on SQLite: step lines, recording chunks and map PNGs as rows of the one file.

use rusqlite::{OptionalExtension, params};

use super::{SqliteBackend, json_value};
use crate::store::logs::read_full;
use crate::store::{Logs, StoreError, StoreResult};

impl Logs for SqliteBackend {
    fn add_step(&self, id: &str, t: usize, line: &str) -> StoreResult<()> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        tx.execute(
            "INSERT OR IGNORE INTO steps(job, t, line) VALUES (?1, ?2, ?3)",
            params![id, t as i64, line],
        )?;
        tx.execute("UPDATE jobs SET steps = max(steps, ?2 + 1) WHERE id = ?1", params![id, t as i64])?;
        tx.commit()?;
        Ok(())
    }

    fn steps_from(&self, id: &str, from: usize, limit: usize) -> StoreResult<Vec<String>> {
        let conn = self.conn();
        let mut stmt = conn.prepare_cached("SELECT line FROM steps WHERE job=?1 AND t >= ?2 ORDER BY t LIMIT ?3")?;
        let rows = stmt.query_map(params![id, from as i64, limit as i64], |r| r.get(0))?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }

    fn truncate_steps(&self, id: &str, t: usize) -> StoreResult<()> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        tx.execute("DELETE FROM steps WHERE job=?1 AND t >= ?2", params![id, t as i64])?;
        tx.execute("UPDATE jobs SET steps = ?2 WHERE id = ?1", params![id, t as i64])?;
        tx.commit()?;
        Ok(())
    }

    fn running_missions(&self) -> StoreResult<Vec<(String, serde_json::Value, Option<String>)>> {
        let conn = self.conn();
        let mut stmt =
            conn.prepare("SELECT id, request, lease_owner FROM jobs WHERE kind='mission' AND status='running' ORDER BY created")?;
        let rows = stmt.query_map([], |r| Ok((r.get(0)?, json_value(r.get(1)?), r.get(2)?)))?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }

    fn put_recording_file(&self, id: &str, path: &std::path::Path, chunk_bytes: usize) -> StoreResult<u64> {
        let mut file = std::fs::File::open(path).map_err(|e| StoreError::Data(format!("{}: {e}", path.display())))?;
        let mut buf = vec![0u8; chunk_bytes.max(1)];
        let mut conn = self.conn();
        // Dropped without a commit on any error: a reader sees all of it or none.
        let tx = conn.transaction()?;
        tx.execute("DELETE FROM recording_chunks WHERE job=?1", params![id])?;
        let mut total = 0u64;
        for k in 0i64.. {
            let n = read_full(&mut file, &mut buf).map_err(|e| StoreError::Data(format!("reading {}: {e}", path.display())))?;
            if n == 0 {
                break;
            }
            tx.execute(
                "INSERT INTO recording_chunks(job, k, bytes) VALUES (?1, ?2, ?3)",
                params![id, k, &buf[..n]],
            )?;
            total += n as u64;
        }
        tx.commit()?;
        Ok(total)
    }

    fn recording_chunks(&self, id: &str) -> StoreResult<usize> {
        let n: i64 = self
            .conn()
            .query_row("SELECT count(*) FROM recording_chunks WHERE job=?1", params![id], |r| r.get(0))?;
        Ok(n.max(0) as usize)
    }

    fn recording_chunk(&self, id: &str, k: usize) -> StoreResult<Option<Vec<u8>>> {
        Ok(self
            .conn()
            .query_row(
                "SELECT bytes FROM recording_chunks WHERE job=?1 AND k=?2",
                params![id, k as i64],
                |r| r.get(0),
            )
            .optional()?)
    }

    fn mission_bytes(&self) -> StoreResult<(i64, i64)> {
        Ok(self.conn().query_row(
            "SELECT (SELECT coalesce(sum(length(bytes)), 0) FROM recording_chunks),
                    (SELECT coalesce(sum(length(CAST(line AS BLOB))), 0) FROM steps)",
            [],
            |r| Ok((r.get(0)?, r.get(1)?)),
        )?)
    }

    fn evict_mission(&self, id: &str) -> StoreResult<()> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        tx.execute("DELETE FROM recording_chunks WHERE job=?1", params![id])?;
        tx.execute("DELETE FROM steps WHERE job=?1", params![id])?;
        tx.commit()?;
        Ok(())
    }

    fn map_png(&self, id: &str) -> StoreResult<Option<Vec<u8>>> {
        let png: Option<Option<Vec<u8>>> = self
            .conn()
            .query_row("SELECT png FROM maps WHERE id=?1", params![id], |r| r.get(0))
            .optional()?;
        Ok(png.flatten())
    }
}
