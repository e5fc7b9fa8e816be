//! The handlers behind `/api`. Every body is parsed and validated here, before a job is
//! queued: a bad request gets a 4xx with the error body and changes nothing.

use std::convert::Infallible;
use std::sync::Arc;
use std::sync::atomic::Ordering;

use axum::Json;
use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use futures::Stream;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::error::{ApiError, ApiResult};
use super::jobs::{EvalSpec, Job, MissionSpec, mission_map};
use super::state::{AppState, CANCEL_USER, LiveJob};
use super::store::JobRow;
use crate::brain::{FusionKind, LoadedModel, ModelKind};
use crate::eval::{EvalRequest, Experiment, Report};
use crate::mission::{Comm, MissionSettings, Policy, Removal};
use crate::world::{MapImage, Split};

/// Largest accepted request body (map uploads included).
pub const MAX_BODY_BYTES: usize = 8 << 20;
/// Largest accepted uploaded map, in pixels per side.
pub const MAX_MAP_SIDE: u32 = 4096;

static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);

/// A fresh id: prefix, then 12 hex digits.
pub fn new_id(prefix: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    format!(
        "{prefix}-{:012x}",
        crate::mix_seed(nanos, n ^ std::process::id() as u64) & 0xFFFF_FFFF_FFFF
    )
}

/// Ids reach file paths: only `[a-z0-9-]` is an id at all.
fn checked_id(id: &str) -> ApiResult<&str> {
    if !id.is_empty() && id.len() <= 64 && id.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-') {
        Ok(id)
    } else {
        Err(ApiError::not_found(format!(
            "no such id '{}'",
            id.chars().take(64).collect::<String>()
        )))
    }
}

/// Parses a JSON body, naming the field that is wrong.
pub fn parse_json<T: serde::de::DeserializeOwned>(body: Result<Bytes, BytesRejection>) -> ApiResult<T> {
    let bytes = body_bytes(body)?;
    if bytes.is_empty() {
        return Err(ApiError::bad_request("the request needs a JSON body"));
    }
    let de = &mut serde_json::Deserializer::from_slice(&bytes);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        if inner.is_syntax() || inner.is_eof() || path == "." {
            ApiError::bad_request(format!("invalid JSON: {inner}"))
        } else {
            ApiError::field(&path, inner)
        }
    })
}

fn body_bytes(body: Result<Bytes, BytesRejection>) -> ApiResult<Bytes> {
    body.map_err(|rej| {
        if rej.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                "too_large",
                format!("the body is over the {} MiB limit", MAX_BODY_BYTES >> 20),
            )
        } else {
            ApiError::bad_request(format!("cannot read the body: {}", rej.body_text()))
        }
    })
}

// ---------------------------------------------------------------- health, models, datasets

#[derive(Serialize, ToSchema)]
pub struct Health {
    pub status: String,
    pub version: String,
    pub models: usize,
    pub workers: usize,
    pub queue_capacity: usize,
}

#[utoipa::path(get, path = "/api/health", responses((status = 200, body = Health)))]
pub async fn health(State(s): State<AppState>) -> Json<Health> {
    Json(Health {
        status: if s.shutting_down.load(Ordering::Relaxed) {
            "stopping".into()
        } else {
            "ok".into()
        },
        version: env!("CARGO_PKG_VERSION").into(),
        models: s.models.len(),
        workers: s.worker_count,
        queue_capacity: s.queue_capacity,
    })
}

#[derive(Serialize, ToSchema)]
pub struct ModelInfo {
    /// The directory name, e.g. `mnist-star4`.
    pub name: String,
    /// `team` or `central`.
    pub kind: String,
    /// `star`, `complete` or `central`.
    pub fusion: String,
    pub dataset: String,
    pub classes: Vec<String>,
    pub delta: usize,
    /// Team size it was trained with.
    pub robots: usize,
    pub horizon: usize,
    pub obs: usize,
    pub observation_percent: f64,
    pub range: f32,
    pub speed: f32,
    pub map_size: [usize; 2],
    /// Accuracy (%) on held-out training maps after training.
    pub validation_accuracy: Option<f64>,
    /// Test-split accuracy rows from the model's committed report (`report.json`), if any.
    #[schema(value_type = Object)]
    pub test_accuracy: Option<serde_json::Value>,
    #[schema(value_type = Object)]
    pub training: serde_json::Value,
}

