//! Persistence: one SQLite file (`mapswarm.db`) in the data folder holds jobs (missions,
//! evaluations and trainings: request, status, result or report), uploaded maps, uploaded
//! datasets and settings; recordings (`recordings/<id>.rrd`), step logs
//! (`steps/<id>.jsonl`, a training's progress lines too), uploads (`maps/<id>.png`),
//! uploaded datasets (`datasets/<name>/`), trainings in progress (`trainings/<id>/`, with
//! their checkpoint) and the models they made (`models/<name>/`) are files beside it.
//! Opening the store marks jobs that were queued or running when the last process died as
//! `failed: interrupted` and remembers which missions those were, so that their recordings
//! can be repaired. The schema is versioned: numbered migrations (`migrations/*.sql`,
//! `PRAGMA user_version`) run in order at open. Every call blocks: handlers make them
//! through `AppState::blocking`, off the async threads.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use rusqlite::{Connection, OptionalExtension, params};
use serde::Serialize;

use super::jobs::{INTERRUPTED, JobKind, JobStatus};

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct JobRow {
    pub id: String,
    pub kind: JobKind,
    pub status: JobStatus,
    pub request: serde_json::Value,
    pub result: Option<serde_json::Value>,
    pub error: Option<String>,
    pub progress: f64,
    pub steps: i64,
    pub created: f64,
    pub updated: f64,
}

pub struct Store {
    conn: Mutex<Connection>,
    pub dir: PathBuf,
    /// Missions that were queued or running when the store was last closed uncleanly.
    interrupted_missions: Mutex<Vec<String>>,
}

pub fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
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
    ("jobs, maps, settings", include_str!("migrations/0001_jobs_maps_settings.sql")),
    ("datasets", include_str!("migrations/0002_datasets.sql")),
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

impl Store {
    pub fn open(dir: &Path) -> anyhow::Result<Self> {
        for sub in ["recordings", "steps", "maps", "datasets", "trainings", "models"] {
            std::fs::create_dir_all(dir.join(sub))?;
        }
        let mut conn = Connection::open(dir.join("mapswarm.db"))?;
        conn.execute_batch("PRAGMA journal_mode=WAL; PRAGMA busy_timeout=5000;")?;
        migrate(&mut conn)?;
        let interrupted: Vec<String> = {
            let mut stmt = conn.prepare(&format!("SELECT id FROM jobs WHERE kind = 'mission' AND {UNFINISHED}"))?;
            stmt.query_map([], |r| r.get(0))?.collect::<rusqlite::Result<_>>()?
        };
        conn.execute(
            &format!("UPDATE jobs SET status='failed', error=?2, updated=?1 WHERE {UNFINISHED}"),
            params![now(), INTERRUPTED],
        )?;
        Ok(Self {
            conn: Mutex::new(conn),
            dir: dir.to_path_buf(),
            interrupted_missions: Mutex::new(interrupted),
        })
    }

    fn conn(&self) -> std::sync::MutexGuard<'_, Connection> {
        self.conn.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The missions the last process left unfinished (each id once).
    pub fn take_interrupted_missions(&self) -> Vec<String> {
        std::mem::take(&mut *self.interrupted_missions.lock().unwrap_or_else(|p| p.into_inner()))
    }

    pub fn insert_job(&self, id: &str, kind: JobKind, request: &serde_json::Value) -> rusqlite::Result<()> {
        let t = now();
        self.conn().execute(
            "INSERT INTO jobs(id, kind, status, request, created, updated) VALUES (?1, ?2, 'queued', ?3, ?4, ?4)",
            params![id, kind.as_str(), request.to_string(), t],
        )?;
        Ok(())
    }

    pub fn delete_job(&self, id: &str) -> rusqlite::Result<()> {
        self.conn().execute("DELETE FROM jobs WHERE id = ?1", params![id])?;
        Ok(())
    }

