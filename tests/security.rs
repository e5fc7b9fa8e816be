//! The door and what passes it, over real TCP, each test named after the hole it pins: the
//! live Rerun proxy that ignored the token and the Host check, silent connections that were
//! held for ever, same-origin checks that ignored the scheme, errors that echoed a whole
//! value, a field checked only on one experiment, channels that did not match, a document
//! that did not say which names the server takes, and a hosted viewer that called out.

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use common::patterns::zip_of;
use common::*;
use serde_json::json;

const TOKEN: &str = "s3cret-token";
const READ_MESSAGES: &str = "/rerun.sdk_comms.v1alpha1.MessageProxyService/ReadMessages";

/// A gRPC-web `ReadMessages` call over a raw socket: the status and whatever of the
/// streamed body arrives within `listen` (the proxy streams until the client goes).
fn read_messages(addr: &str, host: &str, token: Option<&str>, listen: Duration) -> (u16, Vec<u8>) {
    let mut stream = TcpStream::connect(addr).unwrap();
    stream.set_read_timeout(Some(Duration::from_millis(500))).unwrap();
    let auth = token.map(|t| format!("authorization: Bearer {t}\r\n")).unwrap_or_default();
    // One gRPC frame: not compressed, length 0 (ReadMessagesRequest has no fields).
    write!(
        stream,
        "POST {READ_MESSAGES} HTTP/1.1\r\nhost: {host}\r\ncontent-type: application/grpc-web+proto\r\nx-grpc-web: 1\r\n{auth}content-length: 5\r\n\r\n"
    )
    .unwrap();
    stream.write_all(&[0, 0, 0, 0, 0]).unwrap();
    let start = Instant::now();
    let mut raw = Vec::new();
    let mut buf = [0u8; 16 << 10];
    while start.elapsed() < listen {
        match stream.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => raw.extend_from_slice(&buf[..n]),
            Err(_) => continue,
        }
    }
    let text = String::from_utf8_lossy(&raw);
    let status = text.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    let body = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .map(|p| raw[p + 4..].to_vec())
        .unwrap_or_default();
    (status, body)
}

fn with_token(req: ureq::Request) -> ureq::Request {
    req.set("authorization", &format!("Bearer {TOKEN}"))
}

#[test]
fn the_live_proxy_no_longer_streams_to_a_caller_without_the_token_or_with_a_foreign_host() {
    let data = tempfile::tempdir().unwrap();
    let write_port = free_port();
    let server = ServeProcess::start(
        data.path(),
        &["--token", TOKEN, "--workers", "1", "--rerun-port", &write_port.to_string()],
    );
    let addr = server.base.trim_start_matches("http://").to_string();
    // Health tells the proxy's address only to a caller that may read it.
    let public = get_url(&server.url("/api/health"));
    assert!(public["rerun_proxy"].is_null(), "{public}");
    let (_, text) = call(with_token(agent().get(&server.url("/api/health"))), None);
    let health: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(health["rerun_proxy"], format!("rerun+http://{addr}/proxy"));

    let (code, m) = {
        let (code, text) = call(
            with_token(agent().post(&server.url("/api/missions"))),
            Some(&json!({"robots": 20, "horizon": 400, "index": 1}).to_string()),
        );
        (code, serde_json::from_str::<serde_json::Value>(&text).unwrap())
    };
    assert_eq!(code, 202, "{m}");
    let listen = Duration::from_secs(8);
    let (status, body) = read_messages(&addr, &addr, None, listen);
    assert_eq!(status, 401, "no token: {}", String::from_utf8_lossy(&body));
    let (status, _) = read_messages(&addr, "evil.example", Some(TOKEN), listen);
    assert_eq!(status, 403, "a foreign Host");
    let (status, body) = read_messages(&addr, &addr, Some(TOKEN), listen);
    assert_eq!(status, 200);
    assert!(
        body.len() > 10_000,
        "a token holder reads the running mission: {} bytes",
        body.len()
    );
    // The port the missions write into serves no reader.
    let (status, body) = read_messages(&format!("127.0.0.1:{write_port}"), "127.0.0.1", None, Duration::from_secs(3));
    assert_eq!(status, 404, "{}", String::from_utf8_lossy(&body));
}

