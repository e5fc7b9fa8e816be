//! Links that fail and the fusions beyond the paper through the service, over real TCP: a
//! mission with lossy links streams its lost links and keeps its settings; bad links are a
//! 400 that changes nothing; the `links` evaluation runs end to end over the shipped
//! models; a training can ask for gnn-mean or attention.

mod common;

use std::time::Duration;

use common::*;
use serde_json::json;

#[test]
fn a_mission_with_lossy_links_streams_its_lost_links() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 8, None);
    let links = json!({"drop": 0.4, "late": true, "jitter": 0.1});
    let (code, acc) = post_json(
        &s,
        "/api/missions",
        &json!({"model": "mnist-attention", "index": 3, "robots": 20, "links": links}),
    );
    assert_eq!(code, 202, "{acc}");
    let id = acc["id"].as_str().unwrap().to_string();
    let job = wait_job(&s, &format!("/api/missions/{id}"), Duration::from_secs(60));
    assert_eq!(job["status"], "done", "{job}");
    assert_eq!(job["spec"]["settings"]["links"], links, "{job}");
    assert_eq!(job["spec"]["settings"]["comm"], "in_range");
    let (_, text) = call(agent().get(&s.url(&format!("/api/missions/{id}/events"))), None);
    let steps: Vec<serde_json::Value> = sse_events(&text)
        .into_iter()
        .filter(|(e, _)| e == "step")
        .map(|(_, d)| serde_json::from_str(&d).unwrap())
        .collect();
    assert_eq!(steps.len(), 12);
    // late: nothing arrives at t = 0; then some messages arrive and some are lost
    assert!(steps[0]["links"].as_array().unwrap().is_empty());
    assert!(!steps[0]["dropped"].as_array().unwrap().is_empty());
    let lost: usize = steps[1..].iter().map(|s| s["dropped"].as_array().map_or(0, Vec::len)).sum();
    let heard: usize = steps[1..].iter().map(|s| s["links"].as_array().unwrap().len()).sum();
    assert!(lost > 0 && heard > 0, "{lost} lost, {heard} heard");
    let recording = stored_recording(&s.base, &id);
    assert!(
        recording.entities.contains(mapswarm::record::entity::DROPPED),
        "{:?}",
        recording.entities
    );
    s.stop();
}

#[test]
fn bad_links_are_a_4xx_naming_the_field_and_change_nothing() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 8, None);
    for (links, says) in [
        (json!({"drop": 1.5}), "links"),
        (json!({"drop": -0.1}), "links"),
        (json!({"jitter": 1.0}), "links"),
        (json!({"drop": 0.1, "lossy": true}), ""),
        (json!({"drop": "half"}), ""),
    ] {
        let (code, body) = post_json(&s, "/api/missions", &json!({"robots": 5, "links": links}));
        assert!(matches!(code, 400 | 422), "{links} → {code} {body}");
        assert!(body["error"].is_object() || body["error"].is_string(), "{body}");
        assert!(body.to_string().contains(says), "{body}");
    }
    for body in [
        json!({"experiment": "links", "drop_rates": [0.2, 2.0]}),
        json!({"experiment": "links", "drop_rates": []}),
        json!({"experiment": "accuracy", "drop_rates": [0.1]}),
        json!({"experiment": "links", "late": [true, false, true]}),
    ] {
        let (code, v) = post_json(&s, "/api/evaluations", &body);
        assert!(matches!(code, 400 | 422), "{body} → {code} {v}");
    }
    let missions = get_json(&s, "/api/missions");
    let evaluations = get_json(&s, "/api/evaluations");
    assert_eq!(
        missions.as_array().map_or(0, Vec::len) + evaluations.as_array().map_or(0, Vec::len),
        0
    );
    s.stop();
}

