//! `mapswarm bench`: throughput, latency, memory and the CPU's matmul limit.

use std::path::PathBuf;

use clap::Args;

use mapswarm::bench::Section;
use mapswarm::train::TrainingDevice;

#[derive(Args)]
pub struct BenchArgs {
    #[arg(long, default_value = "bench.json")]
    pub out: PathBuf,
    /// The model to benchmark.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Smaller workloads (a quick look, not the reported figures).
    #[arg(long)]
    pub quick: bool,
    /// burn backend of the matmul and training sections: flex (the CPU), or wgpu / ndarray in
    /// a build with that feature.
    #[arg(long, default_value = "flex")]
    pub backend: TrainingDevice,
    /// Run only these sections, comma-separated.
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<Section>,
}

pub fn run(a: BenchArgs) -> anyhow::Result<()> {
    mapswarm::bench::run_bench(a.model.as_deref(), a.quick, a.backend, &a.only, &a.out)
}
