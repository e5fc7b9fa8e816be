//! A real server on an ephemeral TCP port, with a real SQLite file in a temp dir.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use mapswarm::api::{AppState, StateOptions, app};

pub struct Server {
    pub base: String,
    pub state: AppState,
    rt: Option<tokio::runtime::Runtime>,
}

pub fn models_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/models")
}

impl Server {
    pub fn start(data: &Path, workers: usize, queue: usize, token: Option<&str>) -> Self {
        Self::start_with_models(data, &models_dir(), workers, queue, token)
    }

    pub fn start_with_models(data: &Path, models: &Path, workers: usize, queue: usize, token: Option<&str>) -> Self {
        let state = AppState::new(&StateOptions {
            data: data.to_path_buf(),
            models: models.to_path_buf(),
            assets: PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets"),
            token: token.map(str::to_string),
            workers,
            queue,
        })
        .expect("server state");
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).unwrap();
        let base = format!("http://{}", listener.local_addr().unwrap());
        let router = app(state.clone());
        rt.spawn(async move { axum::serve(listener, router).await });
        Self { base, state, rt: Some(rt) }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// Stops the jobs and the HTTP server (as SIGTERM would).
    pub fn stop(mut self) {
        self.state.shutdown();
        if let Some(rt) = self.rt.take() {
            rt.shutdown_timeout(Duration::from_secs(2));
        }
    }
}

pub fn agent() -> ureq::Agent {
    ureq::AgentBuilder::new().timeout(Duration::from_secs(120)).build()
}

/// Any response, error statuses included, as (status, body text).
pub fn call(req: ureq::Request, body: Option<&str>) -> (u16, String) {
    let r = match body {
        Some(b) => req.set("content-type", "application/json").send_string(b),
        None => req.call(),
    };
    match r {
        Ok(resp) => (resp.status(), resp.into_string().unwrap_or_default()),
        Err(ureq::Error::Status(code, resp)) => (code, resp.into_string().unwrap_or_default()),
        Err(e) => panic!("transport error: {e}"),
    }
}

pub fn get_json(s: &Server, path: &str) -> serde_json::Value {
    let (code, body) = call(agent().get(&s.url(path)), None);
    assert_eq!(code, 200, "GET {path}: {body}");
    serde_json::from_str(&body).unwrap()
}

pub fn post_json(s: &Server, path: &str, body: &serde_json::Value) -> (u16, serde_json::Value) {
    let (code, text) = call(agent().post(&s.url(path)), Some(&body.to_string()));
    (code, serde_json::from_str(&text).unwrap_or(serde_json::Value::Null))
}

/// Polls a job until it leaves queued/running.
pub fn wait_job(s: &Server, path: &str, limit: Duration) -> serde_json::Value {
    let start = Instant::now();
    loop {
        let v = get_json(s, path);
        let status = v["status"].as_str().unwrap_or("").to_string();
        if status != "queued" && status != "running" {
            return v;
        }
        assert!(start.elapsed() < limit, "{path} still {status} after {limit:?}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Parses an SSE body into (event, data) pairs.
pub fn sse_events(text: &str) -> Vec<(String, String)> {
    let mut out = Vec::new();
    for block in text.split("\n\n") {
        let mut event = String::from("message");
        let mut data = String::new();
        for line in block.lines() {
            if let Some(e) = line.strip_prefix("event:") {
                event = e.trim().to_string();
            } else if let Some(d) = line.strip_prefix("data:") {
                data.push_str(d.strip_prefix(' ').unwrap_or(d));
            }
        }
        if !data.is_empty() {
            out.push((event, data));
        }
    }
    out
}

/// A POST over a raw socket that keeps reading after the server stops reading (an
/// oversized body is refused before it is all sent): returns (status, body).
pub fn raw_post(s: &Server, path: &str, content_type: &str, body: &[u8]) -> (u16, String) {
    use std::io::{Read, Write};
    let addr = s.base.trim_start_matches("http://");
    let mut stream = std::net::TcpStream::connect(addr).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let head = format!(
        "POST {path} HTTP/1.1\r\nhost: {addr}\r\ncontent-type: {content_type}\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes()).unwrap();
    let _ = stream.write_all(body); // the server may refuse before reading it all
    let mut raw = Vec::new();
    let _ = stream.read_to_end(&mut raw);
    let text = String::from_utf8_lossy(&raw).to_string();
    let status: u16 = text.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    let body = text.split_once("\r\n\r\n").map(|(_, b)| b.to_string()).unwrap_or_default();
    // Chunked bodies: keep the JSON part.
    let body = match (body.find('{'), body.rfind('}')) {
        (Some(a), Some(b)) if b >= a => body[a..=b].to_string(),
        _ => body,
    };
    (status, body)
}
