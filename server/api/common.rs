//! What the resource modules share: ids, the model lookup, queueing a job, a job's row,
//! cancel and delete, list paging, range checks, and serialising a large answer off the
//! async threads.

use std::sync::Arc;

use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::error::{ApiError, ApiResult};
use super::state::AppState;
use crate::brain::{LoadedModel, ModelKind};
pub use crate::jobs::new_id;
use crate::jobs::{CancelReason, JobKind, JobStatus, LiveJob};
use crate::store::JobRow;

/// Largest seed the API takes: every seed a browser's numbers hold exactly (2^53 − 1).
pub const MAX_SEED: u64 = (1 << 53) - 1;

/// Ids reach file paths: only `[a-z0-9-]` is an id at all.
pub fn checked_id(id: &str) -> ApiResult<&str> {
    if !id.is_empty() && id.len() <= 64 && id.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-') {
        Ok(id)
    } else {
        Err(ApiError::NotFound(format!(
            "no such id '{}'",
            id.chars().take(64).collect::<String>()
        )))
    }
}

/// A user-chosen name (a dataset's, a trained model's): it becomes a folder name, so only
/// `[a-z0-9-]`, starting with a letter or digit, at most 48 characters.
pub fn checked_name<'a>(field: &str, name: &'a str) -> ApiResult<&'a str> {
    let ok = !name.is_empty()
        && name.len() <= 48
        && !name.starts_with('-')
        && name.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-');
    if ok {
        Ok(name)
    } else {
        Err(ApiError::field(
            field,
            format!(
                "'{}' is not a name: 1 to 48 of a-z, 0-9 and '-', not starting with '-'",
                name.chars().take(48).collect::<String>()
            ),
        ))
    }
}

/// A model by name, or the default team model. With a shared store, a name this node
/// does not know yet is looked for there first (another node may have added it just now).
pub fn find_model(s: &AppState, name: Option<&str>, field: &str) -> ApiResult<Arc<LoadedModel>> {
    if let Some(n) = name
        && s.store.is_shared()
        && s.model(n).is_none()
    {
        crate::jobs::sync_models(s)?;
    }
    match name {
        Some(n) => s.model(n).ok_or_else(|| {
            ApiError::field(
                field,
                format!(
                    "unknown model '{}' (known: {})",
                    n.chars().take(64).collect::<String>(),
                    s.models().keys().cloned().collect::<Vec<_>>().join(", ")
                ),
            )
        }),
        None => {
            let models = s.models();
            models
                .get("mnist-star4")
                .or_else(|| models.values().find(|m| m.card.kind == ModelKind::Team))
                .cloned()
                .ok_or_else(|| ApiError::field(field, "no team model is loaded"))
        }
    }
}

/// An optional integer in `lo..=hi`, else `default`.
pub fn in_range<T: Copy + PartialOrd + std::fmt::Display>(field: &str, v: Option<T>, default: T, lo: T, hi: T) -> ApiResult<T> {
    let x = v.unwrap_or(default);
    if x < lo || x > hi {
        return Err(ApiError::field(field, format!("{x} is out of range {lo}..={hi}")));
    }
    Ok(x)
}

/// An optional number in `(0, 1e6]`, else `default`.
pub fn positive(field: &str, v: Option<f64>, default: f32) -> ApiResult<f32> {
    match v {
        None => Ok(default),
        Some(x) if x.is_finite() && x > 0.0 && x <= 1e6 => Ok(x as f32),
        Some(x) => Err(ApiError::field(field, format!("{x} must be a number above 0 and at most 1000000"))),
    }
}

/// What `POST` on a job collection answers.
#[derive(Serialize, ToSchema)]
pub struct Accepted {
    pub id: String,
    pub status: JobStatus,
    pub url: String,
}

/// Stores a job under a fresh id: the jobs table is the queue, and any thread of any
/// process that holds the models it `needs` takes it. A full queue answers 429 and stores
/// nothing.
pub fn queue_job(s: &AppState, kind: JobKind, request: &serde_json::Value, needs: &[String]) -> ApiResult<Accepted> {
    queue_job_as(s, new_id(kind.id_prefix()), kind, request, needs)
}

/// [`queue_job`] under an id drawn beforehand.
pub fn queue_job_as(s: &AppState, id: String, kind: JobKind, request: &serde_json::Value, needs: &[String]) -> ApiResult<Accepted> {
    if s.is_stopping() {
        return Err(ApiError::Stopping);
    }
    let capacity = s.queue(kind).capacity;
    if s.store.queued(kind)? >= capacity {
        return Err(ApiError::QueueFull {
            kind: kind.as_str(),
            capacity,
        });
    }
    s.store.insert_job(&id, kind, request, needs)?;
    s.post_work();
    Ok(Accepted {
        url: format!("/api/{}/{id}", kind.collection()),
        id,
        status: JobStatus::Queued,
    })
}

