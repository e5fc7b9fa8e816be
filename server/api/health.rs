//! `/api/health`: whether the server is up, stopping, and how its queues are doing. It
//! reads only counters (no store, no token), so it answers fast whatever else runs.

use axum::Json;
use axum::extract::State;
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
}

#[utoipa::path(get, path = "/api/health", tag = "service", responses((status = 200, body = Health)))]
pub async fn health(State(s): State<AppState>) -> Json<Health> {
    Json(Health {
        status: if s.is_stopping() {
            ServerStatus::Stopping
        } else {
            ServerStatus::Ok
        },
        version: env!("CARGO_PKG_VERSION").into(),
        models: s.models.len(),
        workers: s.missions.workers,
        queue_capacity: s.missions.capacity,
        missions: (&s.missions).into(),
        evaluations: (&s.evaluations).into(),
        unfinished_jobs: s.live.lock().map(|l| l.len()).unwrap_or(0),
        token_required: s.security.token.is_some(),
        disk_used: s.disk_used.load(std::sync::atomic::Ordering::Relaxed),
        disk_quota: s.limits.disk_quota_bytes,
        max_job_robot_steps: s.limits.max_job_robot_steps,
    })
}
