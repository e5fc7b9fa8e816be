//! `/viewer/`: the Rerun web viewer, served by the service itself from the files the
//! `rerun` crate ships (`web_viewer` feature: its HTML, JS and wasm are compiled into the
//! binary; nothing is fetched at run time). `/viewer/?url=<a recording's URL>` opens a
//! mission; `?url=rerun%2Bhttp://HOST:PORT/proxy` watches the live proxy.
//!
//! The viewer's page has inline scripts and compiles wasm, so it gets a policy of its own:
//! its inline scripts by their SHA-256 (still no arbitrary inline script), `wasm-unsafe-eval`,
//! and connections to this server only — its recordings and the live proxy are both served
//! here — so the viewer's analytics (`tel.rerun.io`, always on in its web build) and its
//! version checks (`app.rerun.io`) never leave the browser; the page's web-font links are
//! taken out of the HTML it is served as.

use std::sync::OnceLock;

use axum::Router;
use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::get;
use base64::Engine as _;
use sha2::Digest as _;

use super::state::AppState;

fn data() -> Option<&'static re_web_viewer_server::WebViewerData> {
    static DATA: OnceLock<Option<re_web_viewer_server::WebViewerData>> = OnceLock::new();
    DATA.get_or_init(|| match re_web_viewer_server::WebViewerData::load(None) {
        Ok(d) => Some(d),
        Err(e) => {
            tracing::error!("no Rerun web viewer in this build: {e}");
            None
        }
    })
    .as_ref()
}

/// The SHA-256 sources of every inline `<script>` of the viewer's page.
fn inline_script_hashes(html: &str) -> Vec<String> {
    let mut hashes = Vec::new();
    let mut rest = html;
    while let Some(open) = rest.find("<script") {
        let after = &rest[open..];
        let Some(tag_end) = after.find('>') else { break };
        let tag = &after[..tag_end];
        let body = &after[tag_end + 1..];
        let Some(close) = body.find("</script>") else { break };
        if !tag.contains("src=") {
            let digest = sha2::Sha256::digest(&body.as_bytes()[..close]);
            hashes.push(format!("'sha256-{}'", base64::engine::general_purpose::STANDARD.encode(digest)));
        }
        rest = &body[close..];
    }
    hashes
}

/// The viewer's page without its `<link>`s to web fonts (Google Fonts).
fn without_font_links(html: &str) -> String {
    let mut out = String::with_capacity(html.len());
    let mut rest = html;
    while let Some(open) = rest.find("<link") {
        out.push_str(&rest[..open]);
        let tag_len = rest[open..].find('>').map_or(rest.len() - open, |e| e + 1);
        let tag = &rest[open..open + tag_len];
        if !tag.contains("fonts.googleapis.com") && !tag.contains("fonts.gstatic.com") {
            out.push_str(tag);
        }
        rest = &rest[open + tag_len..];
    }
    out.push_str(rest);
    out
}

fn index_html() -> &'static str {
    static HTML: OnceLock<String> = OnceLock::new();
    HTML.get_or_init(|| {
        data()
            .map(|d| without_font_links(&String::from_utf8_lossy(d.index_html())))
            .unwrap_or_default()
    })
}

fn page_policy() -> &'static str {
    static POLICY: OnceLock<String> = OnceLock::new();
    POLICY.get_or_init(|| {
        format!(
            "default-src 'self'; script-src 'self' 'wasm-unsafe-eval' {}; style-src 'self' 'unsafe-inline'; \
             img-src 'self' data: blob:; connect-src 'self'; worker-src 'self' blob:; \
             object-src 'none'; base-uri 'none'; frame-ancestors 'none'",
            inline_script_hashes(index_html()).join(" ")
        )
    })
}

fn file(content_type: &'static str, bytes: &'static [u8]) -> Response {
    let mut resp = (
        [(header::CONTENT_TYPE, content_type), (header::CACHE_CONTROL, "max-age=3600")],
        bytes,
    )
        .into_response();
    if content_type.starts_with("text/html")
        && let Ok(v) = HeaderValue::from_str(page_policy())
    {
        resp.headers_mut().insert(header::CONTENT_SECURITY_POLICY, v);
    }
    resp
}

fn served(pick: fn(&'static re_web_viewer_server::WebViewerData) -> &'static [u8], content_type: &'static str) -> Response {
    match data() {
        Some(d) => file(content_type, pick(d)),
        None => super::ApiError::NotFound("this build has no web viewer".into()).into_response(),
    }
}

/// The viewer's routes (static files: no token, like the dashboard's).
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/viewer", get(|| async { Redirect::permanent("/viewer/") }))
        .route(
            "/viewer/",
            get(|| async { served(|_| index_html().as_bytes(), "text/html; charset=utf-8") }),
        )
        .route(
            "/viewer/index.html",
            get(|| async { served(|_| index_html().as_bytes(), "text/html; charset=utf-8") }),
        )
        .route(
            "/viewer/re_viewer.js",
            get(|| async { served(|d| d.viewer_js(), "text/javascript") }),
        )
        .route(
            "/viewer/re_viewer_bg.wasm",
            get(|| async { served(|d| d.viewer_wasm(), "application/wasm") }),
        )
        .route("/viewer/sw.js", get(|| async { served(|d| d.sw_js(), "text/javascript") }))
        .route("/viewer/favicon.ico", get(|| async { served(|d| d.favicon(), "image/x-icon") }))
        .route(
            "/viewer/apple-touch-icon.png",
            get(|| async { served(|d| d.apple_touch_icon(), "image/png") }),
        )
}
