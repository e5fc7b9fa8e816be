//! The SQLite backend: one file, one connection behind a mutex (SQLite has one writer, so
//! a claim needs no row locks: the `UPDATE … RETURNING` that takes a job is atomic). Leases
//! run on this machine's clock. Arrays (a job's `needs`, a worker's models) are JSON text.
//! The schema is versioned: numbered migrations (`migrations/*.sql`, `PRAGMA
//! user_version`) run in order at open.

use std::path::Path;
use std::sync::Mutex;

use rusqlite::{Connection, OptionalExtension, params};

use super::{Artifacts, Backend, JobRow, StoreResult, now};
use crate::store::JobKind;

mod artifacts;
mod claims;
mod logs;
mod shards;
mod workers;

/// A JSON array of strings, as `needs` and `models` are kept.
fn json_list(items: &[String]) -> String {
    serde_json::to_string(items).unwrap_or_else(|_| "[]".into())
}

fn json_value(text: String) -> serde_json::Value {
    serde_json::from_str(&text).unwrap_or(serde_json::Value::Null)
}

/// `jobs.needs ⊆ ?N` (the models a worker holds, as a JSON array), for a query's WHERE.
fn needs_within(param: usize) -> String {
    format!("NOT EXISTS (SELECT 1 FROM json_each(jobs.needs) n WHERE n.value NOT IN (SELECT value FROM json_each(?{param})))")
}

pub struct SqliteBackend {
    conn: Mutex<Connection>,
}

fn text_column<T: std::str::FromStr<Err = String>>(r: &rusqlite::Row, k: usize) -> rusqlite::Result<T> {
    let text: String = r.get(k)?;
    text.parse()
        .map_err(|e: String| rusqlite::Error::FromSqlConversionFailure(k, rusqlite::types::Type::Text, e.into()))
}

fn row_to_job(r: &rusqlite::Row) -> rusqlite::Result<JobRow> {
    let request: String = r.get(3)?;
    let result: Option<String> = r.get(4)?;
    Ok(JobRow {
        id: r.get(0)?,
        kind: text_column(r, 1)?,
        status: text_column(r, 2)?,
        request: serde_json::from_str(&request).unwrap_or(serde_json::Value::Null),
        result: result.and_then(|s| serde_json::from_str(&s).ok()),
        error: r.get(5)?,
        progress: r.get(6)?,
        steps: r.get(7)?,
        created: r.get(8)?,
        updated: r.get(9)?,
    })
}

/// The schema's versions, in order: migration k (1-based) brings a database from version
/// k − 1 to k. A database's version is its `PRAGMA user_version`; each migration runs in
/// one transaction with the version bump, so a crash leaves the old version or the new.
const MIGRATIONS: &[(&str, &str)] = &[
    ("jobs, maps, settings", include_str!("../migrations/0001_jobs_maps_settings.sql")),
    ("datasets", include_str!("../migrations/0002_datasets.sql")),
    (
        "claims, logs, artifacts",
        include_str!("../migrations/0003_claims_logs_artifacts.sql"),
    ),
];

/// Applies the migrations a database has not had; refuses one newer than this binary.
pub fn migrate(conn: &mut Connection) -> anyhow::Result<usize> {
    let version: usize = conn.query_row("PRAGMA user_version", [], |r| r.get::<_, i64>(0))?.max(0) as usize;
    anyhow::ensure!(
        version <= MIGRATIONS.len(),
        "the database is at schema version {version}, newer than this mapswarm ({}): upgrade mapswarm",
        MIGRATIONS.len()
    );
    for (k, (name, sql)) in MIGRATIONS.iter().enumerate().skip(version) {
        let tx = conn.transaction()?;
        tx.execute_batch(sql)
            .map_err(|e| anyhow::anyhow!("migration {} ({name}): {e}", k + 1))?;
        tx.pragma_update(None, "user_version", (k + 1) as i64)?;
        tx.commit()?;
        tracing::info!("database migrated to schema version {} ({name})", k + 1);
    }
    Ok(MIGRATIONS.len())
}

const COLUMNS: &str = "id, kind, status, request, result, error, progress, steps, created, updated";
const UNFINISHED: &str = "status IN ('queued', 'running')";

