//! A node's side of the shared store's artifacts (`store::postgres::artifacts`): what it
//! publishes — the models it was given or trained, a training's checkpoints, uploaded
//! datasets — and what it fetches on demand into a bounded local cache (`cache/blobs/`,
//! least recently used out first), so that any model, dataset or checkpoint in the store
//! works on any node. With SQLite (one machine) nothing here runs: the files are local.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use anyhow::Context;

use super::{Engine, EngineInner};
use crate::brain::load_model;
use crate::store::{ArtifactFile, Backend};

/// Blobs fetched from the shared store, under a byte budget.
pub struct ArtifactCache {
    dir: PathBuf,
    limit_bytes: u64,
    /// One fetch or eviction at a time, so no file is taken while it is copied.
    lock: Mutex<()>,
}

impl ArtifactCache {
    pub fn new(dir: PathBuf, limit_bytes: u64) -> Self {
        Self {
            dir,
            limit_bytes,
            lock: Mutex::new(()),
        }
    }

    /// Copies each of `files` to `dest/<path>`, through the cache.
    pub fn materialise(&self, store: &dyn Backend, files: &[ArtifactFile], dest: &Path) -> anyhow::Result<()> {
        let _one = self.lock.lock().unwrap_or_else(|p| p.into_inner());
        std::fs::create_dir_all(&self.dir)?;
        for f in files {
            anyhow::ensure!(safe_relative(&f.path), "an artifact path leaves its folder: '{}'", f.path);
            let blob = self.dir.join(&f.hash);
            if blob.is_file() {
                // Recently used: the last to go.
                let _ = std::fs::File::options()
                    .append(true)
                    .open(&blob)
                    .and_then(|file| file.set_modified(std::time::SystemTime::now()));
            } else {
                store.fetch_blob(&f.hash, &blob)?;
            }
            let target = dest.join(&f.path);
            if let Some(parent) = target.parent() {
                std::fs::create_dir_all(parent)?;
            }
            std::fs::copy(&blob, &target).with_context(|| format!("copying {} from the cache", f.path))?;
        }
        self.evict(files);
        Ok(())
    }

    /// Removes the least recently used blobs (never one of `keep`) until the cache fits.
    fn evict(&self, keep: &[ArtifactFile]) {
        let Ok(entries) = std::fs::read_dir(&self.dir) else { return };
        let mut blobs: Vec<(std::time::SystemTime, u64, PathBuf)> = entries
            .filter_map(|e| {
                let e = e.ok()?;
                let meta = e.metadata().ok()?;
                Some((meta.modified().ok()?, meta.len(), e.path()))
            })
            .collect();
        let mut used: u64 = blobs.iter().map(|b| b.1).sum();
        blobs.sort();
        for (_, len, path) in blobs {
            if used <= self.limit_bytes {
                break;
            }
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
            if keep.iter().any(|f| f.hash == name) {
                continue;
            }
            if std::fs::remove_file(&path).is_ok() {
                used -= len;
            }
        }
    }

    /// Bytes the cache holds.
    pub fn bytes(&self) -> u64 {
        std::fs::read_dir(&self.dir)
            .map(|entries| entries.filter_map(|e| e.ok()?.metadata().ok()).map(|m| m.len()).sum())
            .unwrap_or(0)
    }
}

/// A relative path that stays inside its folder.
fn safe_relative(path: &str) -> bool {
    let p = Path::new(path);
    !path.is_empty() && p.components().all(|c| matches!(c, std::path::Component::Normal(_)))
}

/// Stores every regular file under `dir` (but those under a top folder in `skip`) as a
/// blob: the owner's file list.
pub fn publish_dir(store: &dyn Backend, dir: &Path, skip: &[&str], chunk_bytes: usize) -> anyhow::Result<Vec<ArtifactFile>> {
    let mut files = Vec::new();
    let mut stack = vec![PathBuf::new()];
    while let Some(rel) = stack.pop() {
        for entry in std::fs::read_dir(dir.join(&rel))? {
            let entry = entry?;
            let name = entry.file_name().to_string_lossy().to_string();
            let path = rel.join(&name);
            let kind = entry.file_type()?;
            if kind.is_dir() && !(rel.as_os_str().is_empty() && skip.contains(&name.as_str())) {
                stack.push(path);
            } else if kind.is_file() {
                let hash = store.put_blob(&entry.path(), chunk_bytes)?;
                files.push(ArtifactFile {
                    path: path.to_string_lossy().to_string(),
                    hash,
                });
            }
        }
    }
    files.sort_by(|a, b| a.path.cmp(&b.path));
    Ok(files)
}

/// Enters a model folder in the shared store (its files but any checkpoint); false when
/// the store has a model of that name already.
pub fn publish_model(state: &EngineInner, name: &str, dir: &Path) -> anyhow::Result<bool> {
    let card: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("config.json"))?)?;
    let files = publish_dir(&*state.store, dir, &["checkpoint"], state.store_chunk_bytes)?;
    Ok(state.store.add_model(name, &card, &super::host_name(), &files)?)
}

