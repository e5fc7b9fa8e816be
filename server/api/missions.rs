//! `/api/missions`: start one (validated into a [`MissionSpec`] before anything is
//! stored), list, read, cancel and delete them, their live or replayed step stream (SSE,
//! read from the step rows in both cases, so a replay is the live stream byte for byte),
//! their map and their Rerun recording.

use std::convert::Infallible;
use std::sync::Arc;

use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use futures::Stream;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::common::{
    Accepted, Cancelled, ListQuery, MAX_SEED, cancel_job, check_maps_fit, checked_id, delete_job, find_model, in_range, job_progress,
    job_row, json_bytes, png, positive, queue_job,
};
use super::error::{ApiError, ApiResult, ErrorBody};
use super::extract::{ApiJson, ApiPath, ApiQuery};
use super::feed::job_events;
use super::params::{PolicyName, SplitName};
use super::state::AppState;
use crate::brain::{LoadedModel, ModelKind};
use crate::jobs::mission_map;
use crate::jobs::{JobKind, JobStatus, MissionSpec};
use crate::mission::{Comm, MissionSettings, Policy, Removal};
use crate::store::JobRow;
use crate::world::{Links, Split};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(start_mission, list_missions))
        .routes(routes!(get_mission, delete_mission))
        .routes(routes!(cancel_mission))
        .routes(routes!(mission_events))
        .routes(routes!(mission_recording))
        .routes(routes!(mission_map_png))
}

/// `count` robots, chosen at random, leave at the start of step `step`.
#[derive(Deserialize, ToSchema, Clone, Copy)]
#[serde(deny_unknown_fields)]
pub struct RemovalRequest {
    #[schema(minimum = 0, maximum = 999)]
    pub step: usize,
    #[schema(minimum = 1, maximum = 1000)]
    pub count: usize,
}

/// Start a mission. Every field is optional: the map defaults to one drawn from `seed`,
/// everything else to the model's training settings.
#[derive(Deserialize, ToSchema, Default)]
#[serde(deny_unknown_fields)]
pub struct MissionRequest {
    /// Model name (default `mnist-star4`, else the first team model).
    #[schema(min_length = 1, max_length = 200)]
    pub model: Option<String>,
    /// Dataset (default: the model's).
    #[schema(pattern = "^[a-z0-9][a-z0-9-]{0,47}$", max_length = 48)]
    pub dataset: Option<String>,
    /// Default `test`.
    pub split: Option<SplitName>,
    /// Map index in the split (below its size); with neither `index` nor `map_id`, one is drawn from `seed`.
    #[schema(minimum = 0, maximum = 1000000000)]
    pub index: Option<usize>,
    /// An uploaded map (`POST /api/maps`); not with `index`.
    #[schema(pattern = "^[a-z0-9-]{1,64}$")]
    pub map_id: Option<String>,
    #[schema(minimum = 1, maximum = 1000)]
    pub robots: Option<usize>,
    /// At most the model's δ.
    #[schema(minimum = 1, maximum = 1000)]
    pub delta: Option<usize>,
    #[schema(minimum = 1, maximum = 1000)]
    pub horizon: Option<usize>,
    /// Communication range in pixels.
    #[schema(exclusive_minimum = 0, maximum = 1000000)]
    pub range: Option<f64>,
    /// Largest move per step in pixels.
    #[schema(exclusive_minimum = 0, maximum = 1000000)]
    pub speed: Option<f64>,
    #[schema(minimum = 0, maximum = 9007199254740991_u64)]
    pub seed: Option<u64>,
    pub policy: Option<PolicyName>,
    /// Each `step` below the horizon; fewer robots removed in all than the team has.
    #[schema(max_items = 100)]
    pub removals: Option<Vec<RemovalRequest>>,
    /// How links fail (default: every message within range arrives at once).
    pub links: Option<Links>,
}

fn team_model(s: &AppState, name: Option<&str>) -> ApiResult<Arc<LoadedModel>> {
    let model = find_model(s, name, "model")?;
    if model.card.kind != ModelKind::Team {
        return Err(ApiError::field(
            "model",
            format!("'{}' is a centralized model: missions need a robot team", model.name),
        ));
    }
    Ok(model)
}

