//! Artifacts by content: a file is stored once as its SHA-256's blob, in chunks of at most
//! `chunk_bytes` (no message holds a whole model or dataset), and an owner — a model
//! (`model:NAME`), an uploaded dataset (`dataset:NAME`), a training's checkpoint
//! (`checkpoint:JOB`) — names its files by path. Replacing or dropping an owner's files
//! drops every blob no owner names any more.

use std::io::Write as _;
use std::path::Path;

use sha2::{Digest, Sha256};

use super::logs::read_full;
use super::{StoreError, StoreResult};

/// A file of an owner: its path inside the owner (`checkpoint/model.bpk`) and its blob.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ArtifactFile {
    pub path: String,
    pub hash: String,
}

/// A model in the store: its name, card (`config.json`) and the node that added it.
#[derive(Clone, Debug)]
pub struct StoredModel {
    pub name: String,
    pub card: serde_json::Value,
    pub origin: String,
}

pub fn io_error(path: &Path, e: std::io::Error) -> StoreError {
    StoreError::Data(format!("{}: {e}", path.display()))
}

/// The SHA-256 of a file, read in 1 MiB pieces.
pub fn file_hash(path: &Path) -> StoreResult<String> {
    let mut file = std::fs::File::open(path).map_err(|e| io_error(path, e))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = read_full(&mut file, &mut buf).map_err(|e| io_error(path, e))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(format!("{:x}", hasher.finalize()))
}

pub trait Artifacts {
    fn has_blob(&self, hash: &str) -> StoreResult<bool>;
    /// Stores `file` as blob `hash` in one transaction, a chunk of at most `chunk_bytes`
    /// read at a time; two nodes storing the same blob leave the first one's rows.
    fn store_blob(&self, hash: &str, file: &mut std::fs::File, chunk_bytes: usize) -> StoreResult<()>;
    fn blob_chunk_count(&self, hash: &str) -> StoreResult<usize>;
    fn blob_chunk(&self, hash: &str, k: usize) -> StoreResult<Option<Vec<u8>>>;
    /// Makes `files` the whole of `owner`'s files, then drops the blobs nobody names (a
    /// blob stored in the last minute may be about to be named: it stays).
    fn set_files(&self, owner: &str, files: &[ArtifactFile]) -> StoreResult<()>;
    /// Adds files to `owner` (a dataset's next upload).
    fn add_files(&self, owner: &str, files: &[ArtifactFile]) -> StoreResult<()>;
    /// An owner's files, by path.
    fn files(&self, owner: &str) -> StoreResult<Vec<ArtifactFile>>;
    /// Enters a model and names its files under `model:NAME`; false when the store already
    /// had one of that name (it stands).
    fn add_model(&self, name: &str, card: &serde_json::Value, origin: &str, files: &[ArtifactFile]) -> StoreResult<bool>;
    /// Every model of the deployment, by name.
    fn stored_models(&self) -> StoreResult<Vec<StoredModel>>;
    /// Records that a training's checkpoint holds `epochs` epochs and the first `lines`
    /// progress lines.
    fn set_checkpoint_row(&self, job: &str, epochs: usize, lines: usize) -> StoreResult<()>;
    fn checkpoint_row(&self, job: &str) -> StoreResult<Option<(usize, usize)>>;
    fn drop_checkpoint_row(&self, job: &str) -> StoreResult<()>;

    /// Stores the file at `path` as its blob unless the store has it: its hash.
    fn put_blob(&self, path: &Path, chunk_bytes: usize) -> StoreResult<String> {
        let hash = file_hash(path)?;
        if !self.has_blob(&hash)? {
            let mut file = std::fs::File::open(path).map_err(|e| io_error(path, e))?;
            self.store_blob(&hash, &mut file, chunk_bytes)?;
        }
        Ok(hash)
    }

    /// Writes blob `hash` to `dest` (through a temporary file beside it), checking its hash.
    fn fetch_blob(&self, hash: &str, dest: &Path) -> StoreResult<()> {
        let chunks = self.blob_chunk_count(hash)?;
        let tmp = dest.with_extension(format!("partial-{}", std::process::id()));
        let mut out = std::io::BufWriter::new(std::fs::File::create(&tmp).map_err(|e| io_error(&tmp, e))?);
        let mut hasher = Sha256::new();
        for k in 0..chunks {
            let bytes = self
                .blob_chunk(hash, k)?
                .ok_or_else(|| StoreError::Data(format!("blob {hash} lacks chunk {k}")))?;
            hasher.update(&bytes);
            out.write_all(&bytes).map_err(|e| io_error(&tmp, e))?;
        }
        out.flush().map_err(|e| io_error(&tmp, e))?;
        drop(out);
        if format!("{:x}", hasher.finalize()) != hash {
            let _ = std::fs::remove_file(&tmp);
            return Err(StoreError::Data(format!("blob {hash} does not hash to its name")));
        }
        std::fs::rename(&tmp, dest).map_err(|e| io_error(dest, e))
    }

    /// A training's checkpoint: its files are named under `checkpoint:JOB`.
    fn set_checkpoint(&self, job: &str, epochs: usize, lines: usize, files: &[ArtifactFile]) -> StoreResult<()> {
        self.set_files(&format!("checkpoint:{job}"), files)?;
        self.set_checkpoint_row(job, epochs, lines)
    }

    /// A training's last checkpoint: (epochs, progress lines by then, files).
    fn checkpoint(&self, job: &str) -> StoreResult<Option<(usize, usize, Vec<ArtifactFile>)>> {
        let Some((epochs, lines)) = self.checkpoint_row(job)? else {
            return Ok(None);
        };
        Ok(Some((epochs, lines, self.files(&format!("checkpoint:{job}"))?)))
    }

    /// Drops a finished training's checkpoint.
    fn drop_checkpoint(&self, job: &str) -> StoreResult<()> {
        self.drop_checkpoint_row(job)?;
        self.set_files(&format!("checkpoint:{job}"), &[])
    }
}
