//! The service: an axum router over the REST API (`/api`), the OpenAPI document, the
//! embedded dashboard (`/`), jobs on a bounded pool of worker threads, Server-Sent Events of
//! a mission's steps, Rerun recordings and a SQLite store. The router is a plain
//! [`app`]`(state)` so tests drive it in-process or over a real `TcpListener`.
//!
//! The API never runs models on the async runtime: workers do, through the one mission loop.

mod error;
mod jobs;
mod routes;
mod state;
mod store;

pub use error::{ApiError, ErrorBody};
pub use jobs::{EvalSpec, MissionOutcome, MissionSpec};
pub use routes::{MAX_BODY_BYTES, MAX_MAP_SIDE};
pub use state::{AppState, StateOptions};
pub use store::{JobRow, Store};

use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use utoipa::OpenApi;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "mapswarm",
        description = "A robot team that classifies a map from small local views: missions, evaluations, recordings."
    ),
    paths(
        routes::health,
        routes::models,
        routes::datasets,
        routes::dataset_image,
        routes::upload_map,
        routes::get_map,
        routes::start_mission,
        routes::list_missions,
        routes::get_mission,
        routes::cancel_mission,
        routes::events,
        routes::recording,
        routes::mission_map_png,
        routes::start_evaluation,
        routes::list_evaluations,
        routes::get_evaluation,
        routes::cancel_evaluation,
        routes::report_csv,
    ),
    components(schemas(
        routes::Health,
        routes::ModelInfo,
        routes::DatasetInfo,
        routes::MapUploaded,
        routes::MissionRequest,
        routes::Accepted,
        routes::MissionView,
        routes::EvaluationRequest,
        routes::EvaluationView,
        error::ErrorBody,
        error::ErrorDetail,
    ))
)]
pub struct ApiDoc;

/// The OpenAPI 3 document, generated from the handlers' annotations.
pub fn openapi() -> utoipa::openapi::OpenApi {
    ApiDoc::openapi()
}

const INDEX_HTML: &str = include_str!("../../web/index.html");
const APP_JS: &str = include_str!("../../web/app.js");
const STYLE_CSS: &str = include_str!("../../web/style.css");

fn asset(content_type: &'static str, body: &'static str) -> Response {
    ([(header::CONTENT_TYPE, content_type), (header::CACHE_CONTROL, "no-cache")], body).into_response()
}

async fn not_found() -> ApiError {
    ApiError::not_found("no such endpoint")
}

/// The whole HTTP surface of a server with `state`.
pub fn app(state: AppState) -> Router {
    let api = Router::new()
        .route("/health", get(routes::health))
        .route("/openapi.json", get(|| async { axum::Json(openapi()) }))
        .route("/models", get(routes::models))
        .route("/datasets", get(routes::datasets))
        .route("/datasets/{name}/{split}/{file}", get(routes::dataset_image))
        .route("/maps", axum::routing::post(routes::upload_map))
        .route("/maps/{file}", get(routes::get_map))
        .route("/missions", get(routes::list_missions).post(routes::start_mission))
        .route("/missions/{id}", get(routes::get_mission).delete(routes::cancel_mission))
        .route("/missions/{id}/events", get(routes::events))
        .route("/missions/{id}/recording.rrd", get(routes::recording))
        .route("/missions/{id}/map.png", get(routes::mission_map_png))
        .route("/evaluations", get(routes::list_evaluations).post(routes::start_evaluation))
        .route("/evaluations/{id}", get(routes::get_evaluation).delete(routes::cancel_evaluation))
        .route("/evaluations/{id}/report.csv", get(routes::report_csv))
        .fallback(not_found)
        .layer(axum::middleware::from_fn_with_state(state.clone(), routes::require_token));
    Router::new()
        .route("/", get(|| async { asset("text/html; charset=utf-8", INDEX_HTML) }))
        .route("/app.js", get(|| async { asset("text/javascript; charset=utf-8", APP_JS) }))
        .route("/style.css", get(|| async { asset("text/css; charset=utf-8", STYLE_CSS) }))
        .nest("/api", api)
        .fallback(|| async { (StatusCode::NOT_FOUND, "not found") })
        .layer(DefaultBodyLimit::max(MAX_BODY_BYTES))
        .with_state(state)
}

/// `mapswarm serve` options.
pub struct ServeOptions {
    pub bind: String,
    pub data: std::path::PathBuf,
    pub models: std::path::PathBuf,
    pub token: Option<String>,
    pub workers: usize,
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}

/// Runs the server until SIGINT/SIGTERM: then it stops accepting, stops running jobs
/// (their recordings are finished and flushed) and marks unfinished jobs interrupted.
pub async fn serve(o: ServeOptions) -> anyhow::Result<()> {
    let state = AppState::new(&StateOptions {
        data: o.data.clone(),
        models: o.models.clone(),
        assets: crate::assets::assets_dir(),
        token: o.token,
        workers: o.workers,
        queue: 32,
    })?;
    let listener = tokio::net::TcpListener::bind(&o.bind)
        .await
        .map_err(|e| anyhow::anyhow!("cannot bind {}: {e}", o.bind))?;
    eprintln!(
        "mapswarm serving {} model(s) from {} on http://{} (data in {})",
        state.models.len(),
        o.models.display(),
        listener.local_addr()?,
        o.data.display()
    );
    let st = state.clone();
    axum::serve(listener, app(state.clone()))
        .with_graceful_shutdown(async move {
            shutdown_signal().await;
            eprintln!("shutting down: stopping jobs and finishing recordings");
            // Stop jobs first so that live event streams end and connections can close.
            let st2 = st.clone();
            let _ = tokio::task::spawn_blocking(move || st2.shutdown()).await;
        })
        .await?;
    state.shutdown();
    eprintln!("stopped");
    Ok(())
}
