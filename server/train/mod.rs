//! Offline training (section VI-B of the paper). A team model trains in two phases:
//! phase 1 with communication off, so that each robot learns to look and classify alone;
//! phase 2 with the star library (or the Complete-⟨N⟩ fusion) switched on, all weights
//! training, each batch on a team size drawn from [`TrainingConfig::team_sizes`]. The loss is
//! the cross-entropy of the beliefs (the mean over steps and the final one, weighted) plus
//! REINFORCE for G2's goals: reward `J = −CE(q(i,T))` averaged over the map's robots (the
//! paper's J), baseline the batch mean, an entropy bonus. Adam throughout, its rate on a
//! cosine; optionally a moving average of the weights is what validation scores and the
//! run keeps (`average`). Every one of these constants is a field of [`TrainingConfig`].
//!
//! Rollouts are the one mission loop ([`crate::mission::run_batch`]) in training mode.
//! The last `validation` maps of the training split are held out and scored after every
//! epoch; the test split is never touched here.
//!
//! A run's folder (`--out`) is a model folder — `model.bpk` and `config.json` of the kept
//! epoch (the last or the best, [`crate::brain::KeptEpoch`]), `training.csv` of every epoch —
//! with `checkpoint/` beside them: the last epoch's weights, Adam's state and card, which
//! `--resume` goes on from.

mod average;
mod central;
mod gradients;
mod kept;
mod settings;
mod time_to_target;

pub use crate::brain::TrainingDevice;
pub use crate::brain::{AdvantageScaling, TrainingConfig};
pub use central::{CENTRAL_DROPOUT, CENTRAL_HIDDEN, train_central};
pub use gradients::{BatchGradients, batch_gradients, train_step};
pub use settings::TrainingSettings;
pub use time_to_target::{TimeToTargetReport, TimeToTargetRow, time_to_target};

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use burn::optim::ModuleOptimizer;
use burn::prelude::*;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::brain::{Brain, BrainConfig, CONFIG_FILE, HostBrain, ModelCard, ModelKind, Net, TeamSettings, TrainingRecord, save_card};
use crate::mission::{Comm, MissionMap, MissionSettings, Policy};
use crate::world::{DatasetSpec, MapImage, SensedMap, Split, ViewSpec, load_maps_with, open_dataset};
use average::WeightAverage;
use kept::Scored;

/// One run of a training: what it trains ([`TrainingSettings`]), on which maps, where it
/// writes, and how this run is carried out.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub dataset: DatasetSpec,
    pub out: PathBuf,
    pub settings: TrainingSettings,
    pub resume: bool,
    /// Stop after this epoch (the schedule, e.g. the cosine, is still that of all epochs);
    /// `--resume` later goes on from there.
    pub until_epoch: Option<usize>,
    /// Stop after the first epoch that ends past this many seconds of training in all.
    pub time_limit_s: Option<f64>,
    /// Stop after the first epoch whose validation accuracy (%) reaches this.
    pub stop_at_validation: Option<f64>,
    /// Parts each batch's gradient is computed in, one thread each (see [`batch_gradients`]).
    pub shards: usize,
    /// The burn backend the tensors live on (validation runs on host buffers whatever it is).
    pub device: TrainingDevice,
    /// The command line, recorded in config.json.
    pub command: String,
}

/// Trains what the settings say: the centralized CNN or a team.
pub fn train(opts: &TrainOptions, progress: &mut dyn TrainProgress) -> anyhow::Result<ModelCard> {
    if opts.settings.central {
        if opts.settings.training.weight_average.is_some() {
            bail!("--weight-average is for team models; the central CNN keeps its own weights");
        }
        train_central(opts, progress)
    } else {
        train_team(opts, progress)
    }
}

impl DatasetSpec {
    /// Defaults the paper leaves open, per dataset: (view p, encoder side, range, speed, goal grid).
    pub fn world_defaults(&self) -> (usize, usize, f32, f32, [usize; 2]) {
        match self {
            // 4×4 of 28×28 (2.04 %). Range 10 px: with 5 robots starting uniformly at random,
            // every star degree 0..4 occurs in training; speed 6 px lets a robot cross the
            // digit in a few steps; goals on a 7×7 grid.
            DatasetSpec::Mnist => (4, 4, 10.0, 6.0, [7, 7]),
            // 64×64 of 1024×768 (0.52 %), seen at 16×16. Range 480 px as in the paper.
            DatasetSpec::Campus { .. } => (64, 16, 480.0, 96.0, [8, 6]),
            DatasetSpec::Folder(_) => (32, 16, 160.0, 32.0, [8, 8]),
        }
    }
}

