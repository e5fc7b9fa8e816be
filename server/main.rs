//! The `mapswarm` command line: serve, train, eval, mission, dataset, recording, bench.

use std::path::PathBuf;

use anyhow::{Context, bail};
use burn::prelude::Device;
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use mapswarm::brain::{FusionKind, load_model};
use mapswarm::eval::{EvalControl, EvalRequest, Experiment, run_eval};
use mapswarm::mission::{MissionSettings, Removal, run_one};
use mapswarm::train::{EpochStats, TrainOptions, TrainProgress, TrainingConfig, TrainingDevice, train_central, train_team};
use mapswarm::world::{DatasetSpec, Split, open_dataset};

#[derive(Parser)]
#[command(name = "mapswarm", version, about = "A robot team that classifies a map from small local views")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the dashboard and REST API.
    Serve(ServeArgs),
    /// Train a model (offline) into a model directory.
    Train(TrainArgs),
    /// Run an experiment of the paper and write a report (JSON, CSV beside it).
    Eval(EvalArgs),
    /// Run one mission and print its outcome.
    Mission(MissionArgs),
    /// Look at a dataset.
    #[command(subcommand)]
    Dataset(DatasetCommand),
    /// Look inside an .rrd recording (decoded with Rerun's reader).
    #[command(subcommand)]
    Recording(RecordingCommand),
    /// Measure throughput, latency, memory and the CPU's matmul limit.
    Bench(BenchArgs),
    /// Table III: the training time Complete-⟨N⟩ runs needed to reach Star-⟨5⟩'s accuracy.
    TrainingTime(TrainingTimeArgs),
    /// Run missions and evaluation shards from a shared PostgreSQL store, on any machine.
    Worker(WorkerArgs),
}

/// What a deployment's nodes share.
#[derive(Args)]
struct ClusterArgs {
    /// How long a worker's claim on a mission or shard lasts without a heartbeat before
    /// another worker may take it over (seconds).
    #[arg(long, default_value_t = 30.0)]
    lease_s: f64,
    /// Maps per evaluation shard (with a shared store).
    #[arg(long, default_value_t = 1000)]
    shard_maps: usize,
    /// KiB a recording is stored in a shared store in, a row each (so no recording is ever
    /// one message or one buffer).
    #[arg(long, default_value_t = 8192, value_parser = clap::value_parser!(u32).range(1..=262_144))]
    store_chunk_kb: u32,
}

#[derive(Args)]
struct WorkerArgs {
    /// The shared store: postgres://USER@HOST/DB (or MAPSWARM_DATABASE).
    #[arg(long, env = "MAPSWARM_DATABASE")]
    database: mapswarm::api::DatabaseUrl,
    /// Jobs run at once, one core each.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=1024))]
    threads: u16,
    /// Folder of model directories (default: the shipped assets/models).
    #[arg(long)]
    models: Option<PathBuf>,
    /// Scratch space: recordings being written before they go to the store.
    #[arg(long, default_value = "mapswarm-worker")]
    data: PathBuf,
    /// MiB of recordings and step logs the shared database keeps; past it, a worker that
    /// stores a recording drops the oldest finished missions' (as `serve` does with files).
    #[arg(long, default_value_t = 4096)]
    disk_quota_mb: u64,
    #[command(flatten)]
    cluster: ClusterArgs,
}

#[derive(Args)]
struct TrainingTimeArgs {
    /// The star model whose training time is the reference.
    #[arg(long)]
    star: PathBuf,
    /// Its `eval --experiment scale` report on the runs' validation maps (the targets).
    #[arg(long)]
    targets: PathBuf,
    /// Output JSON.
    #[arg(long)]
    out: PathBuf,
    /// The Complete-⟨N⟩ run folders (`train --stop-at-validation … --time-limit-min …`).
    runs: Vec<PathBuf>,
}