fn model_info(m: &LoadedModel) -> ModelInfo {
    let c = &m.card;
    let fusion = match (c.kind, c.brain.as_ref().map(|b| b.fusion)) {
        (ModelKind::Central, _) => "central",
        (_, Some(FusionKind::Complete)) => "complete",
        _ => "star",
    };
    let report: Option<serde_json::Value> = std::fs::read_to_string(m.dir.join("report.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    let test_accuracy = report.map(|r| {
        serde_json::json!({
            "rows": r.get("rows").cloned().unwrap_or_default(),
            "centralized": r.get("centralized").cloned().unwrap_or_default(),
            "seeds": r.get("seeds").cloned().unwrap_or_default(),
            "samples": r.get("samples").cloned().unwrap_or_default(),
        })
    });
    ModelInfo {
        name: m.name.clone(),
        kind: if c.kind == ModelKind::Team {
            "team".into()
        } else {
            "central".into()
        },
        fusion: fusion.into(),
        dataset: c.dataset.clone(),
        classes: c.classes.clone(),
        delta: c.team.delta,
        robots: c.team.robots,
        horizon: c.team.horizon,
        obs: c.team.view.size,
        observation_percent: c.team.view.percent_of(c.team.map_size[0], c.team.map_size[1]),
        range: c.team.range,
        speed: c.team.speed,
        map_size: c.team.map_size,
        validation_accuracy: c.training.validation_accuracy,
        test_accuracy,
        training: serde_json::to_value(&c.training).unwrap_or_default(),
    }
}

#[utoipa::path(get, path = "/api/models", responses((status = 200, body = [ModelInfo])))]
pub async fn models(State(s): State<AppState>) -> Json<Vec<ModelInfo>> {
    Json(s.models.values().map(|m| model_info(m)).collect())
}

#[derive(Serialize, ToSchema)]
pub struct DatasetInfo {
    pub name: String,
    pub description: String,
    pub classes: Vec<String>,
    pub map_size: [usize; 2],
    pub channels: usize,
    pub train: usize,
    pub test: usize,
}

pub const DATASETS: [(&str, &str); 3] = [
    ("mnist", "MNIST digits, 28×28 grey (the real IDX files)"),
    ("campus", "procedural campus maps, 1024×768 RGB, with 80 clouds"),
    ("campus-clear", "the same campus maps without clouds"),
];

#[utoipa::path(get, path = "/api/datasets", responses((status = 200, body = [DatasetInfo])))]
pub async fn datasets(State(s): State<AppState>) -> ApiResult<Json<Vec<DatasetInfo>>> {
    let s2 = s.clone();
    let list = tokio::task::spawn_blocking(move || {
        let mut out = Vec::new();
        for (name, description) in DATASETS {
            let (Ok(train), Ok(test)) = (s2.dataset(name, Split::Train), s2.dataset(name, Split::Test)) else {
                continue;
            };
            let (w, h) = test.map_size();
            out.push(DatasetInfo {
                name: name.into(),
                description: description.into(),
                classes: test.class_names().to_vec(),
                map_size: [w, h],
                channels: test.channels(),
                train: train.len(),
                test: test.len(),
            });
        }
        out
    })
    .await
    .map_err(ApiError::internal)?;
    Ok(Json(list))
}

fn png(bytes: Vec<u8>) -> Response {
    (
        [(header::CONTENT_TYPE, "image/png"), (header::CACHE_CONTROL, "max-age=3600")],
        bytes,
    )
        .into_response()
}

fn parse_split(s: &str) -> ApiResult<Split> {
    s.parse::<Split>().map_err(|e| ApiError::field("split", e))
}

#[utoipa::path(get, path = "/api/datasets/{name}/{split}/{file}", params(("name" = String, Path), ("split" = String, Path), ("file" = String, Path, description = "INDEX.png")), responses((status = 200, content_type = "image/png"), (status = 404, body = super::error::ErrorBody)))]
pub async fn dataset_image(State(s): State<AppState>, Path((name, split, file)): Path<(String, String, String)>) -> ApiResult<Response> {
    let split = parse_split(&split)?;
    let index: usize = file
        .strip_suffix(".png")
        .and_then(|i| i.parse().ok())
        .ok_or_else(|| ApiError::not_found("expected INDEX.png"))?;
    let bytes = tokio::task::spawn_blocking(move || -> ApiResult<Vec<u8>> {
        let ds = s.dataset(&name, split).map_err(|e| ApiError::not_found(e.to_string()))?;
        let sample = ds.get(index).map_err(|e| ApiError::not_found(e.to_string()))?;
        Ok(sample.image.to_png())
    })
    .await
    .map_err(ApiError::internal)??;
    Ok(png(bytes))
}

// ---------------------------------------------------------------- uploads

#[derive(Serialize, ToSchema)]
pub struct MapUploaded {
    pub id: String,
    pub width: usize,
    pub height: usize,
    pub url: String,
}

