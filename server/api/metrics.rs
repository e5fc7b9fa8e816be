//! `GET /metrics`: the operators' view in the Prometheus (OpenMetrics) text format, written
//! by `prometheus-client`: jobs by kind and status (a queue's depth is `status="queued"`),
//! how long finished jobs took from submission to their end (a histogram), the workers
//! alive, the store errors requests met, and the robot-steps this process's missions and
//! evaluations ran (`rate()` of it is robot-steps per second). Jobs and workers come from
//! the store, so every API node of a deployment reports the same ones. Behind the token,
//! as every `/api` route is.

use axum::Router;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

use super::error::{ApiError, ApiResult};
use super::state::AppState;
use crate::jobs::metrics::KindLabel;

/// Finished jobs the duration histogram is built from, newest first.
const DURATIONS_KEPT: usize = 10_000;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct JobLabels {
    kind: String,
    status: String,
}

pub fn router() -> Router<AppState> {
    Router::new().route("/metrics", get(metrics))
}

async fn metrics(State(s): State<AppState>) -> ApiResult<Response> {
    let text = s.blocking(render).await?;
    Ok((
        [(header::CONTENT_TYPE, "application/openmetrics-text; version=1.0.0; charset=utf-8")],
        text,
    )
        .into_response())
}

/// Every metric, read now.
fn render(s: &AppState) -> ApiResult<String> {
    let mut registry = Registry::with_prefix("mapswarm");
    let jobs = Family::<JobLabels, Gauge>::default();
    for (kind, status, count) in s.store.job_counts()? {
        jobs.get_or_create(&JobLabels { kind, status }).set(count as i64);
    }
    registry.register("jobs", "Jobs in the store, by kind and status", jobs);
    let durations = Family::<KindLabel, Histogram>::new_with_constructor(|| Histogram::new(exponential_buckets(0.1, 4.0, 10)));
    for (kind, seconds) in s.store.finished_durations(DURATIONS_KEPT)? {
        durations.get_or_create(&KindLabel { kind }).observe(seconds);
    }
    registry.register(
        "job_duration_seconds",
        "Finished jobs' time from submission to end (the last 10,000)",
        durations,
    );
    let alive = Gauge::<i64>::default();
    alive.set(super::registry::workers(s)?.iter().filter(|w| w.alive).count() as i64);
    registry.register("workers_alive", "Processes running jobs that renewed their entry lately", alive);
    registry.register("store_errors", "Requests that met a store error", s.metrics.store_errors.clone());
    registry.register(
        "robot_steps",
        "Robot-steps run by this process's missions and evaluations",
        s.metrics.robot_steps.clone(),
    );
    let mut out = String::new();
    encode(&mut out, &registry).map_err(|e| ApiError::Internal(anyhow::anyhow!("encoding the metrics: {e}")))?;
    Ok(out)
}
