//! `/api/health`: whether the server is up, stopping, and how its queues are doing. It
//! reads counters and asks the store one `SELECT 1` (bounded by [`STORE_CHECK`]), so it
//! answers fast whatever else runs, and `503` while the database is unreachable — what a
//! load balancer needs to take the node out.

use axum::Json;
use axum::extract::State;
use axum::http::{HeaderMap, header};
use serde::Serialize;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::error::{ApiError, ErrorBody};
use super::state::AppState;
use crate::jobs::JobQueue;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(health))
}

#[derive(Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ServerStatus {
    Ok,
    Stopping,
}

/// Where the server keeps its rows.
#[derive(Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum StoreKind {
    /// One SQLite file: this machine only.
    Sqlite,
    /// A PostgreSQL server shared with other API nodes and workers.
    Postgres,
}

#[derive(Serialize, ToSchema)]
pub struct QueueHealth {
    pub workers: usize,
    pub capacity: usize,
}

impl From<&JobQueue> for QueueHealth {
    fn from(q: &JobQueue) -> Self {
        Self {
            workers: q.workers,
            capacity: q.capacity,
        }
    }
}

#[derive(Serialize, ToSchema)]
pub struct Health {
    pub status: ServerStatus,
    pub version: String,
    pub models: usize,
    /// Mission workers (also in `missions`).
    pub workers: usize,
    pub queue_capacity: usize,
    pub missions: QueueHealth,
    pub evaluations: QueueHealth,
    /// Jobs this process runs now.
    pub unfinished_jobs: usize,
    /// Whether `/api` (but this route and the OpenAPI document) needs a bearer token.
    pub token_required: bool,
    /// Bytes of recordings, step logs and uploads, and the quota they are kept under.
    pub disk_used: u64,
    pub disk_quota: u64,
    pub max_job_robot_steps: u64,
    /// The live Rerun proxy every running mission streams into (`rerun --connect <this>`),
    /// if it runs and the caller may read it (with `--token`: only to a token holder).
    pub rerun_proxy: Option<String>,
    /// The Rerun web viewer served here (`/viewer/?url=<recording URL>`).
    pub viewer: String,
    /// SQLite, or PostgreSQL shared past this machine (then `workers` are this node's
    /// claiming threads, each taking any kind).
    pub database: StoreKind,
}

/// The proxy's URL as the caller reaches this server: its own address (the proxy's read
/// methods are served on the API's port).
fn proxy_url(headers: &HeaderMap) -> String {
    let authority = headers.get(header::HOST).and_then(|h| h.to_str().ok()).unwrap_or("127.0.0.1");
    format!("rerun+http://{authority}/proxy")
}

/// How long health waits for the database's answer.
const STORE_CHECK: std::time::Duration = std::time::Duration::from_secs(3);

async fn store_answers(s: &AppState) -> Result<(), ApiError> {
    let state = s.clone();
    let ping = tokio::task::spawn_blocking(move || state.store.ping());
    match tokio::time::timeout(STORE_CHECK, ping).await {
        Ok(Ok(Ok(()))) => Ok(()),
        Ok(Ok(Err(e))) => Err(ApiError::StoreUnavailable(e.to_string())),
        Ok(Err(e)) => Err(ApiError::StoreUnavailable(e.to_string())),
        Err(_) => Err(ApiError::StoreUnavailable(format!("no answer within {STORE_CHECK:?}"))),
    }
}

#[utoipa::path(get, path = "/api/health", tag = "service", responses(
    (status = 200, body = Health), (status = 503, body = ErrorBody, description = "the database is unreachable")))]
pub async fn health(State(s): State<AppState>, headers: HeaderMap) -> Result<Json<Health>, ApiError> {
    store_answers(&s).await?;
    Ok(Json(Health {
        status: if s.is_stopping() {
            ServerStatus::Stopping
        } else {
            ServerStatus::Ok
        },
        version: env!("CARGO_PKG_VERSION").into(),
        models: s.models().len(),
        workers: s.missions.workers,
        queue_capacity: s.missions.capacity,
        missions: (&s.missions).into(),
        evaluations: (&s.evaluations).into(),
        unfinished_jobs: s.live.lock().map(|l| l.len()).unwrap_or(0),
        token_required: s.security.token.is_some(),
        disk_used: s.disk_used.load(std::sync::atomic::Ordering::Relaxed),
        disk_quota: s.limits.disk_quota_bytes,
        max_job_robot_steps: s.limits.max_job_robot_steps,
        rerun_proxy: (s.live_streaming && super::security::caller_authorized(&s, &headers)).then(|| proxy_url(&headers)),
        viewer: "/viewer/".into(),
        database: if s.store.is_shared() {
            StoreKind::Postgres
        } else {
            StoreKind::Sqlite
        },
    }))
}