#[utoipa::path(post, path = "/api/maps", request_body(content = Vec<u8>, content_type = "image/png", description = "a PNG or JPEG image, at most 8 MiB and 4096 px a side"), responses((status = 201, body = MapUploaded), (status = 400, body = super::error::ErrorBody), (status = 413, body = super::error::ErrorBody)))]
pub async fn upload_map(State(s): State<AppState>, body: Result<Bytes, BytesRejection>) -> ApiResult<(StatusCode, Json<MapUploaded>)> {
    let bytes = body_bytes(body)?;
    if bytes.is_empty() {
        return Err(ApiError::bad_request("the body must be a PNG or JPEG image"));
    }
    let decoded = tokio::task::spawn_blocking(move || -> ApiResult<MapImage> {
        let reader = image::ImageReader::new(std::io::Cursor::new(&bytes[..]))
            .with_guessed_format()
            .map_err(|e| ApiError::bad_request(format!("cannot read the image: {e}")))?;
        match reader.format() {
            Some(image::ImageFormat::Png | image::ImageFormat::Jpeg) => {}
            _ => return Err(ApiError::bad_request("the image must be a PNG or a JPEG")),
        }
        let (w, h) = reader
            .into_dimensions()
            .map_err(|e| ApiError::bad_request(format!("corrupt image: {e}")))?;
        if w == 0 || h == 0 || w > MAX_MAP_SIDE || h > MAX_MAP_SIDE {
            return Err(ApiError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                "too_large",
                format!("{w}×{h} pixels: a map may be at most {MAX_MAP_SIDE} a side"),
            ));
        }
        MapImage::decode(&bytes, 3).map_err(|e| ApiError::bad_request(format!("corrupt image: {e}")))
    })
    .await
    .map_err(ApiError::internal)??;
    let id = new_id("map");
    let png_bytes = decoded.to_png();
    std::fs::write(s.store.map_path(&id), &png_bytes).map_err(ApiError::internal)?;
    s.store.insert_map(&id, decoded.width, decoded.height, png_bytes.len())?;
    let url = format!("/api/maps/{id}.png");
    Ok((
        StatusCode::CREATED,
        Json(MapUploaded {
            id,
            width: decoded.width,
            height: decoded.height,
            url,
        }),
    ))
}

#[utoipa::path(get, path = "/api/maps/{file}", params(("file" = String, Path, description = "ID.png")), responses((status = 200, content_type = "image/png"), (status = 404, body = super::error::ErrorBody)))]
pub async fn get_map(State(s): State<AppState>, Path(file): Path<String>) -> ApiResult<Response> {
    let id = checked_id(file.strip_suffix(".png").unwrap_or(&file))?.to_string();
    let bytes = std::fs::read(s.store.map_path(&id)).map_err(|_| ApiError::not_found(format!("no map '{id}'")))?;
    Ok(png(bytes))
}

// ---------------------------------------------------------------- missions

/// Start a mission. Only `model` and a map (`index` or `map_id`) matter; every other field
/// defaults to the model's training settings.
#[derive(Deserialize, ToSchema, Default)]
#[serde(deny_unknown_fields)]
pub struct MissionRequest {
    /// Model name (default `mnist-star4`, else the first team model).
    pub model: Option<String>,
    /// Dataset (default: the model's).
    pub dataset: Option<String>,
    /// `train` or `test` (default `test`).
    pub split: Option<String>,
    /// Map index in the split; with neither `index` nor `map_id`, one is drawn from `seed`.
    pub index: Option<usize>,
    /// An uploaded map (`POST /api/maps`).
    pub map_id: Option<String>,
    /// 1..=1000
    pub robots: Option<usize>,
    /// 1..=the model's δ
    pub delta: Option<usize>,
    /// 1..=1000
    pub horizon: Option<usize>,
    /// Communication range in pixels, > 0.
    pub range: Option<f64>,
    /// Largest move per step in pixels, > 0.
    pub speed: Option<f64>,
    pub seed: Option<u64>,
    /// `learned` or `random`.
    pub policy: Option<String>,
    #[schema(value_type = Vec<Object>)]
    pub removals: Option<Vec<Removal>>,
}

#[derive(Serialize, ToSchema)]
pub struct Accepted {
    pub id: String,
    pub status: String,
    pub url: String,
}

fn find_model(s: &AppState, name: Option<&str>, field: &str) -> ApiResult<Arc<LoadedModel>> {
    match name {
        Some(n) => s.models.get(n).cloned().ok_or_else(|| {
            ApiError::field(
                field,
                format!(
                    "unknown model '{n}' (known: {})",
                    s.models.keys().cloned().collect::<Vec<_>>().join(", ")
                ),
            )
        }),
        None => s
            .models
            .get("mnist-star4")
            .or_else(|| s.models.values().find(|m| m.card.kind == ModelKind::Team))
            .cloned()
            .ok_or_else(|| ApiError::field(field, "no team model is loaded")),
    }
}

fn positive(field: &str, v: Option<f64>, default: f32) -> ApiResult<f32> {
    match v {
        None => Ok(default),
        Some(x) if x.is_finite() && x > 0.0 && x <= 1e6 => Ok(x as f32),
        Some(x) => Err(ApiError::field(field, format!("{x} must be a number above 0 and at most 1000000"))),
    }
}

fn in_range(field: &str, v: Option<usize>, default: usize, lo: usize, hi: usize) -> ApiResult<usize> {
    let x = v.unwrap_or(default);
    if x < lo || x > hi {
        return Err(ApiError::field(field, format!("{x} is out of range {lo}..={hi}")));
    }
    Ok(x)
}

fn parse_policy(p: Option<&str>) -> ApiResult<Policy> {
    p.unwrap_or("learned").parse().map_err(|e: String| ApiError::field("policy", e))
}