/// A per-epoch line of training.csv.
#[derive(Clone, Debug, Serialize)]
pub struct EpochStats {
    pub epoch: usize,
    pub phase: usize,
    pub loss: f64,
    pub train_accuracy: f64,
    pub validation_accuracy: f64,
    pub seconds: f64,
    /// Validation accuracy (%) per team size scored, `(robots, accuracy)`.
    pub validation_by_robots: Vec<(usize, f64)>,
}

const CSV_HEADER: &str = "epoch,phase,loss,train_accuracy,validation_accuracy,seconds,validation_by_robots\n";

impl EpochStats {
    fn csv_line(&self) -> String {
        let by: Vec<String> = self.validation_by_robots.iter().map(|(n, a)| format!("{n}={a:.3}")).collect();
        format!(
            "{},{},{:.5},{:.3},{:.3},{:.1},{}\n",
            self.epoch,
            self.phase,
            self.loss,
            self.train_accuracy,
            self.validation_accuracy,
            self.seconds,
            by.join(" ")
        )
    }
}

/// Progress callbacks (the CLI draws a bar; tests stay quiet; the service streams them).
pub trait TrainProgress {
    fn batch(&mut self, _epoch: usize, _done: usize, _total: usize, _loss: f64, _accuracy: f64) {}
    fn epoch(&mut self, _stats: &EpochStats) {}
    /// The run's folder holds the checkpoint of `epochs_done` epochs (to keep elsewhere).
    fn checkpointed(&mut self, _epochs_done: usize) {}
    /// Asked before every batch: true ends the run at once with [`TrainingStopped`]; the
    /// last finished epoch's checkpoint stays, for `resume`.
    fn stop(&mut self) -> bool {
        false
    }
}

/// A run ended by [`TrainProgress::stop`].
#[derive(Debug, thiserror::Error)]
#[error("training stopped after epoch {epochs_done}")]
pub struct TrainingStopped {
    pub epochs_done: usize,
}

/// No output.
pub struct Quiet;
impl TrainProgress for Quiet {}

pub use crate::eval::team_accuracy;

/// Appends one epoch to training.csv (the header first, when the file is new).
fn append_csv(out: &Path, stats: &EpochStats) -> anyhow::Result<()> {
    let path = out.join("training.csv");
    let mut csv = std::fs::OpenOptions::new().create(true).append(true).open(&path)?;
    if csv.metadata()?.len() == 0 {
        csv.write_all(CSV_HEADER.as_bytes())?;
    }
    csv.write_all(stats.csv_line().as_bytes())?;
    Ok(())
}

/// Starts training.csv afresh (a run that does not resume).
fn start_csv(out: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(out)?;
    std::fs::write(out.join("training.csv"), CSV_HEADER)?;
    Ok(())
}

fn check_options(opts: &TrainOptions) -> anyhow::Result<()> {
    let t = &opts.settings.training;
    if opts.settings.robots == 0 || opts.settings.horizon == 0 || t.batch == 0 || opts.settings.delta == 0 {
        bail!("robots, horizon, batch and delta must be at least 1");
    }
    if t.team_sizes.contains(&0) || opts.settings.validation_team_sizes.contains(&0) {
        bail!("team sizes must be at least 1");
    }
    if t.epoch_maps == Some(0) {
        bail!("an epoch needs at least one map");
    }
    if t.weight_average.is_some_and(|d| !TrainingConfig::is_weight_average_decay(d)) {
        bail!("the weight average's decay must lie between 0 and 1 (exclusive)");
    }
    Ok(())
}

/// The maps of one run, sensed once: training and held-out validation.
struct RunMaps {
    train: Vec<(SensedMap, usize)>,
    validation: Vec<(SensedMap, usize)>,
    map_size: [usize; 2],
    channels: usize,
    classes: Vec<String>,
    name: String,
}

fn load_run_maps(opts: &TrainOptions, view: ViewSpec) -> anyhow::Result<RunMaps> {
    let ds = open_dataset(&opts.dataset, Split::Train, &crate::assets::assets_dir())?;
    let (mw, mh) = ds.map_size();
    let n_total = opts.settings.limit.unwrap_or(ds.len()).min(ds.len());
    if n_total <= opts.settings.validation {
        bail!(
            "{n_total} training maps leave none after holding out {} for validation",
            opts.settings.validation
        );
    }
    eprintln!(
        "loading {} training and {} validation maps of {}",
        n_total - opts.settings.validation,
        opts.settings.validation,
        ds.name()
    );
    let sense = |img: MapImage| SensedMap::new(&img, view);
    Ok(RunMaps {
        train: load_maps_with(ds.as_ref(), 0..n_total - opts.settings.validation, &sense)?,
        validation: load_maps_with(ds.as_ref(), n_total - opts.settings.validation..n_total, &sense)?,
        map_size: [mw, mh],
        channels: ds.channels(),
        classes: ds.class_names().to_vec(),
        name: ds.name().to_string(),
    })
}

