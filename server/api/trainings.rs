//! `/api/trainings`: `mapswarm train` as a job. A request is validated into a
//! [`TrainingSpec`] (every setting checked, its robot-steps against the job-size budget,
//! its model name free) before anything is stored; the job runs on the training pool, its
//! progress (a line per few batches and one per epoch) streams over SSE, it can be
//! cancelled, and one the server stopped resumes from its last checkpoint when the server
//! starts again. When it finishes, its model is served at once (`/api/models`).

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::Response;
use axum::response::sse::{KeepAlive, Sse};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::common::{
    Accepted, Cancelled, ListQuery, MAX_SEED, cancel_job, checked_id, checked_name, delete_job, in_range, job_progress, job_row,
    json_bytes, new_id, queue_job_as,
};
use super::error::{ApiError, ApiResult, ErrorBody};
use super::extract::{ApiJson, ApiPath, ApiQuery};
use super::feed::job_events;
use super::state::AppState;
use crate::brain::{FusionKind, KeptEpoch};
use crate::jobs::{JobKind, JobStatus, TrainingSpec};
use crate::store::JobRow;
use crate::train::{TrainingConfig, TrainingSettings};
use crate::world::{DatasetSpec, Split};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(start_training, list_trainings))
        .routes(routes!(get_training, delete_training))
        .routes(routes!(cancel_training))
        .routes(routes!(training_events))
}

#[derive(Deserialize, Serialize, ToSchema, Clone, Copy)]
#[serde(rename_all = "kebab-case")]
pub enum FusionChoice {
    Star,
    Complete,
    GnnMean,
    Attention,
}

impl From<FusionChoice> for FusionKind {
    fn from(choice: FusionChoice) -> Self {
        match choice {
            FusionChoice::Star => FusionKind::Star,
            FusionChoice::Complete => FusionKind::Complete,
            FusionChoice::GnnMean => FusionKind::GnnMean,
            FusionChoice::Attention => FusionKind::Attention,
        }
    }
}

/// Which epoch the trained model holds (`mapswarm train --keep`).
#[derive(Deserialize, Serialize, ToSchema, Clone, Copy)]
#[serde(rename_all = "kebab-case")]
pub enum KeepChoice {
    /// The last epoch run.
    Last,
    /// The epoch with the best accuracy on the validation maps.
    Best,
}

impl From<KeepChoice> for KeptEpoch {
    fn from(choice: KeepChoice) -> Self {
        match choice {
            KeepChoice::Last => KeptEpoch::Last,
            KeepChoice::Best => KeptEpoch::Best,
        }
    }
}

/// Train a model. Every field is optional; the defaults are `mapswarm train`'s, with the
/// view, range and speed scaled to the dataset's map size as MNIST's are to 28 px.
#[derive(Deserialize, ToSchema, Default)]
#[serde(deny_unknown_fields)]
pub struct TrainingRequest {
    /// Dataset, built-in or uploaded (default `mnist`).
    #[schema(pattern = "^[a-z0-9][a-z0-9-]{0,47}$", max_length = 48)]
    pub dataset: Option<String>,
    /// Name of the model it makes (default `<dataset>-<job id>`); must be free.
    #[schema(pattern = "^[a-z0-9][a-z0-9-]{0,47}$", max_length = 48)]
    pub name: Option<String>,
    /// Train the centralized full-image CNN instead of a team.
    pub central: Option<bool>,
    pub fusion: Option<FusionChoice>,
    #[schema(minimum = 1, maximum = 100)]
    pub robots: Option<usize>,
    #[schema(minimum = 1, maximum = 8)]
    pub delta: Option<usize>,
    #[schema(minimum = 1, maximum = 200)]
    pub horizon: Option<usize>,
    /// View side in map pixels.
    #[schema(minimum = 1, maximum = 1024)]
    pub obs: Option<usize>,
    #[schema(minimum = 1, maximum = 1000)]
    pub epochs: Option<usize>,
    /// Epochs without communication first (at most `epochs`).
    #[schema(minimum = 0, maximum = 1000)]
    pub phase1: Option<usize>,
    #[schema(minimum = 1, maximum = 1024)]
    pub batch: Option<usize>,
    /// In (0, 1].
    pub lr: Option<f64>,
    /// Last step's learning rate (cosine from `lr`), in (0, 1].
    pub lr_final: Option<f64>,
    #[schema(minimum = 0, maximum = 9007199254740991_u64)]
    pub seed: Option<u64>,
    /// Team sizes phase 2 draws from, each 1..=100.
    #[schema(min_items = 1, max_items = 20)]
    pub team_sizes: Option<Vec<usize>>,
    /// Train on the first `limit` maps of the training split only.
    #[schema(minimum = 2, maximum = 10000000)]
    pub limit: Option<usize>,
    /// Maps held out at the end of the training split (default a tenth, at most 5000).
    #[schema(minimum = 1, maximum = 100000)]
    pub validation: Option<usize>,
    /// Which epoch the model holds (default `last`).
    pub keep: Option<KeepChoice>,
    /// Share of the final step's cross-entropy in the classification loss, in [0, 1]
    /// (default 0.5; `mapswarm train --final-belief-weight`).
    pub final_belief_weight: Option<f32>,
    /// Decay of a moving average of the weights over steps, in (0, 1): validation scores the
    /// average and the model holds it (default off; team models; `mapswarm train --weight-average`).
    pub weight_average: Option<f64>,
}