/// Validates a mission request into a spec (nothing is written).
pub fn validate_mission(s: &AppState, r: &MissionRequest) -> ApiResult<(MissionSpec, Arc<LoadedModel>)> {
    let model = find_model(s, r.model.as_deref(), "model")?;
    if model.card.kind != ModelKind::Team {
        return Err(ApiError::field(
            "model",
            format!("'{}' is a centralized model: missions need a robot team", model.name),
        ));
    }
    let team = &model.card.team;
    let robots = in_range("robots", r.robots, team.robots, 1, 1000)?;
    let horizon = in_range("horizon", r.horizon, team.horizon, 1, 1000)?;
    let delta = in_range("delta", r.delta, team.delta, 1, team.delta.max(1))?;
    let range = positive("range", r.range, team.range)?;
    let speed = positive("speed", r.speed, team.speed)?;
    let seed = r.seed.unwrap_or(0);
    let policy = parse_policy(r.policy.as_deref())?;
    let removals = r.removals.clone().unwrap_or_default();
    let mut removed = 0usize;
    for (k, rm) in removals.iter().enumerate() {
        if rm.step >= horizon {
            return Err(ApiError::field(
                &format!("removals[{k}].step"),
                format!("{} is not below the horizon {horizon}", rm.step),
            ));
        }
        removed = removed.saturating_add(rm.count);
    }
    if removed >= robots {
        return Err(ApiError::field(
            "removals",
            format!("removing {removed} of {robots} robots leaves none"),
        ));
    }
    let dataset = r.dataset.clone().unwrap_or_else(|| model.card.dataset.clone());
    let split = parse_split(r.split.as_deref().unwrap_or("test"))?;
    let (index, map_id) = match (&r.map_id, r.index) {
        (Some(_), Some(_)) => return Err(ApiError::field("map_id", "give index or map_id, not both")),
        (Some(id), None) => {
            let id = checked_id(id).map_err(|_| ApiError::field("map_id", format!("unknown map '{id}'")))?;
            if !s.store.map_exists(id)? {
                return Err(ApiError::field("map_id", format!("unknown map '{id}'")));
            }
            (None, Some(id.to_string()))
        }
        (None, index) => {
            let ds = s.dataset(&dataset, split).map_err(|e| ApiError::field("dataset", e))?;
            let (w, h) = ds.map_size();
            if [w, h] != team.map_size || ds.channels() != model.card.brain.as_ref().map(|b| b.channels).unwrap_or(0) {
                return Err(ApiError::field(
                    "dataset",
                    format!(
                        "model '{}' flies over {}×{} {} maps; {dataset} has {w}×{h}",
                        model.name, team.map_size[0], team.map_size[1], model.card.dataset
                    ),
                ));
            }
            let index = index.unwrap_or_else(|| (crate::mix_seed(seed, 0xD1CE) % ds.len() as u64) as usize);
            if index >= ds.len() {
                return Err(ApiError::field(
                    "index",
                    format!("{index} is out of range: {dataset} {split} has {} maps", ds.len()),
                ));
            }
            (Some(index), None)
        }
    };
    let comm = match model.card.brain.as_ref().map(|b| b.fusion) {
        Some(FusionKind::Complete) => Comm::Complete,
        _ => Comm::Star,
    };
    let settings = MissionSettings {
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

fn queue_job(s: &AppState, id: &str, kind: &str, request: serde_json::Value, job: Job) -> ApiResult<()> {
    if s.shutting_down.load(Ordering::SeqCst) {
        return Err(ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "stopping",
            "the server is shutting down",
        ));
    }
    s.store.insert_job(id, kind, &request)?;
    s.live
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .insert(id.to_string(), Arc::new(LiveJob::new()));
    if s.enqueue(job).is_err() {
        s.live.lock().unwrap_or_else(|p| p.into_inner()).remove(id);
        s.store.delete_job(id)?;
        return Err(ApiError::new(
            StatusCode::TOO_MANY_REQUESTS,
            "queue_full",
            format!("the job queue is full ({} waiting); retry later", s.queue_capacity),
        ));
    }
    Ok(())
}

#[utoipa::path(post, path = "/api/missions", request_body = MissionRequest, responses((status = 202, body = Accepted), (status = 400, body = super::error::ErrorBody), (status = 422, body = super::error::ErrorBody), (status = 429, body = super::error::ErrorBody)))]
pub async fn start_mission(State(s): State<AppState>, body: Result<Bytes, BytesRejection>) -> ApiResult<(StatusCode, Json<Accepted>)> {
    let req: MissionRequest = parse_json(body)?;
    let s2 = s.clone();
    let (spec, model) = tokio::task::spawn_blocking(move || validate_mission(&s2, &req))
        .await
        .map_err(ApiError::internal)??;
    let id = new_id("m");
    let request = serde_json::to_value(&spec).map_err(ApiError::internal)?;
    queue_job(
        &s,
        &id,
        "mission",
        request,
        Job::Mission {
            id: id.clone(),
            spec,
            model,
        },
    )?;
    Ok((
        StatusCode::ACCEPTED,
        Json(Accepted {
            url: format!("/api/missions/{id}"),
            id,
            status: "queued".into(),
        }),
    ))
}

/// A mission as the API shows it.
#[derive(Serialize, ToSchema)]
pub struct MissionView {
    pub id: String,
    /// queued, running, done, failed or cancelled.
    pub status: String,
    pub error: Option<String>,
    pub progress: f64,
    /// Steps run so far.
    pub steps: usize,
    #[schema(value_type = Object)]
    pub spec: serde_json::Value,
    #[schema(value_type = Object)]
    pub result: Option<serde_json::Value>,
    pub map_url: String,
    pub events_url: String,
    pub recording_url: String,
    pub created: f64,
    pub updated: f64,
}

fn mission_view(s: &AppState, row: JobRow) -> MissionView {
    let live = s.live_job(&row.id);
    let steps = live
        .as_ref()
        .map(|l| l.steps.lock().unwrap_or_else(|p| p.into_inner()).len())
        .unwrap_or(row.steps as usize);
    let progress = match (&live, row.status.as_str()) {
        (_, "done") => 1.0,
        (Some(l), _) => l.progress(),
        _ => row.progress,
    };
    let id = row.id.clone();
    MissionView {
        map_url: format!("/api/missions/{id}/map.png"),
        events_url: format!("/api/missions/{id}/events"),
        recording_url: format!("/api/missions/{id}/recording.rrd"),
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

fn job_row(s: &AppState, id: &str, kind: &str) -> ApiResult<JobRow> {
    let id = checked_id(id)?;
    match s.store.job(id)? {
        Some(row) if row.kind == kind => Ok(row),
        _ => Err(ApiError::not_found(format!("no {kind} '{id}'"))),
    }
}

#[derive(Deserialize)]
pub struct ListQuery {
    pub limit: Option<usize>,
}

#[utoipa::path(get, path = "/api/missions", responses((status = 200, body = [MissionView])))]
pub async fn list_missions(State(s): State<AppState>, Query(q): Query<ListQuery>) -> ApiResult<Json<Vec<MissionView>>> {
    let rows = s.store.jobs("mission", q.limit.unwrap_or(50).clamp(1, 500))?;
    Ok(Json(rows.into_iter().map(|r| mission_view(&s, r)).collect()))
}

#[utoipa::path(get, path = "/api/missions/{id}", params(("id" = String, Path)), responses((status = 200, body = MissionView), (status = 404, body = super::error::ErrorBody)))]
pub async fn get_mission(State(s): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<MissionView>> {
    let row = job_row(&s, &id, "mission")?;
    Ok(Json(mission_view(&s, row)))
}

fn cancel_job(s: &AppState, id: &str, kind: &str) -> ApiResult<Json<serde_json::Value>> {
    let row = job_row(s, id, kind)?;
    if matches!(row.status.as_str(), "queued" | "running") {
        if let Some(live) = s.live_job(&row.id) {
            live.cancel.store(CANCEL_USER, Ordering::SeqCst);
        }
        return Ok(Json(serde_json::json!({"id": row.id, "status": "cancelling"})));
    }
    Ok(Json(
        serde_json::json!({"id": row.id, "status": row.status, "message": "already finished"}),
    ))
}

#[utoipa::path(delete, path = "/api/missions/{id}", params(("id" = String, Path)), responses((status = 200, description = "cancelling, or already finished"), (status = 404, body = super::error::ErrorBody)))]
pub async fn cancel_mission(State(s): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<serde_json::Value>> {
    cancel_job(&s, &id, "mission")
}

#[utoipa::path(get, path = "/api/missions/{id}/map.png", params(("id" = String, Path)), responses((status = 200, content_type = "image/png")))]
pub async fn mission_map_png(State(s): State<AppState>, Path(id): Path<String>) -> ApiResult<Response> {
    let row = job_row(&s, &id, "mission")?;
    let spec: MissionSpec = serde_json::from_value(row.request).map_err(ApiError::internal)?;
    let bytes = tokio::task::spawn_blocking(move || mission_map(&s, &spec).map(|(m, _)| m.to_png()))
        .await
        .map_err(ApiError::internal)?
        .map_err(|e| ApiError::not_found(format!("{e:#}")))?;
    Ok(png(bytes))
}

#[utoipa::path(get, path = "/api/missions/{id}/recording.rrd", params(("id" = String, Path)), responses((status = 200, content_type = "application/octet-stream"), (status = 409, body = super::error::ErrorBody)))]
pub async fn recording(State(s): State<AppState>, Path(id): Path<String>) -> ApiResult<Response> {
    let row = job_row(&s, &id, "mission")?;
    if matches!(row.status.as_str(), "queued" | "running") {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "conflict",
            "the mission is still running; its recording is not finished",
        ));
    }
    let bytes = tokio::fs::read(s.store.recording_path(&row.id))
        .await
        .map_err(|_| ApiError::not_found("this mission has no recording"))?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (header::CONTENT_DISPOSITION, format!("attachment; filename=\"{}.rrd\"", row.id)),
        ],
        bytes,
    )
        .into_response())
}

