//! `/api/evaluations`: run one of the paper's experiments as a job (validated, and sized
//! against the server's robot-step cap, before anything is stored), list, read, cancel and
//! delete them, and their report as CSV.

use std::sync::Arc;

use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::common::{
    Accepted, Cancelled, ListQuery, MAX_SEED, cancel_job, check_maps_fit, delete_job, find_model, in_range, job_progress, job_row,
    json_bytes, queue_job,
};
use super::error::{ApiError, ApiResult, ErrorBody};
use super::extract::{ApiJson, ApiPath, ApiQuery};
use super::params::{ExperimentName, PolicyName, SplitName};
use super::state::AppState;
use crate::brain::{FusionKind, LoadedModel, ModelKind};
use crate::eval::{EvalRequest, Experiment, Report};
use crate::jobs::{EvalSpec, JobKind, JobStatus};
use crate::store::JobRow;
use crate::world::{Links, Split};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(start_evaluation, list_evaluations))
        .routes(routes!(get_evaluation, delete_evaluation))
        .routes(routes!(cancel_evaluation))
        .routes(routes!(report_csv))
}

/// Seeds as a count 1..=20 (`5` → 0..5) or a list of 1 to 20 seeds, each 0..=2^53−1.
#[derive(Deserialize, ToSchema, Clone)]
#[serde(untagged)]
pub enum Seeds {
    Count(u64),
    List(Vec<u64>),
}

/// Most team sizes, seeds, compared models and removal counts one evaluation may list.
const MAX_LIST: usize = 20;

#[derive(Deserialize, ToSchema, Default)]
#[serde(deny_unknown_fields)]
pub struct EvaluationRequest {
    #[schema(min_length = 1, max_length = 200)]
    pub model: Option<String>,
    /// Dataset, built-in or uploaded (default: the model's).
    #[schema(pattern = "^[a-z0-9][a-z0-9-]{0,47}$", max_length = 48)]
    pub dataset: Option<String>,
    pub split: Option<SplitName>,
    pub experiment: Option<ExperimentName>,
    /// Team sizes, each 1..=1000.
    #[schema(min_items = 1, max_items = 20)]
    pub robots: Option<Vec<usize>>,
    #[schema(minimum = 1, maximum = 1000)]
    pub horizon: Option<usize>,
    pub seeds: Option<Seeds>,
    /// First N maps of the split (default 1000; at most the split's size).
    #[schema(minimum = 1, maximum = 1000000)]
    pub samples: Option<usize>,
    /// Models to compare on the same rows (default for `scale`: the Complete models of the same dataset).
    #[schema(max_items = 20)]
    pub compare: Option<Vec<String>>,
    /// The centralized model (default for `accuracy`: the central model of the same dataset).
    #[schema(min_length = 1, max_length = 200)]
    pub central: Option<String>,
    pub policy: Option<PolicyName>,
    /// Robots removed, each count below the team size (`removal`).
    #[schema(max_items = 20)]
    pub removed: Option<Vec<usize>>,
    #[schema(minimum = 0, maximum = 999)]
    pub removal_step: Option<usize>,
    /// Accuracy (%) the `horizon` experiment looks for.
    #[schema(minimum = 0, maximum = 100)]
    pub target: Option<f64>,
    /// How every row's links fail (for `links`, the jitter of its rows).
    pub links: Option<Links>,
    /// `links`: the drop rates p, a row each, each in [0, 1] (default 0, 0.1, 0.3, 0.5).
    #[schema(min_items = 1, max_items = 20)]
    pub drop_rates: Option<Vec<f64>>,
    /// `links`: rows with messages on time (false) and/or a step late (true) (default both).
    #[schema(min_items = 1, max_items = 2)]
    pub late: Option<Vec<bool>>,
}

/// Every row's links and, for the `links` experiment, its drop rates and lateness.
fn checked_links(r: &EvaluationRequest, experiment: Experiment) -> ApiResult<(Links, Vec<f64>, Vec<bool>)> {
    let links = r.links.unwrap_or_default();
    links.check().map_err(|e| ApiError::field("links", e))?;
    let drops = r.drop_rates.clone().unwrap_or_default();
    if r.drop_rates.is_some() && (drops.is_empty() || drops.len() > MAX_LIST) {
        return Err(ApiError::field("drop_rates", format!("give 1 to {MAX_LIST} drop rates")));
    }
    if let Some((k, p)) = drops.iter().enumerate().find(|(_, p)| !(0.0..=1.0).contains(*p)) {
        return Err(ApiError::field(format!("drop_rates[{k}]"), format!("{p} is not in [0, 1]")));
    }
    let late = r.late.clone().unwrap_or_default();
    if r.late.is_some() && (late.is_empty() || late.len() > 2) {
        return Err(ApiError::field("late", "give false, true or both"));
    }
    if experiment != Experiment::Links && (r.drop_rates.is_some() || r.late.is_some()) {
        return Err(ApiError::field(
            "drop_rates",
            "drop_rates and late are for the links experiment; set links for the others",
        ));
    }
    Ok((links, drops, late))
}