#[derive(Args)]
struct ServeArgs {
    #[arg(long, default_value = "127.0.0.1:8080")]
    bind: String,
    /// Where the SQLite database and recordings live (with PostgreSQL: trainings, their
    /// models, uploaded datasets, scratch).
    #[arg(long, default_value = "mapswarm-data")]
    data: PathBuf,
    /// The store: sqlite://PATH (default: DATA/mapswarm.db) or postgres://USER@HOST/DB,
    /// shared with other API nodes and `mapswarm worker`s (or MAPSWARM_DATABASE).
    #[arg(long, env = "MAPSWARM_DATABASE")]
    database: Option<mapswarm::api::DatabaseUrl>,
    #[command(flatten)]
    cluster: ClusterArgs,
    /// Folder of model directories (default: the shipped assets/models).
    #[arg(long)]
    models: Option<PathBuf>,
    /// Bearer token every /api route but health and the OpenAPI document needs (or MAPSWARM_TOKEN).
    #[arg(long, env = "MAPSWARM_TOKEN")]
    token: Option<String>,
    /// Worker threads for missions; with PostgreSQL, threads claiming missions and
    /// evaluation shards from it (0: none, `mapswarm worker`s run them).
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Worker threads for evaluations (their own queue: missions never wait for them).
    #[arg(long, default_value_t = 1)]
    eval_workers: usize,
    /// Trainings run at the same time (each on one thread).
    #[arg(long, default_value_t = 1)]
    training_workers: usize,
    /// Where trainings' tensors live: flex (the CPU), or wgpu (a GPU) in a build with
    /// `--features wgpu` (or MAPSWARM_TRAINING_DEVICE). Missions and evaluations run on the CPU.
    #[arg(long, env = "MAPSWARM_TRAINING_DEVICE", default_value = "flex")]
    training_device: TrainingDevice,
    /// Jobs each queue holds waiting before it answers 429.
    #[arg(long, default_value_t = 32)]
    queue: usize,
    /// Most robot-steps (maps × seeds × robots × horizon) one job may ask for.
    #[arg(long, default_value_t = 200_000_000)]
    max_job_robot_steps: u64,
    /// MiB of recordings, step logs and uploads kept; the oldest finished missions' files
    /// are evicted past it, and uploads answer 507.
    #[arg(long, default_value_t = 4096)]
    disk_quota_mb: u64,
    /// Mega-pixels all uploads being decoded at once may hold.
    #[arg(long, default_value_t = 64)]
    upload_megapixels: u32,
    /// A host name this server answers to besides loopback ones and the bound address
    /// (repeat it, or MAPSWARM_ALLOWED_HOSTS=a,b); `*` for any. Guards against DNS rebinding.
    #[arg(long = "allowed-host", env = "MAPSWARM_ALLOWED_HOSTS", value_delimiter = ',')]
    allowed_hosts: Vec<String>,
    /// Loopback port the running missions write their live Rerun stream into (0: any free
    /// one). Viewers read it on the API's own address, behind its token and Host check:
    /// `rerun --connect rerun+http://HOST:PORT/proxy` with --bind's HOST:PORT.
    #[arg(long, default_value_t = 9876)]
    rerun_port: u16,
    /// No live proxy (the .rrd recordings stay).
    #[arg(long)]
    no_rerun_live: bool,
    /// MiB of history the live proxy keeps for viewers that connect late.
    #[arg(long, default_value_t = 512)]
    rerun_memory_mb: u64,
    /// A browser origin (`https://lab.example`) allowed to call the API (CORS; repeat it).
    #[arg(long = "cors-origin")]
    cors_origins: Vec<String>,
    /// Seconds a connection may take to send a request's header, counted from its first
    /// byte or the end of its last response (so an idle keep-alive connection is closed too).
    #[arg(long, default_value_t = 10)]
    header_read_timeout_s: u64,
    /// Connections held at once; at the cap new ones wait in the backlog. Lowered to the
    /// descriptor limit (RLIMIT_NOFILE, raised to its hard limit) less 96.
    #[arg(long, default_value_t = 1024)]
    max_connections: usize,
    /// Seconds between HTTP/2 pings; a connection whose ping goes unanswered as long is dropped.
    #[arg(long, default_value_t = 20)]
    keep_alive_s: u64,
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
            dataset_upload: Default::default(),
        };
        let connections = mapswarm::api::ConnectionLimits {
            header_read_timeout: std::time::Duration::from_secs(self.header_read_timeout_s.clamp(1, 3600)),
            keep_alive_interval: std::time::Duration::from_secs(self.keep_alive_s.clamp(1, 3600)),
            max_connections: self.max_connections.max(1),
        };
        Ok(mapswarm::api::ServeOptions {
            bind: self.bind,
            connections,
            state,
        })
    }
}

