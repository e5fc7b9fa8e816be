//! The Docker image's CMD, run as a process here (no Docker engine on these machines):
//! the binary with the Dockerfile's own arguments serves health; SIGTERM stops it cleanly,
//! giving a running mission back to the queue, and the restarted server runs it again.

mod common;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{agent, call, sse_events, wait_health};

/// The CMD of the Dockerfile, as a list of arguments.
fn dockerfile_cmd() -> Vec<String> {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/Dockerfile")).unwrap();
    let line = text.lines().find(|l| l.starts_with("CMD ")).expect("a CMD line");
    serde_json::from_str(line.trim_start_matches("CMD ").trim()).expect("CMD in exec form")
}

#[test]
fn the_docker_cmd_serves_health_and_sigterm_stops_it_cleanly() {
    let cmd = dockerfile_cmd();
    assert_eq!(cmd[..2], ["mapswarm".to_string(), "serve".to_string()]);
    let bind = cmd[cmd.iter().position(|a| a == "--bind").unwrap() + 1].clone();
    assert_eq!(bind, "0.0.0.0:8080");
    let port = bind.rsplit(':').next().unwrap().to_string();
    let data = tempfile::tempdir().unwrap();
    // Exactly the CMD's arguments, but the data volume is a temp dir here, not /data.
    let args: Vec<String> = cmd[1..]
        .iter()
        .map(|a| {
            if a == "/data" {
                data.path().display().to_string()
            } else {
                a.clone()
            }
        })
        .collect();
    let mut child = Command::new(env!("CARGO_BIN_EXE_mapswarm"))
        .args(&args)
        .env("MAPSWARM_ASSETS", concat!(env!("CARGO_MANIFEST_DIR"), "/assets"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Read the server's log as it comes (an unread pipe would block the server once full).
    let mut stderr = child.stderr.take().unwrap();
    let log = std::thread::spawn(move || {
        let mut text = String::new();
        let _ = std::io::Read::read_to_string(&mut stderr, &mut text);
        text
    });
    let base = format!("http://127.0.0.1:{port}");
    wait_health(&base);
    let (code, body) = call(agent().get(&format!("{base}/")), None);
    assert_eq!(code, 200);
    assert!(body.contains("mapswarm"));
    // A long mission, then SIGTERM while it runs.
    let (code, text) = call(
        agent().post(&format!("{base}/api/missions")),
        Some(r#"{"robots": 1000, "horizon": 1000, "index": 2}"#),
    );
    assert_eq!(code, 202, "{text}");
    let id = serde_json::from_str::<serde_json::Value>(&text).unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    std::thread::sleep(Duration::from_millis(1500));
    let (_, before) = call(agent().get(&format!("{base}/api/missions/{id}")), None);
    let pid = child.id().to_string();
    assert!(Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(start.elapsed() < Duration::from_secs(30), "server did not stop on SIGTERM");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "exit status {status}");
    let log = log.join().unwrap();

    // Restart: the mission was given back to the queue, not lost, and runs again.
    let mut child = Command::new(env!("CARGO_BIN_EXE_mapswarm"))
        .args(&args)
        .env("MAPSWARM_ASSETS", concat!(env!("CARGO_MANIFEST_DIR"), "/assets"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    wait_health(&base);
    let mission = |base: &str| {
        let (code, text) = call(agent().get(&format!("{base}/api/missions/{id}")), None);
        assert_eq!(code, 200, "{text}");
        serde_json::from_str::<serde_json::Value>(&text).unwrap()
    };
    let start = Instant::now();
    while mission(&base)["steps"].as_u64().unwrap_or(0) < 1 || mission(&base)["status"] != "running" {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "not running again: {}; before SIGTERM: {}\nserver log:\n{log}",
            mission(&base),
            before.chars().take(300).collect::<String>()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(mission(&base)["error"].is_null());
    let (code, _) = call(agent().post(&format!("{base}/api/missions/{id}/cancel")), Some("{}"));
    assert_eq!(code, 200);
    while mission(&base)["status"] != "cancelled" {
        assert!(start.elapsed() < Duration::from_secs(90), "not cancelled: {}", mission(&base));
        std::thread::sleep(Duration::from_millis(50));
    }
    let (_, events) = call(agent().get(&format!("{base}/api/missions/{id}/events")), None);
    let events = sse_events(&events);
    assert!(events.iter().any(|(e, _)| e == "step"), "no steps replayed");
    assert_eq!(events.last().unwrap().0, "end");
    let _ = Command::new("kill").args(["-TERM", &child.id().to_string()]).status();
    let _ = child.wait();
}