/// The row of job `id` of `kind`, or 404.
pub fn job_row(s: &AppState, id: &str, kind: JobKind) -> ApiResult<JobRow> {
    let id = checked_id(id)?;
    match s.store.job(id)? {
        Some(row) if row.kind == kind => Ok(row),
        _ => Err(ApiError::NotFound(format!("no {} '{id}'", kind.as_str()))),
    }
}

/// A job's progress 0..1: its live counter while it runs, else the stored one (1 when done).
pub fn job_progress(row: &JobRow, live: Option<&LiveJob>) -> f64 {
    match (live, row.status) {
        (_, JobStatus::Done) => 1.0,
        (Some(l), _) => l.progress(),
        _ => row.progress,
    }
}

/// What cancelling a job answers.
#[derive(Serialize, ToSchema)]
pub struct Cancelled {
    pub id: String,
    /// The job's status now (`queued` or `running` until it stops at its next step).
    pub status: JobStatus,
    pub message: String,
}

/// Asks an unfinished job to stop (it ends `cancelled`); a finished one is left as it is.
/// The store carries the request to whichever process runs the job (at its next
/// heartbeat); if this one does, it stops at its next step.
pub fn cancel_job(s: &AppState, id: &str, kind: JobKind) -> ApiResult<Cancelled> {
    let row = job_row(s, id, kind)?;
    let (status, message) = match s.store.cancel(&row.id)? {
        Some(status) => (status, "cancelling: it stops at its next step"),
        None => (row.status, "already finished"),
    };
    if let Some(live) = s.live_job(&row.id) {
        live.cancel(CancelReason::User);
    }
    Ok(Cancelled {
        id: row.id,
        status,
        message: message.into(),
    })
}

/// Deletes a finished job and its rows; an unfinished one must be cancelled first (409).
pub fn delete_job(s: &AppState, id: &str, kind: JobKind) -> ApiResult<()> {
    let row = job_row(s, id, kind)?;
    if !row.status.is_finished() {
        return Err(ApiError::Conflict(format!(
            "the {} is {}: cancel it first",
            kind.as_str(),
            row.status.as_str()
        )));
    }
    s.store.delete_job(&row.id)?;
    // Its rows went with it; a recording the store could not take is still a file.
    let _ = std::fs::remove_file(s.store.recording_path(&row.id));
    Ok(())
}

/// Paging of a list.
#[derive(Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ListQuery {
    /// How many, newest first (default 50).
    #[param(minimum = 1, maximum = 500)]
    pub limit: Option<u32>,
}

impl ListQuery {
    pub fn limit(&self) -> ApiResult<usize> {
        Ok(in_range("limit", self.limit, 50, 1, 500)? as usize)
    }
}

/// A JSON answer serialised by the caller (on the blocking pool, for large lists).
pub fn json_bytes<T: Serialize>(value: &T) -> ApiResult<Response> {
    let bytes = serde_json::to_vec(value).map_err(anyhow::Error::from)?;
    Ok((StatusCode::OK, [(header::CONTENT_TYPE, "application/json")], bytes).into_response())
}

/// A PNG answer.
pub fn png(bytes: Vec<u8>) -> Response {
    (
        [(header::CONTENT_TYPE, "image/png"), (header::CACHE_CONTROL, "max-age=3600")],
        bytes,
    )
        .into_response()
}

fn colour_name(channels: usize) -> &'static str {
    if channels == 1 { "grey" } else { "RGB" }
}

/// Whether `model` can fly over `dataset`'s maps: the same size and channels; a 422 on
/// `field` naming both when not.
pub fn check_maps_fit(model: &LoadedModel, dataset: &str, ds: &dyn crate::world::Dataset, field: &str) -> ApiResult<()> {
    let (w, h) = ds.map_size();
    let [mw, mh] = model.card.team.map_size;
    let channels = model.card.brain.as_ref().map(|b| b.channels).unwrap_or(ds.channels());
    if [w, h] == [mw, mh] && ds.channels() == channels {
        return Ok(());
    }
    Err(ApiError::field(
        field,
        format!(
            "model '{}' flies over {mw}×{mh} {} maps; {dataset} has {w}×{h} {} maps",
            model.name,
            colour_name(channels),
            colour_name(ds.channels())
        ),
    ))
}
