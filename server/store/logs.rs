//! A job's logs in the store: a mission's (or a training's) step lines, one JSON line per
//! step, the text its event stream sends; a mission's recording in bounded chunks, so no
//! row, message or buffer holds a whole one; uploaded maps' PNGs.

use super::StoreResult;

pub trait Logs {
    /// Appends a job's step line (a step written twice, by a worker that took over a lost
    /// job, is the same line: missions are deterministic).
    fn add_step(&self, id: &str, t: usize, line: &str) -> StoreResult<()>;
    /// A job's step lines from step `from` on, at most `limit`, in order.
    fn steps_from(&self, id: &str, from: usize, limit: usize) -> StoreResult<Vec<String>>;
    /// Drops a job's step lines from `t` on (a training resumed from a checkpoint writes
    /// them again).
    fn truncate_steps(&self, id: &str, t: usize) -> StoreResult<()>;
    /// The missions running now: (id, request, lease owner).
    fn running_missions(&self) -> StoreResult<Vec<(String, serde_json::Value, Option<String>)>>;
    /// Stores the recording at `path` as chunks of at most `chunk_bytes`, in one
    /// transaction (a reader sees all of it or none), reading one chunk at a time.
    fn put_recording_file(&self, id: &str, path: &std::path::Path, chunk_bytes: usize) -> StoreResult<u64>;
    /// How many chunks a mission's recording has (0: none stored).
    fn recording_chunks(&self, id: &str) -> StoreResult<usize>;
    /// Chunk `k` of a mission's recording.
    fn recording_chunk(&self, id: &str, k: usize) -> StoreResult<Option<Vec<u8>>>;
    /// Bytes of (recordings, step logs) the store holds.
    fn mission_bytes(&self) -> StoreResult<(i64, i64)>;
    /// Drops a finished mission's recording and step log (the disk quota).
    fn evict_mission(&self, id: &str) -> StoreResult<()>;
    /// An uploaded map's PNG.
    fn map_png(&self, id: &str) -> StoreResult<Option<Vec<u8>>>;
}

/// Reads until `buf` is full or the file ends; the bytes read.
pub fn read_full(file: &mut std::fs::File, buf: &mut [u8]) -> std::io::Result<usize> {
    use std::io::Read as _;
    let mut n = 0;
    while n < buf.len() {
        match file.read(&mut buf[n..])? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n)
}