/// The file of a checkpoint's weight average, beside its live weights.
const AVERAGE_FILE: &str = "average.bpk";

/// A team run's state between epochs: what a checkpoint holds (`card` is the last epoch's),
/// and the epoch the model folder keeps.
struct TeamRun {
    brain: Brain,
    optim: ModuleOptimizer,
    /// The weights' moving average, when the run keeps one (`--weight-average`).
    average: Option<WeightAverage>,
    card: ModelCard,
    kept: Option<Scored>,
}

impl TeamRun {
    /// A fresh run, or the one checkpointed in `opts.out` when resuming.
    fn start(opts: &TrainOptions, maps: &RunMaps, view: ViewSpec, ad: &Device) -> anyhow::Result<TeamRun> {
        let brain_cfg = BrainConfig::new(
            opts.settings.encoder_size,
            maps.channels,
            maps.classes.len(),
            opts.settings.delta,
            opts.settings.goal_grid,
            opts.settings.fusion,
        )
        .with_complete_slots(opts.settings.robots.saturating_sub(1).max(1));
        let t = &opts.settings.training;
        let mut run = TeamRun {
            brain: brain_cfg.init(ad),
            optim: t.optimizer.init(),
            average: None,
            card: ModelCard {
                kind: ModelKind::Team,
                dataset: opts.dataset.to_string(),
                classes: maps.classes.clone(),
                brain: Some(brain_cfg),
                central: None,
                team: TeamSettings {
                    robots: opts.settings.robots,
                    delta: opts.settings.delta,
                    horizon: opts.settings.horizon,
                    view,
                    range: opts.settings.range,
                    speed: opts.settings.speed,
                    map_size: maps.map_size,
                },
                training: training_record(opts, maps),
            },
            kept: None,
        };
        let ckpt = opts.out.join("checkpoint");
        if opts.resume && ckpt.join("model.bpk").is_file() {
            // A checkpoint written before it kept its own card has it in the model folder.
            let card_dir = if ckpt.join(CONFIG_FILE).is_file() { &ckpt } else { &opts.out };
            let done = crate::brain::read_card(card_dir)?.training;
            run.brain = run.brain.load_file(ckpt.join("model.bpk"));
            // A model committed without its optimizer state still resumes: Adam's moments
            // start again from zero, and the log says so.
            if ckpt.join("optim.bpk").is_file() {
                run.optim = run.optim.load(ckpt.join("optim.bpk")).context("loading the optimizer checkpoint")?;
            } else {
                eprintln!("no optimizer state in {}: Adam starts afresh from the weights", ckpt.display());
            }
            let r = &mut run.card.training;
            r.epochs_done = done.epochs_done;
            r.wall_seconds = done.wall_seconds;
            r.degree_histogram = done.degree_histogram;
            r.validation_accuracy = done.validation_accuracy;
            r.validation_by_robots = done.validation_by_robots;
            r.machines = crate::machine::resumed_here(done.machines);
            run.kept = Scored::kept_in(&opts.out);
            eprintln!("resuming after epoch {}", r.epochs_done);
        } else {
            start_csv(&opts.out)?;
        }
        run.average = t.weight_average.map(|decay| run.start_average(decay, &ckpt)).transpose()?;
        Ok(run)
    }

    /// The checkpoint's average when it has one, else an average starting at the weights.
    fn start_average(&self, decay: f64, ckpt: &Path) -> anyhow::Result<WeightAverage> {
        let file = ckpt.join(AVERAGE_FILE);
        if file.is_file() {
            let average = self.brain.clone().try_load_file(&file).context("loading the weight average")?;
            return Ok(WeightAverage::new(decay, &average));
        }
        eprintln!(
            "the weight average starts at the weights of epoch {}",
            self.card.training.epochs_done
        );
        Ok(WeightAverage::new(decay, &self.brain))
    }

