//! The PostgreSQL backend, shared by every node of a deployment: API nodes insert jobs and
//! read results, workers (`mapswarm worker`, or a server's own threads) claim them with
//! `SELECT … FOR UPDATE SKIP LOCKED` under a lease they renew (the database's clock, so
//! machines need not agree on the time). A mission's steps and recording and an uploaded
//! map are rows, so any node serves them; an evaluation is split into shard rows that any
//! worker claims, the last one done merging them in the same transaction that finishes the
//! job. Migrations are numbered (`migrations/postgres/*.sql`, table `schema_migrations`),
//! each in one transaction under an advisory lock, so nodes starting together apply each once.

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use postgres::{Client, Row};

mod artifacts;
mod claims;
mod logs;
mod shards;
mod tls;
mod workers;

use super::logs::read_full;
use super::{Artifacts, Backend, JobRow, StoreError, StoreResult, now};
use crate::store::JobKind;

const MIGRATIONS: &[(&str, &str)] = &[
    ("shared store", include_str!("../migrations/postgres/0001_shared_store.sql")),
    ("workers", include_str!("../migrations/postgres/0002_workers.sql")),
    ("recording chunks", include_str!("../migrations/postgres/0003_recording_chunks.sql")),
    ("artifacts", include_str!("../migrations/postgres/0004_artifacts.sql")),
];

/// Connections one process keeps open.
const POOL: usize = 4;
/// How long opening a connection may take when the URL sets no `connect_timeout`.
const CONNECT_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(5);

const COLUMNS: &str = "id, kind, status, request, result, error, progress, steps, created, updated";
const UNFINISHED: &str = "status IN ('queued', 'running')";
/// The database's clock, epoch seconds.
const DB_NOW: &str = "extract(epoch from clock_timestamp())::float8";

pub struct PgBackend {
    config: postgres::Config,
    tls: tls::Tls,
    pool: Vec<Mutex<Option<Client>>>,
    next: AtomicUsize,
}

/// Inserts `file` as rows of `insert` (`$1` the key, `$2` the chunk's index, `$3` its
/// bytes), a chunk of at most `buf.len()` bytes each: the bytes stored, or the read error
/// (the caller rolls back).
fn insert_chunks(
    tx: &mut postgres::Transaction,
    insert: &postgres::Statement,
    key: &str,
    file: &mut std::fs::File,
    buf: &mut [u8],
) -> Result<std::io::Result<u64>, postgres::Error> {
    let mut total = 0u64;
    for k in 0i32.. {
        let n = match read_full(file, buf) {
            Ok(n) => n,
            Err(e) => return Ok(Err(e)),
        };
        if n == 0 {
            break;
        }
        tx.execute(insert, &[&key, &k, &&buf[..n]])?;
        total += n as u64;
    }
    Ok(Ok(total))
}

fn parse<T: std::str::FromStr<Err = String>>(text: &str) -> StoreResult<T> {
    text.parse().map_err(StoreError::Data)
}

fn row_to_job(r: &Row) -> StoreResult<JobRow> {
    let request: String = r.get(3);
    let result: Option<String> = r.get(4);
    Ok(JobRow {
        id: r.get(0),
        kind: parse(r.get::<_, &str>(1))?,
        status: parse(r.get::<_, &str>(2))?,
        request: serde_json::from_str(&request).unwrap_or(serde_json::Value::Null),
        result: result.and_then(|s| serde_json::from_str(&s).ok()),
        error: r.get(5),
        progress: r.get(6),
        steps: r.get(7),
        created: r.get(8),
        updated: r.get(9),
    })
}

fn json(text: String) -> serde_json::Value {
    serde_json::from_str(&text).unwrap_or(serde_json::Value::Null)
}

