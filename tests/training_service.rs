//! Training from the service, over real TCP: a generated ImageFolder zip uploaded, a model
//! trained through the API to a validation accuracy well above chance, listed in
//! `/api/models` without a restart, flown in a mission and scored by an evaluation; a
//! training stopped by a shutdown that resumes from its checkpoint when the server starts
//! again; and every bad upload or training request refused with nothing stored.

mod common;

use std::io::Write;
use std::time::Duration;

use common::patterns::{pattern_dataset, zip_of};
use common::{Server, agent, call, get_json, post_json, sse_events, upload, wait_job};
use serde_json::json;

/// The `progress` events of a training's (finished) stream.
fn progress_events(s: &Server, id: &str) -> Vec<serde_json::Value> {
    let (code, body) = call(agent().get(&s.url(&format!("/api/trainings/{id}/events"))), None);
    assert_eq!(code, 200, "{body}");
    let events = sse_events(&body);
    assert_eq!(events.last().map(|e| e.0.as_str()), Some("end"), "the stream ends with `end`");
    events
        .iter()
        .filter(|(e, _)| e == "progress")
        .map(|(_, d)| serde_json::from_str(d).unwrap())
        .collect()
}

#[test]
fn an_uploaded_dataset_trains_a_model_that_is_served_flown_and_evaluated() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 8, None);
    let (code, up) = upload(&s, "patterns", &zip_of(&pattern_dataset(60)));
    assert_eq!(code, 201, "{up}");
    assert_eq!(up["summary"]["classes"], json!(["checks", "columns", "stripes"]));
    assert_eq!(up["summary"]["train_counts"], json!([60, 60, 60]));
    let listed = get_json(&s, "/api/datasets");
    let mine = listed.as_array().unwrap().iter().find(|d| d["name"] == "patterns").expect("listed");
    assert_eq!(mine["origin"], "uploaded");
    assert_eq!(
        (mine["train"].as_u64(), mine["test"].as_u64()),
        (Some(144), Some(36)),
        "80/20 per class"
    );
    let (code, preview) = call(agent().get(&s.url(mine["preview_url"].as_str().unwrap())), None);
    assert_eq!(code, 200, "{preview}");

    let request = json!({"dataset": "patterns", "name": "patterns-star", "robots": 2, "delta": 1, "horizon": 4,
        "epochs": 6, "phase1": 3, "batch": 16, "lr": 0.01, "seed": 3, "validation": 30, "keep": "best",
        "final_belief_weight": 0.75, "weight_average": 0.9});
    let (code, accepted) = post_json(&s, "/api/trainings", &request);
    assert_eq!(code, 202, "{accepted}");
    let id = accepted["id"].as_str().unwrap().to_string();
    let done = wait_job(&s, &format!("/api/trainings/{id}"), Duration::from_secs(300));
    assert_eq!(done["status"], "done", "{done}");
    let val = done["result"]["validation_accuracy"].as_f64().unwrap();
    assert!(val > 60.0, "validation {val:.1}% is not clearly above the 33% of chance");

    let epoch_lines: Vec<serde_json::Value> = progress_events(&s, &id).into_iter().filter(|e| e["kind"] == "epoch").collect();
    let epochs: Vec<u64> = epoch_lines.iter().map(|e| e["epoch"].as_u64().unwrap()).collect();
    assert_eq!(epochs, (1..=6).collect::<Vec<u64>>(), "one progress line per epoch");
    // `keep: best`: the model holds the phase-2 epoch of the best validation, the first of a tie.
    let phase2 = &epoch_lines[3..];
    let best = phase2
        .iter()
        .map(|e| e["validation_accuracy"].as_f64().unwrap())
        .fold(f64::MIN, f64::max);
    let first_best = phase2.iter().find(|e| e["validation_accuracy"].as_f64() == Some(best)).unwrap();
    assert_eq!(done["result"]["kept_epoch"], first_best["epoch"], "{done}");
    assert_eq!(val, best, "the result reports the kept epoch's validation");

    let models = get_json(&s, "/api/models");
    let model = models
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["name"] == "patterns-star")
        .expect("served without a restart");
    assert_eq!(model["dataset"], "patterns");
    assert_eq!(model["classes"], json!(["checks", "columns", "stripes"]));
    for file in ["config.json", "model.bpk", "training.csv", "validation.json"] {
        assert!(data.path().join("models/patterns-star").join(file).is_file(), "{file}");
    }
    let card: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.path().join("models/patterns-star/config.json")).unwrap()).unwrap();
    let settings = &card["training"]["settings"];
    assert_eq!(
        (settings["final_belief_weight"].as_f64(), settings["weight_average"].as_f64()),
        (Some(0.75), Some(0.9)),
        "{settings}"
    );
    assert!(
        !data.path().join("models/patterns-star/checkpoint").exists(),
        "no checkpoint is kept"
    );

    let (code, m) = post_json(&s, "/api/missions", &json!({"model": "patterns-star", "index": 3, "seed": 1}));
    assert_eq!(code, 202, "{m}");
    let m = wait_job(&s, m["url"].as_str().unwrap(), Duration::from_secs(60));
    assert_eq!(m["status"], "done", "{m}");
    assert!(m["result"]["truth_name"].is_string(), "{m}");

    let (code, e) = post_json(
        &s,
        "/api/evaluations",
        &json!({"model": "patterns-star", "robots": [1, 2], "seeds": 1}),
    );
    assert_eq!(code, 202, "{e}");
    let e = wait_job(&s, e["url"].as_str().unwrap(), Duration::from_secs(120));
    assert_eq!(e["status"], "done", "{e}");
    let rows = e["report"]["rows"].as_array().unwrap();
    assert!(rows.iter().all(|r| r["accuracy"].as_f64().unwrap() > 50.0), "{rows:?}");
    s.stop();
}