fn checked_removals(r: &MissionRequest, robots: usize, horizon: usize) -> ApiResult<Vec<Removal>> {
    let removals = r.removals.clone().unwrap_or_default();
    if removals.len() > 100 {
        return Err(ApiError::field("removals", "at most 100 removals"));
    }
    let mut removed = 0usize;
    for (k, rm) in removals.iter().enumerate() {
        in_range(&format!("removals[{k}].step"), Some(rm.step), 0, 0, 999)?;
        in_range(&format!("removals[{k}].count"), Some(rm.count), 1, 1, 1000)?;
        if rm.step >= horizon {
            return Err(ApiError::field(
                format!("removals[{k}].step"),
                format!("{} is not below the horizon {horizon}", rm.step),
            ));
        }
        removed += rm.count;
    }
    if removed >= robots {
        return Err(ApiError::field(
            "removals",
            format!("removing {removed} of {robots} robots leaves none"),
        ));
    }
    Ok(removals
        .iter()
        .map(|r| Removal {
            step: r.step,
            count: r.count,
        })
        .collect())
}

/// The map of a mission: a dataset index (checked against the dataset) or an uploaded map.
fn checked_map(
    s: &AppState,
    r: &MissionRequest,
    model: &LoadedModel,
    seed: u64,
) -> ApiResult<(String, Split, Option<usize>, Option<String>)> {
    let dataset = r.dataset.clone().unwrap_or_else(|| model.card.dataset.clone());
    let split: Split = r.split.unwrap_or(SplitName::Test).into();
    match (&r.map_id, r.index) {
        (Some(_), Some(_)) => Err(ApiError::field("map_id", "give index or map_id, not both")),
        (Some(id), None) => {
            let id = checked_id(id).map_err(|_| ApiError::field("map_id", "unknown map"))?;
            if !s.store.map_exists(id)? {
                return Err(ApiError::field("map_id", format!("unknown map '{id}'")));
            }
            Ok((dataset, split, None, Some(id.to_string())))
        }
        (None, index) => {
            let ds = s.dataset(&dataset, split).map_err(|e| ApiError::field("dataset", e))?;
            check_maps_fit(model, &dataset, ds.as_ref(), "dataset")?;
            let index = index.unwrap_or_else(|| (crate::mix_seed(seed, 0xD1CE) % ds.len() as u64) as usize);
            if index >= ds.len() {
                return Err(ApiError::field(
                    "index",
                    format!("{index} is out of range: {dataset} {split} has {} maps", ds.len()),
                ));
            }
            Ok((dataset, split, Some(index), None))
        }
    }
}

/// Validates a mission request into a spec (nothing is written).
pub fn validate_mission(s: &AppState, r: &MissionRequest) -> ApiResult<(MissionSpec, Arc<LoadedModel>)> {
    let model = team_model(s, r.model.as_deref())?;
    let team = &model.card.team;
    let robots = in_range("robots", r.robots, team.robots, 1, 1000)?;
    let horizon = in_range("horizon", r.horizon, team.horizon, 1, 1000)?;
    super::state::check_job_size(&s.limits, "horizon", (robots * horizon) as u64)?;
    let delta = in_range("delta", r.delta, team.delta, 1, team.delta.max(1))?;
    let range = positive("range", r.range, team.range)?;
    let speed = positive("speed", r.speed, team.speed)?;
    let seed = in_range("seed", r.seed, 0, 0, MAX_SEED)?;
    let policy: Policy = r.policy.unwrap_or(PolicyName::Learned).into();
    let removals = checked_removals(r, robots, horizon)?;
    let (dataset, split, index, map_id) = checked_map(s, r, &model, seed)?;
    let links = r.links.unwrap_or_default();
    links.check().map_err(|e| ApiError::field("links", e))?;
    let comm = Comm::of_model(&model);
    let settings = MissionSettings {
        links,
        robots,
        horizon,
        delta,
        range,
        speed,
        view: team.view,
        policy,
        comm,
        removals,
        seed,
    };
    let spec = MissionSpec {
        model: model.name.clone(),
        dataset,
        split,
        index,
        map_id,
        settings,
        class_names: model.card.classes.clone(),
        map_size: team.map_size,
    };
    Ok((spec, model))
}

#[utoipa::path(post, path = "/api/missions", tag = "missions", request_body = MissionRequest,
    responses(
        (status = 202, description = "queued", body = Accepted),
        (status = 400, description = "not one JSON value", body = ErrorBody),
        (status = 401, description = "no or wrong token", body = ErrorBody),
        (status = 413, description = "body over 8 MiB", body = ErrorBody),
        (status = 415, description = "not application/json", body = ErrorBody),
        (status = 422, description = "a field is wrong, or the job is over the size cap", body = ErrorBody),
        (status = 429, description = "the mission queue is full", body = ErrorBody),
        (status = 503, description = "shutting down", body = ErrorBody)))]
