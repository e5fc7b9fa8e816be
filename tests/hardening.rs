//! The service under hostile use, over real TCP, each test named after the defect it pins:
//! requests that crashed or exhausted the server, memory that grew with finished jobs,
//! shutdowns that hung, recordings a crash left broken, replays that differed from the
//! live stream, and a door that let too much in.

mod common;

use std::io::{Read, Write};
use std::time::{Duration, Instant};

use common::*;
use serde_json::json;

fn id_of(v: &serde_json::Value) -> String {
    v["id"].as_str().unwrap_or_else(|| panic!("no id in {v}")).to_string()
}

/// The whole HTTP response of a GET, as raw text (status line, headers, body), sent with
/// `host` as its Host header (default: the server's address).
fn raw_get(base: &str, path: &str, host: Option<&str>) -> String {
    let addr = base.trim_start_matches("http://");
    let mut stream = std::net::TcpStream::connect(addr).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    let host = host.unwrap_or(addr);
    write!(stream, "GET {path} HTTP/1.1\r\nhost: {host}\r\nconnection: close\r\n\r\n").unwrap();
    let mut raw = Vec::new();
    let _ = stream.read_to_end(&mut raw);
    String::from_utf8_lossy(&raw).to_string()
}

/// The body of an SSE response read to its end (chunked framing removed by ureq).
fn sse_body(url: &str) -> String {
    let (code, text) = call(agent().get(url), None);
    assert_eq!(code, 200, "{url}: {text}");
    text
}

#[test]
fn a_trillion_seeds_no_longer_aborts_the_process_but_is_a_422() {
    let data = tempfile::tempdir().unwrap();
    let mut server = ServeProcess::start(data.path(), &["--workers", "1"]);
    for body in [
        json!({"seeds": 1_000_000_000_000u64}),
        json!({"seeds": u64::MAX}),
        json!({"seeds": (0..1000).collect::<Vec<u64>>()}),
        json!({"seeds": [9007199254740992u64]}),
        json!({"robots": (1..=100).collect::<Vec<u64>>()}),
        json!({"samples": u64::MAX}),
        json!({"removed": (0..1000).collect::<Vec<u64>>(), "experiment": "removal"}),
        json!({"horizon": u64::MAX}),
    ] {
        let (code, v) = post_url(&server.url("/api/evaluations"), &body);
        assert_eq!(code, 422, "{body}: {v}");
        assert_eq!(v["error"]["code"], "invalid_field", "{v}");
        assert!(v["error"]["field"].is_string(), "{v}");
    }
    for body in [
        json!({"robots": u64::MAX}),
        json!({"removals": (0..1000).map(|_| json!({"step": 0, "count": 1})).collect::<Vec<_>>()}),
        json!({"seed": u64::MAX}),
        json!({"index": u64::MAX}),
    ] {
        let (code, v) = post_url(&server.url("/api/missions"), &body);
        assert_eq!(code, 422, "{body}: {v}");
    }
    assert!(server.is_alive(), "the server died");
    assert_eq!(get_url(&server.url("/api/health"))["status"], "ok");
    assert!(get_url(&server.url("/api/evaluations")).as_array().unwrap().is_empty());
}

#[test]
fn a_job_over_the_robot_step_cap_is_a_422_that_names_the_cap() {
    let data = tempfile::tempdir().unwrap();
    let mut opts = Server::options(data.path());
    opts.limits.max_job_robot_steps = 10_000;
    let s = Server::start_with(opts);
    let (code, v) = post_json(&s, "/api/missions", &json!({"robots": 200, "horizon": 100}));
    assert_eq!(code, 422, "{v}");
    assert_eq!(v["error"]["field"], "horizon");
    assert!(
        v["error"]["message"].as_str().unwrap().contains("--max-job-robot-steps 10000"),
        "{v}"
    );
    let (code, v) = post_json(&s, "/api/evaluations", &json!({"robots": [10], "samples": 1000, "horizon": 12}));
    assert_eq!(code, 422, "{v}");
    assert_eq!(v["error"]["field"], "samples");
    let (code, v) = post_json(&s, "/api/missions", &json!({"robots": 100, "horizon": 100, "index": 0}));
    assert_eq!(code, 202, "exactly at the cap: {v}");
    s.stop();
}

