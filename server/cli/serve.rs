//! `mapswarm serve`: the dashboard and the REST API, with the job workers of this node.

use std::path::PathBuf;

use anyhow::bail;
use clap::Args;

use mapswarm::train::TrainingDevice;

/// What a deployment's nodes share.
#[derive(Args)]
pub struct ClusterArgs {
    /// How long a claim on a job or shard lasts without a heartbeat before another thread
    /// or worker may take it over (seconds).
    #[arg(long, default_value_t = 30.0)]
    pub lease_s: f64,
    /// Maps per evaluation shard (the unit a thread claims).
    #[arg(long, default_value_t = 1000)]
    pub shard_maps: usize,
    /// KiB a recording or artifact is stored in, a row each (so none is ever one message
    /// or one buffer).
    #[arg(long, default_value_t = 8192, value_parser = clap::value_parser!(u32).range(1..=262_144))]
    pub store_chunk_kb: u32,
    /// MiB of models, datasets and checkpoints fetched from a shared store this node keeps
    /// (least recently used out first).
    #[arg(long, default_value_t = 2048, value_parser = clap::value_parser!(u64).range(1..=1_048_576))]
    pub cache_mb: u64,
}

#[derive(Args)]
pub struct ServeArgs {
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub bind: String,
    /// Where the SQLite database lives, and this node's files (trainings between
    /// checkpoints, their models, uploaded datasets, recordings while written, the cache).
    #[arg(long, default_value = "mapswarm-data")]
    pub data: PathBuf,
    /// The store: sqlite://PATH (default: DATA/mapswarm.db) or postgres://USER@HOST/DB,
    /// shared with other API nodes and `mapswarm worker`s (or MAPSWARM_DATABASE).
    #[arg(long, env = "MAPSWARM_DATABASE")]
    pub database: Option<mapswarm::api::DatabaseUrl>,
    #[command(flatten)]
    pub cluster: ClusterArgs,
    /// Folder of model directories (default: the shipped assets/models).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Bearer token every /api route but health and the OpenAPI document needs (or MAPSWARM_TOKEN).
    #[arg(long, env = "MAPSWARM_TOKEN")]
    pub token: Option<String>,
    /// Worker threads for missions; with PostgreSQL, threads claiming missions and
    /// evaluation shards from it (0: none, `mapswarm worker`s run them).
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Worker threads for evaluations (their own queue: missions never wait for them).
    #[arg(long, default_value_t = 1)]
    pub eval_workers: usize,
    /// Trainings run at the same time (each on one thread).
    #[arg(long, default_value_t = 1)]
    pub training_workers: usize,
    /// Where trainings' tensors live: flex (the CPU), or wgpu (a GPU) in a build with
    /// `--features wgpu` (or MAPSWARM_TRAINING_DEVICE). Missions and evaluations run on the CPU.
    #[arg(long, env = "MAPSWARM_TRAINING_DEVICE", default_value = "flex")]
    pub training_device: TrainingDevice,
    /// Jobs each queue holds waiting before it answers 429.
    #[arg(long, default_value_t = 32)]
    pub queue: usize,
    /// Most robot-steps (maps × seeds × robots × horizon) one job may ask for.
    #[arg(long, default_value_t = 200_000_000)]
    pub max_job_robot_steps: u64,
    /// MiB of recordings, step logs and uploads kept; the oldest finished missions' files
    /// are evicted past it, and uploads answer 507.
    #[arg(long, default_value_t = 4096)]
    pub disk_quota_mb: u64,
    /// Mega-pixels all uploads being decoded at once may hold.
    #[arg(long, default_value_t = 64)]
    pub upload_megapixels: u32,
    /// MiB of one dataset zip (`POST /api/datasets`); a larger set goes in parts (append=true).
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u64).range(1..=4096))]
    pub dataset_zip_mb: u64,
    /// Files one dataset upload may hold.
    #[arg(long, default_value_t = 20_000, value_parser = clap::value_parser!(u64).range(1..=10_000_000))]
    pub dataset_max_files: u64,
    /// MiB one dataset upload may inflate to.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u64).range(1..=1_048_576))]
    pub dataset_inflated_mb: u64,
    /// A host name this server answers to besides loopback ones and the bound address
    /// (repeat it, or MAPSWARM_ALLOWED_HOSTS=a,b); `*` for any. Guards against DNS rebinding.
    #[arg(long = "allowed-host", env = "MAPSWARM_ALLOWED_HOSTS", value_delimiter = ',')]
    pub allowed_hosts: Vec<String>,
    /// Loopback port the running missions write their live Rerun stream into (0: any free
    /// one). Viewers read it on the API's own address, behind its token and Host check:
    /// `rerun --connect rerun+http://HOST:PORT/proxy` with --bind's HOST:PORT.
    #[arg(long, default_value_t = 9876)]
    pub rerun_port: u16,
    /// No live proxy (the .rrd recordings stay).
    #[arg(long)]
    pub no_rerun_live: bool,
    /// MiB of history the live proxy keeps for viewers that connect late.
    #[arg(long, default_value_t = 512)]
    pub rerun_memory_mb: u64,
    /// A browser origin (`https://lab.example`) allowed to call the API (CORS; repeat it).
    #[arg(long = "cors-origin")]
    pub cors_origins: Vec<String>,
    /// Seconds a connection may take to send a request's header, counted from its first
    /// byte or the end of its last response (so an idle keep-alive connection is closed too).
    #[arg(long, default_value_t = 10)]
    pub header_read_timeout_s: u64,
    /// Connections held at once; at the cap new ones wait in the backlog. Lowered to the
    /// descriptor limit (RLIMIT_NOFILE, raised to its hard limit) less 96.
    #[arg(long, default_value_t = 1024)]
    pub max_connections: usize,
    /// Seconds between HTTP/2 pings; a connection whose ping goes unanswered as long is dropped.
    #[arg(long, default_value_t = 20)]
    pub keep_alive_s: u64,
}