    pub fn set_status(&self, id: &str, status: JobStatus) -> rusqlite::Result<()> {
        self.conn().execute(
            "UPDATE jobs SET status=?2, updated=?3 WHERE id=?1",
            params![id, status.as_str(), now()],
        )?;
        Ok(())
    }

    pub fn finish(
        &self,
        id: &str,
        status: JobStatus,
        result: Option<&serde_json::Value>,
        error: Option<&str>,
        steps: usize,
    ) -> rusqlite::Result<()> {
        self.conn().execute(
            "UPDATE jobs SET status=?2, result=?3, error=?4, steps=?5, progress=CASE WHEN ?2='done' THEN 1 ELSE progress END, updated=?6 WHERE id=?1",
            params![id, status.as_str(), result.map(|r| r.to_string()), error, steps as i64, now()],
        )?;
        Ok(())
    }

    /// The step count of a mission whose step log was repaired after a crash.
    pub fn set_steps(&self, id: &str, steps: usize) -> rusqlite::Result<()> {
        self.conn()
            .execute("UPDATE jobs SET steps=?2 WHERE id=?1", params![id, steps as i64])?;
        Ok(())
    }

    pub fn job(&self, id: &str) -> rusqlite::Result<Option<JobRow>> {
        self.conn()
            .query_row(&format!("SELECT {COLUMNS} FROM jobs WHERE id = ?1"), params![id], row_to_job)
            .optional()
    }

    pub fn jobs(&self, kind: JobKind, limit: usize) -> rusqlite::Result<Vec<JobRow>> {
        let conn = self.conn();
        let mut stmt = conn.prepare(&format!(
            "SELECT {COLUMNS} FROM jobs WHERE kind = ?1 ORDER BY created DESC LIMIT ?2"
        ))?;
        let rows = stmt.query_map(params![kind.as_str(), limit as i64], row_to_job)?;
        rows.collect()
    }

    /// Finished missions, oldest first (the order recordings are evicted in).
    pub fn finished_missions_oldest_first(&self) -> rusqlite::Result<Vec<String>> {
        let conn = self.conn();
        let mut stmt = conn.prepare(&format!(
            "SELECT id FROM jobs WHERE kind = 'mission' AND NOT {UNFINISHED} ORDER BY created ASC"
        ))?;
        let rows = stmt.query_map([], |r| r.get(0))?;
        rows.collect()
    }

    /// Trainings the last process stopped (shutdown or crash) before they finished: they
    /// are queued again, to resume from their last checkpoint.
    pub fn requeue_interrupted_trainings(&self) -> rusqlite::Result<Vec<JobRow>> {
        let conn = self.conn();
        let rows: Vec<JobRow> = {
            let mut stmt = conn.prepare(&format!(
                "SELECT {COLUMNS} FROM jobs WHERE kind = 'training' AND status = 'failed' AND error = ?1 ORDER BY created ASC"
            ))?;
            stmt.query_map(params![INTERRUPTED], row_to_job)?.collect::<rusqlite::Result<_>>()?
        };
        for r in &rows {
            conn.execute(
                "UPDATE jobs SET status='queued', error=NULL, updated=?2 WHERE id=?1",
                params![r.id, now()],
            )?;
        }
        Ok(rows)
    }

    /// Whether an unfinished training will make a model called `name`.
    pub fn training_makes(&self, name: &str) -> rusqlite::Result<bool> {
        self.unfinished_training_with("name", name)
    }

    /// Whether an unfinished training reads dataset `name`.
    pub fn training_reads(&self, name: &str) -> rusqlite::Result<bool> {
        self.unfinished_training_with("dataset", name)
    }

    /// Whether an unfinished training's request has `field` (a fixed key) equal to `value`.
    fn unfinished_training_with(&self, field: &'static str, value: &str) -> rusqlite::Result<bool> {
        let sql = format!("SELECT 1 FROM jobs WHERE kind = 'training' AND {UNFINISHED} AND json_extract(request, '$.{field}') = ?1");
        Ok(self.conn().query_row(&sql, params![value], |_| Ok(())).optional()?.is_some())
    }