#[test]
fn memory_no_longer_grows_with_each_finished_missions_step_log() {
    // Each mission is 60 robots × 60 steps (~4 MB of step JSON); before, every finished
    // mission's steps stayed in memory, so 100 of them added ~400 MB. The disk quota is
    // small, so the oldest recordings are evicted as they go.
    let data = tempfile::tempdir().unwrap();
    // The live proxy keeps its own capped history (measured apart); here it is off.
    let server = ServeProcess::start(
        data.path(),
        &["--workers", "2", "--queue", "200", "--disk-quota-mb", "64", "--no-rerun-live"],
    );
    let run = |n: usize| {
        let ids: Vec<String> = (0..n)
            .map(|k| {
                let (code, v) = post_url(&server.url("/api/missions"), &json!({"robots": 60, "horizon": 60, "index": k % 50}));
                assert_eq!(code, 202, "{v}");
                id_of(&v)
            })
            .collect();
        for id in &ids {
            let m = wait_until(&server.url(&format!("/api/missions/{id}")), Duration::from_secs(300), |m| {
                m["status"] != "queued" && m["status"] != "running"
            });
            assert_eq!(m["status"], "done", "{m}");
        }
    };
    run(10);
    let after_ten = server.rss_kib();
    run(90);
    let after_hundred = server.rss_kib();
    eprintln!("VmRSS after 10 missions {after_ten} KiB, after 100 {after_hundred} KiB");
    assert!(
        after_hundred < after_ten + 64 * 1024,
        "resident memory grew from {after_ten} to {after_hundred} KiB over 90 finished missions"
    );
    let health = get_url(&server.url("/api/health"));
    assert_eq!(health["unfinished_jobs"], 0, "finished jobs hold no live state");
    let used = health["disk_used"].as_u64().unwrap();
    assert!(used <= 64 << 20, "disk {used} bytes over the 64 MiB quota");
    // The oldest were evicted: gone, said so; the newest is served.
    let missions = get_url(&server.url("/api/missions?limit=500"));
    let list = missions.as_array().unwrap();
    assert_eq!(list.len(), 100);
    let (newest, oldest) = (id_of(&list[0]), id_of(&list[99]));
    let (code, _) = call(agent().get(&server.url(&format!("/api/missions/{newest}/recording.rrd"))), None);
    assert_eq!(code, 200);
    let (code, text) = call(agent().get(&server.url(&format!("/api/missions/{oldest}/recording.rrd"))), None);
    assert_eq!(code, 410, "{text}");
    assert!(text.contains("\"gone\""), "{text}");
}

#[test]
fn sigterm_ends_every_event_stream_and_the_restart_runs_what_was_accepted() {
    let data = tempfile::tempdir().unwrap();
    let mut server = ServeProcess::start(data.path(), &["--workers", "1", "--eval-workers", "1"]);
    let long = json!({"robots": 1000, "horizon": 1000, "index": 1});
    let (_, first) = post_url(&server.url("/api/missions"), &long);
    let running = id_of(&first);
    let (_, second) = post_url(&server.url("/api/missions"), &long);
    let queued = id_of(&second);
    let (code, ev) = post_url(
        &server.url("/api/evaluations"),
        &json!({"robots": [80], "samples": 10000, "seeds": 1}),
    );
    assert_eq!(code, 202, "{ev}");
    let eval = id_of(&ev);
    wait_until(&server.url(&format!("/api/missions/{running}")), Duration::from_secs(60), |m| {
        m["steps"].as_u64().unwrap_or(0) >= 2
    });
    wait_until(&server.url(&format!("/api/evaluations/{eval}")), Duration::from_secs(60), |e| {
        e["status"] == "running"
    });
    assert_eq!(get_url(&server.url(&format!("/api/missions/{queued}")))["status"], "queued");
    // Clients hold the event streams of the queued mission and of the running one.
    let streams: Vec<_> = [queued.clone(), running.clone()]
        .into_iter()
        .map(|id| {
            let url = server.url(&format!("/api/missions/{id}/events"));
            std::thread::spawn(move || sse_body(&url))
        })
        .collect();
    std::thread::sleep(Duration::from_millis(500));
    let took = server.sigterm(Duration::from_secs(10));
    eprintln!("SIGTERM → exit in {took:?}");
    for stream in streams {
        let body = stream.join().unwrap();
        let events = sse_events(&body);
        assert_eq!(
            events.last().map(|e| e.0.as_str()),
            Some("end"),
            "the stream ended with its end event"
        );
    }
    // After the restart nothing accepted was lost: the interrupted mission and evaluation
    // and the queued mission were given back to the queue, and run again.
    server.restart();
    for (path, id) in [("missions", &running), ("evaluations", &eval), ("missions", &queued)] {
        let job = get_url(&server.url(&format!("/api/{path}/{id}")));
        assert!(["queued", "running"].contains(&job["status"].as_str().unwrap()), "{job}");
        assert!(job["error"].is_null(), "{job}");
    }
    let again = wait_until(&server.url(&format!("/api/missions/{running}")), Duration::from_secs(60), |m| {
        m["status"] == "running" && m["steps"].as_u64().unwrap_or(0) >= 2
    });
    eprintln!("running again after the restart: {}", again["steps"]);
    for (path, id) in [("missions", &running), ("evaluations", &eval), ("missions", &queued)] {
        let (code, _) = post_url(&server.url(&format!("/api/{path}/{id}/cancel")), &json!({}));
        assert_eq!(code, 200);
        let ended = wait_until(&server.url(&format!("/api/{path}/{id}")), Duration::from_secs(30), |j| {
            j["status"] == "cancelled"
        });
        assert_eq!(ended["status"], "cancelled");
    }
    // The cancelled mission's recording was finished and agrees with its replay.
    let m = get_url(&server.url(&format!("/api/missions/{running}")));
    let steps = m["steps"].as_u64().unwrap() as usize;
    let replay = sse_events(&sse_body(&server.url(&format!("/api/missions/{running}/events"))));
    assert_eq!(replay.iter().filter(|(e, _)| e == "step").count(), steps);
    assert_eq!(stored_recording(&server.base, &running).steps.len(), steps);
    server.sigterm(Duration::from_secs(10));
}