/// The rows the `links` experiment runs for each model and team size.
fn link_rows(experiment: Experiment, drops: &[f64], late: &[bool]) -> u64 {
    if experiment != Experiment::Links {
        return 1;
    }
    let count = |n: usize, default: usize| if n == 0 { default } else { n } as u64;
    count(drops.len(), crate::eval::DEFAULT_DROP_RATES.len()) * count(late.len(), 2)
}

fn checked_seeds(r: &EvaluationRequest) -> ApiResult<Vec<u64>> {
    let seeds = match r.seeds.clone().unwrap_or(Seeds::Count(1)) {
        // Checked before anything is allocated from it.
        Seeds::Count(n) => (0..in_range("seeds", Some(n), 1, 1, MAX_LIST as u64)?).collect(),
        Seeds::List(v) => v,
    };
    if seeds.is_empty() || seeds.len() > MAX_LIST {
        return Err(ApiError::field("seeds", format!("{} seeds: give 1 to {MAX_LIST}", seeds.len())));
    }
    for (k, &seed) in seeds.iter().enumerate() {
        in_range(&format!("seeds[{k}]"), Some(seed), 0, 0, MAX_SEED)?;
    }
    Ok(seeds)
}

fn checked_robots(r: &EvaluationRequest, experiment: Experiment) -> ApiResult<Vec<usize>> {
    let default_robots = match experiment {
        Experiment::Accuracy | Experiment::Horizon => vec![1, 5, 10],
        Experiment::Scale => vec![5, 10, 20, 40, 80],
        Experiment::Removal => vec![20],
        Experiment::Links => vec![5, 20, 80],
    };
    let robots = r.robots.clone().unwrap_or(default_robots);
    if robots.is_empty() || robots.len() > MAX_LIST {
        return Err(ApiError::field("robots", format!("give 1 to {MAX_LIST} team sizes")));
    }
    for (k, &n) in robots.iter().enumerate() {
        in_range(&format!("robots[{k}]"), Some(n), 1, 1, 1000)?;
    }
    Ok(robots)
}

fn team_models(s: &AppState, names: &[String], like: &LoadedModel, field: &str) -> ApiResult<Vec<Arc<LoadedModel>>> {
    if names.len() > MAX_LIST {
        return Err(ApiError::field(field, format!("at most {MAX_LIST} models")));
    }
    names
        .iter()
        .map(|n| {
            let m = find_model(s, Some(n), field)?;
            if m.card.kind != ModelKind::Team || m.card.team.map_size != like.card.team.map_size {
                return Err(ApiError::field(field, format!("'{n}' is not a team model for the same maps")));
            }
            Ok(m)
        })
        .collect()
}

fn compared_models(s: &AppState, r: &EvaluationRequest, model: &LoadedModel, experiment: Experiment) -> ApiResult<Vec<Arc<LoadedModel>>> {
    match (&r.compare, experiment) {
        (Some(names), _) => team_models(s, names, model, "compare"),
        (None, Experiment::Scale) => Ok(s
            .models()
            .values()
            .filter(|m| {
                m.name != model.name
                    && m.card.dataset == model.card.dataset
                    && m.card.brain.as_ref().map(|b| b.fusion) == Some(FusionKind::Complete)
            })
            .cloned()
            .collect()),
        (None, _) => Ok(vec![]),
    }
}

fn central_model(s: &AppState, r: &EvaluationRequest, model: &LoadedModel, experiment: Experiment) -> ApiResult<Option<Arc<LoadedModel>>> {
    match (&r.central, experiment) {
        (Some(n), _) => {
            let m = find_model(s, Some(n), "central")?;
            if m.card.kind != ModelKind::Central {
                return Err(ApiError::field("central", format!("'{n}' is not a centralized model")));
            }
            Ok(Some(m))
        }
        (None, Experiment::Accuracy) => Ok(s
            .models()
            .values()
            .find(|m| m.card.kind == ModelKind::Central && m.card.dataset == model.card.dataset)
            .cloned()),
        (None, _) => Ok(None),
    }
}