/// `lr`-like: in (0, 1].
fn rate(field: &str, v: Option<f64>, default: f64) -> ApiResult<f64> {
    match v {
        None => Ok(default),
        Some(x) if x.is_finite() && x > 0.0 && x <= 1.0 => Ok(x),
        Some(x) => Err(ApiError::field(field, format!("{x} must be above 0 and at most 1"))),
    }
}

/// `final_belief_weight`: in [0, 1].
fn final_belief_weight(v: Option<f32>) -> ApiResult<Option<f32>> {
    match v {
        Some(w) if !TrainingConfig::is_final_belief_weight(w) => {
            Err(ApiError::field("final_belief_weight", format!("{w} must lie in [0, 1]")))
        }
        v => Ok(v),
    }
}

/// `weight_average`: a decay in (0, 1), for team models only.
fn weight_average(v: Option<f64>, central: bool) -> ApiResult<Option<f64>> {
    match v {
        Some(_) if central => Err(ApiError::field("weight_average", "the central CNN keeps its own weights")),
        Some(d) if !TrainingConfig::is_weight_average_decay(d) => {
            Err(ApiError::field("weight_average", format!("{d} must lie strictly between 0 and 1")))
        }
        v => Ok(v),
    }
}

/// The dataset's train split size and map side, checked.
fn training_maps(s: &AppState, dataset: &str, r: &TrainingRequest) -> ApiResult<(usize, usize, [usize; 2])> {
    let ds = s.dataset(dataset, Split::Train).map_err(|e| ApiError::field("dataset", e))?;
    let (w, h) = ds.map_size();
    let maps = in_range("limit", r.limit, ds.len(), 2, 10_000_000)?.min(ds.len());
    let validation = in_range("validation", r.validation, (maps / 10).clamp(1, 5000), 1, 100_000)?;
    if validation >= maps {
        return Err(ApiError::field(
            "validation",
            format!("{validation} held out leaves none of {maps} maps to train on"),
        ));
    }
    Ok((maps, validation, [w, h]))
}