#[derive(Args)]
struct TrainArgs {
    #[arg(long, default_value = "mnist")]
    dataset: String,
    #[arg(long, default_value_t = 5)]
    robots: usize,
    #[arg(long, default_value_t = 4)]
    delta: usize,
    #[arg(long, default_value_t = 12)]
    horizon: usize,
    /// View side p in map pixels (default per dataset).
    #[arg(long)]
    obs: Option<usize>,
    /// Side the view is resized to for the encoders (default per dataset).
    #[arg(long)]
    encoder_size: Option<usize>,
    #[arg(long)]
    range: Option<f32>,
    #[arg(long)]
    speed: Option<f32>,
    #[arg(long, default_value = "star", value_parser = ["star", "complete"])]
    fusion: String,
    /// Train the centralized full-image CNN instead of a team.
    #[arg(long)]
    central: bool,
    #[arg(long, default_value_t = 6)]
    epochs: usize,
    /// Epochs of phase 1 (no communication) before phase 2.
    #[arg(long, default_value_t = 3)]
    phase1: usize,
    #[arg(long, default_value_t = 64)]
    batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Learning rate of the last step, reached on a cosine from --lr (default: --lr throughout).
    #[arg(long)]
    lr_final: Option<f64>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Team sizes phase 2 draws each batch's from, e.g. 1-10 or 1,5,10 (default: --robots).
    #[arg(long, value_parser = team_sizes)]
    team_sizes: Option<TeamSizes>,
    /// Team sizes scored on the validation maps after each epoch; their mean is the epoch's
    /// validation accuracy (default: --robots).
    #[arg(long, value_parser = team_sizes)]
    validation_robots: Option<TeamSizes>,
    /// Central CNN: shift each training map by up to this many pixels (seeded), 0 = off.
    #[arg(long, default_value_t = 0)]
    augment_shift: usize,
    /// Use only the first N training maps.
    #[arg(long)]
    limit: Option<usize>,
    /// Maps held out at the end of the training split for validation.
    #[arg(long, default_value_t = 5000)]
    validation: usize,
    #[arg(long)]
    resume: bool,
    /// Stop after this epoch, keeping the schedule of --epochs (a later --resume goes on).
    #[arg(long)]
    until_epoch: Option<usize>,
    /// Maps each epoch draws from the (shuffled) training maps; default all.
    #[arg(long)]
    epoch_maps: Option<usize>,
    /// Stop after the first epoch that ends past this many minutes of training.
    #[arg(long)]
    time_limit_min: Option<f64>,
    /// Stop after the first epoch whose validation accuracy (%) reaches this.
    #[arg(long)]
    stop_at_validation: Option<f64>,
    /// Parts each batch's gradient is computed in, one thread each; the result depends on
    /// this number (float rounding), not on the cores (the models trained before it existed used 1).
    #[arg(long, default_value_t = 2)]
    shards: usize,
    /// Where the tensors live: flex (the CPU), or wgpu (a GPU) in a build with `--features wgpu`.
    #[arg(long, default_value = "flex")]
    device: TrainingDevice,
    #[arg(long)]
    out: PathBuf,
}

/// `mapswarm training-time`: writes Table III and prints a line per team size.
fn training_time(a: &TrainingTimeArgs) -> anyhow::Result<()> {
    let report = mapswarm::train::time_to_target(&a.star, &a.targets, &a.runs)?;
    std::fs::write(&a.out, serde_json::to_string(&report)? + "\n")?;
    for r in &report.rows {
        let reached = match (r.seconds_to_target, r.cap_seconds) {
            (Some(s), _) => format!("{s:.0} s"),
            (None, Some(cap)) => format!("> {cap:.0} s (cap)"),
            (None, None) => "not reached".into(),
        };
        println!(
            "{} robots: target {:.2}%, best {:.2}%, {reached}",
            r.robots, r.target, r.best_validation
        );
    }
    Ok(())
}

/// A list of team sizes from the command line.
#[derive(Clone, Debug)]
struct TeamSizes(Vec<usize>);

/// `1-10` (a range) or `1,5,10` (a list).
fn team_sizes(s: &str) -> Result<TeamSizes, String> {
    let sizes: Vec<usize> = match s.split_once('-') {
        Some((a, b)) => {
            let (a, b): (usize, usize) = (
                a.trim().parse().map_err(|_| format!("'{a}' is not a number"))?,
                b.trim().parse().map_err(|_| format!("'{b}' is not a number"))?,
            );
            (a..=b).collect()
        }
        None => list(s)?,
    };
    if sizes.is_empty() || sizes.iter().any(|&n| n == 0 || n > 1000) {
        return Err(format!("'{s}': team sizes are 1..=1000"));
    }
    Ok(TeamSizes(sizes))
}

