//! The service: an axum router over the REST API (`/api`), one module per resource (its
//! types, validation, handlers and `router()`), merged here with the OpenAPI document that
//! the same handler annotations produce; the embedded dashboard (`/`); Server-Sent Events
//! of a job's lines (`feed`); Rerun's viewer and the live proxy's readers. Jobs are the
//! engine's (`crate::jobs`), rows the store's (`crate::store`). [`app`]`(state)` is a plain
//! router, so tests drive it in-process (`oneshot`) or over a real `TcpListener`.
//!
//! The API never runs models, SQLite or large serialisation on the async threads.

mod common;
mod datasets;
mod error;
mod evaluations;
mod extract;
mod feed;
mod health;
mod listener;
mod live;
mod maps;
mod metrics;
mod missions;
mod models;
mod openapi;
mod params;
mod registry;
mod reports;
mod security;
mod sessions;
mod state;
mod trainings;
mod viewer;

pub use crate::jobs::{CancelReason, EvalSpec, JobKind, JobStatus, Limits, MissionOutcome, MissionSpec, TrainingSpec};
pub use crate::store::{DatabaseUrl, JobRow, Store};
pub use crate::world::upload::{DatasetSummary, UploadError, UploadLimits, unpack_dataset};
pub use error::{ApiError, ErrorBody};
pub use extract::MAX_BODY_BYTES;
pub use listener::ConnectionLimits;
pub use live::LiveOptions;
pub use maps::MAX_MAP_SIDE;
pub use state::{AppState, Security, StateOptions, start};

use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use utoipa::OpenApi;
use utoipa_axum::router::OpenApiRouter;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "mapswarm",
        description = "A robot team that classifies a map from small local views: missions, evaluations, recordings."
    ),
    components(schemas(error::ErrorBody, error::ErrorDetail))
)]
struct ApiDoc;

/// Every resource's routes, and the OpenAPI document they make.
fn resources() -> (Router<AppState>, utoipa::openapi::OpenApi) {
    OpenApiRouter::with_openapi(ApiDoc::openapi())
        .merge(health::router())
        .merge(models::router())
        .merge(datasets::router())
        .merge(maps::router())
        .merge(missions::router())
        .merge(evaluations::router())
        .merge(trainings::router())
        .merge(reports::router())
        .merge(registry::router())
        .merge(sessions::router())
        .split_for_parts()
}

/// The OpenAPI 3 document as the handlers' annotations make it, with the bearer scheme;
/// `token_required` puts it on every operation but the public ones.
pub fn openapi(token_required: bool) -> utoipa::openapi::OpenApi {
    openapi::with_bearer(resources().1, token_required)
}

const INDEX_HTML: &str = include_str!("../../web/index.html");
/// The dashboard's ES modules, served at `/js/NAME`.
const WEB_MODULES: [(&str, &str); 11] = [
    ("api.js", include_str!("../../web/js/api.js")),
    ("catalogue.js", include_str!("../../web/js/catalogue.js")),
    ("dom.js", include_str!("../../web/js/dom.js")),
    ("evaluations.js", include_str!("../../web/js/evaluations.js")),
    ("main.js", include_str!("../../web/js/main.js")),
    ("mission.js", include_str!("../../web/js/mission.js")),
    ("missions.js", include_str!("../../web/js/missions.js")),
    ("models.js", include_str!("../../web/js/models.js")),
    ("plot.js", include_str!("../../web/js/plot.js")),
    ("tabs.js", include_str!("../../web/js/tabs.js")),
    ("training.js", include_str!("../../web/js/training.js")),
];
const STYLE_CSS: &str = include_str!("../../web/style.css");

fn asset(content_type: &'static str, body: &'static str) -> Response {
    ([(header::CONTENT_TYPE, content_type), (header::CACHE_CONTROL, "no-cache")], body).into_response()
}

async fn web_module(axum::extract::Path(module): axum::extract::Path<String>) -> Result<Response, ApiError> {
    let (_, body) = WEB_MODULES
        .iter()
        .find(|(name, _)| *name == module)
        .ok_or_else(|| ApiError::NotFound("no such dashboard module".into()))?;
    Ok(asset("text/javascript; charset=utf-8", body))
}