pub async fn start_mission(
    State(s): State<AppState>,
    ApiJson(req): ApiJson<MissionRequest>,
) -> ApiResult<(StatusCode, axum::Json<Accepted>)> {
    let accepted = s
        .blocking(move |s| {
            let (spec, model) = validate_mission(s, &req)?;
            let request = serde_json::to_value(&spec).map_err(anyhow::Error::from)?;
            queue_job(s, JobKind::Mission, &request, std::slice::from_ref(&model.name))
        })
        .await?;
    Ok((StatusCode::ACCEPTED, axum::Json(accepted)))
}

/// A mission as the API shows it.
#[derive(Serialize, ToSchema)]
pub struct MissionView {
    pub id: String,
    pub status: JobStatus,
    pub error: Option<String>,
    pub progress: f64,
    /// Steps run so far (the replay has as many `step` events).
    pub steps: usize,
    #[schema(value_type = Object)]
    pub spec: serde_json::Value,
    #[schema(value_type = Option<Object>)]
    pub result: Option<serde_json::Value>,
    pub map_url: String,
    pub events_url: String,
    /// With `--token`, signed for an hour (`?ticket=…`): a viewer or a plain download that
    /// cannot send the token opens it.
    pub recording_url: String,
    pub created: f64,
    pub updated: f64,
}

fn mission_view(s: &AppState, row: JobRow) -> MissionView {
    let live = s.live_job(&row.id).filter(|_| !row.status.is_finished());
    let steps = live.as_ref().map(|l| l.steps()).unwrap_or(row.steps.max(0) as usize);
    let progress = job_progress(&row, live.as_deref());
    let id = row.id.clone();
    MissionView {
        map_url: format!("/api/missions/{id}/map.png"),
        events_url: format!("/api/missions/{id}/events"),
        recording_url: super::security::signed(s, &format!("/api/missions/{id}/recording.rrd")),
        id,
        status: row.status,
        error: row.error,
        progress,
        steps,
        spec: row.request,
        result: row.result,
        created: row.created,
        updated: row.updated,
    }
}

#[utoipa::path(get, path = "/api/missions", tag = "missions", params(ListQuery),
    responses(
        (status = 200, body = [MissionView]),
        (status = 400, description = "bad query string", body = ErrorBody),
        (status = 401, body = ErrorBody),
        (status = 422, description = "limit out of range", body = ErrorBody)))]
pub async fn list_missions(State(s): State<AppState>, ApiQuery(q): ApiQuery<ListQuery>) -> ApiResult<Response> {
    let limit = q.limit()?;
    s.blocking(move |s| {
        let rows = s.store.jobs(JobKind::Mission, limit)?;
        json_bytes(&rows.into_iter().map(|r| mission_view(s, r)).collect::<Vec<_>>())
    })
    .await
}

#[utoipa::path(get, path = "/api/missions/{id}", tag = "missions", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$")),
    responses((status = 200, body = MissionView), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn get_mission(State(s): State<AppState>, ApiPath(id): ApiPath<String>) -> ApiResult<axum::Json<MissionView>> {
    s.blocking(move |s| Ok(axum::Json(mission_view(s, job_row(s, &id, JobKind::Mission)?))))
        .await
}

#[utoipa::path(delete, path = "/api/missions/{id}", tag = "missions", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$")),
    responses(
        (status = 204, description = "deleted with its recording and step log"),
        (status = 401, body = ErrorBody),
        (status = 404, body = ErrorBody),
        (status = 409, description = "still queued or running: cancel it first", body = ErrorBody)))]
pub async fn delete_mission(State(s): State<AppState>, ApiPath(id): ApiPath<String>) -> ApiResult<StatusCode> {
    s.blocking(move |s| delete_job(s, &id, JobKind::Mission)).await?;
    Ok(StatusCode::NO_CONTENT)
}

#[utoipa::path(post, path = "/api/missions/{id}/cancel", tag = "missions", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$")),
    responses((status = 200, body = Cancelled), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn cancel_mission(State(s): State<AppState>, ApiPath(id): ApiPath<String>) -> ApiResult<axum::Json<Cancelled>> {
    s.blocking(move |s| Ok(axum::Json(cancel_job(s, &id, JobKind::Mission)?))).await
}

#[utoipa::path(get, path = "/api/missions/{id}/map.png", tag = "missions", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$")),
    responses(
        (status = 200, content_type = "image/png", body = Vec<u8>),
        (status = 401, body = ErrorBody),
        (status = 404, body = ErrorBody)))]
