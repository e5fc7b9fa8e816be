//! The service over real TCP: missions, SSE, recordings, evaluations, persistence across a
//! restart, bad inputs, the queue limit, cancellation and the token.

mod common;

use std::time::Duration;

use common::*;
use serde_json::json;

#[test]
fn a_mission_streams_records_and_survives_a_restart() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 2, 8, None);
    let health = get_json(&s, "/api/health");
    assert_eq!(health["status"], "ok");
    assert_eq!(health["database"], "sqlite");
    // One machine: this process is the only worker, its claiming threads a lane per kind
    // (2 for missions, 1 for evaluation shards, 1 for trainings).
    let workers = get_json(&s, "/api/workers");
    assert_eq!(workers.as_array().unwrap().len(), 1, "{workers}");
    assert_eq!(
        (
            workers[0]["pid"].as_u64(),
            workers[0]["threads"].as_u64(),
            workers[0]["alive"].as_bool()
        ),
        (Some(std::process::id() as u64), Some(4), Some(true))
    );
    let models = get_json(&s, "/api/models");
    let names: Vec<&str> = models.as_array().unwrap().iter().map(|m| m["name"].as_str().unwrap()).collect();
    assert!(names.contains(&"mnist-star4"), "{names:?}");
    // Table III as committed, served as it is in the assets.
    let table3 = get_json(&s, "/api/reports/training-time");
    let committed: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(mapswarm::assets::assets_dir().join("reports/mnist-training-time.json")).unwrap())
            .unwrap();
    assert_eq!(table3, committed);
    let robots: Vec<u64> = table3["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["robots"].as_u64().unwrap())
        .collect();
    assert_eq!(robots, [5, 10, 20, 40, 80]);
    let spec = get_json(&s, "/api/openapi.json");
    assert!(spec["openapi"].as_str().unwrap().starts_with("3."));
    assert!(spec["paths"]["/api/missions"]["post"].is_object());

    let (code, acc) = post_json(
        &s,
        "/api/missions",
        &json!({"model": "mnist-star4", "index": 3, "robots": 10, "seed": 1}),
    );
    assert_eq!(code, 202, "{acc}");
    let id = acc["id"].as_str().unwrap().to_string();
    // Read the live stream to its end (it may start before the first step).
    let (code, text) = call(agent().get(&s.url(&format!("/api/missions/{id}/events"))), None);
    assert_eq!(code, 200);
    let events = sse_events(&text);
    let steps: Vec<_> = events.iter().filter(|(e, _)| e == "step").collect();
    assert_eq!(steps.len(), 12, "one event per step");
    for (t, (_, data)) in steps.iter().enumerate() {
        let step: serde_json::Value = serde_json::from_str(data).unwrap();
        assert_eq!(step["t"], t);
        assert_eq!(step["positions"].as_array().unwrap().len(), 10);
        assert_eq!(step["beliefs"][0].as_array().unwrap().len(), 10);
    }
    assert_eq!(events.last().unwrap().0, "end");
    let mission = wait_job(&s, &format!("/api/missions/{id}"), Duration::from_secs(60));
    assert_eq!(mission["status"], "done");
    assert_eq!(mission["result"]["truth"], 0, "MNIST test #3 is a 0");
    assert_eq!(mission["result"]["final_beliefs"].as_array().unwrap().len(), 10);
    assert_eq!(mission["steps"], 12);

    // The recording, decoded with Rerun's own reader.
    let resp = agent().get(&s.url(&format!("/api/missions/{id}/recording.rrd"))).call().unwrap();
    let mut bytes = Vec::new();
    std::io::Read::read_to_end(&mut resp.into_reader(), &mut bytes).unwrap();
    let rrd = data.path().join("downloaded.rrd");
    std::fs::write(&rrd, &bytes).unwrap();
    let summary = mapswarm::record::read_rrd(&rrd).unwrap();
    for entity in [
        "world/map",
        "world/robots",
        "world/robots/footprints",
        "world/links",
        "world/stars",
        "world/goals",
        "world/trails",
        "beliefs/team",
        "beliefs/robots",
        "team/correct",
    ] {
        assert!(summary.entities.contains(entity), "missing {entity}: {:?}", summary.entities);
    }
    assert_eq!(summary.steps, (0..12).collect());

    // An evaluation to completion.
    let (code, acc) = post_json(
        &s,
        "/api/evaluations",
        &json!({"model": "mnist-star4", "experiment": "accuracy", "robots": [1, 5], "samples": 100, "seeds": 2}),
    );
    assert_eq!(code, 202, "{acc}");
    let eid = acc["id"].as_str().unwrap().to_string();
    let ev = wait_job(&s, &format!("/api/evaluations/{eid}"), Duration::from_secs(120));
    assert_eq!(ev["status"], "done", "{ev}");
    assert_eq!(ev["progress"], 1.0);
    let rows = ev["report"]["accuracy_vs_robots"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(ev["report"]["seeds"], json!([0, 1]));
    let (code, csv) = call(agent().get(&s.url(&format!("/api/evaluations/{eid}/report.csv"))), None);
    assert_eq!(code, 200);
    assert!(csv.starts_with("model,robots"), "{csv}");
    s.stop();

    // Restart on the same data folder: everything finished is still served.
    let s = Server::start(data.path(), 1, 4, None);
    let again = get_json(&s, &format!("/api/missions/{id}"));
    assert_eq!(again["status"], "done");
    assert_eq!(again["result"], mission["result"]);
    let (_, text2) = call(agent().get(&s.url(&format!("/api/missions/{id}/events"))), None);
    let replay = sse_events(&text2);
    assert_eq!(replay.iter().filter(|(e, _)| e == "step").count(), 12);
    assert_eq!(replay[..12], events[..12], "the replay is the live stream");
    let resp = agent().get(&s.url(&format!("/api/missions/{id}/recording.rrd"))).call().unwrap();
    assert_eq!(resp.status(), 200);
    let ev2 = get_json(&s, &format!("/api/evaluations/{eid}"));
    assert_eq!(ev2["report"]["rows"], ev["report"]["rows"]);
    let (code, csv2) = call(agent().get(&s.url(&format!("/api/evaluations/{eid}/report.csv"))), None);
    assert_eq!((code, csv2), (200, csv));
    let list = get_json(&s, "/api/missions");
    assert!(list.as_array().unwrap().iter().any(|m| m["id"] == id));
    s.stop();
}

#[test]
fn bad_inputs_get_a_clear_error_and_change_nothing() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    let big = "x".repeat(9 << 20);
    let cases: Vec<(&str, &str, String, u16, &str)> = vec![
        ("POST", "/api/missions", "{not json".into(), 400, "bad_request"),
        ("POST", "/api/missions", "".into(), 400, "bad_request"),
        ("POST", "/api/missions", r#"{"robots": "ten"}"#.into(), 422, "invalid_field"),
        ("POST", "/api/missions", r#"{"robots": -3}"#.into(), 422, "invalid_field"),
        ("POST", "/api/missions", r#"{"robots": 0}"#.into(), 422, "invalid_field"),
        ("POST", "/api/missions", r#"{"robots": 1001}"#.into(), 422, "invalid_field"),
        ("POST", "/api/missions", r#"{"horizon": 0}"#.into(), 422, "invalid_field"),
        ("POST", "/api/missions", r#"{"horizon": 5000}"#.into(), 422, "invalid_field"),
        ("POST", "/api/missions", r#"{"delta": 9}"#.into(), 422, "invalid_field"),
        ("POST", "/api/missions", r#"{"range": 0}"#.into(), 422, "invalid_field"),
        ("POST", "/api/missions", r#"{"range": -1.5}"#.into(), 422, "invalid_field"),
        ("POST", "/api/missions", r#"{"speed": 0}"#.into(), 422, "invalid_field"),
        ("POST", "/api/missions", r#"{"index": 10000}"#.into(), 422, "invalid_field"),
        ("POST", "/api/missions", r#"{"model": "nope"}"#.into(), 422, "invalid_field"),
        (
            "POST",
            "/api/missions",
            r#"{"model": "mnist-central"}"#.into(),
            422,
            "invalid_field",
        ),
        ("POST", "/api/missions", r#"{"dataset": "campus"}"#.into(), 422, "invalid_field"),
        (
            "POST",
            "/api/missions",
            r#"{"dataset": "folder:/etc"}"#.into(),
            422,
            "invalid_field",
        ),
        ("POST", "/api/missions", r#"{"split": "validation"}"#.into(), 422, "invalid_field"),
        ("POST", "/api/missions", r#"{"policy": "cheat"}"#.into(), 422, "invalid_field"),
        (
            "POST",
            "/api/missions",
            r#"{"map_id": "../../etc/passwd"}"#.into(),
            422,
            "invalid_field",
        ),
        (
            "POST",
            "/api/missions",
            r#"{"map_id": "map-000000000000"}"#.into(),
            422,
            "invalid_field",
        ),
        (
            "POST",
            "/api/missions",
            r#"{"removals": [{"step": 50, "count": 1}]}"#.into(),
            422,
            "invalid_field",
        ),
        (
            "POST",
            "/api/missions",
            r#"{"robots": 5, "removals": [{"step": 2, "count": 5}]}"#.into(),
            422,
            "invalid_field",
        ),
        ("POST", "/api/missions", r#"{"colour": "red"}"#.into(), 422, "invalid_field"),
        ("POST", "/api/missions", big.clone(), 413, "too_large"),
        (
            "POST",
            "/api/evaluations",
            r#"{"experiment": "everything"}"#.into(),
            422,
            "invalid_field",
        ),
        ("POST", "/api/evaluations", r#"{"robots": []}"#.into(), 422, "invalid_field"),
        ("POST", "/api/evaluations", r#"{"robots": [0]}"#.into(), 422, "invalid_field"),
        ("POST", "/api/evaluations", r#"{"seeds": 0}"#.into(), 422, "invalid_field"),
        ("POST", "/api/evaluations", r#"{"samples": 20000}"#.into(), 422, "invalid_field"),
        (
            "POST",
            "/api/evaluations",
            r#"{"experiment": "removal", "robots": [20], "removed": [20]}"#.into(),
            422,
            "invalid_field",
        ),
        ("POST", "/api/evaluations", r#"{"target": 150}"#.into(), 422, "invalid_field"),
        ("GET", "/api/missions/m-doesnotexist", String::new(), 404, "not_found"),
        ("GET", "/api/missions/..%2F..%2Fetc/events", String::new(), 404, "not_found"),
        ("GET", "/api/evaluations/e-000000000000/report.csv", String::new(), 404, "not_found"),
        ("GET", "/api/datasets/mnist/test/99999.png", String::new(), 404, "not_found"),
        ("GET", "/api/datasets/mnist/valid/1.png", String::new(), 404, "not_found"),
        ("GET", "/api/nothing-here", String::new(), 404, "not_found"),
    ];
    for (method, path, body, status, code) in &cases {
        let (got, text) = if *method == "POST" {
            raw_post(&s, path, "application/json", body.as_bytes())
        } else {
            call(agent().request(method, &s.url(path)), None)
        };
        assert_eq!(
            got,
            *status,
            "{method} {path} {}: {text}",
            &body.chars().take(60).collect::<String>()
        );
        let v: serde_json::Value = serde_json::from_str(&text).unwrap_or_else(|_| panic!("{method} {path}: not a JSON error body: {text}"));
        assert_eq!(v["error"]["code"], *code, "{method} {path}: {text}");
        assert!(!v["error"]["message"].as_str().unwrap().is_empty());
    }
    // Field errors name their field first (the dashboard puts them next to it).
    let (_, v) = post_json(&s, "/api/missions", &json!({"robots": 0}));
    assert!(v["error"]["message"].as_str().unwrap().starts_with("robots: "), "{v}");

    // Uploads: corrupt, not an image, too many pixels, too many bytes; then a good one.
    let upload = |bytes: &[u8]| raw_post(&s, "/api/maps", "image/png", bytes);
    let mut png = Vec::new();
    image::DynamicImage::new_rgb8(64, 48)
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let (code, text) = upload(&png[..png.len() / 2]);
    assert_eq!(code, 422, "truncated PNG: {text}");
    let (code, _) = upload(b"GIF89a not a png");
    assert_eq!(code, 422);
    let (code, _) = upload(b"");
    assert_eq!(code, 400);
    let mut huge = Vec::new();
    image::DynamicImage::new_luma8(5000, 10)
        .write_to(&mut std::io::Cursor::new(&mut huge), image::ImageFormat::Png)
        .unwrap();
    let (code, text) = upload(&huge);
    assert_eq!(code, 413, "{text}");
    let (code, _) = upload(big.as_bytes());
    assert_eq!(code, 413);
    // Nothing was stored by any of them.
    assert_eq!(get_json(&s, "/api/missions").as_array().unwrap().len(), 0);
    assert_eq!(get_json(&s, "/api/evaluations").as_array().unwrap().len(), 0);
    let db = rusqlite::Connection::open(data.path().join("mapswarm.db")).unwrap();
    let maps: i64 = db.query_row("SELECT count(*) FROM maps", [], |r| r.get(0)).unwrap();
    assert_eq!(maps, 0, "no map was stored");
    let (code, text) = upload(&png);
    assert_eq!(code, 201, "{text}");
    let map: serde_json::Value = serde_json::from_str(&text).unwrap();
    // A mission over the uploaded map: truth unknown.
    let (code, acc) = post_json(&s, "/api/missions", &json!({"map_id": map["id"], "robots": 3}));
    assert_eq!(code, 202, "{acc}");
    let m = wait_job(
        &s,
        &format!("/api/missions/{}", acc["id"].as_str().unwrap()),
        Duration::from_secs(60),
    );
    assert_eq!(m["status"], "done");
    assert!(m["result"]["truth"].is_null());
    // Still serving after all of that.
    assert_eq!(get_json(&s, "/api/health")["status"], "ok");
    s.stop();
}

#[test]
fn a_full_queue_answers_429_and_a_cancelled_mission_stops() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 1, None);
    let long = json!({"robots": 1000, "horizon": 1000, "index": 1});
    let (c1, a1) = post_json(&s, "/api/missions", &long);
    assert_eq!(c1, 202);
    let first = a1["id"].as_str().unwrap().to_string();
    // Wait until the worker took the first one, so that the queue holds exactly one.
    let start = std::time::Instant::now();
    while get_json(&s, &format!("/api/missions/{first}"))["status"] != "running" {
        assert!(start.elapsed() < Duration::from_secs(30));
        std::thread::sleep(Duration::from_millis(20));
    }
    let (c2, a2) = post_json(&s, "/api/missions", &long);
    assert_eq!(c2, 202);
    let second = a2["id"].as_str().unwrap().to_string();
    let resp = agent()
        .post(&s.url("/api/missions"))
        .set("content-type", "application/json")
        .send_string(&long.to_string());
    match resp {
        Err(ureq::Error::Status(429, r)) => {
            assert_eq!(r.header("retry-after"), Some("5"));
            let v: serde_json::Value = serde_json::from_str(&r.into_string().unwrap()).unwrap();
            assert_eq!(v["error"]["code"], "queue_full");
        }
        other => panic!("expected 429, got {other:?}"),
    }
    // Cancel both: the running one stops early, the queued one never runs.
    let (code, _) = post_json(&s, &format!("/api/missions/{first}/cancel"), &json!({}));
    assert_eq!(code, 200);
    let (code, _) = post_json(&s, &format!("/api/missions/{second}/cancel"), &json!({}));
    assert_eq!(code, 200);
    let m1 = wait_job(&s, &format!("/api/missions/{first}"), Duration::from_secs(60));
    assert_eq!(m1["status"], "cancelled");
    assert!(m1["steps"].as_u64().unwrap() < 1000, "{}", m1["steps"]);
    let m2 = wait_job(&s, &format!("/api/missions/{second}"), Duration::from_secs(60));
    assert_eq!(m2["status"], "cancelled");
    // The cancelled mission's recording was still finished and is readable.
    let summary = stored_recording(&s.base, &first);
    assert!(summary.entities.contains("world/robots"));
    s.stop();
}

#[test]
fn with_a_token_reads_and_writes_need_it_but_health_does_not() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, Some("s3cret"));
    let body = json!({"robots": 2, "horizon": 2, "index": 0}).to_string();
    let (code, text) = call(agent().post(&s.url("/api/missions")), Some(&body));
    assert_eq!(code, 401, "{text}");
    assert!(text.contains("unauthorized"));
    let (code, _) = call(
        agent().post(&s.url("/api/missions")).set("authorization", "Bearer wrong"),
        Some(&body),
    );
    assert_eq!(code, 401);
    let (code, text) = call(
        agent().post(&s.url("/api/missions")).set("authorization", "Bearer s3cret"),
        Some(&body),
    );
    assert_eq!(code, 202);
    let id = serde_json::from_str::<serde_json::Value>(&text).unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    // Reads of user data need it too.
    for path in [
        "/api/missions".to_string(),
        format!("/api/missions/{id}"),
        format!("/api/missions/{id}/events"),
        format!("/api/missions/{id}/recording.rrd"),
        format!("/api/missions/{id}/map.png"),
        "/api/evaluations".to_string(),
        "/api/models".to_string(),
        "/api/datasets/mnist/test/0.png".to_string(),
    ] {
        let (code, text) = call(agent().get(&s.url(&path)), None);
        assert_eq!(code, 401, "GET {path} without the token: {text}");
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["error"]["code"], "unauthorized");
    }
    let (code, text) = call(agent().get(&s.url("/api/missions")).set("authorization", "Bearer s3cret"), None);
    assert_eq!(code, 200, "{text}");
    assert_eq!(
        serde_json::from_str::<serde_json::Value>(&text).unwrap().as_array().unwrap().len(),
        1
    );
    // Health, the OpenAPI document and the dashboard's files are public.
    for path in ["/api/health", "/api/openapi.json", "/", "/js/main.js", "/style.css"] {
        let (code, _) = call(agent().get(&s.url(path)), None);
        assert_eq!(code, 200, "GET {path}");
    }
    let spec = get_json(&s, "/api/openapi.json");
    assert_eq!(spec["components"]["securitySchemes"]["bearer"]["scheme"], "bearer");
    assert!(spec["paths"]["/api/missions"]["get"]["security"].is_array());
    assert!(spec["paths"]["/api/health"]["get"]["security"].is_null());
    s.stop();
}

#[test]
fn an_80_robot_15_step_recording_stays_under_5_mb() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    let (code, acc) = post_json(&s, "/api/missions", &json!({"robots": 80, "horizon": 15, "index": 7}));
    assert_eq!(code, 202);
    let id = acc["id"].as_str().unwrap();
    assert_eq!(
        wait_job(&s, &format!("/api/missions/{id}"), Duration::from_secs(60))["status"],
        "done"
    );
    let summary = stored_recording(&s.base, id);
    eprintln!("80 robots × 15 steps: {} bytes, {} chunks", summary.bytes, summary.chunks);
    assert!(summary.bytes < 5_000_000, "{} bytes", summary.bytes);
    assert!(summary.entities.contains("beliefs/robots"));
    assert_eq!(summary.steps.len(), 15);
    s.stop();
}

#[test]
fn a_campus_model_mission_runs_in_the_service() {
    // The shipped campus model, offered like any other: listed, a mission from 1024×768 RGB
    // maps through the CNN encoders to SSE, the map and the recording, and an evaluation
    // that must beat chance (10 %) by far.
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, None);
    let models = get_json(&s, "/api/models");
    let campus = models
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["name"] == "campus-star4")
        .unwrap_or_else(|| panic!("campus-star4 is listed: {models}"));
    assert_eq!(campus["dataset"], "campus");
    let (code, acc) = post_json(
        &s,
        "/api/missions",
        &json!({"model": "campus-star4", "index": 1, "robots": 5, "horizon": 4}),
    );
    assert_eq!(code, 202, "{acc}");
    let id = acc["id"].as_str().unwrap();
    let m = wait_job(&s, &format!("/api/missions/{id}"), Duration::from_secs(60));
    assert_eq!(m["status"], "done", "{m}");
    assert_eq!(m["result"]["truth"], 1);
    assert_eq!(m["spec"]["dataset"], "campus");
    let (_, text) = call(agent().get(&s.url(&format!("/api/missions/{id}/events"))), None);
    assert_eq!(sse_events(&text).iter().filter(|(e, _)| e == "step").count(), 4);
    let resp = agent().get(&s.url(&format!("/api/missions/{id}/map.png"))).call().unwrap();
    let mut png = Vec::new();
    std::io::Read::read_to_end(&mut resp.into_reader(), &mut png).unwrap();
    let img = image::load_from_memory(&png).unwrap();
    assert_eq!((img.width(), img.height()), (1024, 768));
    let summary = stored_recording(&s.base, id);
    assert!(summary.entities.contains("world/robots/footprints"));

    let (code, acc) = post_json(
        &s,
        "/api/evaluations",
        &json!({"model": "campus-star4", "dataset": "campus", "robots": [5], "horizon": 15, "samples": 40, "seeds": 1}),
    );
    assert_eq!(code, 202, "{acc}");
    let ev = wait_job(
        &s,
        &format!("/api/evaluations/{}", acc["id"].as_str().unwrap()),
        Duration::from_secs(120),
    );
    assert_eq!(ev["status"], "done", "{ev}");
    let accuracy = ev["report"]["rows"][0]["accuracy"].as_f64().unwrap();
    assert!(accuracy > 60.0, "5 robots on 40 campus test maps: {accuracy} %");
    s.stop();
}
