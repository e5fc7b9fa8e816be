//! The dashboard in a real headless Chromium (Debian's, driven by playwright-core from
//! node): a 10-robot mission from the form to the end, then an evaluation plot, on a server
//! with a token (the page asks for it once) and under the server's Content-Security-Policy;
//! and the Training page: a dataset dropped and checked, a model trained with its curves
//! drawn live, then flown.
//! Screenshots land in `target/screenshots/`. `.ci/run` installs chromium and the node
//! package; elsewhere, without them, the test says so and passes only outside CI.

mod common;

use std::path::PathBuf;
use std::process::Command;

use common::Server;
use common::patterns::{pattern_dataset, zip_of};

#[test]
fn dashboard_runs_a_mission_and_draws_an_evaluation_in_chromium() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let script = root.join("tests/browser/dashboard.mjs");
    if !common::have_browser() {
        return;
    }
    let data = tempfile::tempdir().unwrap();
    let server = Server::start(data.path(), 2, 8, Some("dash-token"));
    let shots = root.join("target/screenshots");
    let out = Command::new("node")
        .arg(&script)
        .arg(&server.base)
        .arg(&shots)
        .arg("dash-token")
        .output()
        .expect("node runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "browser test failed\nstdout:\n{stdout}\nstderr:\n{stderr}");
    assert!(shots.join("mission.png").is_file() && shots.join("evaluation.png").is_file());
    server.stop();
}

#[test]
fn the_training_page_uploads_trains_draws_curves_and_flies_the_new_model_in_chromium() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let script = root.join("tests/browser/training.mjs");
    if !common::have_browser() {
        return;
    }
    let data = tempfile::tempdir().unwrap();
    let zips = tempfile::tempdir().unwrap();
    let good = zips.path().join("patterns.zip");
    let bad = zips.path().join("one-class.zip");
    std::fs::write(&good, zip_of(&pattern_dataset(60))).unwrap();
    let one_class: Vec<_> = pattern_dataset(4).into_iter().filter(|(n, _)| n.contains("/stripes/")).collect();
    std::fs::write(&bad, zip_of(&one_class)).unwrap();
    let server = Server::start(data.path(), 2, 8, None);
    let shots = root.join("target/screenshots");
    let out = Command::new("node")
        .arg(&script)
        .arg(&server.base)
        .arg(&shots)
        .arg(&good)
        .arg(&bad)
        .output()
        .expect("node runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "browser test failed\nstdout:\n{stdout}\nstderr:\n{stderr}");
    assert!(shots.join("training.png").is_file() && shots.join("training-mission.png").is_file());
    server.stop();
}

#[test]
fn class_names_that_look_like_markup_stay_text_in_chromium() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    if !common::have_browser() {
        return;
    }
    // The shipped model under class names that are HTML (a card's names reach the page as
    // a mission's and the models table's strings).
    let models = tempfile::tempdir().unwrap();
    let model = models.path().join("mnist-star4");
    std::fs::create_dir_all(&model).unwrap();
    for f in ["model.bpk", "config.json"] {
        std::fs::copy(common::models_dir().join("mnist-star4").join(f), model.join(f)).unwrap();
    }
    let mut card: serde_json::Value = serde_json::from_slice(&std::fs::read(model.join("config.json")).unwrap()).unwrap();
    let mut classes: Vec<String> = (0..10).map(|k| k.to_string()).collect();
    classes[0] = "<img src=x id=pwned-img>".into();
    classes[1] = "\"><a id=pwned-a href=https:example.org>x".into();
    classes[2] = "<meta http-equiv=refresh content=1;url=https:example.org>".into();
    card["classes"] = serde_json::json!(classes);
    std::fs::write(model.join("config.json"), card.to_string()).unwrap();
    let data = tempfile::tempdir().unwrap();
    let server = Server::start_with_models(data.path(), models.path(), 1, 4, None);
    let (code, m) = common::post_json(&server, "/api/missions", &serde_json::json!({"robots": 5, "index": 3}));
    assert_eq!(code, 202, "{m}");
    let id = m["id"].as_str().unwrap();
    let done = common::wait_job(&server, &format!("/api/missions/{id}"), std::time::Duration::from_secs(60));
    assert_eq!(done["status"], "done", "{done}");
    let out = Command::new("node")
        .arg(root.join("tests/browser/markup.mjs"))
        .arg(&server.base)
        .arg(id)
        .output()
        .expect("node runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "browser test failed\nstdout:\n{stdout}\nstderr:\n{stderr}");
    server.stop();
}
