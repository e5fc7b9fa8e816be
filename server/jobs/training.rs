//! A training job: the project's own `train` (team or central) on the job's
//! [`TrainingSpec`], writing into `trainings/<id>/` with a checkpoint per epoch that is
//! also put in the store, so a training whose process is lost resumes from it wherever it
//! is claimed next. Its progress goes to the job's step rows (a line every few batches and
//! one per epoch), which the event stream reads; a cancel or a shutdown stops it before the
//! next batch. When it finishes, its model folder moves to `models/<name>/` with
//! `config.json`, `model.bpk`, `training.csv` and `validation.json`, and the server serves
//! it from then on (with a shared store, every node does).

use anyhow::Context;
use serde_json::json;

use std::sync::atomic::{AtomicBool, Ordering};

use super::EngineInner;
use super::{CancelReason, LiveJob, TrainingSpec};
use crate::brain::{ModelCard, load_model, save_card};
use crate::store::Claimed;
use crate::train::{EpochStats, TrainOptions, TrainProgress, train};

/// Progress lines an epoch writes at most, besides its own line.
const BATCH_LINES_PER_EPOCH: usize = 50;

/// Where a training's progress lines go: the job's step rows.
pub type LineSink<'a> = dyn FnMut(&str) -> anyhow::Result<()> + 'a;

/// What a training does after each epoch's checkpoint, given (epochs done, lines written).
pub type OnCheckpoint<'a> = dyn FnMut(usize, usize) -> anyhow::Result<()> + 'a;

/// The service's [`TrainProgress`]: lines to the sink, progress and cancel on the live job.
struct JobProgress<'a> {
    live: &'a LiveJob,
    sink: &'a mut LineSink<'a>,
    on_checkpoint: &'a mut OnCheckpoint<'a>,
    epochs: usize,
    lines: usize,
    error: Option<anyhow::Error>,
}

impl JobProgress<'_> {
    fn line(&mut self, value: serde_json::Value) {
        match (self.sink)(&value.to_string()) {
            Ok(()) => {
                self.lines += 1;
                self.live.step_written();
            }
            Err(e) => {
                self.error.get_or_insert(e);
            }
        }
    }
}

impl TrainProgress for JobProgress<'_> {
    fn batch(&mut self, epoch: usize, done: usize, total: usize, loss: f64, accuracy: f64) {
        self.live
            .set_progress((epoch as f64 + done as f64 / total.max(1) as f64) / self.epochs.max(1) as f64);
        let every = total.div_ceil(BATCH_LINES_PER_EPOCH).max(1);
        if done.is_multiple_of(every) || done == total {
            self.line(
                json!({"kind": "batch", "epoch": epoch + 1, "batch": done, "batches": total, "loss": loss, "train_accuracy": accuracy}),
            );
        }
    }

    fn epoch(&mut self, stats: &EpochStats) {
        let mut v = serde_json::to_value(stats).unwrap_or_default();
        v["kind"] = json!("epoch");
        self.line(v);
    }

    fn checkpointed(&mut self, epochs_done: usize) {
        if let Err(e) = (self.on_checkpoint)(epochs_done, self.lines) {
            self.error.get_or_insert(e.context("keeping the checkpoint"));
        }
    }

    fn stop(&mut self) -> bool {
        self.live.cancelled() || self.error.is_some()
    }
}

fn train_options(state: &EngineInner, id: &str, spec: &TrainingSpec) -> anyhow::Result<TrainOptions> {
    let out = state.store.training_dir(id);
    state.sync_dataset(&spec.dataset)?;
    Ok(TrainOptions {
        dataset: state.dataset_spec(&spec.dataset)?,
        resume: out.join("checkpoint").join("model.bpk").is_file(),
        until_epoch: None,
        time_limit_s: None,
        stop_at_validation: None,
        out,
        settings: spec.settings.clone(),
        shards: 1,
        device: state.training_device,
        command: format!("POST /api/trainings {}", serde_json::to_string(spec)?),
    })
}

/// A training run: `train` on the job's settings into its training
/// folder, `lines` progress lines already written.
pub fn train_with<'a>(
    state: &EngineInner,
    id: &str,
    spec: &TrainingSpec,
    live: &'a LiveJob,
    lines: usize,
    sink: &'a mut LineSink<'a>,
    on_checkpoint: &'a mut OnCheckpoint<'a>,
) -> anyhow::Result<ModelCard> {
    let opts = train_options(state, id, spec)?;
    std::fs::create_dir_all(&opts.out)?;
    live.set_steps(lines);
    let mut progress = JobProgress {
        live,
        sink,
        on_checkpoint,
        epochs: spec.settings.training.epochs,
        lines,
        error: None,
    };
    let card = train(&opts, &mut progress);
    if let Some(e) = progress.error {
        return Err(e.context("writing the training's progress"));
    }
    card
}