async fn not_found() -> ApiError {
    ApiError::NotFound("no such endpoint".into())
}

/// The whole HTTP surface of a server with `state`.
pub fn app(state: AppState) -> Router {
    let (api, doc) = resources();
    let base = Arc::new(serde_json::to_value(openapi::with_bearer(doc, state.security.token.is_some())).unwrap_or_default());
    let doc_route = get(move |axum::extract::State(s): axum::extract::State<AppState>| {
        let base = base.clone();
        async move {
            let doc = tokio::task::spawn_blocking(move || openapi::document_now(&base, &s))
                .await
                .unwrap_or_default();
            axum::Json(doc)
        }
    });
    let live_readers = state
        .live_proxy
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .as_ref()
        .map(|p| p.readers())
        .unwrap_or_default();
    let mut router = Router::new()
        .route("/", get(|| async { asset("text/html; charset=utf-8", INDEX_HTML) }))
        .route("/js/{module}", get(web_module))
        .route("/style.css", get(|| async { asset("text/css; charset=utf-8", STYLE_CSS) }))
        .route("/api/openapi.json", doc_route)
        .merge(metrics::router())
        .merge(api)
        .merge(viewer::router())
        .merge(live_readers)
        .fallback(not_found)
        .layer(DefaultBodyLimit::max(MAX_BODY_BYTES))
        .layer(axum::middleware::from_fn_with_state(state.clone(), security::require_token))
        .layer(axum::middleware::from_fn_with_state(state.clone(), security::same_origin_writes));
    if let Some(cors) = security::cors(&state.security) {
        router = router.layer(cors);
    }
    router
        .layer(axum::middleware::from_fn_with_state(state.clone(), security::check_host))
        .layer(axum::middleware::from_fn(security::harden_response))
        .layer(tower_http::trace::TraceLayer::new_for_http())
        .with_state(state)
}

/// `mapswarm serve` options.
pub struct ServeOptions {
    pub bind: String,
    pub connections: ConnectionLimits,
    pub state: StateOptions,
}

/// How long after SIGTERM the server waits for clients before it closes their connections.
const SHUTDOWN_DEADLINE: Duration = Duration::from_secs(8);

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

/// Runs a worker (no HTTP) until SIGINT/SIGTERM, then gives its unfinished work back to
/// the shared queue.
pub async fn work(opts: StateOptions) -> anyhow::Result<()> {
    let state = tokio::task::spawn_blocking(move || start(&opts)).await??;
    tracing::info!(
        "mapswarm worker: {} model(s), {} thread(s)",
        state.models().len(),
        state.missions.workers
    );
    shutdown_signal().await;
    tracing::info!("worker stopping: giving unfinished work back");
    let _ = tokio::task::spawn_blocking(move || state.shutdown()).await;
    Ok(())
}

/// Runs the server until SIGINT/SIGTERM: then it stops accepting, stops running jobs at
/// their next step and gives them back to the queue (they run again at the next start),
/// and ends every event stream — within [`SHUTDOWN_DEADLINE`] and a little.
pub async fn serve(o: ServeOptions) -> anyhow::Result<()> {
    let listener = tokio::net::TcpListener::bind(&o.bind)
        .await
        .map_err(|e| anyhow::anyhow!("cannot bind {}: {e}", o.bind))?;
    let addr = listener.local_addr()?;
    let mut opts = o.state;
    if !addr.ip().is_unspecified() && !addr.ip().is_loopback() {
        opts.security.allowed_hosts.push(addr.ip().to_string());
    }
    let state = tokio::task::spawn_blocking(move || start(&opts)).await??;
    tracing::info!(
        "mapswarm serving {} model(s) on http://{addr} (data in {})",
        state.models().len(),
        state.store.dir.display()
    );
    let stopping = state.clone();
    let signalled = async move {
        shutdown_signal().await;
        tracing::info!("shutting down: stopping jobs and finishing recordings");
        let _ = tokio::task::spawn_blocking(move || stopping.shutdown()).await;
    };
    listener::serve(listener, app(state.clone()), o.connections, signalled, SHUTDOWN_DEADLINE).await;
    let _ = tokio::task::spawn_blocking(move || state.shutdown()).await;
    tracing::info!("stopped");
    Ok(())
}