#[test]
fn a_mission_cut_by_kill_9_runs_again_after_the_restart_with_a_whole_recording() {
    let data = tempfile::tempdir().unwrap();
    let mut server = ServeProcess::start(data.path(), &["--workers", "1"]);
    let (_, v) = post_url(&server.url("/api/missions"), &json!({"robots": 500, "horizon": 1000, "index": 4}));
    let id = id_of(&v);
    let url = server.url(&format!("/api/missions/{id}"));
    wait_until(&url, Duration::from_secs(60), |m| m["steps"].as_u64().unwrap_or(0) >= 3);
    server.kill9();
    // The dead process's claim is given back at the start, not after its lease.
    let restarted = Instant::now();
    server.restart();
    wait_until(&url, Duration::from_secs(20), |m| {
        m["status"] == "running" && m["steps"].as_u64().unwrap_or(0) >= 1
    });
    eprintln!("running again {:?} after the restart", restarted.elapsed());
    let (code, _) = post_url(&format!("{url}/cancel"), &json!({}));
    assert_eq!(code, 200);
    let m = wait_until(&url, Duration::from_secs(30), |m| m["status"] == "cancelled");
    let steps = m["steps"].as_u64().unwrap() as usize;
    assert!(steps >= 1, "{m}");
    let summary = stored_recording(&server.base, &id);
    assert_eq!(summary.steps.len(), steps, "the recording has the steps the mission reports");
    let replay = sse_events(&sse_body(&server.url(&format!("/api/missions/{id}/events"))));
    assert_eq!(replay.iter().filter(|(e, _)| e == "step").count(), steps);
    for (t, (_, data)) in replay.iter().filter(|(e, _)| e == "step").enumerate() {
        let step: serde_json::Value = serde_json::from_str(data).unwrap();
        assert_eq!(step["t"], t);
    }
}

#[test]
fn a_replay_is_the_live_stream_byte_for_byte_also_after_a_restart() {
    let data = tempfile::tempdir().unwrap();
    let mut server = ServeProcess::start(data.path(), &["--workers", "1"]);
    let (_, v) = post_url(
        &server.url("/api/missions"),
        &json!({"robots": 20, "horizon": 40, "index": 9, "seed": 3}),
    );
    let id = id_of(&v);
    let url = server.url(&format!("/api/missions/{id}/events"));
    let live = sse_body(&url);
    let events = sse_events(&live);
    assert_eq!(events.iter().filter(|(e, _)| e == "step").count(), 40);
    let replay = sse_body(&url);
    assert_eq!(replay, live, "replay while the process lives");
    server.sigterm(Duration::from_secs(10));
    server.restart();
    assert_eq!(sse_body(&url), live, "replay after a restart");
}

