//! Offline training (section VI-B of the paper). A team model trains in two phases:
//! phase 1 with communication off, so that each robot learns to look and classify alone;
//! phase 2 with the star library (or the Complete-⟨N⟩ fusion) switched on, all weights
//! training. The loss is the cross-entropy of the beliefs (every step, and the final one
//! again) plus REINFORCE for G2's goals: reward `J = −CE(q(i,T))` averaged over the map's
//! robots (the paper's J), baseline the batch mean, an entropy bonus. Adam throughout.
//!
//! Rollouts are the one mission loop ([`crate::mission::run_batch`]) in training mode.
//! The last `validation` maps of the training split are held out and scored after every
//! epoch; the test split is never touched here.

mod central;

pub use central::{central_input, central_predict, central_scale, train_central};

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use burn::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamConfig, GradientsAccumulator, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use burn::tensor::activation::log_softmax;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::brain::{Brain, BrainConfig, FusionKind, ModelCard, ModelKind, Net, TeamSettings, TrainingRecord, save_model};
use crate::mission::{Comm, Exec, MissionMap, MissionSettings, Policy, argmax, run_batch};
use crate::world::{DatasetSpec, MapImage, SensedMap, Split, ViewSpec, load_maps_with, open_dataset};

/// Everything `mapswarm train` takes.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub dataset: DatasetSpec,
    pub out: PathBuf,
    pub robots: usize,
    pub delta: usize,
    pub horizon: usize,
    /// View side p in map pixels.
    pub obs: usize,
    /// Side the view is resized to for the encoders.
    pub encoder_size: usize,
    pub range: f32,
    pub speed: f32,
    pub goal_grid: [usize; 2],
    pub fusion: FusionKind,
    pub epochs: usize,
    pub phase1_epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
    /// Use only the first `limit` training maps (smoke tests).
    pub limit: Option<usize>,
    /// Held-out maps at the end of the training split.
    pub validation: usize,
    pub resume: bool,
    /// Parts each batch's gradient is computed in, one thread each (see [`batch_gradients`]).
    pub shards: usize,
    /// The command line, recorded in config.json.
    pub command: String,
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
}

/// Progress callbacks (the CLI draws a bar; tests stay quiet).
pub trait TrainProgress {
    fn batch(&mut self, _epoch: usize, _done: usize, _total: usize, _loss: f64, _accuracy: f64) {}
    fn epoch(&mut self, _stats: &EpochStats) {}
}

/// No output.
pub struct Quiet;
impl TrainProgress for Quiet {}

pub fn adam(lr_clip: f32) -> ModuleOptimizer {
    AdamConfig::new()
        .with_grad_clipping(Some(GradientClippingConfig::Norm(lr_clip)))
        .init()
}

pub use crate::eval::team_accuracy;