#[test]
fn a_viewer_session_reads_with_a_cookie_but_changes_nothing() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, Some(TOKEN));
    let resp = with_token(agent().post(&s.url("/api/viewer-session"))).call().unwrap();
    assert_eq!(resp.status(), 204);
    let cookie = resp.header("set-cookie").unwrap().to_string();
    assert!(cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"), "{cookie}");
    let pair = cookie.split(';').next().unwrap().to_string();
    let (code, _) = call(agent().get(&s.url("/api/missions")).set("cookie", &pair), None);
    assert_eq!(code, 200, "the cookie reads");
    let (code, _) = call(agent().post(&s.url("/api/missions")).set("cookie", &pair), Some(r#"{"robots": 2}"#));
    assert_eq!(code, 401, "the cookie changes nothing");
    let flipped = if pair.ends_with('0') { '1' } else { '0' };
    let forged = format!("{}{flipped}", &pair[..pair.len() - 1]);
    let (code, _) = call(agent().get(&s.url("/api/missions")).set("cookie", &forged), None);
    assert_eq!(code, 401, "a forged cookie reads nothing");
    let (code, _) = call(agent().post(&s.url("/api/viewer-session")), None);
    assert_eq!(code, 401, "no session without the token");
    s.stop();
}

/// Spawns `mapswarm serve` with `RLIMIT_NOFILE` at `limit`.
fn serve_with_descriptor_limit(data: &std::path::Path, limit: u64, extra: &[&str]) -> (std::process::Child, String) {
    use std::os::unix::process::CommandExt;
    let port = free_port();
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_mapswarm"));
    cmd.args(["serve", "--bind", &format!("127.0.0.1:{port}"), "--data"])
        .arg(data)
        .args(["--no-rerun-live"])
        .args(extra)
        .env("MAPSWARM_ASSETS", concat!(env!("CARGO_MANIFEST_DIR"), "/assets"))
        .stdout(std::process::Stdio::null())
        .stderr(process_log());
    // SAFETY: setrlimit only, between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            let lim = libc::rlimit {
                rlim_cur: limit,
                rlim_max: limit,
            };
            if libc::setrlimit(libc::RLIMIT_NOFILE, &lim) == 0 {
                Ok(())
            } else {
                Err(std::io::Error::last_os_error())
            }
        });
    }
    let child = cmd.spawn().unwrap();
    let base = format!("http://127.0.0.1:{port}");
    wait_health(&base);
    (child, base)
}

#[test]
fn three_hundred_silent_connections_at_256_descriptors_no_longer_starve_health() {
    let data = tempfile::tempdir().unwrap();
    let (mut child, base) = serve_with_descriptor_limit(data.path(), 256, &["--header-read-timeout-s", "2"]);
    let addr = base.trim_start_matches("http://").to_string();
    let silent: Vec<TcpStream> = (0..300).map(|_| TcpStream::connect(&addr).unwrap()).collect();
    std::thread::sleep(Duration::from_millis(500));
    let start = Instant::now();
    let health = ureq::AgentBuilder::new()
        .timeout(Duration::from_secs(30))
        .build()
        .get(&format!("{base}/api/health"))
        .call();
    let waited = start.elapsed();
    assert!(matches!(&health, Ok(r) if r.status() == 200), "health: {health:?} after {waited:?}");
    // The silent ones were closed by the server, not held.
    let mut closed = 0;
    for mut s in silent {
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        if matches!(s.read(&mut [0u8; 1]), Ok(0) | Err(_)) {
            closed += 1;
        }
    }
    assert_eq!(closed, 300, "every silent connection is closed");
    assert!(child.try_wait().unwrap().is_none(), "the server is alive");
    let _ = child.kill();
    let _ = child.wait();
}