/// A claimed training: its folder restored from the store's last checkpoint (if a lost
/// process got that far), progress lines as the job's step rows, and
/// each epoch's checkpoint put back in the store, so that a worker lost at any point
/// costs at most one epoch.
pub fn train_claimed(state: &EngineInner, claimed: &Claimed, live: &LiveJob, lost: &AtomicBool) -> anyhow::Result<serde_json::Value> {
    let id = claimed.id.as_str();
    let spec: TrainingSpec = serde_json::from_value(claimed.request.clone()).context("the training's request")?;
    let out = state.store.training_dir(id);
    let _ = std::fs::remove_dir_all(&out);
    let lines = match state.store.checkpoint(id)? {
        Some((epochs, lines, files)) => {
            state
                .artifacts
                .materialise(&*state.store, &files, &out)
                .context("restoring the checkpoint")?;
            tracing::info!(training = id, epochs, "resuming from the store's checkpoint");
            lines
        }
        None => 0,
    };
    // Lines written after the checkpoint are written again by the resumed run.
    state.store.truncate_steps(id, lines)?;
    let mut t = lines;
    let mut to_rows = |line: &str| -> anyhow::Result<()> {
        if state.is_stopping() || lost.load(Ordering::SeqCst) {
            live.cancel(CancelReason::Shutdown);
        }
        state.store.add_step(id, t, line)?;
        t += 1;
        Ok(())
    };
    let mut keep = |epochs: usize, lines: usize| -> anyhow::Result<()> {
        let files = super::artifacts::publish_dir(&*state.store, &out, &[], state.store_chunk_bytes)?;
        Ok(state.store.set_checkpoint(id, epochs, lines, &files)?)
    };
    let card = train_with(state, id, &spec, live, lines, &mut to_rows, &mut keep)?;
    install_model(state, id, &spec, card)
}

/// Moves the finished model to `models/<name>/` (without its checkpoint), writes its
/// validation report, and serves it.
pub fn install_model(state: &EngineInner, id: &str, spec: &TrainingSpec, mut card: ModelCard) -> anyhow::Result<serde_json::Value> {
    let out = state.store.training_dir(id);
    let dest = state.store.trained_models_dir().join(&spec.name);
    anyhow::ensure!(
        !dest.exists() && state.model(&spec.name).is_none(),
        "a model '{}' appeared meanwhile",
        spec.name
    );
    card.dataset = spec.dataset.clone();
    save_card(&out, &card)?;
    let csv = std::fs::read_to_string(out.join("training.csv")).unwrap_or_default();
    let report = json!({
        "model": spec.name,
        "dataset": spec.dataset,
        "validation_maps": card.training.validation_maps,
        "validation_accuracy": card.training.validation_accuracy,
        "validation_by_robots": card.training.validation_by_robots,
        "epochs": card.training.epochs_done,
        "kept_epoch": card.training.kept_epoch,
        "seed": card.training.seed,
        "curve": csv.lines().skip(1).collect::<Vec<_>>(),
    });
    std::fs::write(out.join("validation.json"), serde_json::to_vec_pretty(&report)?)?;
    if state.store.is_shared() {
        // Every node lists and flies it from now on (`artifacts::sync_models`).
        anyhow::ensure!(
            super::artifacts::publish_model(state, &spec.name, &out)?,
            "a model '{}' appeared meanwhile",
            spec.name
        );
    }
    let _ = state.store.drop_checkpoint(id);
    let _ = std::fs::remove_dir_all(out.join("checkpoint"));
    std::fs::rename(&out, &dest).with_context(|| format!("moving the model to {}", dest.display()))?;
    let model = load_model(&dest, &state.device).context("loading the trained model")?;
    state.add_model(model);
    Ok(json!({
        "model": spec.name,
        "validation_accuracy": card.training.validation_accuracy,
        "epochs": card.training.epochs_done,
        "kept_epoch": card.training.kept_epoch,
        "wall_seconds": card.training.wall_seconds,
        "machines": card.training.machines,
        "model_url": "/api/models",
    }))
}