#[test]
fn json_bodies_need_their_content_type_and_nothing_after_them() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    let cases: [(&str, &[u8], u16, &str); 6] = [
        ("text/plain", br#"{"horizon": 2}"#, 415, "unsupported_media_type"),
        ("application/x-www-form-urlencoded", b"horizon=2", 415, "unsupported_media_type"),
        ("application/json", br#"{"horizon": 2} {"horizon": 3}"#, 400, "bad_request"),
        ("application/json", br#"{"horizon": 2}garbage"#, 400, "bad_request"),
        ("application/json", b"[1, 2]", 400, "bad_request"),
        ("application/json", br#"{"horizon": 2, "horizon": 3}"#, 400, "bad_request"),
    ];
    for (content_type, body, status, code) in cases {
        for path in ["/api/missions", "/api/evaluations"] {
            let (got, text) = raw_post(&s, path, content_type, body);
            assert_eq!(got, status, "{path} {content_type} {}: {text}", String::from_utf8_lossy(body));
            let v: serde_json::Value = serde_json::from_str(&text).unwrap();
            assert_eq!(v["error"]["code"], code, "{text}");
        }
    }
    let (got, text) = raw_post(&s, "/api/maps", "application/json", b"{}");
    assert_eq!(got, 415, "{text}");
    // A field error carries its field apart from the message.
    let (code, v) = post_json(&s, "/api/missions", &json!({"removals": [{"step": 999, "count": 1}]}));
    assert_eq!(code, 422);
    assert_eq!(v["error"]["field"], "removals[0].step", "{v}");
    assert!(get_json(&s, "/api/missions").as_array().unwrap().is_empty());
    s.stop();
}

#[test]
fn router_errors_and_bad_queries_have_the_error_shape() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    let cases: [(&str, &str, u16, &str); 8] = [
        ("PUT", "/api/missions", 405, "method_not_allowed"),
        ("PATCH", "/api/health", 405, "method_not_allowed"),
        ("DELETE", "/api/models", 405, "method_not_allowed"),
        ("GET", "/api/nothing", 404, "not_found"),
        ("GET", "/no/such/page", 404, "not_found"),
        ("GET", "/api/missions?limit=abc", 400, "bad_request"),
        ("GET", "/api/missions?limit=0", 422, "invalid_field"),
        ("GET", "/api/evaluations?limit=501", 422, "invalid_field"),
    ];
    for (method, path, status, code) in cases {
        let resp = agent().request(method, &s.url(path)).call();
        let (got, allow, text) = match resp {
            Ok(r) => (r.status(), r.header("allow").map(str::to_string), r.into_string().unwrap()),
            Err(ureq::Error::Status(c, r)) => (c, r.header("allow").map(str::to_string), r.into_string().unwrap()),
            Err(e) => panic!("{e}"),
        };
        assert_eq!(got, status, "{method} {path}: {text}");
        let v: serde_json::Value = serde_json::from_str(&text).unwrap_or_else(|_| panic!("{method} {path}: {text}"));
        assert_eq!(v["error"]["code"], code, "{method} {path}: {text}");
        if status == 405 {
            assert!(allow.is_some_and(|a| a.contains("GET")), "{method} {path}: 405 without Allow");
        }
    }
    s.stop();
}

#[test]
fn every_response_has_security_headers_and_foreign_hosts_and_origins_are_refused() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    for path in ["/", "/js/main.js", "/api/health", "/api/nothing", "/api/missions/m-000000000000"] {
        let raw = raw_get(&s.base, path, None).to_ascii_lowercase();
        for header in [
            "content-security-policy: default-src 'self'; script-src 'self'",
            "x-content-type-options: nosniff",
            "x-frame-options: deny",
        ] {
            assert!(raw.contains(header), "GET {path}: no '{header}'\n{raw}");
        }
        assert!(!raw.contains("access-control-allow-origin"), "no CORS unless configured");
    }
    // DNS rebinding: a page on evil.example resolved to 127.0.0.1.
    let raw = raw_get(&s.base, "/api/missions", Some("evil.example"));
    assert!(raw.starts_with("HTTP/1.1 403"), "{raw}");
    assert!(raw.contains("allowed-host"), "{raw}");
    // A foreign page may not start a mission (its POST carries its Origin).
    let resp = agent()
        .post(&s.url("/api/missions"))
        .set("content-type", "application/json")
        .set("origin", "http://evil.example")
        .send_string(r#"{"robots": 2, "horizon": 2}"#);
    match resp {
        Err(ureq::Error::Status(403, r)) => assert!(r.into_string().unwrap().contains("forbidden")),
        other => panic!("expected 403, got {other:?}"),
    }
    assert!(get_json(&s, "/api/missions").as_array().unwrap().is_empty());
    s.stop();

    // With a CORS origin configured, that origin may.
    let data = tempfile::tempdir().unwrap();
    let mut opts = Server::options(data.path());
    opts.security.cors_origins = vec!["http://lab.example".into()];
    let s = Server::start_with(opts);
    let resp = agent()
        .request("OPTIONS", &s.url("/api/missions"))
        .set("origin", "http://lab.example")
        .set("access-control-request-method", "POST")
        .set("access-control-request-headers", "content-type")
        .call()
        .unwrap();
    assert_eq!(resp.header("access-control-allow-origin"), Some("http://lab.example"));
    let resp = agent()
        .post(&s.url("/api/missions"))
        .set("content-type", "application/json")
        .set("origin", "http://lab.example")
        .send_string(r#"{"robots": 2, "horizon": 2}"#)
        .unwrap();
    assert_eq!(resp.status(), 202);
    s.stop();
}

#[test]
fn a_dataset_is_opened_once_under_200_concurrent_first_requests() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    let started = Instant::now();
    let handles: Vec<_> = (0..200)
        .map(|k| {
            let url = s.url(&format!("/api/datasets/mnist/train/{k}.png"));
            std::thread::spawn(move || call(agent().get(&url), None).0)
        })
        .collect();
    for h in handles {
        assert_eq!(h.join().unwrap(), 200);
    }
    eprintln!("200 first requests in {:?}", started.elapsed());
    assert_eq!(s.state.dataset_opens.load(std::sync::atomic::Ordering::SeqCst), 1);
    s.stop();
}

#[test]
fn health_stays_fast_while_40_large_list_calls_run() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    // 500 finished missions with a large result each (~40 KB): each list call is ~20 MB.
    // They need a model the server lacks, so only this test claims and ends them.
    let result = json!({"final_beliefs": vec![vec![0.123_456_79f32; 10]; 400]});
    let only_here = vec!["a-model-only-this-test-has".to_string()];
    for k in 0..500 {
        let id = format!("m-{k:012x}");
        let store = &s.state.store;
        store
            .insert_job(&id, mapswarm::api::JobKind::Mission, &json!({"k": k}), &only_here)
            .unwrap();
        let claimed = store
            .claim_job(mapswarm::api::JobKind::Mission, "test-0-0", &only_here, 60.0)
            .unwrap()
            .unwrap();
        assert_eq!(claimed.id, id);
        assert!(
            store
                .finish_owned(&id, "test-0-0", mapswarm::api::JobStatus::Done, Some(&result), None, 12)
                .unwrap()
        );
    }
    let lists: Vec<_> = (0..40)
        .map(|_| {
            let url = s.url("/api/missions?limit=500");
            std::thread::spawn(move || call(agent().get(&url), None).0)
        })
        .collect();
    let mut slowest = Duration::ZERO;
    for _ in 0..20 {
        let t = Instant::now();
        assert_eq!(get_json(&s, "/api/health")["status"], "ok");
        slowest = slowest.max(t.elapsed());
        std::thread::sleep(Duration::from_millis(50));
    }
    for l in lists {
        assert_eq!(l.join().unwrap(), 200);
    }
    eprintln!("slowest health answer during the list calls: {slowest:?}");
    assert!(slowest < Duration::from_secs(1), "health took {slowest:?}");
    s.stop();
}

#[test]
fn a_mission_no_longer_waits_behind_a_long_evaluation() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    let (code, ev) = post_json(&s, "/api/evaluations", &json!({"robots": [80], "samples": 10000, "seeds": 1}));
    assert_eq!(code, 202, "{ev}");
    let eval = format!("/api/evaluations/{}", id_of(&ev));
    wait_until(&s.url(&eval), Duration::from_secs(60), |e| e["status"] == "running");
    let (code, m) = post_json(&s, "/api/missions", &json!({"robots": 10, "index": 5}));
    assert_eq!(code, 202);
    let m = wait_job(&s, &format!("/api/missions/{}", id_of(&m)), Duration::from_secs(60));
    assert_eq!(m["status"], "done");
    assert_eq!(get_json(&s, &eval)["status"], "running", "the evaluation still runs beside it");
    let (code, _) = post_json(&s, &format!("{eval}/cancel"), &json!({}));
    assert_eq!(code, 200);
    let started = Instant::now();
    let e = wait_job(&s, &eval, Duration::from_secs(30));
    assert_eq!(e["status"], "cancelled");
    eprintln!("evaluation cancelled in {:?}", started.elapsed());
    s.stop();
}