#[test]
fn a_training_stopped_by_a_shutdown_resumes_from_its_checkpoint_on_restart() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 8, None);
    assert_eq!(upload(&s, "patterns", &zip_of(&pattern_dataset(150))).0, 201);
    let request = json!({"dataset": "patterns", "name": "resumed", "robots": 3, "delta": 2, "horizon": 6,
        "epochs": 5, "phase1": 2, "batch": 8, "seed": 4, "validation": 40});
    let (code, accepted) = post_json(&s, "/api/trainings", &request);
    assert_eq!(code, 202, "{accepted}");
    let id = accepted["id"].as_str().unwrap().to_string();
    // Wait for the first checkpoint, then stop the server mid-run.
    let csv = data.path().join(format!("trainings/{id}/training.csv"));
    let started = std::time::Instant::now();
    while std::fs::read_to_string(&csv).map(|t| t.lines().count()).unwrap_or(0) < 2 {
        assert!(started.elapsed() < Duration::from_secs(120), "no epoch finished");
        std::thread::sleep(Duration::from_millis(20));
    }
    s.stop();
    let stopped: serde_json::Value = {
        let s = Server::start_with(Server::options(data.path()));
        let v = get_json(&s, &format!("/api/trainings/{id}"));
        let done = wait_job(&s, &format!("/api/trainings/{id}"), Duration::from_secs(300));
        assert_eq!(done["status"], "done", "{done}");
        let epochs: Vec<u64> = progress_events(&s, &id)
            .iter()
            .filter(|e| e["kind"] == "epoch")
            .map(|e| e["epoch"].as_u64().unwrap())
            .collect();
        assert_eq!(epochs, (1..=5).collect::<Vec<u64>>(), "each epoch once, across the restart");
        assert!(
            get_json(&s, "/api/models")
                .as_array()
                .unwrap()
                .iter()
                .any(|m| m["name"] == "resumed")
        );
        s.stop();
        v
    };
    assert!(
        matches!(stopped["status"].as_str(), Some("queued" | "running")),
        "after the restart it is queued again: {stopped}"
    );
    let csv = std::fs::read_to_string(data.path().join("models/resumed/training.csv")).unwrap();
    let epochs: Vec<&str> = csv.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(epochs, ["1", "2", "3", "4", "5"], "no epoch repeated:\n{csv}");
}