/// Enters every model this node holds that the store lacks.
pub fn publish_models(state: &EngineInner) -> anyhow::Result<usize> {
    let stored: std::collections::HashSet<String> = state.store.stored_models()?.into_iter().map(|m| m.name).collect();
    let mut added = 0;
    for (name, model) in state.models() {
        if !stored.contains(&name) && publish_model(state, &name, &model.dir)? {
            added += 1;
        }
    }
    Ok(added)
}

/// Loads every model of the store this node lacks (fetched into `cache/models/NAME`).
pub fn sync_models(state: &EngineInner) -> anyhow::Result<usize> {
    let mut loaded = 0;
    for stored in state.store.stored_models()? {
        if state.model(&stored.name).is_some() {
            continue;
        }
        let dir = state.store.dir.join("cache").join("models").join(&stored.name);
        let _ = std::fs::remove_dir_all(&dir);
        let files = state.store.files(&format!("model:{}", stored.name))?;
        state.artifacts.materialise(&*state.store, &files, &dir)?;
        let model = load_model(&dir, &state.device).with_context(|| format!("loading model '{}' from the store", stored.name))?;
        state.add_model(model);
        loaded += 1;
        tracing::info!(model = stored.name, origin = stored.origin, "model fetched from the shared store");
    }
    Ok(loaded)
}

/// The file an uploaded dataset's part `k` is kept as.
fn dataset_part(k: usize) -> String {
    format!("part-{k:04}.zip")
}

/// Makes `dest` hold the uploaded dataset `name` as the store has it (every part, unpacked
/// in order), unless it does already: whether it changed.
pub fn sync_dataset(state: &EngineInner, name: &str, dest: &Path) -> anyhow::Result<bool> {
    let parts = state.store.files(&format!("dataset:{name}"))?;
    anyhow::ensure!(!parts.is_empty(), "the store has no files of dataset '{name}'");
    let stamp = parts_stamp(&parts);
    let stamp_file = dest.join(PARTS_STAMP);
    if std::fs::read_to_string(&stamp_file).is_ok_and(|s| s == stamp) {
        return Ok(false);
    }
    let zips = state.store.dir.join("cache").join("uploads").join(name);
    let _ = std::fs::remove_dir_all(&zips);
    state.artifacts.materialise(&*state.store, &parts, &zips)?;
    let _ = std::fs::remove_dir_all(dest);
    for (k, part) in parts.iter().enumerate() {
        let bytes = std::fs::read(zips.join(&part.path))?;
        crate::world::upload::unpack_part(&bytes, dest, k, &state.limits.dataset_upload)
            .with_context(|| format!("unpacking part {k} of dataset '{name}'"))?;
    }
    let _ = std::fs::remove_dir_all(&zips);
    std::fs::write(&stamp_file, stamp)?;
    Ok(true)
}

/// The file in an uploaded dataset's folder naming the parts it was unpacked from.
const PARTS_STAMP: &str = ".parts";

fn parts_stamp(parts: &[ArtifactFile]) -> String {
    parts.iter().map(|p| format!("{}\n", p.hash)).collect()
}

/// Stores an upload's zip as part `k` of dataset `name`, so every node unpacks the same
/// folder ([`sync_dataset`]); this node's folder, unpacked already, is stamped as holding
/// the parts so far.
pub fn publish_dataset_part(state: &EngineInner, name: &str, k: usize, zip: &[u8]) -> anyhow::Result<()> {
    let tmp = state.store.dir.join("datasets").join(format!(".zip-{}", super::new_id("u")));
    std::fs::write(&tmp, zip)?;
    let hash = state.store.put_blob(&tmp, state.store_chunk_bytes);
    let _ = std::fs::remove_file(&tmp);
    let part = ArtifactFile {
        path: dataset_part(k),
        hash: hash?,
    };
    let owner = format!("dataset:{name}");
    state.store.add_files(&owner, &[part])?;
    let stamp = parts_stamp(&state.store.files(&owner)?);
    std::fs::write(state.store.dataset_dir(name).join(PARTS_STAMP), stamp)?;
    Ok(())
}

/// How often a node looks for models the others added.
const CATALOGUE_EVERY: std::time::Duration = std::time::Duration::from_secs(2);

/// Publishes this node's models, then keeps its table holding every model of the store,
/// until the node stops.
pub fn spawn_catalogue(state: &Engine) -> std::io::Result<std::thread::JoinHandle<()>> {
    let state = state.clone();
    std::thread::Builder::new().name("mapswarm-catalogue".into()).spawn(move || {
        let mut published = false;
        while !state.is_stopping() {
            if !published {
                match publish_models(&state) {
                    Ok(n) => {
                        published = true;
                        tracing::info!(models = n, "models entered in the shared store");
                    }
                    Err(e) => tracing::warn!("publishing this node's models: {e:#}"),
                }
            }
            if let Err(e) = sync_models(&state) {
                tracing::warn!("fetching the store's models: {e:#}");
            }
            let start = std::time::Instant::now();
            while start.elapsed() < CATALOGUE_EVERY && !state.is_stopping() {
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
        }
    })
}
