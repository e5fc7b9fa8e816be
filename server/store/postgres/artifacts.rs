//! [`Artifacts`] on PostgreSQL: blobs and their chunks, the files each owner names, the
//! deployment's models and trainings' checkpoints as rows.

use super::{PgBackend, insert_chunks, json};
use crate::store::artifacts::io_error;
use crate::store::{ArtifactFile, Artifacts, StoreError, StoreResult, StoredModel, now};

/// Names `files` as `owner`'s.
fn name_files(tx: &mut postgres::Transaction, owner: &str, files: &[ArtifactFile]) -> Result<(), postgres::Error> {
    for f in files {
        tx.execute(
            "INSERT INTO artifact_files(owner, path, hash) VALUES ($1, $2, $3)",
            &[&owner, &f.path, &f.hash],
        )?;
    }
    Ok(())
}

impl PgBackend {
    fn drop_unowned_blobs(&self) -> StoreResult<()> {
        self.with(|c| {
            c.execute(
                "DELETE FROM blobs b WHERE NOT EXISTS (SELECT 1 FROM artifact_files f WHERE f.hash = b.hash)
                   AND b.created < $1",
                &[&(now() - 60.0)],
            )
        })?;
        Ok(())
    }
}

impl Artifacts for PgBackend {
    fn has_blob(&self, hash: &str) -> StoreResult<bool> {
        Ok(self.with(|c| c.query_opt("SELECT 1 FROM blobs WHERE hash=$1", &[&hash]))?.is_some())
    }

    fn store_blob(&self, hash: &str, file: &mut std::fs::File, chunk_bytes: usize) -> StoreResult<()> {
        let size = file.metadata().map_err(|e| io_error(std::path::Path::new(hash), e))?.len() as i64;
        let mut buf = vec![0u8; chunk_bytes.max(1)];
        let mut read_error = None;
        self.with(|c| {
            let mut tx = c.transaction()?;
            let fresh = tx.execute(
                "INSERT INTO blobs(hash, size, created) VALUES ($1, $2, $3) ON CONFLICT DO NOTHING",
                &[&hash, &size, &now()],
            )?;
            if fresh == 0 {
                return tx.rollback();
            }
            let insert = tx.prepare("INSERT INTO blob_chunks(hash, k, bytes) VALUES ($1, $2, $3)")?;
            match insert_chunks(&mut tx, &insert, hash, file, &mut buf)? {
                Ok(_) => tx.commit(),
                Err(e) => {
                    read_error = Some(e);
                    tx.rollback()
                }
            }
        })?;
        match read_error {
            Some(e) => Err(StoreError::Data(format!("reading blob {hash}: {e}"))),
            None => Ok(()),
        }
    }

    fn blob_chunk_count(&self, hash: &str) -> StoreResult<usize> {
        let n: i64 = self
            .with(|c| c.query_one("SELECT count(*) FROM blob_chunks WHERE hash=$1", &[&hash]))?
            .get(0);
        Ok(n.max(0) as usize)
    }

    fn blob_chunk(&self, hash: &str, k: usize) -> StoreResult<Option<Vec<u8>>> {
        let row = self.with(|c| c.query_opt("SELECT bytes FROM blob_chunks WHERE hash=$1 AND k=$2", &[&hash, &(k as i32)]))?;
        Ok(row.map(|r| r.get(0)))
    }

    fn set_files(&self, owner: &str, files: &[ArtifactFile]) -> StoreResult<()> {
        self.with(|c| {
            let mut tx = c.transaction()?;
            tx.execute("DELETE FROM artifact_files WHERE owner=$1", &[&owner])?;
            name_files(&mut tx, owner, files)?;
            tx.commit()
        })?;
        self.drop_unowned_blobs()
    }

    fn add_files(&self, owner: &str, files: &[ArtifactFile]) -> StoreResult<()> {
        self.with(|c| {
            let mut tx = c.transaction()?;
            name_files(&mut tx, owner, files)?;
            tx.commit()
        })
    }

    fn files(&self, owner: &str) -> StoreResult<Vec<ArtifactFile>> {
        let rows = self.with(|c| c.query("SELECT path, hash FROM artifact_files WHERE owner=$1 ORDER BY path", &[&owner]))?;
        Ok(rows
            .into_iter()
            .map(|r| ArtifactFile {
                path: r.get(0),
                hash: r.get(1),
            })
            .collect())
    }

    fn add_model(&self, name: &str, card: &serde_json::Value, origin: &str, files: &[ArtifactFile]) -> StoreResult<bool> {
        let owner = format!("model:{name}");
        self.with(|c| {
            let mut tx = c.transaction()?;
            let n = tx.execute(
                "INSERT INTO models(name, card, origin, created) VALUES ($1, $2, $3, $4) ON CONFLICT DO NOTHING",
                &[&name, &card.to_string(), &origin, &now()],
            )?;
            if n == 1 {
                name_files(&mut tx, &owner, files)?;
            }
            tx.commit()?;
            Ok(n == 1)
        })
    }

    fn stored_models(&self) -> StoreResult<Vec<StoredModel>> {
        let rows = self.with(|c| c.query("SELECT name, card, origin FROM models ORDER BY name", &[]))?;
        Ok(rows
            .into_iter()
            .map(|r| StoredModel {
                name: r.get(0),
                card: json(r.get(1)),
                origin: r.get(2),
            })
            .collect())
    }

    fn set_checkpoint_row(&self, job: &str, epochs: usize, lines: usize) -> StoreResult<()> {
        self.with(|c| {
            c.execute(
                "INSERT INTO checkpoints(job, epochs, lines) VALUES ($1, $2, $3)
                 ON CONFLICT (job) DO UPDATE SET epochs = EXCLUDED.epochs, lines = EXCLUDED.lines",
                &[&job, &(epochs as i32), &(lines as i64)],
            )
        })?;
        Ok(())
    }

    fn checkpoint_row(&self, job: &str) -> StoreResult<Option<(usize, usize)>> {
        let row = self.with(|c| c.query_opt("SELECT epochs, lines FROM checkpoints WHERE job=$1", &[&job]))?;
        Ok(row.map(|r| (r.get::<_, i32>(0).max(0) as usize, r.get::<_, i64>(1).max(0) as usize)))
    }

    fn drop_checkpoint_row(&self, job: &str) -> StoreResult<()> {
        self.with(|c| c.execute("DELETE FROM checkpoints WHERE job=$1", &[&job]))?;
        Ok(())
    }
}