/// Each bad upload: its status, the error's code, and nothing kept.
#[test]
fn bad_uploads_and_trainings_are_refused_and_nothing_is_stored() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 8, None);
    let good = pattern_dataset(3);
    let png = good[0].1.clone();
    let bomb = {
        // 200 MB of zeros deflate to ~200 KB; the cap stops inflating at 8 MB.
        let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
        let opts = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Deflated)
            .large_file(true);
        for class in ["a", "b"] {
            w.start_file(format!("{class}/0.png"), opts).unwrap();
            let zeros = vec![0u8; 1 << 20];
            for _ in 0..200 {
                w.write_all(&zeros).unwrap();
            }
        }
        w.finish().unwrap().into_inner()
    };
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("bomb", bomb, "inflates past"),
        (
            "dotdot",
            zip_of(&[("a/0.png".into(), png.clone()), ("../b/0.png".into(), png.clone())]),
            "leaves the dataset's root",
        ),
        (
            "absolute",
            zip_of(&[("a/0.png".into(), png.clone()), ("/etc/b/0.png".into(), png.clone())]),
            "leaves the dataset's root",
        ),
        (
            "oneclass",
            zip_of(&[("a/0.png".into(), png.clone()), ("a/1.png".into(), png.clone())]),
            "at least two classes",
        ),
        (
            "garbage",
            zip_of(&[("a/0.png".into(), png.clone()), ("b/0.png".into(), b"not a png at all".to_vec())]),
            "not a decodable",
        ),
        ("notzip", b"PK\x03\x04 but not really a zip".to_vec(), "not a zip"),
        (
            "stray",
            zip_of(&[
                ("a/0.png".into(), png.clone()),
                ("b/0.png".into(), png.clone()),
                ("b/notes.txt".into(), b"x".to_vec()),
            ]),
            "only .png",
        ),
    ];
    for (name, zip, says) in cases {
        let (code, body) = upload(&s, name, &zip);
        assert_eq!(code, 422, "{name}: {body}");
        assert_eq!(body["error"]["field"], "dataset", "{name}: {body}");
        assert!(body["error"]["message"].as_str().unwrap().contains(says), "{name}: {body}");
    }
    // Not a zip at all, by content type; a path-like name; a built-in name.
    let r = agent()
        .post(&s.url("/api/datasets?name=x"))
        .set("content-type", "image/png")
        .send_bytes(&png);
    assert!(matches!(r, Err(ureq::Error::Status(415, _))));
    assert_eq!(upload(&s, "..%2Fetc", &zip_of(&good)).0, 422);
    assert_eq!(upload(&s, "mnist", &zip_of(&good)).0, 409);

    let listed = get_json(&s, "/api/datasets");
    assert!(listed.as_array().unwrap().iter().all(|d| d["origin"] == "built_in"), "{listed}");
    let left: Vec<_> = std::fs::read_dir(data.path().join("datasets")).unwrap().collect();
    assert!(left.is_empty(), "nothing kept on disk: {left:?}");

    // Trainings: over the job-size budget, out of range, unknown dataset; none stored.
    for (body, field) in [
        (json!({"dataset": "mnist", "epochs": 1000, "robots": 10}), "epochs"),
        (json!({"dataset": "mnist", "robots": 0}), "robots"),
        (json!({"dataset": "mnist", "lr": 5.0}), "lr"),
        (json!({"dataset": "mnist", "weight_average": 1.0}), "weight_average"),
        (
            json!({"dataset": "mnist", "central": true, "weight_average": 0.99}),
            "weight_average",
        ),
        (json!({"dataset": "mnist", "final_belief_weight": 1.5}), "final_belief_weight"),
        (json!({"dataset": "nowhere"}), "dataset"),
        (json!({"dataset": "mnist", "name": "Bad/Name"}), "name"),
    ] {
        let (code, v) = post_json(&s, "/api/trainings", &body);
        assert_eq!(code, 422, "{body}: {v}");
        assert_eq!(v["error"]["field"], field, "{body}: {v}");
    }
    assert_eq!(
        post_json(&s, "/api/trainings", &json!({"name": "mnist-star4"})).0,
        409,
        "a taken model name"
    );
    assert!(get_json(&s, "/api/trainings").as_array().unwrap().is_empty());
    s.stop();
}

