//! A real server on an ephemeral TCP port, with a real SQLite file in a temp dir.
#![allow(dead_code)]

pub mod patterns;
pub mod postgres;
pub mod rollouts;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use mapswarm::api::{AppState, StateOptions, app, start};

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
        let mut opts = Self::options(data);
        opts.models = models.to_path_buf();
        opts.security.token = token.map(str::to_string);
        opts.workers = workers;
        opts.limits.queue = queue;
        Self::start_with(opts)
    }

    /// A server with every option as given.
    pub fn start_with(opts: StateOptions) -> Self {
        let state = start(&opts).expect("server state");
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

    /// Options for a server on `data` with the shipped models.
    pub fn options(data: &Path) -> StateOptions {
        let mut opts = StateOptions::new(data.to_path_buf(), models_dir());
        opts.assets = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets");
        opts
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

/// Any response, error statuses included, as (status, body text) — all of the body (ureq's
/// `into_string` stops at 10 MB; a long mission's replay is more).
pub fn call(req: ureq::Request, body: Option<&str>) -> (u16, String) {
    let r = match body {
        Some(b) => req.set("content-type", "application/json").send_string(b),
        None => req.call(),
    };
    let text = |resp: ureq::Response| {
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut resp.into_reader(), &mut bytes).expect("the body");
        String::from_utf8_lossy(&bytes).into_owned()
    };
    match r {
        Ok(resp) => (resp.status(), text(resp)),
        Err(ureq::Error::Status(code, resp)) => (code, text(resp)),
        Err(e) => panic!("transport error: {e}"),
    }
}

/// `POST /api/datasets?name=NAME` with a zip: (status, JSON body or null).
pub fn upload(s: &Server, name: &str, zip: &[u8]) -> (u16, serde_json::Value) {
    let r = agent()
        .post(&s.url(&format!("/api/datasets?name={name}")))
        .set("content-type", "application/zip")
        .send_bytes(zip);
    let (code, text) = match r {
        Ok(resp) => (resp.status(), resp.into_string().unwrap()),
        Err(ureq::Error::Status(code, resp)) => (code, resp.into_string().unwrap()),
        Err(e) => panic!("transport error: {e}"),
    };
    (code, serde_json::from_str(&text).unwrap_or(serde_json::Value::Null))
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

/// Whether Debian's Chromium and the node driver are installed (`.ci/run` installs both;
/// in CI their absence is a failure, elsewhere the browser tests say so and pass).
pub fn have_browser() -> bool {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let have = Path::new("/usr/bin/chromium").exists() && root.join("tests/browser/node_modules/playwright-core").is_dir();
    if !have {
        assert!(
            std::env::var("CI").is_err(),
            "CI must install chromium and tests/browser/node_modules (see .ci/run)"
        );
        eprintln!("skipping: install chromium and run `npm ci` in tests/browser (as .ci/run does)");
    }
    have
}

/// Waits until `base` answers `/api/health` with 200.
pub fn wait_health(base: &str) {
    let start = Instant::now();
    loop {
        if let Ok(r) = agent().get(&format!("{base}/api/health")).call()
            && r.status() == 200
        {
            return;
        }
        assert!(start.elapsed() < Duration::from_secs(60), "no health at {base}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Where a spawned server's log goes: nowhere, or this terminal with MAPSWARM_TEST_LOGS=1.
pub fn process_log() -> std::process::Stdio {
    if std::env::var_os("MAPSWARM_TEST_LOGS").is_some() {
        std::process::Stdio::inherit()
    } else {
        std::process::Stdio::null()
    }
}

/// A loopback port nobody listens on now.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// `mapswarm serve` as a real process on a loopback port, with the shipped models.
pub struct ServeProcess {
    pub child: std::process::Child,
    pub base: String,
    args: Vec<String>,
}

impl ServeProcess {
    pub fn start(data: &Path, extra: &[&str]) -> Self {
        let port = free_port();
        let mut args: Vec<String> = ["serve", "--bind", &format!("127.0.0.1:{port}"), "--data"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        args.push(data.display().to_string());
        if !extra.contains(&"--rerun-port") {
            args.extend(["--rerun-port".to_string(), free_port().to_string()]);
        }
        args.extend(extra.iter().map(|s| s.to_string()));
        let child = Self::spawn(&args);
        let base = format!("http://127.0.0.1:{port}");
        wait_health(&base);
        Self { child, base, args }
    }

    fn spawn(args: &[String]) -> std::process::Child {
        std::process::Command::new(env!("CARGO_BIN_EXE_mapswarm"))
            .args(args)
            .env("MAPSWARM_ASSETS", concat!(env!("CARGO_MANIFEST_DIR"), "/assets"))
            .stdout(std::process::Stdio::null())
            .stderr(process_log())
            .spawn()
            .unwrap()
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// The same server again on the same data and port.
    pub fn restart(&mut self) {
        self.child = Self::spawn(&self.args);
        wait_health(&self.base);
    }

    /// SIGTERM, then how long it took to exit (it must exit 0 within `limit`).
    pub fn sigterm(&mut self, limit: Duration) -> Duration {
        let pid = self.child.id().to_string();
        assert!(std::process::Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
        let start = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                assert!(status.success(), "exit status {status}");
                return start.elapsed();
            }
            assert!(start.elapsed() < limit, "still running {limit:?} after SIGTERM");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// kill -9: no shutdown at all.
    pub fn kill9(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    pub fn is_alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    /// Resident memory of the process, KiB (`VmRSS`).
    pub fn rss_kib(&self) -> u64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).unwrap();
        let line = status.lines().find(|l| l.starts_with("VmRSS:")).unwrap();
        line.split_whitespace().nth(1).unwrap().parse().unwrap()
    }
}

impl Drop for ServeProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// POST JSON to a full URL: (status, parsed body or Null).
pub fn post_url(url: &str, body: &serde_json::Value) -> (u16, serde_json::Value) {
    let (code, text) = call(agent().post(url), Some(&body.to_string()));
    (code, serde_json::from_str(&text).unwrap_or(serde_json::Value::Null))
}

/// GET a full URL as JSON (must be 200).
pub fn get_url(url: &str) -> serde_json::Value {
    let (code, body) = call(agent().get(url), None);
    assert_eq!(code, 200, "GET {url}: {body}");
    serde_json::from_str(&body).unwrap()
}

/// Polls a job at a full URL until `done(job)` holds.
pub fn wait_until(url: &str, limit: Duration, done: impl Fn(&serde_json::Value) -> bool) -> serde_json::Value {
    let start = Instant::now();
    loop {
        let v = get_url(url);
        if done(&v) {
            return v;
        }
        assert!(start.elapsed() < limit, "{url}: still {v} after {limit:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Reads mission `id` from the live Rerun proxy at `proxy` with Rerun's own client until it
/// has three steps and the robots (90 s at most): what it read.
pub fn read_live(proxy: &str, id: &str) -> mapswarm::record::RrdSummary {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let handle = re_async::AsyncRuntimeHandle::new_native(rt.handle().clone());
    let rx = re_grpc_client::stream(&handle, proxy.parse().unwrap());
    let mut summary = mapswarm::record::RrdSummary::default();
    let started = Instant::now();
    while summary.steps.len() < 3 || !summary.entities.contains(mapswarm::record::entity::ROBOTS) {
        assert!(
            started.elapsed() < Duration::from_secs(90),
            "only {:?} from the proxy",
            summary.steps
        );
        let Ok(msg) = rx.recv_timeout(Duration::from_secs(5)) else {
            continue;
        };
        if let Some(re_log_channel::DataSourceMessage::LogMsg(log)) = msg.data()
            && log.store_id().recording_id().as_str() == id
        {
            mapswarm::record::summarize(&mut summary, log).unwrap();
        }
    }
    summary
}

/// Downloads a finished mission's recording from `base` (`/api/missions/ID/recording.rrd`)
/// and reads it with Rerun's own reader.
pub fn stored_recording(base: &str, id: &str) -> mapswarm::record::RrdSummary {
    let resp = agent()
        .get(&format!("{base}/api/missions/{id}/recording.rrd"))
        .call()
        .unwrap_or_else(|e| panic!("the recording of {id}: {e}"));
    let mut bytes = Vec::new();
    std::io::Read::read_to_end(&mut resp.into_reader(), &mut bytes).unwrap();
    let file = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(file.path(), &bytes).unwrap();
    mapswarm::record::read_rrd(file.path()).expect("a valid recording (with its footer)")
}
