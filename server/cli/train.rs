//! `mapswarm train`: trains a team (or the centralized CNN) into a model directory, with a
//! progress bar.

use std::path::PathBuf;

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use mapswarm::brain::{FusionKind, KeptEpoch};
use mapswarm::train::{EpochStats, TrainOptions, TrainProgress, TrainingConfig, TrainingDevice, TrainingSettings, train};
use mapswarm::world::DatasetSpec;

#[derive(Args)]
pub struct TrainArgs {
    #[arg(long, default_value = "mnist")]
    pub dataset: DatasetSpec,
    #[arg(long, default_value_t = 5)]
    pub robots: usize,
    #[arg(long, default_value_t = 4)]
    pub delta: usize,
    #[arg(long, default_value_t = 12)]
    pub horizon: usize,
    /// View side p in map pixels (default per dataset).
    #[arg(long)]
    pub obs: Option<usize>,
    /// Side the view is resized to for the encoders (default per dataset).
    #[arg(long)]
    pub encoder_size: Option<usize>,
    #[arg(long)]
    pub range: Option<f32>,
    #[arg(long)]
    pub speed: Option<f32>,
    #[arg(long, value_enum, default_value_t = FusionKind::Star)]
    pub fusion: FusionKind,
    /// Train the centralized full-image CNN instead of a team.
    #[arg(long)]
    pub central: bool,
    #[arg(long, default_value_t = 6)]
    pub epochs: usize,
    /// Epochs of phase 1 (no communication) before phase 2.
    #[arg(long, default_value_t = 3)]
    phase1: usize,
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Learning rate of the last step, reached on a cosine from --lr (default: --lr throughout).
    #[arg(long)]
    pub lr_final: Option<f64>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Team sizes phase 2 draws each batch's from, e.g. 1-10 or 1,5,10 (default: --robots).
    #[arg(long, value_parser = team_sizes)]
    pub team_sizes: Option<TeamSizes>,
    /// Team sizes scored on the validation maps after each epoch; their mean is the epoch's
    /// validation accuracy (default: --robots).
    #[arg(long, value_parser = team_sizes)]
    pub validation_robots: Option<TeamSizes>,
    /// Weight w of the final step's cross-entropy in the classification loss,
    /// `(1 − w)·mean_t CE + w·CE_T` (default 0.5).
    #[arg(long, value_parser = unit_weight)]
    pub final_belief_weight: Option<f32>,
    /// Decay d of a moving average of the weights over steps (ā ← d·ā + (1 − d)·w, e.g.
    /// 0.998): validation scores the average and the model folder keeps it (default: off).
    #[arg(long, value_parser = decay)]
    pub weight_average: Option<f64>,
    /// Central CNN: shift each training map by up to this many pixels (seeded), 0 = off.
    #[arg(long, default_value_t = 0)]
    pub augment_shift: usize,
    /// Use only the first N training maps.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Maps held out at the end of the training split for validation.
    #[arg(long, default_value_t = 5000)]
    pub validation: usize,
    /// Which epoch's weights the model folder holds at the end: the last, or the best on the
    /// validation maps (the checkpoint always holds the last, for --resume).
    #[arg(long, value_enum, default_value_t = KeptEpoch::Last)]
    pub keep: KeptEpoch,
    #[arg(long)]
    pub resume: bool,
    /// Stop after this epoch, keeping the schedule of --epochs (a later --resume goes on).
    #[arg(long)]
    pub until_epoch: Option<usize>,
    /// Maps each epoch draws from the (shuffled) training maps; default all.
    #[arg(long)]
    pub epoch_maps: Option<usize>,
    /// Stop after the first epoch that ends past this many minutes of training.
    #[arg(long)]
    pub time_limit_min: Option<f64>,
    /// Stop after the first epoch whose validation accuracy (%) reaches this.
    #[arg(long)]
    pub stop_at_validation: Option<f64>,
    /// Parts each batch's gradient is computed in, one thread each; the result depends on
    /// this number (float rounding), not on the cores (the models trained before it existed used 1).
    #[arg(long, default_value_t = 2)]
    pub shards: usize,
    /// Where the tensors live: flex (the CPU), or wgpu (a GPU) in a build with `--features wgpu`.
    #[arg(long, value_enum, default_value_t = TrainingDevice::Flex)]
    pub device: TrainingDevice,
    #[arg(long)]
    pub out: PathBuf,
}

