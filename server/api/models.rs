//! `/api/models`: the loaded models with their settings, validation accuracy and the test
//! rows of their committed report.

use axum::extract::State;
use axum::response::Response;
use serde::Serialize;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::common::json_bytes;
use super::error::{ApiResult, ErrorBody};
use super::state::AppState;
use crate::brain::{FusionKind, LoadedModel, ModelKind};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(list_models))
}

#[derive(Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ModelKindName {
    Team,
    Central,
}

#[derive(Serialize, ToSchema)]
#[serde(rename_all = "kebab-case")]
pub enum FusionName {
    Star,
    Complete,
    GnnMean,
    Attention,
    Central,
}

#[derive(Serialize, ToSchema)]
pub struct ModelInfo {
    /// The directory name, e.g. `mnist-star4`.
    pub name: String,
    pub kind: ModelKindName,
    pub fusion: FusionName,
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
    #[schema(value_type = Option<Object>)]
    pub test_accuracy: Option<serde_json::Value>,
    #[schema(value_type = Object)]
    pub training: serde_json::Value,
}

fn model_info(m: &LoadedModel) -> ModelInfo {
    let c = &m.card;
    let fusion = match (c.kind, c.brain.as_ref().map(|b| b.fusion)) {
        (ModelKind::Central, _) => FusionName::Central,
        (_, Some(FusionKind::Complete)) => FusionName::Complete,
        (_, Some(FusionKind::GnnMean)) => FusionName::GnnMean,
        (_, Some(FusionKind::Attention)) => FusionName::Attention,
        _ => FusionName::Star,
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
        kind: match c.kind {
            ModelKind::Team => ModelKindName::Team,
            _ => ModelKindName::Central,
        },
        fusion,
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
        training: serde_json::to_value(&c.training).unwrap_or_else(|_| serde_json::json!({})),
    }
}

#[utoipa::path(get, path = "/api/models", tag = "service", responses((status = 200, body = [ModelInfo]), (status = 401, body = ErrorBody)))]
pub async fn list_models(State(s): State<AppState>) -> ApiResult<Response> {
    s.blocking(|s| json_bytes(&s.models().values().map(|m| model_info(m)).collect::<Vec<_>>()))
        .await
}