/// Applies the migrations a database has not had; refuses one newer than this binary.
pub fn migrate(client: &mut Client) -> anyhow::Result<usize> {
    let mut tx = client.transaction()?;
    // One node at a time, whoever starts first.
    tx.execute("SELECT pg_advisory_xact_lock(7042601)", &[])?;
    tx.batch_execute("SET LOCAL client_min_messages = warning")?;
    tx.batch_execute(
        "CREATE TABLE IF NOT EXISTS schema_migrations (version INTEGER PRIMARY KEY, name TEXT NOT NULL, applied DOUBLE PRECISION NOT NULL)",
    )?;
    let version: i32 = tx.query_one("SELECT coalesce(max(version), 0) FROM schema_migrations", &[])?.get(0);
    let version = version.max(0) as usize;
    anyhow::ensure!(
        version <= MIGRATIONS.len(),
        "the database is at schema version {version}, newer than this mapswarm ({}): upgrade mapswarm",
        MIGRATIONS.len()
    );
    for (k, (name, sql)) in MIGRATIONS.iter().enumerate().skip(version) {
        tx.batch_execute(sql)
            .map_err(|e| anyhow::anyhow!("migration {} ({name}): {e}", k + 1))?;
        tx.execute(
            "INSERT INTO schema_migrations(version, name, applied) VALUES ($1, $2, $3)",
            &[&((k + 1) as i32), name, &now()],
        )?;
        tracing::info!("database migrated to schema version {} ({name})", k + 1);
    }
    tx.commit()?;
    Ok(MIGRATIONS.len())
}

impl PgBackend {
    /// Connects (with TLS when the URL's `sslmode` asks for it) and migrates.
    pub fn open(url: &str) -> anyhow::Result<Self> {
        let (mut config, tls) = tls::parse_url(url)?;
        if config.get_connect_timeout().is_none() {
            // A database host that went away answers nothing: don't wait on it for ever.
            config.connect_timeout(CONNECT_TIMEOUT);
        }
        let mut client = tls.connect(&config)?;
        migrate(&mut client)?;
        let pool = std::iter::once(Mutex::new(Some(client)))
            .chain((1..POOL).map(|_| Mutex::new(None)))
            .collect();
        Ok(Self {
            config,
            tls,
            pool,
            next: AtomicUsize::new(0),
        })
    }

    /// Whether the connections are encrypted (`sslmode` require or verify-*).
    pub fn encrypted(&self) -> bool {
        self.tls.encrypts()
    }

    /// Runs `f` on a free connection of the pool (opened again if it was lost).
    fn with<R>(&self, f: impl FnOnce(&mut Client) -> Result<R, postgres::Error>) -> StoreResult<R> {
        let start = self.next.fetch_add(1, Ordering::Relaxed);
        let slot = (0..POOL)
            .find_map(|k| self.pool[(start + k) % POOL].try_lock().ok())
            .unwrap_or_else(|| self.pool[start % POOL].lock().unwrap_or_else(|p| p.into_inner()));
        let mut slot = slot;
        if slot.as_ref().is_none_or(|c| c.is_closed()) {
            *slot = Some(self.tls.connect(&self.config)?);
        }
        let client = slot.as_mut().expect("connected above");
        let out = f(client);
        if client.is_closed() {
            *slot = None;
        }
        Ok(out?)
    }
}

impl Backend for PgBackend {
    fn ping(&self) -> StoreResult<()> {
        self.with(|c| c.simple_query("SELECT 1").map(|_| ()))
    }

    fn insert_job(&self, id: &str, kind: JobKind, request: &serde_json::Value, needs: &[String]) -> StoreResult<()> {
        let t = now();
        self.with(|c| {
            c.execute(
                "INSERT INTO jobs(id, kind, status, request, created, updated, needs) VALUES ($1, $2, 'queued', $3, $4, $4, $5)",
                &[&id, &kind.as_str(), &request.to_string(), &t, &needs],
            )
        })?;
        Ok(())
    }

    fn delete_job(&self, id: &str) -> StoreResult<()> {
        self.with(|c| c.execute("DELETE FROM jobs WHERE id = $1", &[&id]))?;
        Ok(())
    }

    fn job(&self, id: &str) -> StoreResult<Option<JobRow>> {
        let row = self.with(|c| c.query_opt(&format!("SELECT {COLUMNS} FROM jobs WHERE id = $1"), &[&id]))?;
        row.as_ref().map(row_to_job).transpose()
    }

    fn jobs(&self, kind: JobKind, limit: usize) -> StoreResult<Vec<JobRow>> {
        let rows = self.with(|c| {
            c.query(
                &format!("SELECT {COLUMNS} FROM jobs WHERE kind = $1 ORDER BY created DESC LIMIT $2"),
                &[&kind.as_str(), &(limit as i64)],
            )
        })?;
        rows.iter().map(row_to_job).collect()
    }