fn list<T: std::str::FromStr>(s: &str) -> Result<Vec<T>, String> {
    s.split(',')
        .filter(|x| !x.is_empty())
        .map(|x| x.trim().parse::<T>().map_err(|_| format!("'{x}' is not a number")))
        .collect()
}

#[derive(Args)]
struct EvalArgs {
    #[arg(long)]
    model: PathBuf,
    #[arg(long, default_value = "mnist")]
    dataset: String,
    #[arg(long, default_value = "test")]
    split: String,
    #[arg(long, default_value = "accuracy")]
    experiment: String,
    /// Team sizes, comma separated.
    #[arg(long, default_value = "1,5,10")]
    robots: String,
    #[arg(long, default_value_t = 12)]
    horizon: usize,
    /// Number of seeds (seed-base, seed-base+1, …).
    #[arg(long, default_value_t = 5)]
    seeds: u64,
    #[arg(long, default_value_t = 0)]
    seed_base: u64,
    #[arg(long)]
    samples: Option<usize>,
    /// First map index (55000 on the training split: its held-out validation maps).
    #[arg(long, default_value_t = 0)]
    offset: usize,
    #[arg(long, default_value = "learned", value_parser = ["learned", "greedy", "sample", "random"])]
    policy: String,
    /// Other team models to run on the same rows (e.g. a Complete-⟨5⟩ model).
    #[arg(long)]
    compare: Vec<PathBuf>,
    /// The centralized model for the full-image row.
    #[arg(long)]
    central: Option<PathBuf>,
    /// Removal experiment: robots removed, comma separated.
    #[arg(long, default_value = "")]
    removed: String,
    #[arg(long)]
    removal_step: Option<usize>,
    /// Horizon experiment: target accuracy, percent.
    #[arg(long, default_value_t = 97.0)]
    target: f64,
    #[arg(long)]
    delta: Option<usize>,
    #[arg(long)]
    range: Option<f32>,
    #[arg(long)]
    speed: Option<f32>,
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct MissionArgs {
    #[arg(long)]
    model: PathBuf,
    #[arg(long, default_value = "mnist")]
    dataset: String,
    #[arg(long, default_value = "test")]
    split: String,
    #[arg(long, default_value_t = 0)]
    index: usize,
    #[arg(long)]
    robots: Option<usize>,
    #[arg(long)]
    horizon: Option<usize>,
    #[arg(long)]
    delta: Option<usize>,
    #[arg(long)]
    range: Option<f32>,
    #[arg(long)]
    speed: Option<f32>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value = "learned", value_parser = ["learned", "greedy", "sample", "random"])]
    policy: String,
    /// Remove robots mid-mission: STEP:COUNT, comma separated.
    #[arg(long, default_value = "")]
    remove: String,
    /// Write a Rerun recording.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Print the result as JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Subcommand)]
enum DatasetCommand {
    /// Write one map as PNG.
    Preview {
        #[arg(long)]
        dataset: String,
        #[arg(long, default_value = "test")]
        split: String,
        #[arg(long, default_value_t = 0)]
        index: usize,
        #[arg(long)]
        no_clouds: bool,
        #[arg(long)]
        out: PathBuf,
    },
    /// Maps per class.
    Stats {
        #[arg(long)]
        dataset: String,
        #[arg(long, default_value = "test")]
        split: String,
    },
}

#[derive(Subcommand)]
enum RecordingCommand {
    /// Entities and steps of a recording.
    Inspect { file: PathBuf },
}

#[derive(Args)]
struct BenchArgs {
    #[arg(long, default_value = "bench.json")]
    out: PathBuf,
    /// The model to benchmark.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Smaller workloads (a quick look, not the reported figures).
    #[arg(long)]
    quick: bool,
    /// burn backend of the matmul and training sections: flex (the CPU), or wgpu / ndarray in
    /// a build with that feature.
    #[arg(long, default_value = "flex")]
    backend: TrainingDevice,
    /// Run only these sections (matmul, eval, sweeps, full, mission, train), comma-separated.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
}