#[test]
fn an_idle_keep_alive_connection_is_closed_after_the_header_timeout() {
    let data = tempfile::tempdir().unwrap();
    let (mut child, base) = serve_with_descriptor_limit(data.path(), 1024, &["--header-read-timeout-s", "2"]);
    let addr = base.trim_start_matches("http://").to_string();
    let mut s = TcpStream::connect(&addr).unwrap();
    write!(s, "GET /api/health HTTP/1.1\r\nhost: {addr}\r\n\r\n").unwrap();
    s.set_read_timeout(Some(Duration::from_secs(15))).unwrap();
    let start = Instant::now();
    let mut raw = Vec::new();
    let _ = s.read_to_end(&mut raw);
    assert!(String::from_utf8_lossy(&raw).starts_with("HTTP/1.1 200"));
    assert!(
        start.elapsed() < Duration::from_secs(10),
        "held {:?} after its response",
        start.elapsed()
    );
    let _ = child.kill();
    let _ = child.wait();
}

#[test]
fn a_page_of_another_scheme_on_the_same_host_and_port_may_not_write() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    let authority = s.base.trim_start_matches("http://").to_string();
    let post = |origin: &str| {
        call(
            agent().post(&s.url("/api/missions")).set("origin", origin),
            Some(r#"{"robots": 2, "horizon": 2}"#),
        )
        .0
    };
    assert_eq!(post(&format!("https://{authority}")), 403);
    assert_eq!(post(&format!("file://{authority}")), 403);
    assert_eq!(post(&format!("http://{authority}")), 202);
    s.stop();
}

#[test]
fn an_error_quotes_only_a_short_prefix_of_a_huge_value() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    let huge = "x".repeat(1 << 20);
    for field in ["dataset", "split", "policy"] {
        let (code, body) = post_json(&s, "/api/missions", &json!({ field: huge }));
        assert_eq!(code, 422, "{field}");
        let message = body["error"]["message"].as_str().unwrap();
        assert!(message.len() < 700, "{field}: a {}-byte message", message.len());
    }
    s.stop();
}

#[test]
fn removed_is_checked_on_every_experiment() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    for experiment in ["accuracy", "scale", "horizon", "removal"] {
        let (code, body) = post_json(
            &s,
            "/api/evaluations",
            &json!({"experiment": experiment, "removed": [9223372036854775807u64], "samples": 1}),
        );
        assert_eq!(code, 422, "{experiment}: {body}");
        assert_eq!(body["error"]["field"], "removed", "{experiment}: {body}");
    }
    s.stop();
}

/// A two-class ImageFolder zip of 28×28 images, grey or in colour.
fn two_class_zip(colour: bool) -> Vec<u8> {
    let mut entries = Vec::new();
    for (k, class) in ["dark", "light"].iter().enumerate() {
        for i in 0..6u8 {
            let v = if k == 0 { 20 + i } else { 220 - i };
            let img = if colour {
                image::DynamicImage::ImageRgb8(image::RgbImage::from_pixel(28, 28, image::Rgb([v, 255 - v, i * 30])))
            } else {
                image::DynamicImage::ImageLuma8(image::GrayImage::from_pixel(28, 28, image::Luma([v])))
            };
            let mut png = Vec::new();
            img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
            entries.push((format!("{class}/{i}.png"), png));
        }
    }
    zip_of(&entries)
}

#[test]
fn a_grey_upload_stays_grey_and_a_channel_mismatch_is_a_422_on_every_route() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    assert_eq!(upload(&s, "greys", &two_class_zip(false)).0, 201);
    assert_eq!(upload(&s, "colours", &two_class_zip(true)).0, 201);
    let datasets = get_json(&s, "/api/datasets");
    let channels = |name: &str| datasets.as_array().unwrap().iter().find(|d| d["name"] == name).unwrap()["channels"].clone();
    assert_eq!(channels("greys"), 1);
    assert_eq!(channels("colours"), 3);
    // The grey MNIST model flies over the grey upload…
    let (code, e) = post_json(
        &s,
        "/api/evaluations",
        &json!({"dataset": "greys", "robots": [2], "samples": 2, "seeds": 1}),
    );
    assert_eq!(code, 202, "{e}");
    let e = wait_job(
        &s,
        &format!("/api/evaluations/{}", e["id"].as_str().unwrap()),
        Duration::from_secs(60),
    );
    assert_eq!(e["status"], "done", "{e}");
    // …and is refused over the colour one, on both routes, naming both.
    for (path, request) in [
        ("/api/evaluations", json!({"dataset": "colours", "samples": 2})),
        ("/api/missions", json!({"dataset": "colours", "index": 0})),
    ] {
        let (code, body) = post_json(&s, path, &request);
        assert_eq!(code, 422, "{path}: {body}");
        let message = body["error"]["message"].as_str().unwrap();
        assert!(message.contains("grey") && message.contains("RGB"), "{path}: {message}");
    }
    s.stop();
}