/// A list of team sizes from the command line.
#[derive(Clone, Debug)]
pub struct TeamSizes(Vec<usize>);

/// A weight in [0, 1].
fn unit_weight(s: &str) -> Result<f32, String> {
    match s.trim().parse::<f32>() {
        Ok(w) if TrainingConfig::is_final_belief_weight(w) => Ok(w),
        _ => Err(format!("'{s}' is not a weight between 0 and 1")),
    }
}

/// A decay in (0, 1).
fn decay(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(d) if TrainingConfig::is_weight_average_decay(d) => Ok(d),
        _ => Err(format!("'{s}' is not a decay between 0 and 1 (exclusive)")),
    }
}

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
        None => super::list(s)?,
    };
    if sizes.is_empty() || sizes.iter().any(|&n| n == 0 || n > 1000) {
        return Err(format!("'{s}': team sizes are 1..=1000"));
    }
    Ok(TeamSizes(sizes))
}

/// The CLI's progress: a bar per epoch, a line at its end.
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

pub fn run(a: TrainArgs) -> anyhow::Result<()> {
    let opts = TrainOptions {
        settings: settings(&a),
        dataset: a.dataset,
        out: a.out,
        resume: a.resume,
        until_epoch: a.until_epoch,
        time_limit_s: a.time_limit_min.map(|m| m * 60.0),
        stop_at_validation: a.stop_at_validation,
        shards: a.shards.max(1),
        device: a.device,
        command: super::command_line(),
    };
    let card = train(&opts, &mut BarProgress { bar: None })?;
    eprintln!(
        "trained {} in {:.0} s; it holds epoch {}, validation accuracy {:.2}%",
        opts.out.display(),
        card.training.wall_seconds,
        card.training.kept_epoch.unwrap_or(card.training.epochs_done),
        card.training.validation_accuracy.unwrap_or(0.0)
    );
    if !card.training.degree_histogram.is_empty() {
        eprintln!("star degrees met in phase 2 (0..=δ): {:?}", card.training.degree_histogram);
    }
    Ok(())
}

/// The dataset's defaults ([`TrainingSettings::new`]) with what the arguments set.
fn settings(a: &TrainArgs) -> TrainingSettings {
    let mut s = TrainingSettings::new(&a.dataset, a.robots);
    let encoder_default = a.dataset.world_defaults().1;
    s.central = a.central;
    s.fusion = a.fusion;
    s.delta = a.delta;
    s.horizon = a.horizon;
    s.obs = a.obs.unwrap_or(s.obs);
    s.encoder_size = a.encoder_size.unwrap_or(encoder_default.min(s.obs));
    s.range = a.range.unwrap_or(s.range);
    s.speed = a.speed.unwrap_or(s.speed);
    s.training = TrainingConfig::new()
        .with_epochs(a.epochs)
        .with_phase1_epochs(a.phase1)
        .with_batch(a.batch)
        .with_lr(a.lr)
        .with_lr_final(a.lr_final)
        .with_seed(a.seed)
        .with_team_sizes(a.team_sizes.clone().map(|t| t.0).unwrap_or_default())
        .with_augment_shift(a.augment_shift)
        .with_epoch_maps(a.epoch_maps)
        .with_keep(a.keep)
        .with_weight_average(a.weight_average);
    if let Some(w) = a.final_belief_weight {
        s.training.final_belief_weight = w;
    }
    s.validation_team_sizes = a.validation_robots.clone().map(|t| t.0).unwrap_or_default();
    s.limit = a.limit;
    s.validation = a.validation;
    s
}