/// Trains a team model into `opts.out`. Returns the final card.
pub fn train_team(opts: &TrainOptions, progress: &mut dyn TrainProgress) -> anyhow::Result<ModelCard> {
    if opts.robots == 0 || opts.horizon == 0 || opts.batch == 0 || opts.delta == 0 {
        bail!("robots, horizon, batch and delta must be at least 1");
    }
    let assets = crate::assets::assets_dir();
    let ds = open_dataset(&opts.dataset, Split::Train, &assets)?;
    let (mw, mh) = ds.map_size();
    let n_total = opts.limit.unwrap_or(ds.len()).min(ds.len());
    if n_total <= opts.validation {
        bail!(
            "{n_total} training maps leave none after holding out {} for validation",
            opts.validation
        );
    }
    let view = ViewSpec {
        size: opts.obs,
        encoder_size: opts.encoder_size,
    };
    eprintln!(
        "loading {} training and {} validation maps of {}",
        n_total - opts.validation,
        opts.validation,
        ds.name()
    );
    let sense = |img: MapImage| SensedMap::new(&img, view);
    let train_maps = load_maps_with(ds.as_ref(), 0..n_total - opts.validation, &sense)?;
    let val_maps = load_maps_with(ds.as_ref(), n_total - opts.validation..n_total, &sense)?;
    let brain_cfg = BrainConfig::new(
        opts.encoder_size,
        ds.channels(),
        ds.class_names().len(),
        opts.delta,
        opts.goal_grid,
        opts.fusion,
    )
    .with_complete_slots(opts.robots.saturating_sub(1).max(1));
    let device = Device::flex();
    device.seed(opts.seed);
    let ad = device.clone().autodiff();
    let mut brain = brain_cfg.init(&ad);
    let mut optim = adam(5.0);
    let ckpt = opts.out.join("checkpoint");
    let mut record = TrainingRecord {
        command: opts.command.clone(),
        seed: opts.seed,
        epochs: opts.epochs,
        phase1_epochs: opts.phase1_epochs,
        batch: opts.batch,
        lr: opts.lr,
        train_maps: train_maps.len(),
        validation_maps: val_maps.len(),
        degree_histogram: vec![0; opts.delta + 1],
        shards: opts.shards.max(1),
        ..Default::default()
    };
    if opts.resume && ckpt.join("model.bpk").is_file() {
        let card = crate::brain::read_card(&opts.out)?;
        brain = brain.load_file(ckpt.join("model.bpk"));
        optim = optim.load(ckpt.join("optim.bpk")).context("loading the optimizer checkpoint")?;
        record.epochs_done = card.training.epochs_done;
        record.wall_seconds = card.training.wall_seconds;
        record.degree_histogram = card.training.degree_histogram.clone();
        eprintln!("resuming after epoch {}", record.epochs_done);
    } else {
        std::fs::create_dir_all(&opts.out)?;
        std::fs::write(
            opts.out.join("training.csv"),
            "epoch,phase,loss,train_accuracy,validation_accuracy,seconds\n",
        )?;
    }
    let team = TeamSettings {
        robots: opts.robots,
        delta: opts.delta,
        horizon: opts.horizon,
        view,
        range: opts.range,
        speed: opts.speed,
        map_size: [mw, mh],
    };
    let mut card = ModelCard {
        kind: ModelKind::Team,
        dataset: opts.dataset.to_string(),
        classes: ds.class_names().to_vec(),
        brain: Some(brain_cfg.clone()),
        central: None,
        team: team.clone(),
        training: record.clone(),
    };
    let fused = match opts.fusion {
        FusionKind::Star => Comm::Star,
        FusionKind::Complete => Comm::Complete,
    };
    let base = MissionSettings {
        robots: opts.robots,
        horizon: opts.horizon,
        delta: opts.delta,
        range: opts.range,
        speed: opts.speed,
        view,
        policy: Policy::Sample,
        comm: Comm::Off,
        removals: vec![],
        seed: opts.seed,
    };
    for epoch in record.epochs_done..opts.epochs {
        let started = Instant::now();
        let phase = if epoch < opts.phase1_epochs { 1 } else { 2 };
        let comm = if phase == 1 { Comm::Off } else { fused };
        let mut order: Vec<usize> = (0..train_maps.len()).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(crate::mix_seed(opts.seed, epoch as u64)));
        let batches = order.len().div_ceil(opts.batch);
        let (mut loss_sum, mut correct, mut seen) = (0.0, 0usize, 0usize);
        for (k, chunk) in order.chunks(opts.batch).enumerate() {
            let maps: Vec<MissionMap> = chunk
                .iter()
                .map(|&i| MissionMap {
                    sensed: &train_maps[i].0,
                    label: train_maps[i].1,
                    key: (epoch * 10_000_000 + i) as u64,
                })
                .collect();
            let s = MissionSettings {
                policy: Policy::Sample,
                comm,
                ..base.clone()
            };
            let (loss, acc, hist) = train_step(&mut brain, &mut optim, opts, &maps, &s, &ad);
            if phase == 2 {
                for (h, v) in record.degree_histogram.iter_mut().zip(hist) {
                    *h += v;
                }
            }
            loss_sum += loss * chunk.len() as f64;
            correct += (acc * (chunk.len() * opts.robots) as f64).round() as usize;
            seen += chunk.len();
            progress.batch(
                epoch,
                k + 1,
                batches,
                loss_sum / seen as f64,
                100.0 * correct as f64 / (seen * opts.robots) as f64,
            );
        }
        let val_settings = MissionSettings {
            policy: Policy::Learned,
            comm,
            ..base.clone()
        };
        let valid = brain.valid();
        let val_acc = team_accuracy(&valid, opts.goal_grid, &val_maps, &val_settings, &device);
        let stats = EpochStats {
            epoch: epoch + 1,
            phase,
            loss: loss_sum / seen.max(1) as f64,
            train_accuracy: 100.0 * correct as f64 / (seen * opts.robots).max(1) as f64,
            validation_accuracy: val_acc,
            seconds: started.elapsed().as_secs_f64(),
        };
        progress.epoch(&stats);
        let mut csv = std::fs::OpenOptions::new().append(true).open(opts.out.join("training.csv"))?;
        writeln!(
            csv,
            "{},{},{:.5},{:.3},{:.3},{:.1}",
            stats.epoch, stats.phase, stats.loss, stats.train_accuracy, stats.validation_accuracy, stats.seconds
        )?;
        record.epochs_done = epoch + 1;
        record.wall_seconds += stats.seconds;
        record.validation_accuracy = Some(val_acc);
        card.training = record.clone();
        save_model(&opts.out, &card, &Net::Team(brain.clone()))?;
        std::fs::create_dir_all(&ckpt)?;
        brain
            .clone()
            .save_file(ckpt.join("model.bpk"))
            .map_err(|e| anyhow::anyhow!("saving checkpoint: {e}"))?;
        optim
            .save(ckpt.join("optim.bpk"))
            .map_err(|e| anyhow::anyhow!("saving optimizer: {e}"))?;
    }
    Ok(card)
}

