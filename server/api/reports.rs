//! `/api/reports`: the committed reports that no single evaluation job makes, read from
//! `assets/reports/`: Table III's training time of Complete-⟨N⟩ against Star-⟨5⟩
//! (`mapswarm training-time`, [`crate::train::TimeToTargetReport`]), and the comparisons
//! beyond the paper ([`Committed`]: the four fusions on 5…80 robots, accuracy as links fail),
//! each an evaluation report made by `mapswarm eval`.

use axum::extract::State;
use axum::response::Response;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::common::json_bytes;
use super::error::{ApiError, ApiResult, ErrorBody};
use super::extract::ApiPath;
use super::state::AppState;
use crate::train::TimeToTargetReport;

/// Where the committed Table III report lives under the assets.
pub const TRAINING_TIME_REPORT: &str = "reports/mnist-training-time.json";

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(training_time))
        .routes(routes!(committed_report))
}

/// A committed evaluation report.
#[derive(serde::Deserialize, Clone, Copy)]
#[serde(rename_all = "lowercase")]
pub enum Committed {
    /// Star-⟨5⟩, Complete-⟨5⟩, gnn-mean and attention, trained alike on 5, tested on 5…80.
    Fusions,
    /// The same four as links fail: accuracy against the drop rate, on time and a step late.
    Links,
}

impl Committed {
    fn file(self) -> &'static str {
        match self {
            Committed::Fusions => "reports/mnist-fusions.json",
            Committed::Links => "reports/mnist-links.json",
        }
    }
}

/// A committed evaluation report (`fusions` or `links`), as `mapswarm eval` wrote it.
#[utoipa::path(get, path = "/api/reports/{name}", tag = "service",
    params(("name" = String, Path, pattern = "^(fusions|links)$")),
    responses((status = 200, body = Object), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn committed_report(State(s): State<AppState>, ApiPath(name): ApiPath<Committed>) -> ApiResult<Response> {
    s.blocking(move |_| {
        let path = crate::assets::assets_dir().join(name.file());
        let text = std::fs::read_to_string(&path).map_err(|_| ApiError::NotFound("that report is not installed".into()))?;
        let report: crate::eval::Report = serde_json::from_str(&text).map_err(anyhow::Error::from)?;
        json_bytes(&report)
    })
    .await
}

/// Table III: the training time each Complete-⟨N⟩ model needed (or its cap, not reached) to
/// reach Star-⟨5⟩'s validation accuracy at N robots.
#[utoipa::path(get, path = "/api/reports/training-time", tag = "service", responses(
    (status = 200, body = TimeToTargetReport), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn training_time(State(s): State<AppState>) -> ApiResult<Response> {
    s.blocking(|_| {
        let path = crate::assets::assets_dir().join(TRAINING_TIME_REPORT);
        let text = std::fs::read_to_string(&path).map_err(|_| ApiError::NotFound("no training-time report is installed".into()))?;
        let report: TimeToTargetReport = serde_json::from_str(&text).map_err(anyhow::Error::from)?;
        json_bytes(&report)
    })
    .await
}