    /// After an epoch: the checkpoint (weights, optimizer, card) of this epoch, then the
    /// model folder, which takes this epoch's weights if it replaces the kept one.
    fn save(&mut self, opts: &TrainOptions, scored: Scored) -> anyhow::Result<()> {
        let ckpt = opts.out.join("checkpoint");
        std::fs::create_dir_all(&ckpt)?;
        self.brain
            .clone()
            .save_file(ckpt.join("model.bpk"))
            .map_err(|e| anyhow::anyhow!("saving checkpoint: {e}"))?;
        self.optim
            .save(ckpt.join("optim.bpk"))
            .map_err(|e| anyhow::anyhow!("saving optimizer: {e}"))?;
        match &self.average {
            Some(average) => average
                .brain()
                .clone()
                .save_file(ckpt.join(AVERAGE_FILE))
                .map_err(|e| anyhow::anyhow!("saving the weight average: {e}"))?,
            // An average of an earlier leg is stale once a leg has trained without one.
            None => {
                if let Err(e) = std::fs::remove_file(ckpt.join(AVERAGE_FILE))
                    && e.kind() != std::io::ErrorKind::NotFound
                {
                    return Err(e.into());
                }
            }
        }
        save_card(&ckpt, &self.card)?;
        let keep = opts.settings.training.keep;
        let (average, brain) = (&self.average, &self.brain);
        kept::keep_epoch(&opts.out, &self.card, scored, &mut self.kept, keep, || {
            Net::Team(scored_brain(average.as_ref(), brain))
        })?;
        Ok(())
    }
}

/// The weights validation scores and the model folder keeps: the weights' average when the
/// run keeps one, else the live weights (without autodiff).
fn scored_brain(average: Option<&WeightAverage>, live: &Brain) -> Brain {
    match average {
        Some(average) => average.brain().clone(),
        None => live.valid(),
    }
}

fn training_record(opts: &TrainOptions, maps: &RunMaps) -> TrainingRecord {
    let t = &opts.settings.training;
    TrainingRecord {
        command: opts.command.clone(),
        seed: t.seed,
        epochs: t.epochs,
        phase1_epochs: t.phase1_epochs,
        batch: t.batch,
        lr: t.lr,
        train_maps: maps.train.len(),
        validation_maps: maps.validation.len(),
        degree_histogram: vec![0; opts.settings.delta + 1],
        shards: opts.shards.max(1),
        device: opts.device,
        machines: vec![crate::machine::describe()],
        settings: Some(t.clone()),
        validation_team_sizes: opts.settings.validation_sizes(),
        ..Default::default()
    }
}

/// The settings every rollout of this run shares; `robots`, `policy` and `comm` are set per use.
fn base_settings(opts: &TrainOptions, view: ViewSpec) -> MissionSettings {
    MissionSettings {
        links: Default::default(),
        robots: opts.settings.robots,
        horizon: opts.settings.horizon,
        delta: opts.settings.delta,
        range: opts.settings.range,
        speed: opts.settings.speed,
        view,
        policy: Policy::Sample,
        comm: Comm::Off,
        removals: vec![],
        seed: opts.settings.training.seed,
    }
}

/// Trains a team model into `opts.out`. Returns the model folder's card.
pub fn train_team(opts: &TrainOptions, progress: &mut dyn TrainProgress) -> anyhow::Result<ModelCard> {
    check_options(opts)?;
    let view = ViewSpec {
        size: opts.settings.obs,
        encoder_size: opts.settings.encoder_size,
    };
    let device = opts.device.device()?;
    let maps = load_run_maps(opts, view)?;
    device.seed(opts.settings.training.seed);
    let ad = device.clone().autodiff();
    let mut run = TeamRun::start(opts, &maps, view, &ad)?;
    eprintln!("training {} on {}", opts.out.display(), maps.name);
    let last = opts.until_epoch.unwrap_or(usize::MAX).min(opts.settings.training.epochs);
    for epoch in run.card.training.epochs_done..last {
        let started = Instant::now();
        let phase = if epoch < opts.settings.training.phase1_epochs { 1 } else { 2 };
        let comm = if phase == 1 { Comm::Off } else { Comm::fused(opts.settings.fusion) };
        let (loss, train_accuracy) = train_epoch(&mut run, opts, &maps, view, epoch, comm, &ad, progress)?;
        let by_robots = validate(&scored_brain(run.average.as_ref(), &run.brain), opts, &maps, view, comm, &device);
        let stats = EpochStats {
            epoch: epoch + 1,
            phase,
            loss,
            train_accuracy,
            validation_accuracy: by_robots.iter().map(|(_, a)| a).sum::<f64>() / by_robots.len() as f64,
            seconds: started.elapsed().as_secs_f64(),
            validation_by_robots: by_robots,
        };
        progress.epoch(&stats);
        append_csv(&opts.out, &stats)?;
        let r = &mut run.card.training;
        r.epochs_done = epoch + 1;
        r.wall_seconds += stats.seconds;
        r.validation_accuracy = Some(stats.validation_accuracy);
        r.validation_by_robots = stats.validation_by_robots.clone();
        run.save(opts, Scored::of(&stats))?;
        progress.checkpointed(epoch + 1);
        if let Some(reason) = early_stop(opts, &run.card.training) {
            eprintln!("stopping after epoch {}: {reason}", epoch + 1);
            break;
        }
    }
    Ok(kept::kept_card(&run.card, run.kept.as_ref()))
}