#[test]
fn a_class_folder_named_like_markup_is_refused_at_upload_naming_the_entry() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    let png = {
        let mut png = Vec::new();
        image::DynamicImage::ImageLuma8(image::GrayImage::new(28, 28))
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        png
    };
    for bad in [
        "<img src=x onerror=alert(1)>",
        "\"><a href=https:example.org>x",
        "<meta http-equiv=refresh content=1>",
    ] {
        let zip = zip_of(&[(format!("{bad}/0.png"), png.clone()), ("fine/0.png".into(), png.clone())]);
        let (code, body) = upload(&s, "markup", &zip);
        assert_eq!(code, 422, "{bad}: {body}");
        let message = body["error"]["message"].as_str().unwrap();
        assert!(message.contains("class name"), "{message}");
    }
    assert!(
        !get_json(&s, "/api/datasets")
            .as_array()
            .unwrap()
            .iter()
            .any(|d| d["name"] == "markup"),
        "nothing stored"
    );
    s.stop();
}

#[test]
fn the_openapi_document_names_the_models_and_datasets_the_server_takes() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    let doc = get_json(&s, "/api/openapi.json");
    let prop = |doc: &serde_json::Value, schema: &str, p: &str| doc["components"]["schemas"][schema]["properties"][p].clone();
    let models = prop(&doc, "MissionRequest", "model")["enum"].clone();
    assert!(models.as_array().unwrap().iter().any(|m| m == "mnist-star4"), "{models}");
    assert!(!models.as_array().unwrap().iter().any(|m| m == ""), "{models}");
    let datasets = prop(&doc, "TrainingRequest", "dataset")["enum"].clone();
    assert!(datasets.as_array().unwrap().iter().any(|d| d == "mnist"), "{datasets}");
    assert!(!datasets.as_array().unwrap().iter().any(|d| d == "0"), "{datasets}");
    assert_eq!(upload(&s, "greys", &two_class_zip(false)).0, 201);
    let doc = get_json(&s, "/api/openapi.json");
    let datasets = prop(&doc, "EvaluationRequest", "dataset")["enum"].clone();
    assert!(
        datasets.as_array().unwrap().iter().any(|d| d == "greys"),
        "an upload is named at once: {datasets}"
    );
    s.stop();
}

#[test]
fn the_hosted_viewer_may_connect_to_this_server_only_and_loads_no_web_fonts() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    let resp = agent().get(&s.url("/viewer/")).call().unwrap();
    let policy = resp.header("content-security-policy").unwrap().to_string();
    assert!(policy.contains("connect-src 'self';"), "{policy}");
    assert!(!policy.contains("https:"), "{policy}");
    let html = resp.into_string().unwrap();
    assert!(html.contains("re_viewer.js"), "the viewer's page");
    assert!(!html.contains("fonts.googleapis.com") && !html.contains("fonts.gstatic.com"));
    s.stop();
}

#[test]
fn an_empty_team_sizes_list_is_a_422_not_the_default_mix() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    let (code, body) = post_json(&s, "/api/trainings", &json!({"dataset": "mnist", "team_sizes": []}));
    assert_eq!(code, 422, "{body}");
    assert_eq!(body["error"]["field"], "team_sizes", "{body}");
    assert!(get_json(&s, "/api/trainings").as_array().unwrap().is_empty(), "nothing queued");
    s.stop();
}