pub async fn mission_map_png(State(s): State<AppState>, ApiPath(id): ApiPath<String>) -> ApiResult<Response> {
    s.blocking(move |s| {
        let row = job_row(s, &id, JobKind::Mission)?;
        let spec: MissionSpec = serde_json::from_value(row.request).map_err(anyhow::Error::from)?;
        let (map, _) = mission_map(&s.engine, &spec).map_err(|e| ApiError::NotFound(format!("{e:#}")))?;
        Ok(png(map.to_png()))
    })
    .await
}

#[utoipa::path(get, path = "/api/missions/{id}/recording.rrd", tag = "missions", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$")),
    responses(
        (status = 200, content_type = "application/octet-stream", body = Vec<u8>, description = "the Rerun recording"),
        (status = 401, body = ErrorBody),
        (status = 404, body = ErrorBody),
        (status = 409, description = "still running: the recording is not finished", body = ErrorBody),
        (status = 410, description = "evicted by the disk quota, or lost in a crash", body = ErrorBody)))]
pub async fn mission_recording(State(s): State<AppState>, ApiPath(id): ApiPath<String>) -> ApiResult<Response> {
    let (row, path, chunks) = s
        .blocking(move |s| {
            let row = job_row(s, &id, JobKind::Mission)?;
            let path = s.store.recording_path(&row.id);
            let chunks = if row.status.is_finished() {
                s.store.recording_chunks(&row.id)?
            } else {
                0
            };
            Ok((row, path, chunks))
        })
        .await?;
    if !row.status.is_finished() {
        return Err(ApiError::Conflict(
            "the mission is still running; its recording is not finished".into(),
        ));
    }
    let gone = || ApiError::Gone("this mission's recording is gone (evicted by the disk quota, or never finished)".into());
    // Streamed, a chunk (or a file buffer) at a time: a recording is never held whole.
    let body = match chunks {
        // Not in the store: the store could not take it when it ended, or it was written
        // before recordings were rows; its file, if there is one.
        0 => {
            let file = tokio::fs::File::open(&path).await.map_err(|_| gone())?;
            axum::body::Body::from_stream(tokio_util::io::ReaderStream::with_capacity(file, 256 << 10))
        }
        n => axum::body::Body::from_stream(stored_chunks(s.clone(), row.id.clone(), n)),
    };
    Ok((
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (header::CONTENT_DISPOSITION, format!("attachment; filename=\"{}.rrd\"", row.id)),
        ],
        body,
    )
        .into_response())
}

/// A stored recording's `n` chunks in order, each read from the store when the client
/// has taken the one before.
fn stored_chunks(s: AppState, id: String, n: usize) -> impl Stream<Item = Result<axum::body::Bytes, std::io::Error>> {
    futures::stream::unfold(0usize, move |k| {
        let (s, id) = (s.clone(), id.clone());
        async move {
            if k >= n {
                return None;
            }
            let chunk = tokio::task::spawn_blocking(move || s.store.recording_chunk(&id, k)).await;
            let item = match chunk {
                Ok(Ok(Some(bytes))) => Ok(axum::body::Bytes::from(bytes)),
                Ok(Ok(None)) => Err(std::io::Error::other(format!("chunk {k} of the recording is gone"))),
                Ok(Err(e)) => Err(std::io::Error::other(e.to_string())),
                Err(e) => Err(std::io::Error::other(e.to_string())),
            };
            // After an error the stream ends (the client sees a short body).
            let next = if item.is_ok() { k + 1 } else { n };
            Some((item, next))
        }
    })
}

#[utoipa::path(get, path = "/api/missions/{id}/events", tag = "missions", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$")),
    responses(
        (status = 200, content_type = "text/event-stream", body = MissionEvent, description = "`step` events from step 0, then one `end` event"),
        (status = 401, body = ErrorBody),
        (status = 404, body = ErrorBody),
        (status = 410, description = "the step log was evicted by the disk quota", body = ErrorBody)))]
pub async fn mission_events(
    State(s): State<AppState>,
    ApiPath(id): ApiPath<String>,
) -> ApiResult<Sse<impl Stream<Item = Result<Event, Infallible>>>> {
    let feed = s.blocking(move |s| job_events(s, &id, JobKind::Mission, "step")).await?;
    Ok(Sse::new(feed).keep_alive(KeepAlive::default()))
}

/// One Server-Sent Event of a mission: `step` (data: the step as JSON — positions, links,
/// stars, goals, beliefs) or, last, `end` (data: `{status, error, result}`).
#[derive(Serialize, ToSchema)]
pub struct MissionEvent {
    /// `step` or `end`.
    pub event: String,
    /// JSON text.
    pub data: String,
}
