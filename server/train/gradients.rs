//! A batch's gradient: its rollouts through the mission loop in training mode, split into
//! `--shards` parts on a thread each, the losses (CE of every step's belief and of the
//! final one, REINFORCE for the goals with the batch's mean as baseline, G2's entropy),
//! and the parts' gradients summed in shard order; and one optimiser step on it.

use burn::optim::{GradientsAccumulator, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use burn::tensor::activation::log_softmax;

use super::{AdvantageScaling, TrainOptions, TrainingConfig};
use crate::brain::Brain;
use crate::mission::{Exec, MissionMap, MissionSettings, argmax, run_batch};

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
    tensors: crate::brain::TrainTensors,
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
    let out = run_batch(Exec::Train(&brain), opts.settings.goal_grid, maps, s, device, None);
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
fn shard_gradients(r: ShardRollout, adv: Vec<f32>, weight: f32, t: &TrainingConfig, device: &Device) -> (GradientsParams, f64) {
    let tt = r.tensors;
    let rows = adv.len();
    let steps = r.ce.len();
    let final_ce = r.ce[steps - 1].clone();
    let mean_ce = Tensor::stack::<2>(r.ce, 0).mean(); // over steps and rows
    let w = t.final_belief_weight;
    let cls_loss = mean_ce * (1.0 - w) + final_ce.mean() * w;
    let mut loss = cls_loss.clone();
    if !tt.log_probs.is_empty() {
        let adv = Tensor::<1>::from_data(TensorData::new(adv, [rows]), device);
        let lp: Tensor<1> = Tensor::stack::<2>(tt.log_probs, 0).sum_dim(0).reshape([rows]); // [rows]
        let pg = (lp * adv).mean().neg() / (steps as f32);
        let ent = Tensor::stack::<2>(tt.entropies, 0).mean();
        loss = loss + pg * t.policy_weight - ent * t.entropy_weight;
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
    let scale = match opts.settings.training.advantage_scaling {
        AdvantageScaling::BatchStd => {
            (rewards.iter().map(|r| (r - mean_r).powi(2)).sum::<f32>() / rewards.len() as f32).sqrt()
                + opts.settings.training.advantage_std_floor
        }
        AdvantageScaling::None => 1.0,
    };
    let mut adv = rewards.iter().map(|r| (r - mean_r) / scale);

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
    let parts: Vec<(GradientsParams, f64)> = crate::on_threads(jobs, |(r, a, w)| shard_gradients(r, a, w, &opts.settings.training, device));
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
    *brain = optim.step(opts.settings.training.lr, brain.clone(), g.grads);
    let rows = maps.len() * s.robots;
    (g.loss, g.correct as f64 / rows as f64, g.degree_histogram)
}
