//! `mapswarm dataset`: look at a dataset (one map as PNG, maps per class).

use std::path::PathBuf;

use anyhow::Context;
use clap::Subcommand;

use mapswarm::world::{DatasetSpec, Split, open_dataset};

#[derive(Subcommand)]
pub enum DatasetCommand {
    /// Write one map as PNG.
    Preview {
        #[arg(long)]
        dataset: DatasetSpec,
        #[arg(long, value_enum, default_value_t = Split::Test)]
        split: Split,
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
        dataset: DatasetSpec,
        #[arg(long, value_enum, default_value_t = Split::Test)]
        split: Split,
    },
}

pub fn run(command: DatasetCommand) -> anyhow::Result<()> {
    match command {
        DatasetCommand::Preview {
            dataset,
            split,
            index,
            no_clouds,
            out,
        } => preview(dataset, split, index, no_clouds, out),
        DatasetCommand::Stats { dataset, split } => stats(dataset, split),
    }
}

fn preview(dataset: DatasetSpec, split: Split, index: usize, no_clouds: bool, out: PathBuf) -> anyhow::Result<()> {
    let mut spec = dataset;
    if let (true, DatasetSpec::Campus { clouds }) = (no_clouds, &mut spec) {
        *clouds = false;
    }
    let ds = open_dataset(&spec, split, &mapswarm::assets::assets_dir())?;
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

fn stats(dataset: DatasetSpec, split: Split) -> anyhow::Result<()> {
    let spec = dataset;
    let ds = open_dataset(&spec, split, &mapswarm::assets::assets_dir())?;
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