#[utoipa::path(get, path = "/api/missions/{id}/events", params(("id" = String, Path)), responses((status = 200, content_type = "text/event-stream", description = "`step` events from step 0, then one `end` event")))]
pub async fn events(State(s): State<AppState>, Path(id): Path<String>) -> ApiResult<Sse<impl Stream<Item = Result<Event, Infallible>>>> {
    let row = job_row(&s, &id, "mission")?;
    let source = match s.live_job(&row.id) {
        Some(live) => EventSource::Live(live),
        None => {
            let text = tokio::fs::read_to_string(s.store.steps_path(&row.id)).await.unwrap_or_default();
            let steps: Vec<String> = text.lines().map(str::to_string).collect();
            let end = serde_json::json!({"status": row.status, "error": row.error, "result": row.result}).to_string();
            EventSource::Stored(steps, end)
        }
    };
    let shutdown = s.shutdown_tx.subscribe();
    let stream = futures::stream::unfold(
        (source, 0usize, false, shutdown),
        |(source, k, finished, mut shutdown)| async move {
            if finished {
                return None;
            }
            match &source {
                EventSource::Stored(steps, end) => {
                    if k < steps.len() {
                        let ev = Event::default().event("step").data(steps[k].clone());
                        Some((Ok(ev), (source, k + 1, false, shutdown)))
                    } else {
                        let ev = Event::default().event("end").data(end.clone());
                        Some((Ok(ev), (source, k, true, shutdown)))
                    }
                }
                EventSource::Live(live) => {
                    let mut rx = live.tx.subscribe();
                    loop {
                        rx.borrow_and_update();
                        let next = live.steps.lock().unwrap_or_else(|p| p.into_inner()).get(k).cloned();
                        if let Some(step) = next {
                            let ev = Event::default().event("step").data(&*step);
                            return Some((Ok(ev), (source, k + 1, false, shutdown)));
                        }
                        if live.done.load(Ordering::SeqCst) {
                            let end = live.end.lock().unwrap_or_else(|p| p.into_inner()).clone().unwrap_or_default();
                            return Some((Ok(Event::default().event("end").data(end)), (source, k, true, shutdown)));
                        }
                        tokio::select! {
                            r = rx.changed() => if r.is_err() { return None; },
                            _ = shutdown.changed() => {
                                // keep draining: the job is being stopped and will finish shortly
                                tokio::time::sleep(std::time::Duration::from_millis(50)).await;
                            }
                        }
                    }
                }
            }
        },
    );
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}

