//! Who may call the server and how its answers protect a browser: the bearer token on
//! `/api` (all of it but health and the OpenAPI document), the `Host` check against DNS
//! rebinding, the same-origin rule for requests that change something (CORS only for
//! configured origins), security headers on every response, and every bare 404/405 the
//! router makes turned into the API's error shape.

use axum::extract::{Request, State};
use axum::http::{HeaderMap, HeaderValue, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::error::ApiError;
use super::state::{AppState, Security};

/// Routes anyone may read, with or without the token.
const PUBLIC_API: [&str; 2] = ["/api/health", "/api/openapi.json"];

const CONTENT_SECURITY_POLICY: &str = "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; \
     connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'; form-action 'self'";

/// Host names that are this machine whatever the bind address.
fn is_loopback_name(host: &str) -> bool {
    matches!(host, "localhost" | "127.0.0.1" | "[::1]" | "::1") || host.ends_with(".localhost")
}

/// `host[:port]` without the port (IPv6 literals keep their brackets).
fn host_without_port(authority: &str) -> &str {
    if authority.starts_with('[') {
        return authority.split_inclusive(']').next().unwrap_or(authority);
    }
    authority.rsplit_once(':').map(|(h, _)| h).unwrap_or(authority)
}

fn host_allowed(security: &Security, authority: &str) -> bool {
    let authority = authority.to_ascii_lowercase();
    let host = host_without_port(&authority);
    is_loopback_name(host)
        || security
            .allowed_hosts
            .iter()
            .any(|a| a == "*" || a.eq_ignore_ascii_case(host) || a.eq_ignore_ascii_case(&authority))
}

fn request_authority(req: &Request) -> Option<String> {
    req.headers()
        .get(header::HOST)
        .and_then(|h| h.to_str().ok())
        .map(str::to_string)
        .or_else(|| req.uri().authority().map(|a| a.to_string()))
}

/// Refuses a request whose `Host` is not this server's (a DNS-rebinding page's name).
pub async fn check_host(State(s): State<AppState>, req: Request, next: Next) -> Response {
    if let Some(authority) = request_authority(&req)
        && !host_allowed(&s.security, &authority)
    {
        let shown: String = authority.chars().take(100).collect();
        return ApiError::Forbidden(format!(
            "host '{shown}' is not this server's; start it with --allowed-host {}",
            host_without_port(&shown)
        ))
        .into_response();
    }
    next.run(req).await
}

fn changes_something(method: &Method) -> bool {
    !matches!(*method, Method::GET | Method::HEAD | Method::OPTIONS)
}

/// A browser page of another origin may not start, cancel or delete anything unless that
/// origin is configured for CORS.
pub async fn same_origin_writes(State(s): State<AppState>, req: Request, next: Next) -> Response {
    if changes_something(req.method())
        && let Some(origin) = req.headers().get(header::ORIGIN).and_then(|o| o.to_str().ok())
    {
        let own = request_authority(&req).unwrap_or_default();
        let same = origin.split_once("://").is_some_and(|(_, rest)| rest.eq_ignore_ascii_case(&own));
        let configured = s.security.cors_origins.iter().any(|o| o.eq_ignore_ascii_case(origin));
        if !same && !configured {
            let shown: String = origin.chars().take(100).collect();
            return ApiError::Forbidden(format!("requests from the page at '{shown}' may not change anything here")).into_response();
        }
    }
    next.run(req).await
}

fn authorized(headers: &HeaderMap, token: &str) -> bool {
    let Some(value) = headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()) else {
        return false;
    };
    let Some(given) = value.strip_prefix("Bearer ") else { return false };
    // constant-time comparison
    given.len() == token.len() && given.bytes().zip(token.bytes()).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0
}

/// With a token, every `/api` route but [`PUBLIC_API`] needs `Authorization: Bearer <token>`.
pub async fn require_token(State(s): State<AppState>, req: Request, next: Next) -> Response {
    let path = req.uri().path();
    let guarded = path.starts_with("/api/") && !PUBLIC_API.contains(&path) && req.method() != Method::OPTIONS;
    if let (true, Some(token)) = (guarded, s.security.token.as_deref())
        && !authorized(req.headers(), token)
    {
        return ApiError::Unauthorized.into_response();
    }
    next.run(req).await
}

fn is_json(resp: &Response) -> bool {
    resp.headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"))
}

/// Security headers on every response (a page with a policy of its own, the Rerun viewer,
/// keeps it); a router-made 404 or 405 (no JSON body) gets the
/// API's error body, keeping its `Allow` header.
pub async fn harden_response(req: Request, next: Next) -> Response {
    let method = req.method().clone();
    let mut resp = next.run(req).await;
    let status = resp.status();
    if matches!(status, StatusCode::NOT_FOUND | StatusCode::METHOD_NOT_ALLOWED) && !is_json(&resp) {
        let allow = resp.headers().get(header::ALLOW).cloned();
        resp = if status == StatusCode::NOT_FOUND {
            ApiError::NotFound("no such endpoint".into()).into_response()
        } else {
            let allowed = allow.as_ref().and_then(|a| a.to_str().ok()).unwrap_or("").to_string();
            ApiError::MethodNotAllowed(format!("{method} is not allowed here (allowed: {allowed})")).into_response()
        };
        if let Some(allow) = allow {
            resp.headers_mut().insert(header::ALLOW, allow);
        }
    }
    let h = resp.headers_mut();
    if !h.contains_key(header::CONTENT_SECURITY_POLICY) {
        h.insert(header::CONTENT_SECURITY_POLICY, HeaderValue::from_static(CONTENT_SECURITY_POLICY));
    }
    h.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    h.insert(header::REFERRER_POLICY, HeaderValue::from_static("no-referrer"));
    h.insert("cross-origin-opener-policy", HeaderValue::from_static("same-origin"));
    resp
}

/// CORS for the configured origins only (none by default: no CORS headers at all).
pub fn cors(security: &Security) -> Option<tower_http::cors::CorsLayer> {
    if security.cors_origins.is_empty() {
        return None;
    }
    let origins: Vec<HeaderValue> = security.cors_origins.iter().filter_map(|o| HeaderValue::from_str(o).ok()).collect();
    Some(
        tower_http::cors::CorsLayer::new()
            .allow_origin(origins)
            .allow_methods([Method::GET, Method::POST, Method::DELETE])
            .allow_headers([header::AUTHORIZATION, header::CONTENT_TYPE]),
    )
}