fn checked_removal(r: &EvaluationRequest, experiment: Experiment, robots: &[usize], horizon: usize) -> ApiResult<Vec<usize>> {
    let removed = r.removed.clone().unwrap_or_default();
    if removed.len() > MAX_LIST {
        return Err(ApiError::field("removed", format!("at most {MAX_LIST} removal counts")));
    }
    in_range("removal_step", r.removal_step, 0, 0, 999)?;
    // Checked on every experiment, so that no value is taken without a look; the removal
    // experiment removes from its first team, the others from every team.
    let smallest = if experiment == Experiment::Removal {
        robots[0]
    } else {
        robots.iter().copied().min().unwrap_or(1)
    };
    if let Some(bad) = removed.iter().find(|&&k| k >= smallest) {
        return Err(ApiError::field("removed", format!("cannot remove {bad} of {smallest} robots")));
    }
    if let Some(st) = r.removal_step
        && st >= horizon
    {
        return Err(ApiError::field("removal_step", format!("{st} is not below the horizon {horizon}")));
    }
    Ok(removed)
}

/// An evaluation checked, and the models a worker must hold to run it.
pub fn validate_evaluation(s: &AppState, r: &EvaluationRequest) -> ApiResult<(EvalSpec, Vec<String>)> {
    let model = find_model(s, r.model.as_deref(), "model")?;
    if model.card.kind != ModelKind::Team {
        return Err(ApiError::field(
            "model",
            format!("'{}' is a centralized model: evaluations run robot teams", model.name),
        ));
    }
    let experiment: Experiment = r.experiment.unwrap_or(ExperimentName::Accuracy).into();
    let robots = checked_robots(r, experiment)?;
    let default_t = if experiment == Experiment::Horizon {
        30
    } else {
        model.card.team.horizon
    };
    let horizon = in_range("horizon", r.horizon, default_t, 1, 1000)?;
    let seeds = checked_seeds(r)?;
    let removed = checked_removal(r, experiment, &robots, horizon)?;
    let (links, drop_rates, late) = checked_links(r, experiment)?;
    let target = r.target.unwrap_or(97.0);
    if !(target.is_finite() && (0.0..=100.0).contains(&target)) {
        return Err(ApiError::field("target", format!("{target} is not a percentage")));
    }
    let dataset = r.dataset.clone().unwrap_or_else(|| model.card.dataset.clone());
    let split: Split = r.split.unwrap_or(SplitName::Test).into();
    in_range("samples", r.samples, 1, 1, 1_000_000)?;
    let compare = compared_models(s, r, &model, experiment)?;
    let central = central_model(s, r, &model, experiment)?;
    let ds = s.dataset(&dataset, split).map_err(|e| ApiError::field("dataset", e))?;
    check_maps_fit(&model, &dataset, ds.as_ref(), "dataset")?;
    let samples = in_range("samples", r.samples, 1000.min(ds.len()), 1, ds.len())?;
    let rows_per_map = (1 + compare.len()) as u64
        * if experiment == Experiment::Removal {
            removed.len().max(robots[0] / 2) as u64 * robots[0] as u64
        } else {
            robots.iter().map(|&n| n as u64).sum::<u64>() * link_rows(experiment, &drop_rates, &late)
        };
    let work = rows_per_map * samples as u64 * horizon as u64 * seeds.len() as u64;
    super::state::check_job_size(&s.limits, "samples", work)?;
    let request = EvalRequest {
        experiment,
        dataset: dataset.clone(),
        split,
        robots,
        horizon,
        seeds,
        samples: Some(samples),
        offset: 0,
        policy: r.policy.unwrap_or(PolicyName::Learned).into(),
        delta: None,
        range: None,
        speed: None,
        removed,
        removal_step: r.removal_step,
        target,
        links,
        drop_rates,
        late,
    };
    let spec = EvalSpec {
        model: model.name.clone(),
        compare: compare.iter().map(|m| m.name.clone()).collect(),
        central: central.as_ref().map(|m| m.name.clone()),
        request,
    };
    let needs = std::iter::once(&model)
        .chain(&compare)
        .chain(&central)
        .map(|m| m.name.clone())
        .collect();
    Ok((spec, needs))
}

#[utoipa::path(post, path = "/api/evaluations", tag = "evaluations", request_body = EvaluationRequest,
    responses(
        (status = 202, description = "queued", body = Accepted),
        (status = 400, description = "not one JSON value", body = ErrorBody),
        (status = 401, body = ErrorBody),
        (status = 413, body = ErrorBody),
        (status = 415, body = ErrorBody),
        (status = 422, description = "a field is wrong, or the job is over the size cap", body = ErrorBody),
        (status = 429, description = "the evaluation queue is full", body = ErrorBody),
        (status = 503, body = ErrorBody)))]
