//! [`Artifacts`] on SQLite: blobs and their chunks, owners' files, models and checkpoints
//! as rows of the one file.

use rusqlite::{OptionalExtension, params};

use super::{SqliteBackend, json_value};
use crate::store::logs::read_full;
use crate::store::{ArtifactFile, Artifacts, StoreError, StoreResult, StoredModel, now};

fn name_files(tx: &rusqlite::Transaction, owner: &str, files: &[ArtifactFile]) -> rusqlite::Result<()> {
    for f in files {
        tx.execute(
            "INSERT INTO artifact_files(owner, path, hash) VALUES (?1, ?2, ?3)",
            params![owner, f.path, f.hash],
        )?;
    }
    Ok(())
}

impl Artifacts for SqliteBackend {
    fn has_blob(&self, hash: &str) -> StoreResult<bool> {
        Ok(self
            .conn()
            .query_row("SELECT 1 FROM blobs WHERE hash=?1", params![hash], |_| Ok(()))
            .optional()?
            .is_some())
    }

    fn store_blob(&self, hash: &str, file: &mut std::fs::File, chunk_bytes: usize) -> StoreResult<()> {
        let size = file.metadata().map_err(|e| StoreError::Data(format!("blob {hash}: {e}")))?.len() as i64;
        let mut buf = vec![0u8; chunk_bytes.max(1)];
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let fresh = tx.execute(
            "INSERT OR IGNORE INTO blobs(hash, size, created) VALUES (?1, ?2, ?3)",
            params![hash, size, now()],
        )?;
        if fresh == 0 {
            return Ok(());
        }
        for k in 0i64.. {
            let n = read_full(file, &mut buf).map_err(|e| StoreError::Data(format!("reading blob {hash}: {e}")))?;
            if n == 0 {
                break;
            }
            tx.execute(
                "INSERT INTO blob_chunks(hash, k, bytes) VALUES (?1, ?2, ?3)",
                params![hash, k, &buf[..n]],
            )?;
        }
        tx.commit()?;
        Ok(())
    }

    fn blob_chunk_count(&self, hash: &str) -> StoreResult<usize> {
        let n: i64 = self
            .conn()
            .query_row("SELECT count(*) FROM blob_chunks WHERE hash=?1", params![hash], |r| r.get(0))?;
        Ok(n.max(0) as usize)
    }

    fn blob_chunk(&self, hash: &str, k: usize) -> StoreResult<Option<Vec<u8>>> {
        Ok(self
            .conn()
            .query_row(
                "SELECT bytes FROM blob_chunks WHERE hash=?1 AND k=?2",
                params![hash, k as i64],
                |r| r.get(0),
            )
            .optional()?)
    }

    fn set_files(&self, owner: &str, files: &[ArtifactFile]) -> StoreResult<()> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        tx.execute("DELETE FROM artifact_files WHERE owner=?1", params![owner])?;
        name_files(&tx, owner, files)?;
        tx.execute(
            "DELETE FROM blobs WHERE NOT EXISTS (SELECT 1 FROM artifact_files f WHERE f.hash = blobs.hash) AND created < ?1",
            params![now() - 60.0],
        )?;
        tx.commit()?;
        Ok(())
    }

    fn add_files(&self, owner: &str, files: &[ArtifactFile]) -> StoreResult<()> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        name_files(&tx, owner, files)?;
        tx.commit()?;
        Ok(())
    }

    fn files(&self, owner: &str) -> StoreResult<Vec<ArtifactFile>> {
        let conn = self.conn();
        let mut stmt = conn.prepare("SELECT path, hash FROM artifact_files WHERE owner=?1 ORDER BY path")?;
        let rows = stmt.query_map(params![owner], |r| {
            Ok(ArtifactFile {
                path: r.get(0)?,
                hash: r.get(1)?,
            })
        })?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }

    fn add_model(&self, name: &str, card: &serde_json::Value, origin: &str, files: &[ArtifactFile]) -> StoreResult<bool> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let n = tx.execute(
            "INSERT OR IGNORE INTO models(name, card, origin, created) VALUES (?1, ?2, ?3, ?4)",
            params![name, card.to_string(), origin, now()],
        )?;
        if n == 1 {
            name_files(&tx, &format!("model:{name}"), files)?;
        }
        tx.commit()?;
        Ok(n == 1)
    }

    fn stored_models(&self) -> StoreResult<Vec<StoredModel>> {
        let conn = self.conn();
        let mut stmt = conn.prepare("SELECT name, card, origin FROM models ORDER BY name")?;
        let rows = stmt.query_map([], |r| {
            Ok(StoredModel {
                name: r.get(0)?,
                card: json_value(r.get(1)?),
                origin: r.get(2)?,
            })
        })?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }

    fn set_checkpoint_row(&self, job: &str, epochs: usize, lines: usize) -> StoreResult<()> {
        self.conn().execute(
            "INSERT INTO checkpoints(job, epochs, lines) VALUES (?1, ?2, ?3)
             ON CONFLICT (job) DO UPDATE SET epochs = excluded.epochs, lines = excluded.lines",
            params![job, epochs as i64, lines as i64],
        )?;
        Ok(())
    }

    fn checkpoint_row(&self, job: &str) -> StoreResult<Option<(usize, usize)>> {
        Ok(self
            .conn()
            .query_row("SELECT epochs, lines FROM checkpoints WHERE job=?1", params![job], |r| {
                Ok((r.get::<_, i64>(0)?.max(0) as usize, r.get::<_, i64>(1)?.max(0) as usize))
            })
            .optional()?)
    }

    fn drop_checkpoint_row(&self, job: &str) -> StoreResult<()> {
        self.conn().execute("DELETE FROM checkpoints WHERE job=?1", params![job])?;
        Ok(())
    }
}