/// Why a run stops before its last epoch: `--stop-at-validation` reached, or
/// `--time-limit` spent.
fn early_stop(opts: &TrainOptions, done: &TrainingRecord) -> Option<String> {
    let accuracy = done.validation_accuracy.unwrap_or(0.0);
    if let Some(target) = opts.stop_at_validation.filter(|&t| accuracy >= t) {
        return Some(format!("validation {accuracy:.2}% reached the target {target}%"));
    }
    opts.time_limit_s
        .filter(|&cap| done.wall_seconds >= cap)
        .map(|cap| format!("{:.0} s of training reached the time limit of {cap:.0} s", done.wall_seconds))
}

/// One epoch of batches over the shuffled training maps; returns (loss, train accuracy %).
#[allow(clippy::too_many_arguments)]
fn train_epoch(
    run: &mut TeamRun,
    opts: &TrainOptions,
    maps: &RunMaps,
    view: ViewSpec,
    epoch: usize,
    comm: Comm,
    ad: &Device,
    progress: &mut dyn TrainProgress,
) -> anyhow::Result<(f64, f64)> {
    let t = &opts.settings.training;
    let mut order: Vec<usize> = (0..maps.train.len()).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(crate::mix_seed(t.seed, epoch as u64)));
    order.truncate(t.epoch_maps.unwrap_or(usize::MAX));
    let batches = order.len().div_ceil(t.batch);
    let sizes = if comm == Comm::Off {
        vec![opts.settings.robots]
    } else {
        t.phase2_team_sizes(opts.settings.robots)
    };
    let (mut loss_sum, mut correct, mut seen, mut rows) = (0.0, 0usize, 0usize, 0usize);
    for (k, chunk) in order.chunks(t.batch).enumerate() {
        if progress.stop() {
            return Err(TrainingStopped { epochs_done: epoch }.into());
        }
        let batch: Vec<MissionMap> = chunk
            .iter()
            .map(|&i| MissionMap {
                sensed: &maps.train[i].0,
                label: maps.train[i].1,
                key: epoch as u64 * t.map_key_epoch_stride + i as u64,
            })
            .collect();
        let step = epoch * batches + k;
        let mut pick = ChaCha8Rng::seed_from_u64(crate::mix_seed(t.seed ^ 0x7EA5_512E, step as u64));
        let s = MissionSettings {
            robots: sizes[pick.gen_range(0..sizes.len())],
            comm,
            ..base_settings(opts, view)
        };
        let lr = t.lr_at(step, batches * t.epochs);
        let g = batch_gradients(&run.brain, opts, &batch, &s, ad);
        run.brain = run.optim.step(lr, run.brain.clone(), g.grads);
        if let Some(average) = &mut run.average {
            average.update(&run.brain);
        }
        if comm != Comm::Off {
            for (h, v) in run.card.training.degree_histogram.iter_mut().zip(g.degree_histogram) {
                *h += v;
            }
        }
        loss_sum += g.loss * chunk.len() as f64;
        correct += g.correct;
        seen += chunk.len();
        rows += chunk.len() * s.robots;
        progress.batch(epoch, k + 1, batches, loss_sum / seen as f64, 100.0 * correct as f64 / rows as f64);
    }
    Ok((loss_sum / seen.max(1) as f64, 100.0 * correct as f64 / rows.max(1) as f64))
}

/// Validation accuracy (%) at each team size of [`TrainOptions::validation_team_sizes`].
fn validate(brain: &Brain, opts: &TrainOptions, maps: &RunMaps, view: ViewSpec, comm: Comm, device: &Device) -> Vec<(usize, f64)> {
    let brain = HostBrain::new(brain);
    opts.settings
        .validation_sizes()
        .into_iter()
        .map(|robots| {
            let s = MissionSettings {
                robots,
                policy: Policy::Learned,
                comm,
                ..base_settings(opts, view)
            };
            (robots, team_accuracy(&brain, opts.settings.goal_grid, &maps.validation, &s, device))
        })
        .collect()
}

/// The folder training writes into for a given name under `models/`.
pub fn default_out(name: &str) -> PathBuf {
    Path::new("models").join(name)
}
