//! Training of the centralized full-image CNN baseline (the paper's "VGG-19 w/ full image"):
//! cross-entropy, Adam on [`TrainingConfig`]'s cosine, dropout on the hidden layer and
//! seeded random shifts of each training map ([`TrainingConfig::augment_shift`]).

use std::time::Instant;

use anyhow::bail;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{EpochStats, Scored, TrainOptions, TrainProgress, TrainingStopped, append_csv, start_csv};
use crate::brain::{
    CentralCnn, CentralCnnConfig, ModelCard, ModelKind, Net, TeamSettings, TrainingRecord, argmax, central_input, central_pixels,
    central_predict, central_scale,
};
use crate::world::{MapImage, SensedMap, Split, ViewSpec, load_maps_with, open_dataset};

/// Hidden width and dropout of a central CNN trained by `train --central`.
pub const CENTRAL_HIDDEN: usize = 256;
pub const CENTRAL_DROPOUT: f64 = 0.4;

/// `pixels` (`[maps, channels, h, w]`) with map `m` moved by `shifts[m]` = (dx, dy), zero fill.
fn shifted(pixels: &[f32], shifts: &[(isize, isize)], channels: usize, w: usize, h: usize) -> Vec<f32> {
    let mut out = vec![0.0; pixels.len()];
    let plane = w * h;
    for (m, &(dx, dy)) in shifts.iter().enumerate() {
        for c in 0..channels {
            let base = (m * channels + c) * plane;
            for y in 0..h {
                let sy = y as isize - dy;
                if sy < 0 || sy >= h as isize {
                    continue;
                }
                for x in 0..w {
                    let sx = x as isize - dx;
                    if sx >= 0 && sx < w as isize {
                        out[base + y * w + x] = pixels[base + sy as usize * w + sx as usize];
                    }
                }
            }
        }
    }
    out
}

/// One training batch's input: the maps, each shifted by its seeded (map, epoch) offset.
fn training_batch(
    maps: &[&(SensedMap, usize)],
    ids: &[usize],
    epoch: usize,
    opts: &TrainOptions,
    cfg: &CentralCnnConfig,
    device: &Device,
) -> Tensor<4> {
    let pixels = central_pixels(maps, cfg);
    let k = opts.settings.training.augment_shift as isize;
    let pixels = if k == 0 {
        pixels
    } else {
        let t = &opts.settings.training;
        let shifts: Vec<(isize, isize)> = ids
            .iter()
            .map(|&i| {
                let key = epoch as u64 * t.map_key_epoch_stride + i as u64;
                let mut rng = ChaCha8Rng::seed_from_u64(crate::mix_seed(t.seed, key));
                (rng.gen_range(-k..=k), rng.gen_range(-k..=k))
            })
            .collect();
        shifted(&pixels, &shifts, cfg.channels, cfg.width, cfg.height)
    };
    Tensor::from_data(TensorData::new(pixels, [maps.len(), cfg.channels, cfg.height, cfg.width]), device)
}

fn central_card(
    opts: &TrainOptions,
    cfg: &CentralCnnConfig,
    classes: Vec<String>,
    map_size: [usize; 2],
    record: TrainingRecord,
) -> ModelCard {
    let [mw, mh] = map_size;
    ModelCard {
        kind: ModelKind::Central,
        dataset: opts.dataset.to_string(),
        classes,
        brain: None,
        central: Some(cfg.clone()),
        team: TeamSettings {
            robots: 1,
            delta: 0,
            horizon: 1,
            view: ViewSpec {
                size: mw.min(mh),
                encoder_size: cfg.width,
            },
            range: 0.0,
            speed: 0.0,
            map_size,
        },
        training: record,
    }
}