enum EventSource {
    Live(Arc<LiveJob>),
    Stored(Vec<String>, String),
}

// ---------------------------------------------------------------- evaluations

/// Seeds as a count (`5` → 0..5) or an explicit list.
#[derive(Deserialize, ToSchema, Clone)]
#[serde(untagged)]
pub enum Seeds {
    Count(u64),
    List(Vec<u64>),
}

#[derive(Deserialize, ToSchema, Default)]
#[serde(deny_unknown_fields)]
pub struct EvaluationRequest {
    pub model: Option<String>,
    pub dataset: Option<String>,
    pub split: Option<String>,
    /// accuracy, scale, removal or horizon.
    pub experiment: Option<String>,
    pub robots: Option<Vec<usize>>,
    pub horizon: Option<usize>,
    #[schema(value_type = Object)]
    pub seeds: Option<Seeds>,
    /// First N maps of the split (default 1000).
    pub samples: Option<usize>,
    /// Models to compare on the same rows (default for `scale`: the Complete models of the same dataset).
    pub compare: Option<Vec<String>>,
    /// The centralized model (default for `accuracy`: the central model of the same dataset).
    pub central: Option<String>,
    pub policy: Option<String>,
    pub removed: Option<Vec<usize>>,
    pub removal_step: Option<usize>,
    pub target: Option<f64>,
}

/// Most robot-steps one evaluation may ask for.
pub const MAX_EVAL_ROBOT_STEPS: u64 = 2_000_000_000;