/// Cross-entropy `[rows]` of logits against targets.
fn cross_entropy(logits: Tensor<2>, targets: &Tensor<2, Int>) -> Tensor<1> {
    let rows = logits.dims()[0];
    log_softmax(logits, 1).gather(1, targets.clone()).neg().reshape([rows])
}

/// What one batch's gradients came with.
pub struct BatchGradients {
    pub grads: GradientsParams,
    /// The classification part of the loss (what training.csv logs).
    pub loss: f64,
    /// Robots whose final belief was right.
    pub correct: usize,
    pub degree_histogram: Vec<u64>,
}

/// One shard's rollout, on its own fork of the brain (its own autodiff graph).
struct ShardRollout {
    brain: Brain,
    tensors: crate::mission::TrainTensors,
    /// `[rows]` CE of the beliefs at each step.
    ce: Vec<Tensor<1>>,
    final_ce_host: Vec<f32>,
    correct: usize,
    degree_histogram: Vec<u64>,
}

fn rollout(brain: &Brain, opts: &TrainOptions, maps: &[MissionMap], s: &MissionSettings, device: &Device, fork: bool) -> ShardRollout {
    let n = s.robots;
    let rows = maps.len() * n;
    // A fork has fresh autodiff nodes (same parameter ids): two shards never share a graph,
    // so their rollouts and backward passes run on separate threads without one lock.
    let brain = if fork { brain.clone().fork(device) } else { brain.clone() };
    let out = run_batch(&brain, opts.goal_grid, maps, s, device, Exec::Train, None);
    let mut tensors = out.train.expect("training mode keeps tensors");
    let labels: Vec<i64> = maps.iter().flat_map(|m| std::iter::repeat_n(m.label as i64, n)).collect();
    let targets = Tensor::<2, Int>::from_data(TensorData::new(labels, [rows, 1]), device);
    let ce: Vec<Tensor<1>> = std::mem::take(&mut tensors.class_logits)
        .into_iter()
        .map(|l| cross_entropy(l, &targets))
        .collect();
    let final_ce_host: Vec<f32> = ce[ce.len() - 1]
        .clone()
        .detach()
        .into_data()
        .convert::<f32>()
        .try_to_vec()
        .expect("f32");
    let correct = out
        .final_beliefs
        .iter()
        .zip(maps)
        .map(|(qs, m)| qs.iter().filter(|q| argmax(q) == m.label).count())
        .sum::<usize>();
    ShardRollout {
        brain,
        tensors,
        ce,
        final_ce_host,
        correct,
        degree_histogram: out.degree_histogram,
    }
}

