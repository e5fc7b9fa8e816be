//! Who may call the server and how its answers protect a browser: the bearer token on
//! `/api` (all of it but health and the OpenAPI document) and on the live Rerun proxy's
//! read methods, the `Host` check against DNS rebinding, the same-origin rule for requests
//! that change something (CORS only for configured origins), security headers on every
//! response, and every bare 404/405 the router makes turned into the API's error shape.
//!
//! The hosted Rerun viewer cannot send a header. So a recording's URL, as a token holder is
//! given it, carries a ticket (`?ticket=EXPIRY.MAC`, an HMAC under the token of that path
//! and its expiry, an hour); and the live proxy takes a viewer session (`POST
//! /api/viewer-session`): an `HttpOnly`, `SameSite=Strict` cookie, an HMAC of its expiry,
//! good for reading (`GET` on `/api`, the proxy's read methods) and nothing else. The
//! viewer's gRPC-web client sends the page's cookies; its file download sends none.

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use axum::extract::{Request, State};
use axum::http::{HeaderMap, HeaderValue, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use hmac::Mac as _;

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

/// Whether a page at `origin` is this server: the same host and port, over the scheme this
/// listener speaks (plain HTTP; `https` only when the request itself says it came so).
fn is_same_origin(origin: &str, own_authority: &str, request_scheme: Option<&str>) -> bool {
    let Some((scheme, rest)) = origin.split_once("://") else {
        return false;
    };
    let own_scheme = request_scheme.unwrap_or("http");
    scheme.eq_ignore_ascii_case(own_scheme) && rest.eq_ignore_ascii_case(own_authority)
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
        // Behind a TLS-terminating proxy the page is https; a browser cannot set this
        // header on a cross-origin request without a CORS preflight, which fails here.
        let forwarded = req.headers().get("x-forwarded-proto").and_then(|v| v.to_str().ok());
        let same = is_same_origin(origin, &own, forwarded.or(req.uri().scheme_str()));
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

/// The viewer session's cookie.
pub const VIEWER_COOKIE: &str = "mapswarm-viewer";
/// How long a viewer session lasts.
pub const VIEWER_SESSION: Duration = Duration::from_secs(3600);

/// The MAC under `token` of what a cookie or ticket grants (`subject`) until `expiry`.
fn grant_mac(token: &str, subject: &str, expiry: u64) -> hmac::Hmac<sha2::Sha256> {
    let mut mac = hmac::Hmac::<sha2::Sha256>::new_from_slice(token.as_bytes()).expect("HMAC takes any key length");
    mac.update(format!("{subject}\n{expiry}").as_bytes());
    mac
}

/// `EXPIRY.MAC` for `subject`, good for [`VIEWER_SESSION`] from now.
fn grant(token: &str, subject: &str) -> String {
    let expiry = unix_now() + VIEWER_SESSION.as_secs();
    let mac: String = grant_mac(token, subject, expiry)
        .finalize()
        .into_bytes()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    format!("{expiry}.{mac}")
}

/// Whether `value` (`EXPIRY.MAC`) grants `subject` now.
fn granted(token: &str, subject: &str, value: &str) -> bool {
    let Some((expiry, mac)) = value.split_once('.') else { return false };
    let (Ok(expiry), Some(mac)) = (expiry.parse::<u64>(), hex_bytes(mac)) else {
        return false;
    };
    expiry >= unix_now() && grant_mac(token, subject, expiry).verify_slice(&mac).is_ok()
}

/// `path` as a token holder is given it: with a token, signed with a ticket for an hour.
pub fn signed(s: &AppState, path: &str) -> String {
    match s.security.token.as_deref() {
        Some(token) => format!("{path}?ticket={}", grant(token, path)),
        None => path.to_string(),
    }
}

fn valid_ticket(path: &str, query: Option<&str>, token: &str) -> bool {
    query
        .into_iter()
        .flat_map(|q| q.split('&'))
        .filter_map(|pair| pair.strip_prefix("ticket="))
        .any(|value| granted(token, path, value))
}

fn unix_now() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0)
}

/// A `Set-Cookie` value for a viewer session that ends [`VIEWER_SESSION`] from now.
pub fn viewer_session_cookie(token: &str) -> String {
    format!(
        "{VIEWER_COOKIE}={}; Path=/; Max-Age={}; HttpOnly; SameSite=Strict",
        grant(token, VIEWER_COOKIE),
        VIEWER_SESSION.as_secs()
    )
}

fn hex_bytes(hex: &str) -> Option<Vec<u8>> {
    if !hex.len().is_multiple_of(2) || !hex.is_ascii() {
        return None;
    }
    (0..hex.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&hex[i..i + 2], 16).ok())
        .collect()
}

fn valid_viewer_session(headers: &HeaderMap, token: &str) -> bool {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|pair| pair.trim().strip_prefix(VIEWER_COOKIE)?.strip_prefix('='))
        .any(|value| granted(token, VIEWER_COOKIE, value))
}

/// Whether the request may pass where the token guards: the bearer token; or, to read (a
/// `GET`, or the live proxy's read methods), a viewer session or a ticket for this path.
fn may_pass(req: &Request, token: &str) -> bool {
    let path = req.uri().path();
    let get = matches!(*req.method(), Method::GET | Method::HEAD);
    let read = get || super::live::is_read_path(path);
    authorized(req.headers(), token)
        || (read && valid_viewer_session(req.headers(), token))
        || (get && valid_ticket(path, req.uri().query(), token))
}

/// Whether the caller may use what the token guards (anyone, without a token).
pub fn caller_authorized(s: &AppState, headers: &HeaderMap) -> bool {
    s.security
        .token
        .as_deref()
        .is_none_or(|t| authorized(headers, t) || valid_viewer_session(headers, t))
}

/// With a token, every `/api` route but [`PUBLIC_API`], and the live proxy's read
/// methods, need `Authorization: Bearer <token>` (or a viewer session, to read).
pub async fn require_token(State(s): State<AppState>, req: Request, next: Next) -> Response {
    let path = req.uri().path();
    let guarded = (path.starts_with("/api/") && !PUBLIC_API.contains(&path) && req.method() != Method::OPTIONS)
        || path == "/metrics"
        || super::live::is_read_path(path);
    if let (true, Some(token)) = (guarded, s.security.token.as_deref())
        && !may_pass(&req, token)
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