    fn queued(&self, kind: JobKind) -> StoreResult<usize> {
        let row = self.with(|c| c.query_one("SELECT count(*) FROM jobs WHERE kind = $1 AND status = 'queued'", &[&kind.as_str()]))?;
        Ok(row.get::<_, i64>(0) as usize)
    }

    fn job_counts(&self) -> StoreResult<Vec<(String, String, u64)>> {
        let rows = self.with(|c| c.query("SELECT kind, status, count(*) FROM jobs GROUP BY kind, status", &[]))?;
        Ok(rows.into_iter().map(|r| (r.get(0), r.get(1), r.get::<_, i64>(2) as u64)).collect())
    }

    fn finished_durations(&self, limit: usize) -> StoreResult<Vec<(String, f64)>> {
        let rows = self.with(|c| {
            c.query(
                "SELECT kind, updated - created FROM jobs WHERE status IN ('done', 'failed', 'cancelled') ORDER BY updated DESC LIMIT $1",
                &[&(limit as i64)],
            )
        })?;
        Ok(rows.into_iter().map(|r| (r.get(0), r.get(1))).collect())
    }

    fn finished_missions_oldest_first(&self) -> StoreResult<Vec<String>> {
        let rows = self.with(|c| {
            c.query(
                &format!("SELECT id FROM jobs WHERE kind = 'mission' AND NOT {UNFINISHED} ORDER BY created ASC"),
                &[],
            )
        })?;
        Ok(rows.into_iter().map(|r| r.get(0)).collect())
    }

    fn unfinished_training_with(&self, field: &'static str, value: &str) -> StoreResult<bool> {
        let sql = format!("SELECT 1 FROM jobs WHERE kind = 'training' AND {UNFINISHED} AND (request::jsonb)->>'{field}' = $1");
        Ok(self.with(|c| c.query_opt(&sql, &[&value]))?.is_some())
    }

    fn insert_dataset(&self, name: &str, summary: &serde_json::Value) -> StoreResult<()> {
        self.with(|c| {
            c.execute(
                "INSERT INTO datasets(name, summary, created) VALUES ($1, $2, $3)",
                &[&name, &summary.to_string(), &now()],
            )
        })?;
        Ok(())
    }

    fn update_dataset(&self, name: &str, summary: &serde_json::Value) -> StoreResult<()> {
        self.with(|c| c.execute("UPDATE datasets SET summary=$2 WHERE name=$1", &[&name, &summary.to_string()]))?;
        Ok(())
    }

    fn datasets(&self) -> StoreResult<Vec<(String, serde_json::Value, f64)>> {
        let rows = self.with(|c| c.query("SELECT name, summary, created FROM datasets ORDER BY created ASC", &[]))?;
        Ok(rows.into_iter().map(|r| (r.get(0), json(r.get(1)), r.get(2))).collect())
    }

    fn has_dataset(&self, name: &str) -> bool {
        self.with(|c| c.query_opt("SELECT 1 FROM datasets WHERE name = $1", &[&name]))
            .ok()
            .flatten()
            .is_some()
    }

    fn delete_dataset(&self, name: &str) -> StoreResult<bool> {
        let deleted = self.with(|c| c.execute("DELETE FROM datasets WHERE name = $1", &[&name]))? > 0;
        self.set_files(&format!("dataset:{name}"), &[])?;
        Ok(deleted)
    }

    fn insert_map(&self, id: &str, width: usize, height: usize, png: &[u8]) -> StoreResult<()> {
        self.with(|c| {
            c.execute(
                "INSERT INTO maps(id, width, height, bytes, created, png) VALUES ($1, $2, $3, $4, $5, $6)",
                &[&id, &(width as i32), &(height as i32), &(png.len() as i64), &now(), &png],
            )
        })?;
        Ok(())
    }

    fn map_exists(&self, id: &str) -> StoreResult<bool> {
        Ok(self.with(|c| c.query_opt("SELECT 1 FROM maps WHERE id = $1", &[&id]))?.is_some())
    }

    fn is_shared(&self) -> bool {
        true
    }
}
