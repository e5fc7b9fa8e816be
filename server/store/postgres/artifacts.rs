//! Artifacts in the shared store, by content: a file is stored once as its SHA-256's blob,
//! in chunks of at most `chunk_bytes` (no message holds a whole model or dataset), and an
//! owner — a model, an uploaded dataset, a training's checkpoint — names its files by
//! path. Replacing or dropping an owner's files drops every blob no owner names any more.

use std::io::Write as _;
use std::path::Path;

use sha2::{Digest, Sha256};

use super::{PgBackend, insert_chunks, read_full};
use crate::store::{StoreError, StoreResult, now};

/// A file of an owner: its path inside the owner (`checkpoint/model.bpk`) and its blob.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ArtifactFile {
    pub path: String,
    pub hash: String,
}

/// A model in the shared store: its name, card (`config.json`) and the node that added it.
#[derive(Clone, Debug)]
pub struct StoredModel {
    pub name: String,
    pub card: serde_json::Value,
    pub origin: String,
}

fn io(path: &Path, e: std::io::Error) -> StoreError {
    StoreError::Data(format!("{}: {e}", path.display()))
}

/// The SHA-256 of a file, read in 1 MiB pieces.
pub fn file_hash(path: &Path) -> StoreResult<String> {
    let mut file = std::fs::File::open(path).map_err(|e| io(path, e))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = read_full(&mut file, &mut buf).map_err(|e| io(path, e))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(format!("{:x}", hasher.finalize()))
}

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
    /// Stores the file at `path` as its blob unless the store has it: its hash.
    pub fn put_blob(&self, path: &Path, chunk_bytes: usize) -> StoreResult<String> {
        let hash = file_hash(path)?;
        let exists = self.with(|c| c.query_opt("SELECT 1 FROM blobs WHERE hash=$1", &[&hash]))?.is_some();
        if exists {
            return Ok(hash);
        }
        let mut file = std::fs::File::open(path).map_err(|e| io(path, e))?;
        let size = file.metadata().map_err(|e| io(path, e))?.len() as i64;
        let mut buf = vec![0u8; chunk_bytes.max(1)];
        let mut read_error = None;
        self.with(|c| {
            let mut tx = c.transaction()?;
            // Two nodes storing the same file: the first one's rows stand, the same bytes.
            let fresh = tx.execute(
                "INSERT INTO blobs(hash, size, created) VALUES ($1, $2, $3) ON CONFLICT DO NOTHING",
                &[&hash, &size, &now()],
            )?;
            if fresh == 0 {
                return tx.rollback();
            }
            let insert = tx.prepare("INSERT INTO blob_chunks(hash, k, bytes) VALUES ($1, $2, $3)")?;
            match insert_chunks(&mut tx, &insert, &hash, &mut file, &mut buf)? {
                Ok(_) => tx.commit(),
                Err(e) => {
                    read_error = Some(e);
                    tx.rollback()
                }
            }
        })?;
        match read_error {
            Some(e) => Err(io(path, e)),
            None => Ok(hash),
        }
    }

    /// Writes blob `hash` to `dest` (through a temporary file beside it), checking its hash.
    pub fn fetch_blob(&self, hash: &str, dest: &Path) -> StoreResult<()> {
        let chunks: i64 = self
            .with(|c| c.query_one("SELECT count(*) FROM blob_chunks WHERE hash=$1", &[&hash]))?
            .get(0);
        let tmp = dest.with_extension(format!("partial-{}", std::process::id()));
        let mut out = std::io::BufWriter::new(std::fs::File::create(&tmp).map_err(|e| io(&tmp, e))?);
        let mut hasher = Sha256::new();
        for k in 0..chunks as i32 {
            let row = self.with(|c| c.query_opt("SELECT bytes FROM blob_chunks WHERE hash=$1 AND k=$2", &[&hash, &k]))?;
            let bytes: Vec<u8> = row.ok_or_else(|| StoreError::Data(format!("blob {hash} lacks chunk {k}")))?.get(0);
            hasher.update(&bytes);
            out.write_all(&bytes).map_err(|e| io(&tmp, e))?;
        }
        out.flush().map_err(|e| io(&tmp, e))?;
        drop(out);
        if format!("{:x}", hasher.finalize()) != hash {
            let _ = std::fs::remove_file(&tmp);
            return Err(StoreError::Data(format!("blob {hash} does not hash to its name")));
        }
        std::fs::rename(&tmp, dest).map_err(|e| io(dest, e))
    }

    /// Makes `files` the whole of `owner`'s files, then drops the blobs nobody names.
    pub fn set_files(&self, owner: &str, files: &[ArtifactFile]) -> StoreResult<()> {
        self.with(|c| {
            let mut tx = c.transaction()?;
            tx.execute("DELETE FROM artifact_files WHERE owner=$1", &[&owner])?;
            name_files(&mut tx, owner, files)?;
            tx.commit()
        })?;
        self.drop_unowned_blobs()
    }

    /// Adds files to `owner` (a dataset's next upload).
    pub fn add_files(&self, owner: &str, files: &[ArtifactFile]) -> StoreResult<()> {
        self.with(|c| {
            let mut tx = c.transaction()?;
            name_files(&mut tx, owner, files)?;
            tx.commit()
        })
    }

    /// An owner's files, by path.
    pub fn files(&self, owner: &str) -> StoreResult<Vec<ArtifactFile>> {
        let rows = self.with(|c| c.query("SELECT path, hash FROM artifact_files WHERE owner=$1 ORDER BY path", &[&owner]))?;
        Ok(rows
            .into_iter()
            .map(|r| ArtifactFile {
                path: r.get(0),
                hash: r.get(1),
            })
            .collect())
    }

    fn drop_unowned_blobs(&self) -> StoreResult<()> {
        self.with(|c| {
            c.execute(
                "DELETE FROM blobs b WHERE NOT EXISTS (SELECT 1 FROM artifact_files f WHERE f.hash = b.hash)
                   AND b.created < $1",
                // A blob stored in the last minute may be about to be named.
                &[&(now() - 60.0)],
            )
        })?;
        Ok(())
    }

    /// Enters a model (its files already named under `model:NAME`); false when the store
    /// already had one of that name (it stands).
    pub fn add_model(&self, name: &str, card: &serde_json::Value, origin: &str, files: &[ArtifactFile]) -> StoreResult<bool> {
        let owner = format!("model:{name}");
        let added = self.with(|c| {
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
        })?;
        Ok(added)
    }

    /// Every model of the deployment.
    pub fn stored_models(&self) -> StoreResult<Vec<StoredModel>> {
        let rows = self.with(|c| c.query("SELECT name, card, origin FROM models ORDER BY name", &[]))?;
        Ok(rows
            .into_iter()
            .map(|r| StoredModel {
                name: r.get(0),
                card: super::json(r.get(1)),
                origin: r.get(2),
            })
            .collect())
    }

    /// A training's checkpoint: its files are named under `checkpoint:JOB`.
    pub fn set_checkpoint(&self, job: &str, epochs: usize, lines: usize, files: &[ArtifactFile]) -> StoreResult<()> {
        self.set_files(&format!("checkpoint:{job}"), files)?;
        self.with(|c| {
            c.execute(
                "INSERT INTO checkpoints(job, epochs, lines) VALUES ($1, $2, $3)
                 ON CONFLICT (job) DO UPDATE SET epochs = EXCLUDED.epochs, lines = EXCLUDED.lines",
                &[&job, &(epochs as i32), &(lines as i64)],
            )
        })?;
        Ok(())
    }

    /// A training's last checkpoint: (epochs, progress lines by then, files).
    pub fn checkpoint(&self, job: &str) -> StoreResult<Option<(usize, usize, Vec<ArtifactFile>)>> {
        let row = self.with(|c| c.query_opt("SELECT epochs, lines FROM checkpoints WHERE job=$1", &[&job]))?;
        let Some(row) = row else { return Ok(None) };
        let files = self.files(&format!("checkpoint:{job}"))?;
        Ok(Some((
            row.get::<_, i32>(0).max(0) as usize,
            row.get::<_, i64>(1).max(0) as usize,
            files,
        )))
    }

    /// Drops a finished training's checkpoint.
    pub fn drop_checkpoint(&self, job: &str) -> StoreResult<()> {
        self.with(|c| c.execute("DELETE FROM checkpoints WHERE job=$1", &[&job]))?;
        self.set_files(&format!("checkpoint:{job}"), &[])
    }

    /// Drops a mission's step lines from `t` on (a training resumed from a checkpoint
    /// writes them again).
    pub fn truncate_steps(&self, job: &str, t: usize) -> StoreResult<()> {
        self.with(|c| {
            c.execute(
                "WITH gone AS (DELETE FROM steps WHERE job=$1 AND t >= $2) UPDATE jobs SET steps = $2::bigint WHERE id=$1",
                &[&job, &(t as i32)],
            )
        })?;
        Ok(())
    }
}
