//! The store's one interface, implemented whole by both backends: the same sequence of
//! claims, leases, logs, shards, artifacts and registry calls, with the same answers, on a
//! real SQLite file and on a real PostgreSQL server.

mod common;

use std::time::Duration;

use mapswarm::store::{ArtifactFile, Backend, DatabaseUrl, JobKind, JobStatus, Store, WorkerRow};
use serde_json::json;

fn models(names: &[&str]) -> Vec<String> {
    names.iter().map(|s| s.to_string()).collect()
}

/// A lease of 0.3 s: long enough for the calls made under it, short enough to run out.
const LEASE_S: f64 = 0.3;

fn claims_and_leases(store: &dyn Backend) {
    store
        .insert_job("m-a", JobKind::Mission, &json!({"n": 1}), &models(&["star"]))
        .unwrap();
    // A worker without the model the job needs does not get it; one with it does.
    assert!(
        store
            .claim_job(JobKind::Mission, "h-1-a", &models(&["other"]), LEASE_S)
            .unwrap()
            .is_none()
    );
    assert!(
        store
            .claim_job(JobKind::Training, "h-1-a", &models(&["star"]), LEASE_S)
            .unwrap()
            .is_none()
    );
    let claimed = store
        .claim_job(JobKind::Mission, "h-1-a", &models(&["star", "other"]), LEASE_S)
        .unwrap()
        .unwrap();
    assert_eq!(
        (claimed.id.as_str(), claimed.request["n"].as_i64(), claimed.cancel),
        ("m-a", Some(1), false)
    );
    // Held: nobody else claims it while the lease runs.
    assert!(
        store
            .claim_job(JobKind::Mission, "h-2-b", &models(&["star"]), LEASE_S)
            .unwrap()
            .is_none()
    );
    assert_eq!(store.heartbeat_job("m-a", "h-1-a", LEASE_S, 0.5, 3).unwrap(), Some(false));
    assert_eq!(store.job("m-a").unwrap().unwrap().steps, 3);
    // The holder stops renewing: the lease runs out and another worker takes it over.
    std::thread::sleep(Duration::from_secs_f64(LEASE_S * 2.0));
    let taken = store
        .claim_job(JobKind::Mission, "h-2-b", &models(&["star"]), 30.0)
        .unwrap()
        .unwrap();
    assert_eq!(taken.id, "m-a");
    assert_eq!(
        store.heartbeat_job("m-a", "h-1-a", LEASE_S, 0.6, 4).unwrap(),
        None,
        "the first holder lost it"
    );
    assert!(!store.finish_owned("m-a", "h-1-a", JobStatus::Done, None, None, 4).unwrap());
    // A cancel reaches the holder at its heartbeat; it ends the job.
    assert_eq!(store.cancel("m-a").unwrap(), Some(JobStatus::Running));
    assert_eq!(store.heartbeat_job("m-a", "h-2-b", 30.0, 0.7, 5).unwrap(), Some(true));
    assert!(
        store
            .finish_owned("m-a", "h-2-b", JobStatus::Cancelled, None, Some("cancelled"), 5)
            .unwrap()
    );
    assert_eq!(store.job("m-a").unwrap().unwrap().status, JobStatus::Cancelled);
    assert_eq!(store.cancel("m-a").unwrap(), None, "a finished job stays as it is");

    // Released by a stopping worker, a job is queued for the next.
    store.insert_job("t-b", JobKind::Training, &json!({}), &[]).unwrap();
    store.claim_job(JobKind::Training, "h-1-a", &[], 30.0).unwrap().unwrap();
    store.release_job("t-b", "h-1-a").unwrap();
    assert_eq!(store.job("t-b").unwrap().unwrap().status, JobStatus::Queued);
    // Cancelled while queued: it ends at once, and its next claimant sees the flag.
    assert_eq!(store.cancel("t-b").unwrap(), Some(JobStatus::Cancelled));
    assert!(store.claim_job(JobKind::Training, "h-1-a", &[], 30.0).unwrap().is_none());
}

