//! `/api/health`: whether the server is up, stopping, and how its queues are doing. It
//! reads only counters (no store, no token), so it answers fast whatever else runs.

use axum::Json;
use axum::extract::State;
use axum::http::{HeaderMap, header};
use serde::Serialize;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::state::{AppState, JobQueue};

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
    /// Jobs queued or running now.
    pub unfinished_jobs: usize,
    /// Whether `/api` (but this route and the OpenAPI document) needs a bearer token.
    pub token_required: bool,
    /// Bytes of recordings, step logs and uploads, and the quota they are kept under.
    pub disk_used: u64,
    pub disk_quota: u64,
    pub max_job_robot_steps: u64,
    /// The live Rerun proxy every running mission streams into
    /// (`rerun --connect <this>`), if it runs.
    pub rerun_proxy: Option<String>,
    /// The Rerun web viewer served here (`/viewer/?url=<recording URL>`).
    pub viewer: String,
    /// SQLite, or PostgreSQL shared past this machine (then `workers` are this node's
    /// claiming threads, and `unfinished_jobs` counts its trainings only).
    pub database: StoreKind,
}

/// The proxy's URL as the caller reaches this server: the same host, the proxy's port.
fn proxy_url(headers: &HeaderMap, port: u16) -> String {
    let host = headers
        .get(header::HOST)
        .and_then(|h| h.to_str().ok())
        .map(|h| match h.rsplit_once(':') {
            Some((name, p)) if !name.is_empty() && p.bytes().all(|b| b.is_ascii_digit()) => name.to_string(),
            _ => h.to_string(),
        })
        .unwrap_or_else(|| "127.0.0.1".into());
    format!("rerun+http://{host}:{port}/proxy")
}

#[utoipa::path(get, path = "/api/health", tag = "service", responses((status = 200, body = Health)))]
pub async fn health(State(s): State<AppState>, headers: HeaderMap) -> Json<Health> {
    Json(Health {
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
        rerun_proxy: s.live_port.map(|port| proxy_url(&headers, port)),
        viewer: "/viewer/".into(),
        database: if s.store.shared().is_some() {
            StoreKind::Postgres
        } else {
            StoreKind::Sqlite
        },
    })
}