/// A shard's part of the batch loss, weighted by its share `weight` of the batch's rows (so
/// the shards' gradients add up to the batch's), and its gradients. `adv`: the advantage of
/// each of its rows.
fn shard_gradients(r: ShardRollout, adv: Vec<f32>, weight: f32, device: &Device) -> (GradientsParams, f64) {
    let tt = r.tensors;
    let rows = adv.len();
    let steps = r.ce.len();
    let final_ce = r.ce[steps - 1].clone();
    let mean_ce = Tensor::stack::<2>(r.ce, 0).mean(); // over steps and rows
    let cls_loss = (mean_ce + final_ce.mean()) * 0.5;
    let mut loss = cls_loss.clone();
    if !tt.log_probs.is_empty() {
        let adv = Tensor::<1>::from_data(TensorData::new(adv, [rows]), device);
        let lp: Tensor<1> = Tensor::stack::<2>(tt.log_probs, 0).sum_dim(0).reshape([rows]); // [rows]
        let pg = (lp * adv).mean().neg() / (steps as f32);
        let ent = Tensor::stack::<2>(tt.entropies, 0).mean();
        loss = loss + pg - ent * 0.01;
    }
    if weight != 1.0 {
        loss = loss * weight;
    }
    let value = cls_loss.into_scalar::<f32>() as f64 * weight as f64;
    (GradientsParams::from_grads(loss.backward(), &r.brain), value)
}

/// The gradients of one batch of maps, computed in `shards` parts of consecutive maps, one
/// thread each ([`crate::on_threads`]), then summed in shard order. The loss is the same
/// function of the batch for any shard count (each part's means are weighted by its share
/// of the rows, the REINFORCE baseline is the whole batch's), so the shards' sum is the
/// batch gradient up to float rounding; for a given shard count the result is exactly
/// reproducible, whatever the cores. One shard is the plain single-graph computation.
pub fn batch_gradients(brain: &Brain, opts: &TrainOptions, maps: &[MissionMap], s: &MissionSettings, device: &Device) -> BatchGradients {
    let n = s.robots;
    let per_shard = maps.len().div_ceil(opts.shards.max(1)).max(1);
    let parts: Vec<&[MissionMap]> = maps.chunks(per_shard).collect();
    let fork = parts.len() > 1;
    let rollouts: Vec<ShardRollout> = crate::on_threads(parts, |part| rollout(brain, opts, part, s, device, fork));

    // REINFORCE: per-map reward J_b = mean_i −CE_i(T), baseline the batch mean.
    let final_ce: Vec<f32> = rollouts.iter().flat_map(|r| r.final_ce_host.iter().copied()).collect();
    let rewards: Vec<f32> = final_ce.chunks(n).map(|c| -c.iter().sum::<f32>() / n as f32).collect();
    let mean_r = rewards.iter().sum::<f32>() / rewards.len() as f32;
    let std_r = (rewards.iter().map(|r| (r - mean_r).powi(2)).sum::<f32>() / rewards.len() as f32).sqrt() + 1e-3;
    let mut adv = rewards.iter().map(|r| (r - mean_r) / std_r);

    let total_rows = (maps.len() * n) as f32;
    let mut correct = 0;
    let mut hist = vec![0u64; s.delta + 1];
    let mut jobs = Vec::new();
    for r in rollouts {
        let rows = r.final_ce_host.len();
        let a: Vec<f32> = adv.by_ref().take(rows / n).flat_map(|a| std::iter::repeat_n(a, n)).collect();
        correct += r.correct;
        for (h, v) in hist.iter_mut().zip(&r.degree_histogram) {
            *h += v;
        }
        let weight = if fork { rows as f32 / total_rows } else { 1.0 };
        jobs.push((r, a, weight));
    }
    let parts: Vec<(GradientsParams, f64)> = crate::on_threads(jobs, |(r, a, w)| shard_gradients(r, a, w, device));
    let mut sum = GradientsAccumulator::<Brain>::new();
    let mut loss = 0.0;
    for (g, v) in parts {
        sum.accumulate(brain, g);
        loss += v;
    }
    BatchGradients {
        grads: sum.grads(),
        loss,
        correct,
        degree_histogram: hist,
    }
}

/// One optimisation step on one batch of maps; returns (loss, final accuracy, degree histogram).
/// `brain` must live on an autodiff device.
pub fn train_step(
    brain: &mut Brain,
    optim: &mut ModuleOptimizer,
    opts: &TrainOptions,
    maps: &[MissionMap],
    s: &MissionSettings,
    device: &Device,
) -> (f64, f64, Vec<u64>) {
    let g = batch_gradients(brain, opts, maps, s, device);
    *brain = optim.step(opts.lr, brain.clone(), g.grads);
    let rows = maps.len() * s.robots;
    (g.loss, g.correct as f64 / rows as f64, g.degree_histogram)
}

/// The folder training writes into for a given name under `models/`.
pub fn default_out(name: &str) -> PathBuf {
    Path::new("models").join(name)
}