impl SqliteBackend {
    /// The database at `path`, migrated, and the missions its last process left unfinished.
    /// The database at `path`, migrated. Jobs an older mapswarm left running (they hold
    /// no lease) are queued again.
    pub fn open(path: &Path) -> anyhow::Result<Self> {
        let mut conn = Connection::open(path)?;
        // WAL with `synchronous=NORMAL`: a commit (a mission's step) waits for no fsync, and
        // a crash loses at most the last commits, never the file.
        conn.execute_batch("PRAGMA journal_mode=WAL; PRAGMA synchronous=NORMAL; PRAGMA busy_timeout=5000; PRAGMA foreign_keys=ON;")?;
        migrate(&mut conn)?;
        conn.execute(
            "UPDATE jobs SET status='queued', updated=?1 WHERE status='running' AND lease_owner IS NULL",
            params![now()],
        )?;
        Ok(Self { conn: Mutex::new(conn) })
    }

    fn conn(&self) -> std::sync::MutexGuard<'_, Connection> {
        self.conn.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl Backend for SqliteBackend {
    fn ping(&self) -> StoreResult<()> {
        // A connection in use answers; health never waits behind a long write.
        match self.conn.try_lock() {
            Ok(conn) => Ok(conn.query_row("SELECT 1", [], |_| Ok(()))?),
            Err(std::sync::TryLockError::WouldBlock) => Ok(()),
            Err(std::sync::TryLockError::Poisoned(p)) => Ok(p.into_inner().query_row("SELECT 1", [], |_| Ok(()))?),
        }
    }

    fn insert_job(&self, id: &str, kind: JobKind, request: &serde_json::Value, needs: &[String]) -> StoreResult<()> {
        let t = now();
        self.conn().execute(
            "INSERT INTO jobs(id, kind, status, request, created, updated, needs) VALUES (?1, ?2, 'queued', ?3, ?4, ?4, ?5)",
            params![id, kind.as_str(), request.to_string(), t, json_list(needs)],
        )?;
        Ok(())
    }

    fn delete_job(&self, id: &str) -> StoreResult<()> {
        self.conn().execute("DELETE FROM jobs WHERE id = ?1", params![id])?;
        Ok(())
    }

    fn job(&self, id: &str) -> StoreResult<Option<JobRow>> {
        Ok(self
            .conn()
            .query_row(&format!("SELECT {COLUMNS} FROM jobs WHERE id = ?1"), params![id], row_to_job)
            .optional()?)
    }

    fn jobs(&self, kind: JobKind, limit: usize) -> StoreResult<Vec<JobRow>> {
        let conn = self.conn();
        let mut stmt = conn.prepare(&format!(
            "SELECT {COLUMNS} FROM jobs WHERE kind = ?1 ORDER BY created DESC LIMIT ?2"
        ))?;
        let rows = stmt.query_map(params![kind.as_str(), limit as i64], row_to_job)?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }

    fn queued(&self, kind: JobKind) -> StoreResult<usize> {
        let n: i64 = self.conn().query_row(
            "SELECT count(*) FROM jobs WHERE kind = ?1 AND status = 'queued'",
            params![kind.as_str()],
            |r| r.get(0),
        )?;
        Ok(n as usize)
    }

    fn job_counts(&self) -> StoreResult<Vec<(String, String, u64)>> {
        let conn = self.conn();
        let mut stmt = conn.prepare("SELECT kind, status, count(*) FROM jobs GROUP BY kind, status")?;
        let rows = stmt.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get::<_, i64>(2)? as u64)))?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    fn finished_durations(&self, limit: usize) -> StoreResult<Vec<(String, f64)>> {
        let conn = self.conn();
        let mut stmt = conn.prepare(
            "SELECT kind, updated - created FROM jobs WHERE status IN ('done', 'failed', 'cancelled') ORDER BY updated DESC LIMIT ?1",
        )?;
        let rows = stmt.query_map(params![limit as i64], |r| Ok((r.get(0)?, r.get(1)?)))?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// Finished missions, oldest first (the order recordings are evicted in).
    fn finished_missions_oldest_first(&self) -> StoreResult<Vec<String>> {
        let conn = self.conn();
        let mut stmt = conn.prepare(&format!(
            "SELECT id FROM jobs WHERE kind = 'mission' AND NOT {UNFINISHED} ORDER BY created ASC"
        ))?;
        let rows = stmt.query_map([], |r| r.get(0))?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }

    /// Whether an unfinished training's request has `field` (a fixed key) equal to `value`.
    fn unfinished_training_with(&self, field: &'static str, value: &str) -> StoreResult<bool> {
        let sql = format!("SELECT 1 FROM jobs WHERE kind = 'training' AND {UNFINISHED} AND json_extract(request, '$.{field}') = ?1");
        Ok(self.conn().query_row(&sql, params![value], |_| Ok(())).optional()?.is_some())
    }

    fn insert_dataset(&self, name: &str, summary: &serde_json::Value) -> StoreResult<()> {
        self.conn().execute(
            "INSERT INTO datasets(name, summary, created) VALUES (?1, ?2, ?3)",
            params![name, summary.to_string(), now()],
        )?;
        Ok(())
    }

    fn update_dataset(&self, name: &str, summary: &serde_json::Value) -> StoreResult<()> {
        self.conn()
            .execute("UPDATE datasets SET summary=?2 WHERE name=?1", params![name, summary.to_string()])?;
        Ok(())
    }

    /// Uploaded datasets, oldest first: (name, summary, created).
    fn datasets(&self) -> StoreResult<Vec<(String, serde_json::Value, f64)>> {
        let conn = self.conn();
        let mut stmt = conn.prepare("SELECT name, summary, created FROM datasets ORDER BY created ASC")?;
        let rows = stmt.query_map([], |r| {
            let summary: String = r.get(1)?;
            Ok((r.get(0)?, serde_json::from_str(&summary).unwrap_or_default(), r.get(2)?))
        })?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }

    fn has_dataset(&self, name: &str) -> bool {
        self.conn()
            .query_row("SELECT 1 FROM datasets WHERE name = ?1", params![name], |_| Ok(()))
            .optional()
            .ok()
            .flatten()
            .is_some()
    }

    fn delete_dataset(&self, name: &str) -> StoreResult<bool> {
        let deleted = self.conn().execute("DELETE FROM datasets WHERE name = ?1", params![name])? > 0;
        self.set_files(&format!("dataset:{name}"), &[])?;
        Ok(deleted)
    }

    fn insert_map(&self, id: &str, width: usize, height: usize, png: &[u8]) -> StoreResult<()> {
        self.conn().execute(
            "INSERT INTO maps(id, width, height, bytes, created, png) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            params![id, width as i64, height as i64, png.len() as i64, now(), png],
        )?;
        Ok(())
    }

    fn map_exists(&self, id: &str) -> StoreResult<bool> {
        Ok(self
            .conn()
            .query_row("SELECT 1 FROM maps WHERE id = ?1", params![id], |_| Ok(()))
            .optional()?
            .is_some())
    }

    fn is_shared(&self) -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tables(conn: &Connection) -> Vec<String> {
        let mut stmt = conn
            .prepare("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")
            .unwrap();
        stmt.query_map([], |r| r.get(0)).unwrap().map(|r| r.unwrap()).collect()
    }

    #[test]
    fn a_new_database_gets_every_migration_and_a_second_run_changes_nothing() {
        let mut conn = Connection::open_in_memory().unwrap();
        assert_eq!(migrate(&mut conn).unwrap(), MIGRATIONS.len());
        let version: i64 = conn.query_row("PRAGMA user_version", [], |r| r.get(0)).unwrap();
        assert_eq!(version as usize, MIGRATIONS.len());
        let all = [
            "artifact_files",
            "blob_chunks",
            "blobs",
            "checkpoints",
            "datasets",
            "jobs",
            "maps",
            "models",
            "recording_chunks",
            "settings",
            "shards",
            "steps",
            "workers",
        ];
        assert_eq!(tables(&conn), all);
        migrate(&mut conn).unwrap();
        assert_eq!(tables(&conn), all);
    }

    #[test]
    fn a_database_from_before_numbered_migrations_keeps_its_rows() {
        let mut conn = Connection::open_in_memory().unwrap();
        conn.execute_batch(MIGRATIONS[0].1).unwrap(); // what the old binary made, version 0
        conn.execute(
            "INSERT INTO jobs(id, kind, status, request, created, updated) VALUES ('m-1', 'mission', 'done', '{}', 1, 1)",
            [],
        )
        .unwrap();
        migrate(&mut conn).unwrap();
        let n: i64 = conn.query_row("SELECT count(*) FROM jobs", [], |r| r.get(0)).unwrap();
        assert_eq!(n, 1);
        assert!(tables(&conn).contains(&"datasets".to_string()));
    }

    #[test]
    fn a_database_newer_than_the_binary_is_refused() {
        let mut conn = Connection::open_in_memory().unwrap();
        conn.pragma_update(None, "user_version", 99i64).unwrap();
        let err = migrate(&mut conn).unwrap_err().to_string();
        assert!(err.contains("newer than this mapswarm"), "{err}");
    }
}