/// Checks a request into a spec; `id` names the model when the request does not.
pub fn validate_training(s: &AppState, r: &TrainingRequest, id: &str) -> ApiResult<TrainingSpec> {
    let dataset = r.dataset.clone().unwrap_or_else(|| "mnist".into());
    let (maps, validation, [w, h]) = training_maps(s, &dataset, r)?;
    let central = r.central.unwrap_or(false);
    let robots = in_range("robots", r.robots, if central { 1 } else { 5 }, 1, 100)?;
    let delta = in_range("delta", r.delta, 4, 1, 8)?;
    let horizon = in_range("horizon", r.horizon, 12, 1, 200)?;
    let side = w.min(h);
    // MNIST's 4 px view of 28, 10 px range and 6 px speed, at this map's scale.
    let obs = in_range("obs", r.obs, (side / 7).max(1), 1, side)?;
    let epochs = in_range("epochs", r.epochs, 6, 1, 1000)?;
    let phase1 = in_range("phase1", r.phase1, epochs / 2, 0, epochs)?;
    let batch = in_range("batch", r.batch, 64, 1, 1024)?;
    let seed = in_range("seed", r.seed, 0, 0, MAX_SEED)?;
    // Absent: the default mix; given: 1 to 20 sizes (an empty list would silently mean the
    // default, which is not what it says).
    let team_sizes = r.team_sizes.clone().unwrap_or_default();
    if r.team_sizes.as_ref().is_some_and(|t| t.is_empty()) || team_sizes.len() > 20 || team_sizes.iter().any(|&n| n == 0 || n > 100) {
        return Err(ApiError::field("team_sizes", "1 to 20 sizes, each 1..=100"));
    }
    let mut training = TrainingConfig::new()
        .with_epochs(epochs)
        .with_phase1_epochs(phase1)
        .with_batch(batch)
        .with_lr(rate("lr", r.lr, 3e-3)?)
        .with_lr_final(r.lr_final.map(|x| rate("lr_final", Some(x), x)).transpose()?)
        .with_seed(seed)
        .with_team_sizes(team_sizes.clone())
        .with_augment_shift(if central { 2 } else { 0 })
        .with_keep(r.keep.map_or(KeptEpoch::Last, KeptEpoch::from))
        .with_weight_average(weight_average(r.weight_average, central)?);
    if let Some(w) = final_belief_weight(r.final_belief_weight)? {
        training.final_belief_weight = w;
    }
    let widest = team_sizes.iter().copied().max().unwrap_or(robots).max(robots) as u64;
    let robot_steps = if central {
        (epochs * maps) as u64
    } else {
        epochs as u64 * maps as u64 * widest * horizon as u64
    };
    super::state::check_job_size(&s.limits, "epochs", robot_steps)?;
    let name = match &r.name {
        Some(n) => checked_name("name", n)?.to_string(),
        None => format!("{dataset}-{id}"),
    };
    if s.model(&name).is_some() || s.store.training_makes(&name)? {
        return Err(ApiError::Conflict(format!("a model '{name}' exists or is being trained")));
    }
    // every world setting is set below, at this map's scale
    let mut settings = TrainingSettings::new(&DatasetSpec::Mnist, robots);
    settings.central = central;
    settings.fusion = r.fusion.map_or(FusionKind::Star, FusionKind::from);
    settings.delta = delta;
    settings.horizon = horizon;
    settings.obs = obs;
    settings.encoder_size = obs.min(16);
    settings.range = side as f32 * 10.0 / 28.0;
    settings.speed = side as f32 * 6.0 / 28.0;
    settings.goal_grid = [7, 7];
    settings.training = training;
    settings.validation = validation;
    settings.limit = r.limit;
    Ok(TrainingSpec {
        name,
        dataset,
        settings,
        robot_steps,
    })
}

#[utoipa::path(post, path = "/api/trainings", tag = "trainings", request_body = TrainingRequest,
    responses(
        (status = 202, body = Accepted),
        (status = 400, body = ErrorBody),
        (status = 401, body = ErrorBody),
        (status = 409, description = "the model name is taken", body = ErrorBody),
        (status = 415, body = ErrorBody),
        (status = 422, description = "a field is out of range, or the run is over the job-size budget", body = ErrorBody),
        (status = 429, description = "the training queue is full", body = ErrorBody)))]
pub async fn start_training(
    State(s): State<AppState>,
    ApiJson(req): ApiJson<TrainingRequest>,
) -> ApiResult<(StatusCode, axum::Json<Accepted>)> {
    let accepted = s
        .blocking(move |s| {
            // The id is drawn first so that a default model name can carry it.
            let id = new_id(JobKind::Training.id_prefix());
            let spec = validate_training(s, &req, &id)?;
            let request = serde_json::to_value(&spec).map_err(anyhow::Error::from)?;
            queue_job_as(s, id, JobKind::Training, &request, &[])
        })
        .await?;
    Ok((StatusCode::ACCEPTED, axum::Json(accepted)))
}

/// A training as the API shows it.
#[derive(Serialize, ToSchema)]
pub struct TrainingView {
    pub id: String,
    pub status: JobStatus,
    pub error: Option<String>,
    /// 0..1 over all epochs.
    pub progress: f64,
    /// Progress lines so far (the event stream has as many `progress` events).
    pub events: usize,
    #[schema(value_type = Object)]
    pub spec: serde_json::Value,
    /// When done: the model's name, its validation accuracy, epochs and wall time.
    #[schema(value_type = Option<Object>)]
    pub result: Option<serde_json::Value>,
    pub events_url: String,
    pub created: f64,
    pub updated: f64,
}