#[test]
fn uploads_over_the_disk_quota_answer_507_and_store_nothing() {
    let data = tempfile::tempdir().unwrap();
    let mut opts = Server::options(data.path());
    opts.limits.disk_quota_bytes = 1000;
    let s = Server::start_with(opts);
    let mut png = Vec::new();
    image::DynamicImage::new_rgb8(256, 256)
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let (code, text) = raw_post(&s, "/api/maps", "image/png", &png);
    assert_eq!(code, 507, "{text}");
    assert!(text.contains("insufficient_storage"), "{text}");
    let db = rusqlite::Connection::open(data.path().join("mapswarm.db")).unwrap();
    let maps: i64 = db.query_row("SELECT count(*) FROM maps", [], |r| r.get(0)).unwrap();
    assert_eq!(maps, 0, "no map was stored");
    s.stop();
}

#[test]
fn a_finished_mission_can_be_deleted_and_is_then_gone() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    let (_, v) = post_json(&s, "/api/missions", &json!({"robots": 3, "horizon": 3, "index": 0}));
    let path = format!("/api/missions/{}", id_of(&v));
    assert_eq!(wait_job(&s, &path, Duration::from_secs(60))["status"], "done");
    let (code, _) = call(agent().delete(&s.url(&path)), None);
    assert_eq!(code, 204);
    let (code, text) = call(agent().get(&s.url(&path)), None);
    assert_eq!(code, 404, "{text}");
    assert_eq!(std::fs::read_dir(data.path().join("recordings")).unwrap().count(), 0);
    assert_eq!(
        s.state.store.mission_bytes().unwrap(),
        (0, 0),
        "its recording and steps went with it"
    );
    s.stop();
}