struct BarProgress {
    bar: Option<ProgressBar>,
}

impl TrainProgress for BarProgress {
    fn batch(&mut self, epoch: usize, done: usize, total: usize, loss: f64, accuracy: f64) {
        let bar = self.bar.get_or_insert_with(|| {
            let b = ProgressBar::new(total as u64);
            b.set_style(ProgressStyle::with_template("epoch {prefix} [{bar:30}] {pos}/{len} {msg} ({elapsed}<{eta})").expect("template"));
            b
        });
        bar.set_length(total as u64);
        bar.set_prefix(format!("{}", epoch + 1));
        bar.set_position(done as u64);
        bar.set_message(format!("loss {loss:.4} acc {accuracy:.2}%"));
    }
    fn epoch(&mut self, s: &EpochStats) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
        eprintln!(
            "epoch {} (phase {}): loss {:.4}, train {:.2}%, validation {:.2}%, {:.0} s",
            s.epoch, s.phase, s.loss, s.train_accuracy, s.validation_accuracy, s.seconds
        );
    }
}

fn command_line() -> String {
    let mut args: Vec<String> = std::env::args().collect();
    if let Some(first) = args.first_mut() {
        *first = "mapswarm".into();
    }
    args.join(" ")
}

/// Logs (the server's, through `tracing`) to stderr; `RUST_LOG` chooses what.
fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,tower_http=warn"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}

fn run_worker(a: WorkerArgs) -> anyhow::Result<()> {
    let mapswarm::api::DatabaseUrl::Postgres(_) = &a.database else {
        bail!("a worker claims jobs from a shared store: --database postgres://…");
    };
    let mut state = mapswarm::api::StateOptions::new(a.data, a.models.unwrap_or_else(mapswarm::assets::models_dir));
    state.database = Some(a.database);
    state.workers = a.threads.max(1) as usize;
    state.runs_trainings = false;
    state.limits.disk_quota_bytes = a.disk_quota_mb.saturating_mul(1 << 20);
    state.lease_s = a.cluster.lease_s;
    state.shard_maps = a.cluster.shard_maps;
    state.store_chunk_bytes = a.cluster.store_chunk_kb as usize * 1024;
    let rt = tokio::runtime::Runtime::new()?;
    let worked = rt.block_on(mapswarm::api::work(state));
    rt.shutdown_timeout(std::time::Duration::from_secs(1));
    worked
}

