//! `/api/viewer-session`: trades the bearer token for a short-lived cookie that lets the
//! hosted Rerun viewer (which cannot send a header) read recordings and the live proxy
//! through this server ([`super::security`]).

use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::error::ErrorBody;
use super::security::viewer_session_cookie;
use super::state::AppState;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(open_viewer_session))
}

/// A viewer session for this browser (an `HttpOnly`, `SameSite=Strict` cookie, an hour):
/// needs the bearer token; without a token configured there is nothing to open (204).
#[utoipa::path(post, path = "/api/viewer-session", tag = "service", responses(
    (status = 204, description = "the session cookie is set (or no token is needed)"), (status = 401, body = ErrorBody)))]
pub async fn open_viewer_session(State(s): State<AppState>) -> Response {
    match s.security.token.as_deref() {
        Some(token) => (StatusCode::NO_CONTENT, [(header::SET_COOKIE, viewer_session_cookie(token))]).into_response(),
        None => StatusCode::NO_CONTENT.into_response(),
    }
}