fn logs(store: &dyn Backend, dir: &std::path::Path) {
    store.insert_job("m-l", JobKind::Mission, &json!({}), &[]).unwrap();
    for t in [0, 1, 2, 1] {
        store.add_step("m-l", t, &format!("{{\"t\":{t}}}")).unwrap();
    }
    assert_eq!(store.steps_from("m-l", 1, 10).unwrap(), ["{\"t\":1}", "{\"t\":2}"]);
    assert_eq!(store.job("m-l").unwrap().unwrap().steps, 3);
    store.truncate_steps("m-l", 1).unwrap();
    assert_eq!(store.steps_from("m-l", 0, 10).unwrap(), ["{\"t\":0}"]);
    assert_eq!(store.job("m-l").unwrap().unwrap().steps, 1);

    store.claim_job(JobKind::Mission, "h-9-z", &[], 30.0).unwrap().unwrap();
    let running = store.running_missions().unwrap();
    assert_eq!(running.len(), 1);
    assert_eq!((running[0].0.as_str(), running[0].2.as_deref()), ("m-l", Some("h-9-z")));

    let rrd = dir.join("m-l.rrd");
    let bytes: Vec<u8> = (0..2500u32).map(|i| (i * 7 % 251) as u8).collect();
    std::fs::write(&rrd, &bytes).unwrap();
    assert_eq!(store.put_recording_file("m-l", &rrd, 1000).unwrap(), 2500);
    assert_eq!(store.recording_chunks("m-l").unwrap(), 3);
    let back: Vec<u8> = (0..3).flat_map(|k| store.recording_chunk("m-l", k).unwrap().unwrap()).collect();
    assert_eq!(back, bytes);
    assert_eq!(store.mission_bytes().unwrap(), (2500, 7));
    store.evict_mission("m-l").unwrap();
    assert_eq!(
        (store.recording_chunks("m-l").unwrap(), store.mission_bytes().unwrap()),
        (0, (0, 0))
    );

    store.insert_map("map-1", 2, 3, b"png bytes").unwrap();
    assert_eq!(store.map_png("map-1").unwrap().as_deref(), Some(&b"png bytes"[..]));
    assert_eq!(store.map_png("map-2").unwrap(), None);
}

fn shards(store: &dyn Backend) {
    store
        .insert_job("e-s", JobKind::Evaluation, &json!({"maps": 3}), &models(&["star"]))
        .unwrap();
    assert!(!store.plan_evaluation(&models(&["other"]), &mut |_, _| Ok(vec![])).unwrap());
    let planned = store
        .plan_evaluation(&models(&["star"]), &mut |id, request| {
            assert_eq!((id, request["maps"].as_i64()), ("e-s", Some(3)));
            Ok(vec!["s0".into(), "s1".into()])
        })
        .unwrap();
    assert!(planned);
    assert_eq!(store.job("e-s").unwrap().unwrap().status, JobStatus::Running);
    let a = store.claim_shard("h-1-a", &models(&["star"]), LEASE_S).unwrap().unwrap();
    let b = store.claim_shard("h-2-b", &models(&["star"]), 30.0).unwrap().unwrap();
    assert_eq!((a.k, a.spec.as_str(), b.k, b.spec.as_str()), (0, "s0", 1, "s1"));
    assert!(store.claim_shard("h-3-c", &models(&["star"]), 30.0).unwrap().is_none());
    let mut never = |_: &[(String, String)]| -> Result<serde_json::Value, String> { panic!("not the last shard") };
    assert!(store.complete_shard("e-s", 1, "h-2-b", "r1", &mut never).unwrap());
    // Shard 0's holder goes silent: its shard goes to another worker, which ends the job.
    std::thread::sleep(Duration::from_secs_f64(LEASE_S * 2.0));
    assert!(!store.heartbeat_shard("e-s", 0, "h-3-c", 30.0).unwrap());
    let again = store.claim_shard("h-3-c", &models(&["star"]), 30.0).unwrap().unwrap();
    assert_eq!(again.k, 0);
    let mut merged = vec![];
    let mut merge = |parts: &[(String, String)]| {
        merged = parts.to_vec();
        Ok(json!({"accuracy": 1.0}))
    };
    assert!(
        !store.complete_shard("e-s", 0, "h-1-a", "late", &mut merge).unwrap(),
        "the lost holder writes nothing"
    );
    assert!(store.complete_shard("e-s", 0, "h-3-c", "r0", &mut merge).unwrap());
    assert_eq!(merged, [("s0".to_string(), "r0".to_string()), ("s1".to_string(), "r1".to_string())]);
    let row = store.job("e-s").unwrap().unwrap();
    assert_eq!(
        (row.status, row.result, row.progress),
        (JobStatus::Done, Some(json!({"accuracy": 1.0})), 1.0)
    );

    // A failing shard fails its evaluation; a cancelled one drops its shards.
    store.insert_job("e-f", JobKind::Evaluation, &json!({}), &[]).unwrap();
    store.plan_evaluation(&[], &mut |_, _| Ok(vec!["x".into()])).unwrap();
    store.fail_job("e-f", "a shard failed").unwrap();
    assert_eq!(store.job("e-f").unwrap().unwrap().error.as_deref(), Some("a shard failed"));
    store.insert_job("e-c", JobKind::Evaluation, &json!({}), &[]).unwrap();
    store.plan_evaluation(&[], &mut |_, _| Ok(vec!["x".into()])).unwrap();
    assert_eq!(store.cancel("e-c").unwrap(), Some(JobStatus::Cancelled));
    assert!(store.claim_shard("h-1-a", &[], 30.0).unwrap().is_none());
}

