//! `mapswarm worker`: a process that claims jobs from a shared PostgreSQL store.

use std::path::PathBuf;

use anyhow::bail;
use clap::Args;

use super::serve::ClusterArgs;

#[derive(Args)]
pub struct WorkerArgs {
    /// The shared store: postgres://USER@HOST/DB (or MAPSWARM_DATABASE).
    #[arg(long, env = "MAPSWARM_DATABASE")]
    pub database: mapswarm::api::DatabaseUrl,
    /// Jobs run at once, one core each.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=1024))]
    pub threads: u16,
    /// Folder of model directories (default: the shipped assets/models).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Scratch space: recordings being written before they go to the store, trainings
    /// between checkpoints, and the cache of what it fetched from the store.
    #[arg(long, default_value = "mapswarm-worker")]
    pub data: PathBuf,
    /// MiB of recordings and step logs the shared database keeps; past it, a worker that
    /// stores a recording drops the oldest finished missions' (as `serve` does with files).
    #[arg(long, default_value_t = 4096)]
    pub disk_quota_mb: u64,
    #[command(flatten)]
    pub cluster: ClusterArgs,
}

pub fn run(a: WorkerArgs) -> anyhow::Result<()> {
    let mapswarm::api::DatabaseUrl::Postgres(_) = &a.database else {
        bail!("a worker claims jobs from a shared store: --database postgres://…");
    };
    let mut state = mapswarm::api::StateOptions::new(a.data, a.models.unwrap_or_else(mapswarm::assets::models_dir));
    state.database = Some(a.database);
    state.workers = a.threads.max(1) as usize;
    state.cache_bytes = a.cluster.cache_mb << 20;
    state.limits.disk_quota_bytes = a.disk_quota_mb.saturating_mul(1 << 20);
    state.lease_s = a.cluster.lease_s;
    state.shard_maps = a.cluster.shard_maps;
    state.store_chunk_bytes = a.cluster.store_chunk_kb as usize * 1024;
    let rt = tokio::runtime::Runtime::new()?;
    let worked = rt.block_on(mapswarm::api::work(state));
    rt.shutdown_timeout(std::time::Duration::from_secs(1));
    worked
}