pub fn validate_evaluation(s: &AppState, r: &EvaluationRequest) -> ApiResult<(EvalSpec, Job)> {
    let model = find_model(s, r.model.as_deref(), "model")?;
    if model.card.kind != ModelKind::Team {
        return Err(ApiError::field(
            "model",
            format!("'{}' is a centralized model: evaluations run robot teams", model.name),
        ));
    }
    let experiment: Experiment = r
        .experiment
        .as_deref()
        .unwrap_or("accuracy")
        .parse()
        .map_err(|e: String| ApiError::field("experiment", e))?;
    let dataset = r.dataset.clone().unwrap_or_else(|| model.card.dataset.clone());
    let split = parse_split(r.split.as_deref().unwrap_or("test"))?;
    let ds = s.dataset(&dataset, split).map_err(|e| ApiError::field("dataset", e))?;
    let (w, h) = ds.map_size();
    if [w, h] != model.card.team.map_size {
        return Err(ApiError::field(
            "dataset",
            format!(
                "model '{}' flies over {:?} maps; {dataset} has {w}×{h}",
                model.name, model.card.team.map_size
            ),
        ));
    }
    let default_robots = match experiment {
        Experiment::Accuracy | Experiment::Horizon => vec![1, 5, 10],
        Experiment::Scale => vec![5, 10, 20, 40, 80],
        Experiment::Removal => vec![20],
    };
    let robots = r.robots.clone().unwrap_or(default_robots);
    if robots.is_empty() || robots.len() > 20 {
        return Err(ApiError::field("robots", "give 1 to 20 team sizes"));
    }
    for (k, &n) in robots.iter().enumerate() {
        if !(1..=1000).contains(&n) {
            return Err(ApiError::field(&format!("robots[{k}]"), format!("{n} is out of range 1..=1000")));
        }
    }
    let default_t = if experiment == Experiment::Horizon {
        30
    } else {
        model.card.team.horizon
    };
    let horizon = in_range("horizon", r.horizon, default_t, 1, 1000)?;
    let seeds: Vec<u64> = match r.seeds.clone().unwrap_or(Seeds::Count(1)) {
        Seeds::Count(n) => (0..n).collect(),
        Seeds::List(v) => v,
    };
    if seeds.is_empty() || seeds.len() > 20 {
        return Err(ApiError::field("seeds", format!("{} seeds: give 1 to 20", seeds.len())));
    }
    let samples = in_range("samples", r.samples, 1000.min(ds.len()), 1, ds.len())?;
    let removed = r.removed.clone().unwrap_or_default();
    if experiment == Experiment::Removal {
        if let Some(bad) = removed.iter().find(|&&k| k >= robots[0]) {
            return Err(ApiError::field("removed", format!("cannot remove {bad} of {} robots", robots[0])));
        }
        if let Some(st) = r.removal_step
            && st >= horizon
        {
            return Err(ApiError::field("removal_step", format!("{st} is not below the horizon {horizon}")));
        }
    }
    let target = r.target.unwrap_or(97.0);
    if !(target.is_finite() && (0.0..=100.0).contains(&target)) {
        return Err(ApiError::field("target", format!("{target} is not a percentage")));
    }
    let pick = |names: &[String], field: &str| -> ApiResult<Vec<Arc<LoadedModel>>> {
        names
            .iter()
            .map(|n| {
                let m = find_model(s, Some(n), field)?;
                if m.card.kind != ModelKind::Team || m.card.team.map_size != model.card.team.map_size {
                    return Err(ApiError::field(field, format!("'{n}' is not a team model for the same maps")));
                }
                Ok(m)
            })
            .collect()
    };
    let compare = match (&r.compare, experiment) {
        (Some(names), _) => pick(names, "compare")?,
        (None, Experiment::Scale) => s
            .models
            .values()
            .filter(|m| {
                m.name != model.name
                    && m.card.dataset == model.card.dataset
                    && m.card.brain.as_ref().map(|b| b.fusion) == Some(FusionKind::Complete)
            })
            .cloned()
            .collect(),
        (None, _) => vec![],
    };
    let central = match (&r.central, experiment) {
        (Some(n), _) => {
            let m = find_model(s, Some(n), "central")?;
            if m.card.kind != ModelKind::Central {
                return Err(ApiError::field("central", format!("'{n}' is not a centralized model")));
            }
            Some(m)
        }
        (None, Experiment::Accuracy) => s
            .models
            .values()
            .find(|m| m.card.kind == ModelKind::Central && m.card.dataset == model.card.dataset)
            .cloned(),
        (None, _) => None,
    };
    let plan_rows = (1 + compare.len()) as u64
        * if experiment == Experiment::Removal {
            removed.len().max(robots[0] / 2) as u64 * robots[0] as u64
        } else {
            robots.iter().map(|&n| n as u64).sum()
        };
    let work = plan_rows * samples as u64 * horizon as u64 * seeds.len() as u64;
    if work > MAX_EVAL_ROBOT_STEPS {
        return Err(ApiError::field(
            "samples",
            format!("{work} robot-steps is more than one evaluation may run ({MAX_EVAL_ROBOT_STEPS})"),
        ));
    }
    let request = EvalRequest {
        experiment,
        dataset: ds.name(),
        split,
        robots,
        horizon,
        seeds,
        samples: Some(samples),
        offset: 0,
        policy: parse_policy(r.policy.as_deref())?,
        delta: None,
        range: None,
        speed: None,
        removed,
        removal_step: r.removal_step,
        target,
    };
    let spec = EvalSpec {
        model: model.name.clone(),
        compare: compare.iter().map(|m| m.name.clone()).collect(),
        central: central.as_ref().map(|m| m.name.clone()),
        request,
    };
    let job = Job::Evaluation {
        id: String::new(),
        spec: spec.clone(),
        model,
        compare,
        central,
    };
    Ok((spec, job))
}

