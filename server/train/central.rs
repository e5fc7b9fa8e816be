//! Training of the centralized full-image CNN baseline (the paper's "VGG-19 w/ full image").

use std::io::Write;
use std::time::Instant;

use anyhow::bail;
use burn::optim::GradientsParams;
use burn::prelude::*;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use super::{EpochStats, TrainOptions, TrainProgress, adam};
use crate::brain::{CentralCnn, CentralCnnConfig, ModelCard, ModelKind, Net, TeamSettings, TrainingRecord, save_model};
use crate::mission::argmax;
use crate::world::{MapImage, SensedMap, Split, ViewSpec, load_maps_with, open_dataset};

/// The whole factor a map of width `w` is box-downsampled by for the central CNN: the map
/// itself up to 64 px wide, else at most 64 wide.
pub fn central_scale(w: usize) -> usize {
    w.div_ceil(64).max(1)
}

/// The input size of the central CNN for a `w × h` map.
pub fn central_input(w: usize, h: usize) -> (usize, usize) {
    let f = central_scale(w);
    (w / f, h / f)
}

/// `maps` must be at [`central_scale`] (a [`SensedMap`] of that scale).
fn batch_tensor(maps: &[&(SensedMap, usize)], cfg: &CentralCnnConfig, device: &Device) -> Tensor<4> {
    let mut data = Vec::with_capacity(maps.len() * cfg.channels * cfg.width * cfg.height);
    for (map, _) in maps {
        data.extend(map.image.to_chw(cfg.width, cfg.height));
    }
    Tensor::from_data(TensorData::new(data, [maps.len(), cfg.channels, cfg.height, cfg.width]), device)
}

/// Class predictions of the central CNN on maps at [`central_scale`].
pub fn central_predict(cnn: &CentralCnn, cfg: &CentralCnnConfig, maps: &[&(SensedMap, usize)], device: &Device) -> Vec<usize> {
    let logits = cnn.forward(batch_tensor(maps, cfg, device));
    let classes = cfg.classes;
    let v: Vec<f32> = logits.into_data().convert::<f32>().try_to_vec().expect("f32");
    v.chunks(classes).map(argmax).collect()
}

pub fn train_central(opts: &TrainOptions, progress: &mut dyn TrainProgress) -> anyhow::Result<ModelCard> {
    let ds = open_dataset(&opts.dataset, Split::Train, &crate::assets::assets_dir())?;
    let n_total = opts.limit.unwrap_or(ds.len()).min(ds.len());
    if n_total <= opts.validation {
        bail!("{n_total} training maps leave none for validation");
    }
    let (mw, mh) = ds.map_size();
    let reduce = |img: MapImage| SensedMap::at_scale(&img, central_scale(mw));
    let train = load_maps_with(ds.as_ref(), 0..n_total - opts.validation, &reduce)?;
    let val = load_maps_with(ds.as_ref(), n_total - opts.validation..n_total, &reduce)?;
    let (iw, ih) = central_input(mw, mh);
    let cfg = CentralCnnConfig::new(ds.channels(), iw, ih, ds.class_names().len());
    let device = Device::flex();
    device.seed(opts.seed);
    let ad = device.clone().autodiff();
    let mut cnn = cfg.init(&ad);
    let mut optim = adam(5.0);
    std::fs::create_dir_all(&opts.out)?;
    std::fs::write(
        opts.out.join("training.csv"),
        "epoch,phase,loss,train_accuracy,validation_accuracy,seconds\n",
    )?;
    let mut record = TrainingRecord {
        command: opts.command.clone(),
        seed: opts.seed,
        epochs: opts.epochs,
        batch: opts.batch,
        lr: opts.lr,
        train_maps: train.len(),
        validation_maps: val.len(),
        ..Default::default()
    };
    let mut card = ModelCard {
        kind: ModelKind::Central,
        dataset: opts.dataset.to_string(),
        classes: ds.class_names().to_vec(),
        brain: None,
        central: Some(cfg.clone()),
        team: TeamSettings {
            robots: 1,
            delta: 0,
            horizon: 1,
            view: ViewSpec {
                size: mw.min(mh),
                encoder_size: iw,
            },
            range: 0.0,
            speed: 0.0,
            map_size: [mw, mh],
        },
        training: record.clone(),
    };
    for epoch in 0..opts.epochs {
        let started = Instant::now();
        let mut order: Vec<usize> = (0..train.len()).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(crate::mix_seed(opts.seed, epoch as u64)));
        let batches = order.len().div_ceil(opts.batch);
        let (mut loss_sum, mut correct, mut seen) = (0.0, 0usize, 0usize);
        for (k, chunk) in order.chunks(opts.batch).enumerate() {
            let maps: Vec<&(SensedMap, usize)> = chunk.iter().map(|&i| &train[i]).collect();
            let x = batch_tensor(&maps, &cfg, &ad);
            let labels: Vec<i64> = maps.iter().map(|m| m.1 as i64).collect();
            let targets = Tensor::<2, Int>::from_data(TensorData::new(labels, [maps.len(), 1]), &ad);
            let logits = cnn.forward(x);
            let preds: Vec<f32> = logits.clone().detach().into_data().convert::<f32>().try_to_vec().expect("f32");
            correct += preds.chunks(cfg.classes).zip(&maps).filter(|(q, m)| argmax(q) == m.1).count();
            let loss = burn::tensor::activation::log_softmax(logits, 1).gather(1, targets).neg().mean();
            loss_sum += loss.clone().into_scalar::<f32>() as f64 * maps.len() as f64;
            seen += maps.len();
            let grads = GradientsParams::from_grads(loss.backward(), &cnn);
            cnn = optim.step(opts.lr, cnn, grads);
            progress.batch(epoch, k + 1, batches, loss_sum / seen as f64, 100.0 * correct as f64 / seen as f64);
        }
        let valid = cnn.valid();
        let mut vc = 0;
        for chunk in val.chunks(256) {
            let refs: Vec<&(SensedMap, usize)> = chunk.iter().collect();
            vc += central_predict(&valid, &cfg, &refs, &device)
                .iter()
                .zip(chunk)
                .filter(|(p, m)| **p == m.1)
                .count();
        }
        let stats = EpochStats {
            epoch: epoch + 1,
            phase: 1,
            loss: loss_sum / seen.max(1) as f64,
            train_accuracy: 100.0 * correct as f64 / seen.max(1) as f64,
            validation_accuracy: 100.0 * vc as f64 / val.len() as f64,
            seconds: started.elapsed().as_secs_f64(),
        };
        progress.epoch(&stats);
        let mut csv = std::fs::OpenOptions::new().append(true).open(opts.out.join("training.csv"))?;
        writeln!(
            csv,
            "{},1,{:.5},{:.3},{:.3},{:.1}",
            stats.epoch, stats.loss, stats.train_accuracy, stats.validation_accuracy, stats.seconds
        )?;
        record.epochs_done = epoch + 1;
        record.wall_seconds += stats.seconds;
        record.validation_accuracy = Some(stats.validation_accuracy);
        card.training = record.clone();
        save_model(&opts.out, &card, &Net::Central(cnn.clone()))?;
    }
    Ok(card)
}
