//! `/api/workers`: the processes that run this deployment's jobs. Every process with
//! claiming threads — a server, or a `mapswarm worker` on a shared store — is entered in
//! the store's registry and renews its entry while it runs (alive: renewed within three
//! leases), so an operator sees a machine join or die.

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

/// The processes running this deployment's jobs, as the store's registry has them.
pub fn workers(s: &AppState) -> ApiResult<Vec<WorkerRow>> {
    Ok(s.store.workers(s.lease_s)?)
}
