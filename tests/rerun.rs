//! Rerun as its users meet it: a recording whose drawn entities share the map's 2D space
//! and come with a layout, the web viewer served by the service, a running mission read
//! live from the service's gRPC proxy with Rerun's own client, and the viewer in headless
//! Chromium drawing the robots over the map.

mod common;

use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use common::*;
use serde_json::json;

fn download(url: &str) -> (u16, Option<String>, Vec<u8>) {
    let resp = agent().get(url).call().unwrap();
    let status = resp.status();
    let csp = resp.header("content-security-policy").map(str::to_string);
    let mut bytes = Vec::new();
    std::io::Read::read_to_end(&mut resp.into_reader(), &mut bytes).unwrap();
    (status, csp, bytes)
}

#[test]
fn everything_a_recording_draws_is_in_the_maps_2d_space_with_a_layout() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    let (code, acc) = post_json(
        &s,
        "/api/missions",
        &json!({"robots": 80, "horizon": 6, "index": 3, "links": {"drop": 0.3}}),
    );
    assert_eq!(code, 202, "{acc}");
    let id = acc["id"].as_str().unwrap();
    assert_eq!(
        wait_job(&s, &format!("/api/missions/{id}"), Duration::from_secs(60))["status"],
        "done"
    );
    let summary = stored_recording(&s.base, id);
    use mapswarm::record::entity;
    for drawn in [
        entity::MAP,
        entity::ROBOTS,
        entity::FOOTPRINTS,
        entity::LINKS,
        entity::STARS,
        entity::DROPPED,
        entity::GOALS,
        entity::TRAILS,
    ] {
        assert!(summary.entities.contains(drawn), "missing {drawn}: {:?}", summary.entities);
        assert!(drawn.starts_with("world/"), "{drawn} is drawn over the map");
    }
    for other in [
        entity::TEAM_BELIEF,
        entity::ROBOT_BELIEFS,
        entity::TEAM_CORRECT,
        entity::ROBOT_ACCURACY,
        entity::TRUTH,
        entity::PREDICTION,
        entity::SETTINGS,
    ] {
        assert!(summary.entities.contains(other), "missing {other}: {:?}", summary.entities);
    }
    // Nothing drawn in pixels outside world/, and no per-robot chart (unreadable at 80).
    for e in &summary.entities {
        assert!(
            e.starts_with("world/")
                || e.starts_with("beliefs/")
                || e.starts_with("team/")
                || e.starts_with("class/")
                || e.starts_with("mission/")
                || e.starts_with("__"),
            "unexpected entity {e}"
        );
    }
    assert_eq!(summary.entities.iter().filter(|e| e.starts_with("beliefs/")).count(), 2);
    assert!(summary.blueprint, "the recording brings its layout");
    assert!(
        summary.entities.iter().any(|e| e.starts_with("__properties/mission")),
        "the settings are recording properties: {:?}",
        summary.entities
    );
    assert_eq!(summary.steps.len(), 6);
    s.stop();
}

#[test]
fn the_service_serves_the_rerun_web_viewer() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, Some("t0ken"));
    let (code, csp, html) = download(&s.url("/viewer/"));
    assert_eq!(code, 200);
    let html = String::from_utf8(html).unwrap();
    assert!(html.contains("re_viewer.js") && html.contains("re_viewer_bg.wasm"), "{html}");
    let csp = csp.unwrap();
    assert!(csp.contains("'wasm-unsafe-eval'") && csp.contains("'sha256-"), "{csp}");
    assert!(
        !csp.contains("script-src 'self' 'unsafe-inline'"),
        "no arbitrary inline script: {csp}"
    );
    let (code, _, js) = download(&s.url("/viewer/re_viewer.js"));
    assert_eq!(code, 200);
    assert!(String::from_utf8_lossy(&js).contains("wasm_bindgen"));
    let (code, _, wasm) = download(&s.url("/viewer/re_viewer_bg.wasm"));
    assert_eq!(code, 200);
    assert_eq!(&wasm[..4], b"\0asm", "a wasm module");
    assert!(wasm.len() > 1_000_000);
    // The dashboard's static files and the viewer are public even with a token.
    let resp = agent().get(&s.url("/viewer")).call().unwrap();
    assert_eq!(resp.status(), 200, "/viewer redirects to /viewer/");
    s.stop();
}

