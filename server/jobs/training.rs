//! A training job on the worker pool: the project's own `train` (team or central) on the
//! job's [`TrainingSpec`], writing into `trainings/<id>/` with a checkpoint per epoch. Its
//! progress goes to the job's step file (a line every few batches and one per epoch), which
//! the event stream reads; a cancel or a shutdown stops it before the next batch. When it
//! finishes, its model folder moves to `models/<name>/` with `config.json`, `model.bpk`,
//! `training.csv` and `validation.json`, and the server serves it from then on.

use std::io::Write;

use anyhow::Context;
use serde_json::json;

use std::sync::atomic::{AtomicBool, Ordering};

use super::EngineInner;
use super::{CancelReason, Job, LiveJob, TrainingSpec};
use crate::brain::{ModelCard, load_model, save_card};
use crate::store::{Claimed, PgBackend};
use crate::train::{EpochStats, TrainOptions, TrainProgress, train};

/// Progress lines an epoch writes at most, besides its own line.
const BATCH_LINES_PER_EPOCH: usize = 50;

/// Where a training's progress lines go: the step file, or the shared store's rows.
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

/// A training of this node's queue: progress lines appended to its step file, resumed from
/// the checkpoint in its training folder.
pub fn run_training(state: &EngineInner, id: &str, spec: &TrainingSpec, live: &LiveJob) -> anyhow::Result<serde_json::Value> {
    let steps_path = state.store.steps_path(id);
    let done = match super::whole_lines(&steps_path) {
        Ok(text) => text.iter().filter(|&&b| b == b'\n').count(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => 0,
        Err(e) => return Err(e.into()),
    };
    let file = std::fs::OpenOptions::new().create(true).append(true).open(&steps_path)?;
    let mut file = std::io::BufWriter::new(file);
    let mut to_file = |line: &str| -> anyhow::Result<()> {
        writeln!(file, "{line}")?;
        Ok(file.flush()?)
    };
    let card = train_with(state, id, spec, live, done, &mut to_file, &mut |_, _| Ok(()))?;
    install_model(state, id, spec, card)
}

/// The one training run of both engines: `train` on the job's settings into its training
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

/// A training claimed from the shared store: its folder restored from the store's last
/// checkpoint (if another worker got that far), progress lines as the job's step rows, and
/// each epoch's checkpoint put back in the store, so that a worker lost at any point
/// costs at most one epoch.
pub fn train_claimed(
    state: &EngineInner,
    pg: &PgBackend,
    claimed: &Claimed,
    live: &LiveJob,
    lost: &AtomicBool,
) -> anyhow::Result<serde_json::Value> {
    let id = claimed.id.as_str();
    let spec: TrainingSpec = serde_json::from_value(claimed.request.clone()).context("the training's request")?;
    let out = state.store.training_dir(id);
    let _ = std::fs::remove_dir_all(&out);
    let lines = match pg.checkpoint(id)? {
        Some((epochs, lines, files)) => {
            state.artifacts.materialise(pg, &files, &out).context("restoring the checkpoint")?;
            tracing::info!(training = id, epochs, "resuming from the store's checkpoint");
            lines
        }
        None => 0,
    };
    // Lines written after the checkpoint are written again by the resumed run.
    pg.truncate_steps(id, lines)?;
    let mut t = lines;
    let mut to_rows = |line: &str| -> anyhow::Result<()> {
        if state.is_stopping() || lost.load(Ordering::SeqCst) {
            live.cancel(CancelReason::Shutdown);
        }
        pg.add_step(id, t, line)?;
        t += 1;
        Ok(())
    };
    let mut keep = |epochs: usize, lines: usize| -> anyhow::Result<()> {
        let files = super::artifacts::publish_dir(pg, &out, &[], state.store_chunk_bytes)?;
        Ok(pg.set_checkpoint(id, epochs, lines, &files)?)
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
        "seed": card.training.seed,
        "curve": csv.lines().skip(1).collect::<Vec<_>>(),
    });
    std::fs::write(out.join("validation.json"), serde_json::to_vec_pretty(&report)?)?;
    if let Some(pg) = state.store.shared() {
        // Every node lists and flies it from now on (`artifacts::sync_models`).
        anyhow::ensure!(
            super::artifacts::publish_model(state, pg, &spec.name, &out)?,
            "a model '{}' appeared meanwhile",
            spec.name
        );
        let _ = pg.drop_checkpoint(id);
    }
    let _ = std::fs::remove_dir_all(out.join("checkpoint"));
    std::fs::rename(&out, &dest).with_context(|| format!("moving the model to {}", dest.display()))?;
    let model = load_model(&dest, &state.device).context("loading the trained model")?;
    state.add_model(model);
    Ok(json!({
        "model": spec.name,
        "validation_accuracy": card.training.validation_accuracy,
        "epochs": card.training.epochs_done,
        "wall_seconds": card.training.wall_seconds,
        "model_url": "/api/models",
    }))
}

/// Queues again the trainings the last process stopped, to resume from their checkpoints.
pub fn resume_interrupted(state: &EngineInner) {
    let rows = match state.store.requeue_interrupted_trainings() {
        Ok(rows) => rows,
        Err(e) => {
            tracing::error!("cannot list interrupted trainings: {e}");
            return;
        }
    };
    for row in rows {
        let spec: TrainingSpec = match serde_json::from_value(row.request) {
            Ok(spec) => spec,
            Err(e) => {
                let _ = state.store.finish(
                    &row.id,
                    super::JobStatus::Failed,
                    None,
                    Some(&format!("unreadable request: {e}")),
                    0,
                );
                continue;
            }
        };
        state.insert_live(&row.id);
        let job = Job::Training {
            id: row.id.clone(),
            spec: Box::new(spec),
        };
        if state.enqueue(job).is_err() {
            state.remove_live(&row.id);
            let _ = state
                .store
                .finish(&row.id, super::JobStatus::Failed, None, Some(super::INTERRUPTED), 0);
        } else {
            tracing::info!(
                training = row.id,
                "interrupted training queued again: it resumes from its checkpoint"
            );
        }
    }
}
