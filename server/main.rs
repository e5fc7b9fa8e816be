//! The `mapswarm` binary: parses the command line and runs the command (`cli/`, a file per
//! command).

mod cli;

use clap::Parser;

fn main() -> anyhow::Result<()> {
    mapswarm::keep_freed_memory();
    mapswarm::one_core_matmuls();
    cli::init_logging();
    cli::Cli::parse().run()
}