#[test]
fn a_running_missions_steps_are_read_from_the_live_proxy_before_it_ends() {
    let data = tempfile::tempdir().unwrap();
    let rerun_port = free_port().to_string();
    let server = ServeProcess::start(data.path(), &["--workers", "1", "--rerun-port", &rerun_port]);
    let health = get_url(&server.url("/api/health"));
    let proxy = health["rerun_proxy"].as_str().unwrap().to_string();
    // Read on the API's own port (gRPC over HTTP/2), behind its door; the missions write
    // into the loopback port.
    let api = server.base.trim_start_matches("http://");
    assert_eq!(proxy, format!("rerun+http://{api}/proxy"));
    let (code, v) = post_url(&server.url("/api/missions"), &json!({"robots": 300, "horizon": 1000, "index": 5}));
    assert_eq!(code, 202, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    let summary = read_live(&proxy, &id);
    let mission = get_url(&server.url(&format!("/api/missions/{id}")));
    assert_eq!(mission["status"], "running", "read before the mission ended");
    assert!(
        summary.entities.contains(mapswarm::record::entity::ROBOTS),
        "{:?}",
        summary.entities
    );
    let (code, _) = post_url(&server.url(&format!("/api/missions/{id}/cancel")), &json!({}));
    assert_eq!(code, 200);
}

/// Counts pixels close to one of the first robots' colours.
fn robot_coloured_pixels(png: &std::path::Path) -> usize {
    let img = image::open(png).unwrap().to_rgb8();
    let colours: Vec<[u8; 3]> = (0..10).map(mapswarm::record::robot_colour).collect();
    img.pixels()
        .filter(|p| colours.iter().any(|c| (0..3).all(|k| (p.0[k] as i32 - c[k] as i32).abs() <= 6)))
        .count()
}

#[test]
fn the_web_viewer_draws_an_80_robot_missions_robots_over_its_map_in_chromium() {
    if !have_browser() {
        return;
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let data = tempfile::tempdir().unwrap();
    // With a token: the viewer reads the recording through its signed URL.
    let token = "viewer-token";
    let s = Server::start(data.path(), 1, 4, Some(token));
    let bearer = format!("Bearer {token}");
    let (code, text) = call(
        agent().post(&s.url("/api/missions")).set("authorization", &bearer),
        Some(&json!({"robots": 80, "horizon": 12, "index": 3, "seed": 1, "links": {"drop": 0.3}}).to_string()),
    );
    assert_eq!(code, 202, "{text}");
    let id = serde_json::from_str::<serde_json::Value>(&text).unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let started = Instant::now();
    let job = loop {
        let (_, job) = call(
            agent().get(&s.url(&format!("/api/missions/{id}"))).set("authorization", &bearer),
            None,
        );
        let job: serde_json::Value = serde_json::from_str(&job).unwrap();
        if job["status"] == "done" {
            break job;
        }
        assert!(started.elapsed() < Duration::from_secs(60), "{job}");
        std::thread::sleep(Duration::from_millis(100));
    };
    let (code, _) = call(agent().get(&s.url(&format!("/api/missions/{id}/recording.rrd"))), None);
    assert_eq!(code, 401, "the recording needs the token");
    // What a token holder is given is signed: the viewer opens it without the token.
    let signed = job["recording_url"].as_str().unwrap();
    assert!(signed.contains("?ticket="), "{signed}");
    let flipped = if signed.ends_with('0') { '1' } else { '0' };
    let forged = format!("{}{flipped}", &signed[..signed.len() - 1]);
    assert_eq!(call(agent().get(&s.url(&forged)), None).0, 401, "a forged ticket");
    let out_dir = root.join("target/screenshots");
    let shot = out_dir.join("rerun-viewer-80.png");
    let _ = std::fs::remove_file(&shot);
    let recording = s.url(signed).replace('?', "%3F").replace('&', "%26").replace('=', "%3D");
    let url = s.url(&format!("/viewer/?url={recording}"));
    let out = Command::new("node")
        .arg(root.join("tests/browser/viewer.mjs"))
        .arg(&url)
        .arg(&shot)
        .arg(serde_json::to_string(&(0..10).map(mapswarm::record::robot_colour).collect::<Vec<_>>()).unwrap())
        .output()
        .expect("node runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "viewer test failed\nstdout:\n{stdout}\nstderr:\n{stderr}");
    let pixels = robot_coloured_pixels(&shot);
    eprintln!("{pixels} pixels in the first robots' colours");
    assert!(
        pixels > 200,
        "the robots are not drawn: {pixels} pixels in their colours ({})",
        shot.display()
    );
    s.stop();
}
