//! `/api/workers`: the processes that run this deployment's jobs. With PostgreSQL, every
//! `mapswarm worker` and every server with claiming threads is entered in the `workers`
//! table and renews its entry while it runs (alive: renewed within three leases), so an
//! operator sees a machine join or die. With SQLite, the one entry is this server's own pools.

use axum::extract::State;
use axum::response::Response;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::common::json_bytes;
use super::error::{ApiResult, ErrorBody};
use super::state::AppState;
use crate::store::WorkerRow;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(list_workers))
}

/// The processes running jobs, oldest first.
#[utoipa::path(get, path = "/api/workers", tag = "service", responses(
    (status = 200, body = Vec<WorkerRow>), (status = 401, body = ErrorBody)))]
pub async fn list_workers(State(s): State<AppState>) -> ApiResult<Response> {
    s.blocking(|s| json_bytes(&workers(s)?)).await
}

/// The processes running this deployment's jobs: the store's entries, or this server's own
/// pools on SQLite.
pub fn workers(s: &AppState) -> ApiResult<Vec<WorkerRow>> {
    Ok(match s.store.shared() {
        Some(pg) => pg.workers(s.lease_s)?,
        None => vec![WorkerRow {
            id: "local".into(),
            host: "this server".into(),
            pid: std::process::id(),
            threads: s.missions.workers + s.evaluations.workers,
            models: s.models().keys().cloned().collect(),
            started: s.started,
            running: s.live.lock().unwrap_or_else(|p| p.into_inner()).keys().cloned().collect(),
            seen_s_ago: 0.0,
            alive: !s.is_stopping(),
        }],
    })
}