fn main() -> anyhow::Result<()> {
    mapswarm::keep_freed_memory();
    mapswarm::one_core_matmuls();
    init_logging();
    let cli = Cli::parse();
    match cli.command {
        Command::Serve(a) => {
            let rt = tokio::runtime::Runtime::new()?;
            let served = rt.block_on(mapswarm::api::serve(a.options()?));
            rt.shutdown_timeout(std::time::Duration::from_secs(1));
            served
        }
        Command::Worker(a) => run_worker(a),
        Command::Train(a) => {
            let dataset: DatasetSpec = a.dataset.parse()?;
            let (obs, enc, range, speed, grid) = dataset.world_defaults();
            let opts = TrainOptions {
                obs: a.obs.unwrap_or(obs),
                encoder_size: a.encoder_size.unwrap_or(enc.min(a.obs.unwrap_or(obs))),
                range: a.range.unwrap_or(range),
                speed: a.speed.unwrap_or(speed),
                goal_grid: grid,
                dataset,
                out: a.out,
                robots: a.robots,
                delta: a.delta,
                horizon: a.horizon,
                fusion: if a.fusion == "complete" {
                    FusionKind::Complete
                } else {
                    FusionKind::Star
                },
                training: TrainingConfig::new()
                    .with_epochs(a.epochs)
                    .with_phase1_epochs(a.phase1)
                    .with_batch(a.batch)
                    .with_lr(a.lr)
                    .with_lr_final(a.lr_final)
                    .with_seed(a.seed)
                    .with_team_sizes(a.team_sizes.map(|t| t.0).unwrap_or_default())
                    .with_augment_shift(a.augment_shift)
                    .with_epoch_maps(a.epoch_maps),
                validation_team_sizes: a.validation_robots.map(|t| t.0).unwrap_or_default(),
                limit: a.limit,
                validation: a.validation,
                resume: a.resume,
                until_epoch: a.until_epoch,
                time_limit_s: a.time_limit_min.map(|m| m * 60.0),
                stop_at_validation: a.stop_at_validation,
                shards: a.shards.max(1),
                device: a.device,
                command: command_line(),
            };
            let mut progress = BarProgress { bar: None };
            let card = if a.central {
                train_central(&opts, &mut progress)?
            } else {
                train_team(&opts, &mut progress)?
            };
            eprintln!(
                "trained {} in {:.0} s, validation accuracy {:.2}%",
                opts.out.display(),
                card.training.wall_seconds,
                card.training.validation_accuracy.unwrap_or(0.0)
            );
            if !card.training.degree_histogram.is_empty() {
                eprintln!("star degrees met in phase 2 (0..=δ): {:?}", card.training.degree_histogram);
            }
            Ok(())
        }
        Command::Eval(a) => {
            let device = Device::flex();
            let model = load_model(&a.model, &device)?;
            let compare = a.compare.iter().map(|p| load_model(p, &device)).collect::<Result<Vec<_>, _>>()?;
            let central = a.central.as_ref().map(|p| load_model(p, &device)).transpose()?;
            let split: Split = a.split.parse()?;
            let spec: DatasetSpec = a.dataset.parse()?;
            let ds = open_dataset(&spec, split, &mapswarm::assets::assets_dir())?;
            let req = EvalRequest {
                experiment: a.experiment.parse::<Experiment>().map_err(anyhow::Error::msg)?,
                dataset: spec.to_string(),
                split,
                robots: list(&a.robots).map_err(anyhow::Error::msg)?,
                horizon: a.horizon,
                seeds: (a.seed_base..a.seed_base + a.seeds).collect(),
                samples: a.samples,
                offset: a.offset,
                policy: a.policy.parse().map_err(anyhow::Error::msg)?,
                delta: a.delta,
                range: a.range,
                speed: a.speed,
                removed: list(&a.removed).map_err(anyhow::Error::msg)?,
                removal_step: a.removal_step,
                target: a.target,
            };
            let bar = ProgressBar::new(1000);
            bar.set_style(ProgressStyle::with_template("eval [{bar:30}] {percent}% ({elapsed}<{eta})").expect("template"));
            let cancel = || false;
            let progress = |f: f64| bar.set_position((f * 1000.0) as u64);
            let report = run_eval(
                &model,
                &compare,
                central.as_ref(),
                ds.as_ref(),
                &req,
                &EvalControl {
                    progress: &progress,
                    cancel: &cancel,
                },
            )?;
            bar.finish_and_clear();
            std::fs::write(&a.out, serde_json::to_string_pretty(&report)? + "\n")
                .with_context(|| format!("writing {}", a.out.display()))?;
            let csv = a.out.with_extension("csv");
            std::fs::write(&csv, report.to_csv())?;
            print!("{}", report.to_csv());
            eprintln!(
                "{} robot-steps in {:.1} s ({:.0} robot-steps/s); wrote {} and {}",
                report.robot_steps,
                report.elapsed_s,
                report.robot_steps_per_s,
                a.out.display(),
                csv.display()
            );
            Ok(())
        }
        Command::Mission(a) => {
            let device = Device::flex();
            let model = load_model(&a.model, &device)?;
            let brain = model.host().context("a mission needs a team model, not a central one")?;
            let card = &model.card;
            let spec: DatasetSpec = a.dataset.parse()?;
            let ds = open_dataset(&spec, a.split.parse()?, &mapswarm::assets::assets_dir())?;
            let sample = ds.get(a.index)?;
            if ds.map_size() != (card.team.map_size[0], card.team.map_size[1]) {
                bail!(
                    "model {} flies over {:?} maps, dataset {} has {:?}",
                    model.name,
                    card.team.map_size,
                    spec,
                    ds.map_size()
                );
            }
            let mut removals = Vec::new();
            for part in a.remove.split(',').filter(|p| !p.is_empty()) {
                let (step, count) = part.split_once(':').context("--remove takes STEP:COUNT")?;
                removals.push(Removal {
                    step: step.parse()?,
                    count: count.parse()?,
                });
            }
            let req_like = mapswarm::eval::EvalRequest {
                experiment: Experiment::Accuracy,
                dataset: spec.to_string(),
                split: a.split.parse()?,
                robots: vec![],
                horizon: 0,
                seeds: vec![],
                samples: None,
                offset: 0,
                policy: a.policy.parse().map_err(anyhow::Error::msg)?,
                delta: a.delta,
                range: a.range,
                speed: a.speed,
                removed: vec![],
                removal_step: None,
                target: 0.0,
            };
            let mut s: MissionSettings = mapswarm::eval::settings_for(
                &model,
                &req_like,
                a.robots.unwrap_or(card.team.robots),
                a.horizon.unwrap_or(card.team.horizon),
                a.seed,
            );
            s.removals = removals;
            let grid = card.brain.as_ref().expect("team").goal_grid;
            let mut recorder = match &a.record {
                Some(p) => {
                    let header = mapswarm::record::MissionHeader {
                        id: format!("cli-{}", a.index),
                        model: model.name.clone(),
                        map: format!("{} {} #{}", a.dataset, a.split, a.index),
                        settings: s.clone(),
                    };
                    Some(mapswarm::record::Recorder::create(
                        p,
                        &header,
                        &sample.image,
                        Some(sample.label),
                        None,
                    )?)
                }
                None => None,
            };
            let mut record_err = None;
            let result = run_one(
                brain,
                grid,
                &sample.image,
                Some(sample.label),
                a.index as u64,
                &s,
                &device,
                &mut |step| {
                    if let Some(r) = recorder.as_mut()
                        && let Err(e) = r.step(step)
                    {
                        record_err = Some(e);
                        return false;
                    }
                    true
                },
            );
            if let Some(e) = record_err {
                return Err(e);
            }
            if let Some(r) = recorder {
                r.finish()?;
            }
            if a.json {
                let out = serde_json::json!({ "model": model.name, "dataset": spec.to_string(), "index": a.index, "settings": s, "result": result });
                println!("{}", serde_json::to_string_pretty(&out)?);
            } else {
                for (i, q) in result.final_beliefs.iter().enumerate() {
                    match result.predictions[i] {
                        Some(p) => println!("robot {i:>3}: predicts {p} ({:.1}%)", 100.0 * q[p]),
                        None => println!("robot {i:>3}: removed"),
                    }
                }
                println!(
                    "team predicts {} ({}), truth {}: {}",
                    result.prediction,
                    ds.class_names()[result.prediction],
                    sample.label,
                    if result.correct == Some(true) { "correct" } else { "wrong" }
                );
            }
            if let Some(p) = &a.record {
                eprintln!("recording written to {} (open it with: rerun {})", p.display(), p.display());
            }
            Ok(())
        }
        Command::Dataset(DatasetCommand::Preview {
            dataset,
            split,
            index,
            no_clouds,
            out,
        }) => {
            let mut spec: DatasetSpec = dataset.parse()?;
            if let (true, DatasetSpec::Campus { clouds }) = (no_clouds, &mut spec) {
                *clouds = false;
            }
            let ds = open_dataset(&spec, split.parse()?, &mapswarm::assets::assets_dir())?;
            let sample = ds.get(index)?;
            std::fs::write(&out, sample.image.to_png()).with_context(|| format!("writing {}", out.display()))?;
            eprintln!(
                "{} {split} #{index}: class {} ({}), {}x{} written to {}",
                spec,
                sample.label,
                ds.class_names()[sample.label],
                sample.image.width,
                sample.image.height,
                out.display()
            );
            Ok(())
        }
        Command::Dataset(DatasetCommand::Stats { dataset, split }) => {
            let spec: DatasetSpec = dataset.parse()?;
            let ds = open_dataset(&spec, split.parse()?, &mapswarm::assets::assets_dir())?;
            let mut counts = vec![0usize; ds.class_names().len()];
            for i in 0..ds.len() {
                counts[ds.label(i)?] += 1;
            }
            let (w, h) = ds.map_size();
            println!("{spec} {split}: {} maps of {w}x{h}x{}", ds.len(), ds.channels());
            for (name, c) in ds.class_names().iter().zip(counts) {
                println!("{name}\t{c}");
            }
            Ok(())
        }
        Command::Recording(RecordingCommand::Inspect { file }) => {
            let s = mapswarm::record::read_rrd(&file)?;
            println!("{}", serde_json::to_string_pretty(&s)?);
            Ok(())
        }
        Command::TrainingTime(a) => training_time(&a),
        Command::Bench(a) => mapswarm::bench::run_bench(a.model.as_deref(), a.quick, a.backend, &a.only, &a.out),
    }
}