#[utoipa::path(post, path = "/api/evaluations", request_body = EvaluationRequest, responses((status = 202, body = Accepted), (status = 422, body = super::error::ErrorBody), (status = 429, body = super::error::ErrorBody)))]
pub async fn start_evaluation(State(s): State<AppState>, body: Result<Bytes, BytesRejection>) -> ApiResult<(StatusCode, Json<Accepted>)> {
    let req: EvaluationRequest = parse_json(body)?;
    let s2 = s.clone();
    let (spec, job) = tokio::task::spawn_blocking(move || validate_evaluation(&s2, &req))
        .await
        .map_err(ApiError::internal)??;
    let id = new_id("e");
    let job = match job {
        Job::Evaluation {
            spec,
            model,
            compare,
            central,
            ..
        } => Job::Evaluation {
            id: id.clone(),
            spec,
            model,
            compare,
            central,
        },
        other => other,
    };
    let request = serde_json::to_value(&spec).map_err(ApiError::internal)?;
    queue_job(&s, &id, "evaluation", request, job)?;
    Ok((
        StatusCode::ACCEPTED,
        Json(Accepted {
            url: format!("/api/evaluations/{id}"),
            id,
            status: "queued".into(),
        }),
    ))
}

#[derive(Serialize, ToSchema)]
pub struct EvaluationView {
    pub id: String,
    pub status: String,
    pub error: Option<String>,
    pub progress: f64,
    #[schema(value_type = Object)]
    pub spec: serde_json::Value,
    #[schema(value_type = Object)]
    pub report: Option<serde_json::Value>,
    pub csv_url: String,
    pub created: f64,
    pub updated: f64,
}

fn evaluation_view(s: &AppState, row: JobRow) -> EvaluationView {
    let progress = match (s.live_job(&row.id), row.status.as_str()) {
        (_, "done") => 1.0,
        (Some(l), _) => l.progress(),
        _ => row.progress,
    };
    EvaluationView {
        csv_url: format!("/api/evaluations/{}/report.csv", row.id),
        id: row.id,
        status: row.status,
        error: row.error,
        progress,
        spec: row.request,
        report: row.result,
        created: row.created,
        updated: row.updated,
    }
}

#[utoipa::path(get, path = "/api/evaluations", responses((status = 200, body = [EvaluationView])))]
pub async fn list_evaluations(State(s): State<AppState>, Query(q): Query<ListQuery>) -> ApiResult<Json<Vec<EvaluationView>>> {
    let rows = s.store.jobs("evaluation", q.limit.unwrap_or(50).clamp(1, 500))?;
    Ok(Json(rows.into_iter().map(|r| evaluation_view(&s, r)).collect()))
}

#[utoipa::path(get, path = "/api/evaluations/{id}", params(("id" = String, Path)), responses((status = 200, body = EvaluationView), (status = 404, body = super::error::ErrorBody)))]
pub async fn get_evaluation(State(s): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<EvaluationView>> {
    let row = job_row(&s, &id, "evaluation")?;
    Ok(Json(evaluation_view(&s, row)))
}

#[utoipa::path(delete, path = "/api/evaluations/{id}", params(("id" = String, Path)), responses((status = 200, description = "cancelling, or already finished")))]
pub async fn cancel_evaluation(State(s): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<serde_json::Value>> {
    cancel_job(&s, &id, "evaluation")
}

#[utoipa::path(get, path = "/api/evaluations/{id}/report.csv", params(("id" = String, Path)), responses((status = 200, content_type = "text/csv"), (status = 409, body = super::error::ErrorBody)))]
pub async fn report_csv(State(s): State<AppState>, Path(id): Path<String>) -> ApiResult<Response> {
    let row = job_row(&s, &id, "evaluation")?;
    let report: Report = match row.result {
        Some(v) => serde_json::from_value(v).map_err(ApiError::internal)?,
        None => {
            return Err(ApiError::new(
                StatusCode::CONFLICT,
                "conflict",
                format!("the evaluation is {}; it has no report yet", row.status),
            ));
        }
    };
    Ok((
        [
            (header::CONTENT_TYPE, "text/csv".to_string()),
            (header::CONTENT_DISPOSITION, format!("attachment; filename=\"{}.csv\"", row.id)),
        ],
        report.to_csv(),
    )
        .into_response())
}

// ---------------------------------------------------------------- auth

/// With a token set, POST and DELETE need `Authorization: Bearer <token>`.
pub async fn require_token(State(s): State<AppState>, req: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let mutating = matches!(
        *req.method(),
        axum::http::Method::POST | axum::http::Method::DELETE | axum::http::Method::PUT | axum::http::Method::PATCH
    );
    if let (true, Some(token)) = (mutating, s.token.as_deref())
        && !authorized(req.headers(), token)
    {
        return ApiError::new(
            StatusCode::UNAUTHORIZED,
            "unauthorized",
            "this server needs 'Authorization: Bearer <token>' for POST and DELETE",
        )
        .into_response();
    }
    next.run(req).await
}

fn authorized(headers: &HeaderMap, token: &str) -> bool {
    let Some(value) = headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()) else {
        return false;
    };
    let Some(given) = value.strip_prefix("Bearer ") else { return false };
    // constant-time comparison
    given.len() == token.len() && given.bytes().zip(token.bytes()).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0
}