pub fn train_central(opts: &TrainOptions, progress: &mut dyn TrainProgress) -> anyhow::Result<ModelCard> {
    let t = &opts.settings.training;
    if t.batch == 0 {
        bail!("batch must be at least 1");
    }
    let device = opts.device.device()?;
    let ds = open_dataset(&opts.dataset, Split::Train, &crate::assets::assets_dir())?;
    let n_total = opts.settings.limit.unwrap_or(ds.len()).min(ds.len());
    if n_total <= opts.settings.validation {
        bail!("{n_total} training maps leave none for validation");
    }
    let (mw, mh) = ds.map_size();
    let reduce = |img: MapImage| SensedMap::at_scale(&img, central_scale(mw));
    let train = load_maps_with(ds.as_ref(), 0..n_total - opts.settings.validation, &reduce)?;
    let val = load_maps_with(ds.as_ref(), n_total - opts.settings.validation..n_total, &reduce)?;
    let (iw, ih) = central_input(mw, mh);
    let cfg = CentralCnnConfig::new(ds.channels(), iw, ih, ds.class_names().len())
        .with_hidden(CENTRAL_HIDDEN)
        .with_dropout(CENTRAL_DROPOUT);
    device.seed(t.seed);
    let ad = device.clone().autodiff();
    let mut cnn = cfg.init(&ad);
    let mut optim = t.optimizer.init();
    start_csv(&opts.out)?;
    let record = TrainingRecord {
        command: opts.command.clone(),
        seed: t.seed,
        epochs: t.epochs,
        batch: t.batch,
        lr: t.lr,
        train_maps: train.len(),
        validation_maps: val.len(),
        device: opts.device,
        machines: vec![crate::machine::describe()],
        settings: Some(t.clone()),
        ..Default::default()
    };
    let mut card = central_card(opts, &cfg, ds.class_names().to_vec(), [mw, mh], record);
    let mut kept = None;
    for epoch in 0..t.epochs {
        let started = Instant::now();
        let (loss, train_accuracy) = central_epoch(&mut cnn, &mut optim, opts, &cfg, &train, epoch, &ad, progress)?;
        let accuracy = central_accuracy(&cnn.valid(), &cfg, &val, &device);
        let stats = EpochStats {
            epoch: epoch + 1,
            phase: 1,
            loss,
            train_accuracy,
            validation_accuracy: accuracy,
            seconds: started.elapsed().as_secs_f64(),
            validation_by_robots: vec![],
        };
        progress.epoch(&stats);
        append_csv(&opts.out, &stats)?;
        let r = &mut card.training;
        r.epochs_done = epoch + 1;
        r.wall_seconds += stats.seconds;
        r.validation_accuracy = Some(accuracy);
        super::kept::keep_epoch(&opts.out, &card, Scored::of(&stats), &mut kept, t.keep, || {
            Net::Central(cnn.clone())
        })?;
    }
    Ok(super::kept::kept_card(&card, kept.as_ref()))
}

/// One epoch over the shuffled training maps; returns (loss, train accuracy %).
#[allow(clippy::too_many_arguments)]
fn central_epoch(
    cnn: &mut CentralCnn,
    optim: &mut ModuleOptimizer,
    opts: &TrainOptions,
    cfg: &CentralCnnConfig,
    train: &[(SensedMap, usize)],
    epoch: usize,
    ad: &Device,
    progress: &mut dyn TrainProgress,
) -> anyhow::Result<(f64, f64)> {
    let t = &opts.settings.training;
    let mut order: Vec<usize> = (0..train.len()).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(crate::mix_seed(t.seed, epoch as u64)));
    let batches = order.len().div_ceil(t.batch);
    let (mut loss_sum, mut correct, mut seen) = (0.0, 0usize, 0usize);
    for (k, chunk) in order.chunks(t.batch).enumerate() {
        if progress.stop() {
            return Err(TrainingStopped { epochs_done: epoch }.into());
        }
        let maps: Vec<&(SensedMap, usize)> = chunk.iter().map(|&i| &train[i]).collect();
        let x = training_batch(&maps, chunk, epoch, opts, cfg, ad);
        let labels: Vec<i64> = maps.iter().map(|m| m.1 as i64).collect();
        let targets = Tensor::<2, Int>::from_data(TensorData::new(labels, [maps.len(), 1]), ad);
        let logits = cnn.forward(x);
        let preds: Vec<f32> = logits.clone().detach().into_data().convert::<f32>().try_to_vec().expect("f32");
        correct += preds.chunks(cfg.classes).zip(&maps).filter(|(q, m)| argmax(q) == m.1).count();
        let loss = burn::tensor::activation::log_softmax(logits, 1).gather(1, targets).neg().mean();
        loss_sum += loss.clone().into_scalar::<f32>() as f64 * maps.len() as f64;
        seen += maps.len();
        let grads = GradientsParams::from_grads(loss.backward(), &*cnn);
        *cnn = optim.step(t.lr_at(epoch * batches + k, batches * t.epochs), cnn.clone(), grads);
        progress.batch(epoch, k + 1, batches, loss_sum / seen as f64, 100.0 * correct as f64 / seen as f64);
    }
    Ok((loss_sum / seen.max(1) as f64, 100.0 * correct as f64 / seen.max(1) as f64))
}

fn central_accuracy(cnn: &CentralCnn, cfg: &CentralCnnConfig, val: &[(SensedMap, usize)], device: &Device) -> f64 {
    let mut right = 0;
    for chunk in val.chunks(256) {
        let refs: Vec<&(SensedMap, usize)> = chunk.iter().collect();
        right += central_predict(cnn, cfg, &refs, device)
            .iter()
            .zip(chunk)
            .filter(|(p, m)| **p == m.1)
            .count();
    }
    100.0 * right as f64 / val.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::shifted;

    #[test]
    fn a_shift_moves_the_pixels_and_fills_with_zero() {
        // one 3×2 map: [1 2 3; 4 5 6]
        let px = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        assert_eq!(shifted(&px, &[(1, 0)], 1, 3, 2), vec![0.0, 1.0, 2.0, 0.0, 4.0, 5.0]);
        assert_eq!(shifted(&px, &[(0, -1)], 1, 3, 2), vec![4.0, 5.0, 6.0, 0.0, 0.0, 0.0]);
        assert_eq!(shifted(&px, &[(0, 0)], 1, 3, 2), px.to_vec());
    }
}