fn artifacts(store: &dyn Backend, dir: &std::path::Path) {
    let file = dir.join("model.bpk");
    let bytes: Vec<u8> = (0..5000u32).map(|i| (i % 253) as u8).collect();
    std::fs::write(&file, &bytes).unwrap();
    let hash = store.put_blob(&file, 2048).unwrap();
    assert_eq!(hash, mapswarm::store::file_hash(&file).unwrap());
    assert_eq!(store.put_blob(&file, 2048).unwrap(), hash, "stored once");
    assert_eq!(store.blob_chunk_count(&hash).unwrap(), 3);
    let fetched = dir.join("fetched");
    store.fetch_blob(&hash, &fetched).unwrap();
    assert_eq!(std::fs::read(&fetched).unwrap(), bytes);

    let files = vec![ArtifactFile {
        path: "model.bpk".into(),
        hash: hash.clone(),
    }];
    assert!(store.add_model("star", &json!({"kind": "team"}), "node-a", &files).unwrap());
    assert!(!store.add_model("star", &json!({}), "node-b", &[]).unwrap(), "the first stands");
    let stored = store.stored_models().unwrap();
    assert_eq!((stored.len(), stored[0].origin.as_str()), (1, "node-a"));
    assert_eq!(store.files("model:star").unwrap(), files);

    store.insert_job("t-c", JobKind::Training, &json!({}), &[]).unwrap();
    store.set_checkpoint("t-c", 2, 40, &files).unwrap();
    store.set_checkpoint("t-c", 3, 61, &files).unwrap();
    assert_eq!(store.checkpoint("t-c").unwrap(), Some((3, 61, files.clone())));
    store.drop_checkpoint("t-c").unwrap();
    assert_eq!(store.checkpoint("t-c").unwrap(), None);
    assert!(store.files("checkpoint:t-c").unwrap().is_empty());
    assert!(store.has_blob(&hash).unwrap(), "the model still names it");
}

fn registry(store: &dyn Backend) {
    let w = WorkerRow {
        id: "h-7-w".into(),
        host: "h".into(),
        pid: 7,
        threads: 2,
        models: models(&["star"]),
        started: 1.0,
        running: vec![],
        seen_s_ago: 0.0,
        alive: true,
    };
    store.register_worker(&w).unwrap();
    store.register_worker(&w).unwrap();
    store.insert_job("m-r", JobKind::Mission, &json!({}), &[]).unwrap();
    store.claim_job(JobKind::Mission, "h-7-0-x", &[], 30.0).unwrap().unwrap();
    let listed = store.workers(30.0).unwrap();
    assert_eq!(listed.len(), 1);
    assert_eq!((listed[0].threads, listed[0].alive), (2, true));
    assert_eq!(
        (listed[0].models.clone(), listed[0].running.clone()),
        (models(&["star"]), vec!["m-r".to_string()])
    );
    assert!(store.worker_seen("h-7-w").unwrap());
    store.remove_worker("h-7-w").unwrap();
    assert!(!store.worker_seen("h-7-w").unwrap());
    assert!(store.workers(30.0).unwrap().is_empty());
}

fn the_whole_interface(database: Option<DatabaseUrl>) {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path(), database.as_ref()).unwrap();
    let backend: &dyn Backend = &*store;
    claims_and_leases(backend);
    logs(backend, dir.path());
    shards(backend);
    artifacts(backend, dir.path());
    registry(backend);
}

#[test]
fn sqlite_implements_the_whole_store_interface() {
    the_whole_interface(None);
}

#[test]
fn postgres_implements_the_whole_store_interface() {
    let pg = common::postgres::Postgres::start();
    let url = pg.database("contract");
    the_whole_interface(Some(DatabaseUrl::Postgres(url)));
}