#[test]
fn a_cancelled_training_ends_cancelled_and_serves_no_model() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 8, None);
    assert_eq!(upload(&s, "patterns", &zip_of(&pattern_dataset(150))).0, 201);
    let request = json!({"dataset": "patterns", "name": "never", "robots": 3, "horizon": 6, "epochs": 200, "batch": 8});
    let (code, accepted) = post_json(&s, "/api/trainings", &request);
    assert_eq!(code, 202, "{accepted}");
    let id = accepted["id"].as_str().unwrap().to_string();
    let started = std::time::Instant::now();
    while s.state.store.steps_from(&id, 0, 3).unwrap().len() < 3 {
        assert!(started.elapsed() < Duration::from_secs(120), "no progress");
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(
        post_json(&s, "/api/trainings/never-an-id/cancel", &json!({})).0,
        404,
        "an unknown training"
    );
    let (code, c) = post_json(&s, &format!("/api/trainings/{id}/cancel"), &json!({}));
    assert_eq!(code, 200, "{c}");
    let done = wait_job(&s, &format!("/api/trainings/{id}"), Duration::from_secs(30));
    assert_eq!(done["status"], "cancelled", "{done}");
    assert!(done["progress"].as_f64().unwrap() < 0.5, "it stopped early: {done}");
    assert!(!get_json(&s, "/api/models").as_array().unwrap().iter().any(|m| m["name"] == "never"));
    // The name is free again, and the finished job can be deleted.
    let (code, _) = call(agent().delete(&s.url(&format!("/api/trainings/{id}"))), None);
    assert_eq!(code, 204);
    assert!(!data.path().join(format!("trainings/{id}")).exists());
    s.stop();
}

#[test]
fn a_dataset_grows_by_parts_of_the_same_classes_and_a_zip_over_the_configured_limit_is_413() {
    let data = tempfile::tempdir().unwrap();
    let mut opts = Server::options(data.path());
    opts.limits.dataset_upload.max_zip_bytes = 256 << 10;
    let s = Server::start_with(opts);
    let part = |per_class: usize, skip: usize| -> Vec<(String, Vec<u8>)> {
        pattern_dataset(per_class + skip)
            .into_iter()
            .filter(|(name, _)| name[name.len() - 8..name.len() - 4].parse::<usize>().unwrap() >= skip)
            .collect()
    };
    assert_eq!(upload(&s, "grown", &zip_of(&part(20, 0))).0, 201);
    let append = |zip: &[u8]| common::raw_post(&s, "/api/datasets?name=grown&append=true", "application/zip", zip);
    let (code, body) = append(&zip_of(&part(10, 20)));
    assert_eq!(code, 201, "{body}");
    let grown: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(grown["summary"]["train_counts"], json!([30, 30, 30]), "{grown}");
    assert_eq!(grown["summary"]["parts"], 2);
    let listed = get_json(&s, "/api/datasets");
    let mine = listed.as_array().unwrap().iter().find(|d| d["name"] == "grown").unwrap();
    assert_eq!((mine["train"].as_u64(), mine["test"].as_u64()), (Some(72), Some(18)), "{mine}");

    // Other classes are refused and change nothing; so is a part of no dataset.
    let other: Vec<(String, Vec<u8>)> = part(5, 0).into_iter().filter(|(n, _)| !n.contains("/checks/")).collect();
    let (code, body) = append(&zip_of(&other));
    assert_eq!(code, 422, "{body}");
    let again = get_json(&s, "/api/datasets");
    let mine = again.as_array().unwrap().iter().find(|d| d["name"] == "grown").unwrap();
    assert_eq!((mine["train"].as_u64(), mine["test"].as_u64()), (Some(72), Some(18)), "unchanged");
    let (code, body) = common::raw_post(
        &s,
        "/api/datasets?name=nothing&append=true",
        "application/zip",
        &zip_of(&part(5, 0)),
    );
    assert_eq!(code, 404, "{body}");

    // Past --dataset-zip-mb (here 256 KiB): 413, naming the limit and the way round it.
    let big = zip_of(&part(300, 0));
    assert!(big.len() > 256 << 10);
    let (code, body) = common::raw_post(&s, "/api/datasets?name=big", "application/zip", &big);
    assert_eq!(code, 413, "{body}");
    assert!(body.contains("append=true"), "{body}");
    s.stop();
}