impl ServeArgs {
    fn options(self) -> anyhow::Result<mapswarm::api::ServeOptions> {
        let shared = matches!(self.database, Some(mapswarm::api::DatabaseUrl::Postgres(_)));
        if self.workers == 0 && !shared {
            bail!("--workers 0 leaves nothing to run missions: it needs a shared --database postgres://…");
        }
        let mut state = mapswarm::api::StateOptions::new(self.data, self.models.unwrap_or_else(mapswarm::assets::models_dir));
        state.database = self.database;
        state.lease_s = self.cluster.lease_s;
        state.shard_maps = self.cluster.shard_maps;
        state.store_chunk_bytes = self.cluster.store_chunk_kb as usize * 1024;
        state.security = mapswarm::api::Security {
            token: self.token.filter(|t| !t.is_empty()),
            allowed_hosts: self.allowed_hosts,
            cors_origins: self.cors_origins,
        };
        state.live = (!self.no_rerun_live).then(|| mapswarm::api::LiveOptions {
            write_port: self.rerun_port,
            memory_limit: self.rerun_memory_mb.saturating_mul(1 << 20),
        });
        state.workers = if shared { self.workers } else { self.workers.max(1) };
        state.eval_workers = self.eval_workers.max(1);
        state.training_workers = self.training_workers.max(1);
        state.training_device = self.training_device;
        state.limits = mapswarm::api::Limits {
            max_job_robot_steps: self.max_job_robot_steps,
            disk_quota_bytes: self.disk_quota_mb.saturating_mul(1 << 20),
            upload_pixel_budget: self.upload_megapixels.clamp(17, 4095) << 20,
            queue: self.queue.max(1),
            dataset_upload: mapswarm::api::UploadLimits {
                max_zip_bytes: (self.dataset_zip_mb as usize) << 20,
                max_entries: self.dataset_max_files as usize,
                max_total_bytes: self.dataset_inflated_mb << 20,
                ..Default::default()
            },
        };
        let connections = mapswarm::api::ConnectionLimits {
            header_read_timeout: std::time::Duration::from_secs(self.header_read_timeout_s.clamp(1, 3600)),
            keep_alive_interval: std::time::Duration::from_secs(self.keep_alive_s.clamp(1, 3600)),
            max_connections: self.max_connections.max(1),
        };
        state.cache_bytes = self.cluster.cache_mb << 20;
        Ok(mapswarm::api::ServeOptions {
            bind: self.bind,
            connections,
            state,
        })
    }
}

pub fn run(a: ServeArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Runtime::new()?;
    let served = rt.block_on(mapswarm::api::serve(a.options()?));
    rt.shutdown_timeout(std::time::Duration::from_secs(1));
    served
}