#[test]
fn the_links_experiment_runs_end_to_end_over_the_new_fusions() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 8, None);
    let (code, acc) = post_json(
        &s,
        "/api/evaluations",
        &json!({"model": "mnist-star4-short", "compare": ["mnist-gnn-mean", "mnist-attention"],
                "experiment": "links", "robots": [5, 20], "drop_rates": [0.0, 0.5, 1.0], "late": [false],
                "samples": 100, "seeds": 1}),
    );
    assert_eq!(code, 202, "{acc}");
    let id = acc["id"].as_str().unwrap();
    let job = wait_job(&s, &format!("/api/evaluations/{id}"), Duration::from_secs(300));
    assert_eq!(job["status"], "done", "{job}");
    let rows = job["report"]["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 3 * 2 * 3, "3 models × 2 team sizes × 3 drop rates");
    let acc_of = |model: &str, robots: u64, drop: f64| {
        rows.iter()
            .find(|r| r["model"] == model && r["robots"] == robots && r["links"]["drop"].as_f64().unwrap_or(0.0) == drop)
            .unwrap_or_else(|| panic!("no row {model} {robots} {drop}: {rows:?}"))["accuracy"]
            .as_f64()
            .unwrap()
    };
    for model in ["mnist-star4-short", "mnist-gnn-mean", "mnist-attention"] {
        // perfect links are the row without a links field, as every other experiment's
        let perfect = rows.iter().find(|r| r["model"] == model && r["robots"] == 20).unwrap();
        assert!(perfect.get("links").is_none(), "{perfect}");
        assert!(acc_of(model, 20, 0.0) > acc_of(model, 20, 1.0), "{model}: hearing helps 20 robots");
    }
    let (code, csv) = call(agent().get(&s.url(&format!("/api/evaluations/{id}/report.csv"))), None);
    assert_eq!(code, 200);
    assert!(csv.lines().next().unwrap().ends_with(",drop,late"), "{csv}");
    // the links of every row combine with the other experiments: robots removed over lossy links
    let (code, acc) = post_json(
        &s,
        "/api/evaluations",
        &json!({"model": "mnist-star4", "experiment": "removal", "robots": [10], "removed": [0, 5],
                "links": {"drop": 0.5}, "samples": 50, "seeds": 1}),
    );
    assert_eq!(code, 202, "{acc}");
    let id = acc["id"].as_str().unwrap();
    let job = wait_job(&s, &format!("/api/evaluations/{id}"), Duration::from_secs(120));
    let rows = job["report"]["rows"].as_array().unwrap();
    assert_eq!(rows.iter().map(|r| r["removed"].as_u64().unwrap()).collect::<Vec<_>>(), [0, 5]);
    assert!(rows.iter().all(|r| r["links"]["drop"] == 0.5), "{rows:?}");
    assert_eq!(job["report"]["request"]["links"]["drop"], 0.5);
    s.stop();
}

#[test]
fn models_list_their_fusion_and_a_training_can_ask_for_each() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 8, None);
    let models = get_json(&s, "/api/models");
    let fusion = |name: &str| {
        models.as_array().unwrap().iter().find(|m| m["name"] == name).unwrap()["fusion"]
            .as_str()
            .unwrap()
            .to_string()
    };
    assert_eq!(fusion("mnist-gnn-mean"), "gnn-mean");
    assert_eq!(fusion("mnist-attention"), "attention");
    assert_eq!(fusion("mnist-star4"), "star");
    let (code, v) = post_json(&s, "/api/missions", &json!({"model": "mnist-gnn-mean", "robots": 80, "horizon": 3}));
    assert_eq!(code, 202, "{v}");
    let (code, v) = post_json(
        &s,
        "/api/trainings",
        &json!({"fusion": "attention", "name": "tiny-attention", "epochs": 2, "phase1": 1, "limit": 128, "validation": 64, "batch": 16}),
    );
    assert_eq!(code, 202, "{v}");
    let id = v["id"].as_str().unwrap();
    let job = wait_job(&s, &format!("/api/trainings/{id}"), Duration::from_secs(300));
    assert_eq!(job["status"], "done", "{job}");
    let models = get_json(&s, "/api/models");
    let made = models
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["name"] == "tiny-attention")
        .expect("the trained model is served");
    assert_eq!(made["fusion"], "attention", "{made}");
    let (code, v) = post_json(&s, "/api/trainings", &json!({"fusion": "transformer"}));
    assert_eq!(code, 422, "{v}");
    s.stop();
}
