//! The `mapswarm` command line, a file per command: each holds its arguments (clap, with a
//! `ValueEnum` for every closed set) and a `run` that calls the library.

use clap::{Parser, Subcommand};

mod bench;
mod dataset;
mod eval;
mod mission;
mod recording;
mod serve;
mod train;
mod training_time;
mod worker;

#[derive(Parser)]
#[command(name = "mapswarm", version, about = "A robot team that classifies a map from small local views")]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the dashboard and REST API.
    Serve(serve::ServeArgs),
    /// Train a model (offline) into a model directory.
    Train(train::TrainArgs),
    /// Run an experiment of the paper and write a report (JSON, CSV beside it).
    Eval(eval::EvalArgs),
    /// Run one mission and print its outcome.
    Mission(mission::MissionArgs),
    /// Look at a dataset.
    #[command(subcommand)]
    Dataset(dataset::DatasetCommand),
    /// Look inside an .rrd recording (decoded with Rerun's reader).
    #[command(subcommand)]
    Recording(recording::RecordingCommand),
    /// Measure throughput, latency, memory and the CPU's matmul limit.
    Bench(bench::BenchArgs),
    /// Table III: the training time Complete-⟨N⟩ runs needed to reach Star-⟨5⟩'s accuracy.
    TrainingTime(training_time::TrainingTimeArgs),
    /// Run missions and evaluation shards from a shared PostgreSQL store, on any machine.
    Worker(worker::WorkerArgs),
}

impl Cli {
    pub fn run(self) -> anyhow::Result<()> {
        match self.command {
            Command::Serve(a) => serve::run(a),
            Command::Worker(a) => worker::run(a),
            Command::Train(a) => train::run(a),
            Command::Eval(a) => eval::run(a),
            Command::Mission(a) => mission::run(a),
            Command::Dataset(c) => dataset::run(c),
            Command::Recording(c) => recording::run(c),
            Command::TrainingTime(a) => training_time::run(a),
            Command::Bench(a) => bench::run(a),
        }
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
pub fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,tower_http=warn"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}

/// A comma-separated list of numbers.
fn list<T: std::str::FromStr>(s: &str) -> Result<Vec<T>, String> {
    s.split(',')
        .filter(|x| !x.is_empty())
        .map(|x| x.trim().parse::<T>().map_err(|_| format!("'{x}' is not a number")))
        .collect()
}

/// How links fail, for a mission or every row of an evaluation.
#[derive(clap::Args, Clone, Copy)]
struct LinkArgs {
    /// Probability that a message is lost, each message independently.
    #[arg(long, default_value_t = 0.0)]
    drop: f64,
    /// Messages arrive one step late.
    #[arg(long)]
    late: bool,
    /// Relative range jitter: each robot's range scaled by U[1 − j, 1 + j] each step.
    #[arg(long, default_value_t = 0.0)]
    jitter: f64,
}

impl LinkArgs {
    fn links(self) -> anyhow::Result<mapswarm::world::Links> {
        let links = mapswarm::world::Links {
            drop: self.drop,
            late: self.late,
            jitter: self.jitter,
        };
        links.check().map_err(anyhow::Error::msg)?;
        Ok(links)
    }
}