    pub fn insert_dataset(&self, name: &str, summary: &serde_json::Value) -> rusqlite::Result<()> {
        self.conn().execute(
            "INSERT INTO datasets(name, summary, created) VALUES (?1, ?2, ?3)",
            params![name, summary.to_string(), now()],
        )?;
        Ok(())
    }

    /// Uploaded datasets, oldest first: (name, summary, created).
    pub fn datasets(&self) -> rusqlite::Result<Vec<(String, serde_json::Value, f64)>> {
        let conn = self.conn();
        let mut stmt = conn.prepare("SELECT name, summary, created FROM datasets ORDER BY created ASC")?;
        let rows = stmt.query_map([], |r| {
            let summary: String = r.get(1)?;
            Ok((r.get(0)?, serde_json::from_str(&summary).unwrap_or_default(), r.get(2)?))
        })?;
        rows.collect()
    }

    pub fn has_dataset(&self, name: &str) -> bool {
        self.conn()
            .query_row("SELECT 1 FROM datasets WHERE name = ?1", params![name], |_| Ok(()))
            .optional()
            .ok()
            .flatten()
            .is_some()
    }

    pub fn delete_dataset(&self, name: &str) -> rusqlite::Result<bool> {
        Ok(self.conn().execute("DELETE FROM datasets WHERE name = ?1", params![name])? > 0)
    }

    /// Marks every unfinished job as failed: interrupted (shutdown).
    pub fn interrupt_unfinished(&self) -> rusqlite::Result<usize> {
        self.conn().execute(
            &format!("UPDATE jobs SET status='failed', error=?2, updated=?1 WHERE {UNFINISHED}"),
            params![now(), INTERRUPTED],
        )
    }

    pub fn insert_map(&self, id: &str, width: usize, height: usize, bytes: usize) -> rusqlite::Result<()> {
        self.conn().execute(
            "INSERT INTO maps(id, width, height, bytes, created) VALUES (?1, ?2, ?3, ?4, ?5)",
            params![id, width as i64, height as i64, bytes as i64, now()],
        )?;
        Ok(())
    }

    pub fn map_exists(&self, id: &str) -> rusqlite::Result<bool> {
        Ok(self
            .conn()
            .query_row("SELECT 1 FROM maps WHERE id = ?1", params![id], |_| Ok(()))
            .optional()?
            .is_some())
    }

    pub fn recording_path(&self, id: &str) -> PathBuf {
        self.dir.join("recordings").join(format!("{id}.rrd"))
    }
    pub fn steps_path(&self, id: &str) -> PathBuf {
        self.dir.join("steps").join(format!("{id}.jsonl"))
    }
    pub fn map_path(&self, id: &str) -> PathBuf {
        self.dir.join("maps").join(format!("{id}.png"))
    }
    /// An uploaded dataset's ImageFolder tree (names are checked before they get here).
    pub fn dataset_dir(&self, name: &str) -> PathBuf {
        self.dir.join("datasets").join(name)
    }
    /// Where a training writes its model and checkpoint while it runs.
    pub fn training_dir(&self, id: &str) -> PathBuf {
        self.dir.join("trainings").join(id)
    }
    /// The models trainings made, one folder each, loaded at start.
    pub fn trained_models_dir(&self) -> PathBuf {
        self.dir.join("models")
    }

    /// Bytes of every file the store keeps beside the database (recordings, steps, maps).
    pub fn files_bytes(&self) -> u64 {
        ["recordings", "steps", "maps"]
            .iter()
            .filter_map(|sub| std::fs::read_dir(self.dir.join(sub)).ok())
            .flat_map(|entries| entries.filter_map(|e| e.ok()?.metadata().ok()))
            .map(|m| m.len())
            .sum()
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
        assert_eq!(tables(&conn), ["datasets", "jobs", "maps", "settings"]);
        migrate(&mut conn).unwrap();
        assert_eq!(tables(&conn), ["datasets", "jobs", "maps", "settings"]);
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