pub async fn start_evaluation(
    State(s): State<AppState>,
    ApiJson(req): ApiJson<EvaluationRequest>,
) -> ApiResult<(StatusCode, axum::Json<Accepted>)> {
    let accepted = s
        .blocking(move |s| {
            let (spec, needs) = validate_evaluation(s, &req)?;
            let request = serde_json::to_value(&spec).map_err(anyhow::Error::from)?;
            queue_job(s, JobKind::Evaluation, &request, &needs)
        })
        .await?;
    Ok((StatusCode::ACCEPTED, axum::Json(accepted)))
}

#[derive(Serialize, ToSchema)]
pub struct EvaluationView {
    pub id: String,
    pub status: JobStatus,
    pub error: Option<String>,
    pub progress: f64,
    #[schema(value_type = Object)]
    pub spec: serde_json::Value,
    #[schema(value_type = Option<Object>)]
    pub report: Option<serde_json::Value>,
    pub csv_url: String,
    pub created: f64,
    pub updated: f64,
}

fn evaluation_view(s: &AppState, row: JobRow) -> EvaluationView {
    let progress = job_progress(&row, s.live_job(&row.id).as_deref());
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

#[utoipa::path(get, path = "/api/evaluations", tag = "evaluations", params(ListQuery),
    responses(
        (status = 200, body = [EvaluationView]),
        (status = 400, body = ErrorBody),
        (status = 401, body = ErrorBody),
        (status = 422, body = ErrorBody)))]
pub async fn list_evaluations(State(s): State<AppState>, ApiQuery(q): ApiQuery<ListQuery>) -> ApiResult<Response> {
    let limit = q.limit()?;
    s.blocking(move |s| {
        let rows = s.store.jobs(JobKind::Evaluation, limit)?;
        json_bytes(&rows.into_iter().map(|r| evaluation_view(s, r)).collect::<Vec<_>>())
    })
    .await
}

#[utoipa::path(get, path = "/api/evaluations/{id}", tag = "evaluations", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$")),
    responses((status = 200, body = EvaluationView), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn get_evaluation(State(s): State<AppState>, ApiPath(id): ApiPath<String>) -> ApiResult<Response> {
    s.blocking(move |s| json_bytes(&evaluation_view(s, job_row(s, &id, JobKind::Evaluation)?)))
        .await
}

#[utoipa::path(delete, path = "/api/evaluations/{id}", tag = "evaluations", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$")),
    responses(
        (status = 204, description = "deleted"),
        (status = 401, body = ErrorBody),
        (status = 404, body = ErrorBody),
        (status = 409, description = "still queued or running: cancel it first", body = ErrorBody)))]
pub async fn delete_evaluation(State(s): State<AppState>, ApiPath(id): ApiPath<String>) -> ApiResult<StatusCode> {
    s.blocking(move |s| delete_job(s, &id, JobKind::Evaluation)).await?;
    Ok(StatusCode::NO_CONTENT)
}

#[utoipa::path(post, path = "/api/evaluations/{id}/cancel", tag = "evaluations", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$")),
    responses((status = 200, body = Cancelled), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn cancel_evaluation(State(s): State<AppState>, ApiPath(id): ApiPath<String>) -> ApiResult<axum::Json<Cancelled>> {
    s.blocking(move |s| Ok(axum::Json(cancel_job(s, &id, JobKind::Evaluation)?))).await
}

#[utoipa::path(get, path = "/api/evaluations/{id}/report.csv", tag = "evaluations", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$")),
    responses(
        (status = 200, content_type = "text/csv", body = String),
        (status = 401, body = ErrorBody),
        (status = 404, body = ErrorBody),
        (status = 409, description = "no report yet", body = ErrorBody)))]
pub async fn report_csv(State(s): State<AppState>, ApiPath(id): ApiPath<String>) -> ApiResult<Response> {
    s.blocking(move |s| {
        let row = job_row(s, &id, JobKind::Evaluation)?;
        let Some(report) = row.result else {
            return Err(ApiError::Conflict(format!(
                "the evaluation is {}; it has no report yet",
                row.status.as_str()
            )));
        };
        let report: Report = serde_json::from_value(report).map_err(anyhow::Error::from)?;
        Ok((
            [
                (header::CONTENT_TYPE, "text/csv".to_string()),
                (header::CONTENT_DISPOSITION, format!("attachment; filename=\"{}.csv\"", row.id)),
            ],
            report.to_csv(),
        )
            .into_response())
    })
    .await
}