fn training_view(s: &AppState, row: JobRow) -> TrainingView {
    let live = s.live_job(&row.id).filter(|_| !row.status.is_finished());
    let id = row.id.clone();
    let progress = job_progress(&row, live.as_deref());
    TrainingView {
        events_url: format!("/api/trainings/{id}/events"),
        id,
        status: row.status,
        error: row.error,
        progress,
        events: live.as_ref().map(|l| l.steps()).unwrap_or(row.steps.max(0) as usize),
        spec: row.request,
        result: row.result,
        created: row.created,
        updated: row.updated,
    }
}

#[utoipa::path(get, path = "/api/trainings", tag = "trainings", params(ListQuery),
    responses(
        (status = 200, body = [TrainingView]),
        (status = 400, body = ErrorBody),
        (status = 401, body = ErrorBody),
        (status = 422, body = ErrorBody)))]
pub async fn list_trainings(State(s): State<AppState>, ApiQuery(q): ApiQuery<ListQuery>) -> ApiResult<Response> {
    let limit = q.limit()?;
    s.blocking(move |s| {
        let rows = s.store.jobs(JobKind::Training, limit)?;
        json_bytes(&rows.into_iter().map(|r| training_view(s, r)).collect::<Vec<_>>())
    })
    .await
}

#[utoipa::path(get, path = "/api/trainings/{id}", tag = "trainings", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$")),
    responses((status = 200, body = TrainingView), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn get_training(State(s): State<AppState>, ApiPath(id): ApiPath<String>) -> ApiResult<axum::Json<TrainingView>> {
    s.blocking(move |s| Ok(axum::Json(training_view(s, job_row(s, &id, JobKind::Training)?))))
        .await
}

#[utoipa::path(delete, path = "/api/trainings/{id}", tag = "trainings", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$")),
    responses(
        (status = 204, description = "deleted with its progress log and checkpoint (not the model it made)"),
        (status = 401, body = ErrorBody),
        (status = 404, body = ErrorBody),
        (status = 409, description = "still queued or running: cancel it first", body = ErrorBody)))]
pub async fn delete_training(State(s): State<AppState>, ApiPath(id): ApiPath<String>) -> ApiResult<StatusCode> {
    s.blocking(move |s| {
        delete_job(s, &id, JobKind::Training)?;
        let _ = std::fs::remove_dir_all(s.store.training_dir(checked_id(&id)?));
        Ok(())
    })
    .await?;
    Ok(StatusCode::NO_CONTENT)
}

#[utoipa::path(post, path = "/api/trainings/{id}/cancel", tag = "trainings", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$")),
    responses((status = 200, body = Cancelled), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn cancel_training(State(s): State<AppState>, ApiPath(id): ApiPath<String>) -> ApiResult<axum::Json<Cancelled>> {
    s.blocking(move |s| Ok(axum::Json(cancel_job(s, &id, JobKind::Training)?))).await
}

/// One Server-Sent Event of a training: `progress` (data: `{"kind":"batch", epoch, batch,
/// batches, loss, train_accuracy}` every few batches, `{"kind":"epoch", epoch, phase, loss,
/// train_accuracy, validation_accuracy, seconds, validation_by_robots}` after each epoch)
/// or, last, `end` (data: `{status, error, result}`).
#[derive(Serialize, ToSchema)]
pub struct TrainingEvent {
    pub event: String,
    /// JSON text.
    pub data: String,
}

#[utoipa::path(get, path = "/api/trainings/{id}/events", tag = "trainings", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$")),
    responses(
        (status = 200, content_type = "text/event-stream", body = TrainingEvent, description = "`progress` events from the start, then one `end` event"),
        (status = 401, body = ErrorBody),
        (status = 404, body = ErrorBody),
        (status = 410, description = "the progress lines were evicted", body = ErrorBody)))]
pub async fn training_events(
    State(s): State<AppState>,
    ApiPath(id): ApiPath<String>,
) -> ApiResult<Sse<impl futures::Stream<Item = Result<axum::response::sse::Event, std::convert::Infallible>>>> {
    let feed = s.blocking(move |s| job_events(s, &id, JobKind::Training, "progress")).await?;
    Ok(Sse::new(feed).keep_alive(KeepAlive::default()))
}
