//! `mapswarm recording`: look inside an .rrd recording, decoded with Rerun's reader.

use std::path::PathBuf;

use clap::Subcommand;

#[derive(Subcommand)]
pub enum RecordingCommand {
    /// Entities and steps of a recording.
    Inspect { file: PathBuf },
}

pub fn run(command: RecordingCommand) -> anyhow::Result<()> {
    match command {
        RecordingCommand::Inspect { file } => {
            let s = mapswarm::record::read_rrd(&file)?;
            println!("{}", serde_json::to_string_pretty(&s)?);
            Ok(())
        }
    }
}