fn peak_rss_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = status.lines().find(|l| l.starts_with("VmHWM:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

#[test]
fn concurrent_uploads_no_longer_decode_all_at_once_but_share_a_pixel_budget() {
    // Four 4096×4096 maps at once: each decodes to ~50 MB of pixels and more while it is
    // converted and stored. With a budget of one such map (17 Mpx), they take turns.
    let data = tempfile::tempdir().unwrap();
    let server = ServeProcess::start(data.path(), &["--upload-megapixels", "17", "--no-rerun-live"]);
    let mut png = Vec::new();
    image::DynamicImage::ImageRgb8(image::RgbImage::from_fn(4096, 4096, |x, y| {
        image::Rgb([(x / 16) as u8, (y / 16) as u8, 90])
    }))
    .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
    .unwrap();
    assert!(png.len() < 8 << 20, "{} bytes", png.len());
    let before = peak_rss_kib(server.child.id());
    let png = std::sync::Arc::new(png);
    let uploads: Vec<_> = (0..4)
        .map(|_| {
            let (url, png) = (server.url("/api/maps"), png.clone());
            std::thread::spawn(move || match agent().post(&url).set("content-type", "image/png").send_bytes(&png) {
                Ok(r) => r.status(),
                Err(ureq::Error::Status(c, _)) => c,
                Err(e) => panic!("{e}"),
            })
        })
        .collect();
    for u in uploads {
        assert_eq!(u.join().unwrap(), 201);
    }
    let peak = peak_rss_kib(server.child.id());
    eprintln!("peak RSS {before} KiB before, {peak} KiB after 4 concurrent 16.8-Mpx uploads");
    // Measured: +101 MB with the budget, +383 MB with it lifted (all four decoded at once).
    assert!(peak < before + 200 * 1024, "peak {peak} KiB: the uploads were decoded together");
}
