//! Past one machine: API nodes and `mapswarm worker`s as real processes sharing a real
//! PostgreSQL server (a throw-away cluster, `common::postgres`). An evaluation sharded over
//! two workers — one killed with -9 in the middle of a shard — gives the report one process
//! computes; a mission run by a worker streams over SSE from an API node that did not
//! start it; after a restart of everything, every finished result is still served.

mod common;

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::postgres::Postgres;
use common::{ServeProcess, agent, call, get_url, post_url, sse_events, wait_until};
use serde_json::json;

/// One scale-out test at a time: each runs its own processes on the two cores.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Short leases, so a killed worker's shard is taken over within seconds.
const LEASE: &str = "2";

fn cluster_args<'a>(url: &'a str, shard_maps: &'a str) -> Vec<&'a str> {
    vec!["--database", url, "--lease-s", LEASE, "--shard-maps", shard_maps]
}

/// An API node that runs nothing itself.
fn api_node(data: &Path, url: &str, shard_maps: &str) -> ServeProcess {
    let mut args = cluster_args(url, shard_maps);
    args.extend(["--workers", "0", "--no-rerun-live"]);
    ServeProcess::start(data, &args)
}

struct Worker {
    child: Child,
    args: Vec<String>,
}

impl Worker {
    fn start(data: &Path, url: &str, shard_maps: &str) -> Self {
        Self::start_with(data, url, shard_maps, &[])
    }

    fn start_with(data: &Path, url: &str, shard_maps: &str, extra: &[&str]) -> Self {
        let mut args: Vec<String> = ["worker", "--threads", "1", "--data"].iter().map(|s| s.to_string()).collect();
        args.push(data.display().to_string());
        args.extend(cluster_args(url, shard_maps).into_iter().map(String::from));
        args.extend(extra.iter().map(|s| s.to_string()));
        let child = Self::spawn(&args);
        Self { child, args }
    }

    fn spawn(args: &[String]) -> Child {
        Command::new(env!("CARGO_BIN_EXE_mapswarm"))
            .args(args)
            .env("MAPSWARM_ASSETS", concat!(env!("CARGO_MANIFEST_DIR"), "/assets"))
            .stdout(Stdio::null())
            .stderr(common::process_log())
            .spawn()
            .unwrap()
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn kill9(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGTERM: it gives its work back and exits 0 within seconds.
    fn sigterm(&mut self) {
        unsafe {
            libc::kill(self.child.id() as i32, libc::SIGTERM);
        }
        let start = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                assert!(status.success(), "worker exit status {status}");
                return;
            }
            assert!(start.elapsed() < Duration::from_secs(10), "worker still running 10 s after SIGTERM");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn restart(&mut self) {
        self.child = Self::spawn(&self.args);
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.kill9();
    }
}

/// The same evaluation in this process, with the library (`eval::run_eval`).
fn in_process_report(req: &serde_json::Value) -> serde_json::Value {
    use burn::prelude::Device;
    use mapswarm::eval::{EvalControl, EvalRequest, Experiment, run_eval};
    use mapswarm::world::{MnistDataset, Split};
    let device = Device::flex();
    let models = mapswarm::assets::models_dir();
    let model = mapswarm::brain::load_model(&models.join("mnist-star4"), &device).unwrap();
    let central = mapswarm::brain::load_model(&models.join("mnist-central"), &device).unwrap();
    let ds = MnistDataset::open(&mapswarm::assets::assets_dir().join("mnist"), Split::Test).unwrap();
    let r = EvalRequest {
        experiment: Experiment::Accuracy,
        samples: req["samples"].as_u64().map(|n| n as usize),
        ..EvalRequest::accuracy(
            "mnist",
            Split::Test,
            serde_json::from_value(req["robots"].clone()).unwrap(),
            req["horizon"].as_u64().unwrap() as usize,
            serde_json::from_value(req["seeds"].clone()).unwrap(),
        )
    };
    let ctl = EvalControl {
        progress: &|_| {},
        cancel: &|| false,
    };
    serde_json::to_value(run_eval(&model, &[], Some(&central), &ds, &r, &ctl).unwrap()).unwrap()
}

/// What must be equal bit for bit between two reports: everything but the clock.
fn results(report: &serde_json::Value) -> serde_json::Value {
    let mut r = report.clone();
    for timing in ["elapsed_s", "robot_steps_per_s", "created_unix"] {
        r.as_object_mut().unwrap().remove(timing);
    }
    r
}

/// The shards running now, with their owners (`host-PID-…`).
fn running_shards(db: &mut postgres::Client) -> Vec<String> {
    db.query("SELECT lease_owner FROM shards WHERE status = 'running'", &[])
        .unwrap()
        .into_iter()
        .map(|r| r.get(0))
        .collect()
}

#[test]
fn an_evaluation_over_two_workers_one_killed_mid_shard_gives_the_in_process_report() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let pg = Postgres::start();
    let url = pg.database("evaluation");
    let (api_data, w1_data, w2_data) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    let api = api_node(api_data.path(), &url, "50");
    let mut w1 = Worker::start(w1_data.path(), &url, "50");
    let mut w2 = Worker::start(w2_data.path(), &url, "50");

    // Both workers entered themselves in the registry, one thread each; the API node runs none.
    let registry = api.url("/api/workers");
    let pids = |v: &serde_json::Value, alive: bool| -> Vec<u64> {
        v.as_array()
            .unwrap()
            .iter()
            .filter(|w| w["alive"] == alive)
            .map(|w| w["pid"].as_u64().unwrap())
            .collect()
    };
    let listed = wait_until(&registry, Duration::from_secs(30), |v| v.as_array().unwrap().len() == 2);
    let mut alive = pids(&listed, true);
    alive.sort_unstable();
    let mut started = vec![w1.pid() as u64, w2.pid() as u64];
    started.sort_unstable();
    assert_eq!(alive, started, "{listed}");
    assert!(listed.as_array().unwrap().iter().all(|w| w["threads"] == 1), "{listed}");
    assert_eq!(get_url(&api.url("/api/health"))["database"], "postgres");

    let req = json!({"model": "mnist-star4", "experiment": "accuracy", "robots": [5, 20], "horizon": 12,
                     "seeds": [0, 1], "samples": 400, "central": "mnist-central"});
    let (code, accepted) = post_url(&api.url("/api/evaluations"), &req);
    assert_eq!(code, 202, "{accepted}");
    let job = api.url(&format!("/api/evaluations/{}", accepted["id"].as_str().unwrap()));

    // Kill worker 1 with -9 while it holds a shard.
    let mut db = postgres::Client::connect(&url, postgres::NoTls).unwrap();
    let mine = format!("-{}-", w1.pid());
    let start = Instant::now();
    while !running_shards(&mut db).iter().any(|owner| owner.contains(&mine)) {
        assert!(start.elapsed() < Duration::from_secs(60), "worker 1 never ran a shard");
        std::thread::sleep(Duration::from_millis(2));
    }
    w1.kill9();
    assert!(
        running_shards(&mut db).iter().any(|owner| owner.contains(&mine)),
        "the killed worker's shard is left running, its lease to run out"
    );

    let done = wait_until(&job, Duration::from_secs(240), |v| {
        v["status"] != "queued" && v["status"] != "running"
    });
    assert_eq!(done["status"], "done", "{done}");
    let report = &done["report"];
    let taken_over: i64 = db.query_one("SELECT count(*) FROM shards", &[]).map(|r| r.get(0)).unwrap();
    assert_eq!(taken_over, 0, "a finished evaluation's shards are merged and dropped");
    assert_eq!(
        results(report),
        results(&in_process_report(&req)),
        "the merged report is the in-process one"
    );
    assert_eq!(report["rows"].as_array().unwrap().len(), 2);
    assert!(report["centralized"]["accuracy"].as_f64().unwrap() > 90.0, "{report}");
    // The killed worker shows as lost (no heartbeat for three leases); a stopped one leaves.
    let killed = w1.pid() as u64;
    wait_until(&registry, Duration::from_secs(30), |v| pids(v, false) == [killed]);
    let stopped = w2.pid() as u64;
    w2.sigterm();
    let after = get_url(&registry);
    assert!(
        !pids(&after, true).contains(&stopped) && !pids(&after, false).contains(&stopped),
        "{after}"
    );
}

#[test]
fn a_mission_streams_from_another_api_node_and_everything_survives_a_restart() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let mut pg = Postgres::start();
    let url = pg.database("missions");
    let (a_data, b_data, w_data) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    let mut a = api_node(a_data.path(), &url, "100");
    let mut b = api_node(b_data.path(), &url, "100");

    // Queued on A before any worker runs: then B's stream is open while it runs.
    let (code, accepted) = post_url(
        &a.url("/api/missions"),
        &json!({"model": "mnist-star4", "robots": 80, "horizon": 120, "seed": 3, "index": 7}),
    );
    assert_eq!(code, 202, "{accepted}");
    let id = accepted["id"].as_str().unwrap().to_string();
    // A second one, cancelled from B while queued: it ends at once and no worker runs it.
    let (_, queued) = post_url(&a.url("/api/missions"), &json!({"robots": 5, "horizon": 5}));
    let queued_url = format!("/api/missions/{}", queued["id"].as_str().unwrap());
    let (code, cancelled) = post_url(&b.url(&format!("{queued_url}/cancel")), &json!({}));
    assert_eq!((code, cancelled["status"].as_str()), (200, Some("cancelled")), "{cancelled}");
    let mut w = Worker::start(w_data.path(), &url, "100");
    let events_url = b.url(&format!("/api/missions/{id}/events"));
    let live = std::thread::spawn(move || {
        let r = agent().get(&events_url).call().unwrap();
        let mut reader = std::io::BufReader::new(r.into_reader());
        let mut text = String::new();
        std::io::Read::read_to_string(&mut reader, &mut text).unwrap();
        text
    });
    let text = live.join().unwrap();
    let events = sse_events(&text);
    let steps: Vec<_> = events.iter().filter(|(e, _)| e == "step").collect();
    assert_eq!(steps.len(), 120, "every step, from the node that did not start the mission");
    let (last, end) = events.last().unwrap();
    assert_eq!(last, "end");
    let end: serde_json::Value = serde_json::from_str(end).unwrap();
    assert_eq!(end["status"], "done", "{end}");
    let on_a = get_url(&a.url(&format!("/api/missions/{id}")));
    assert_eq!(on_a["status"], "done");
    assert_eq!(on_a["steps"], 120);
    let never_ran = get_url(&a.url(&queued_url));
    assert_eq!(
        (never_ran["status"].as_str(), never_ran["steps"].as_u64()),
        (Some("cancelled"), Some(0))
    );

    // A running mission cancelled from the node that did not start it stops at its
    // worker's next heartbeat, its recording kept.
    let (_, long) = post_url(&a.url("/api/missions"), &json!({"robots": 80, "horizon": 1000}));
    let long_url = format!("/api/missions/{}", long["id"].as_str().unwrap());
    wait_until(&b.url(&long_url), Duration::from_secs(60), |v| v["steps"].as_u64().unwrap_or(0) > 0);
    let (code, _) = post_url(&b.url(&format!("{long_url}/cancel")), &json!({}));
    assert_eq!(code, 200);
    let stopped = wait_until(&a.url(&long_url), Duration::from_secs(30), |v| v["status"] != "running");
    assert_eq!(stopped["status"], "cancelled", "{stopped}");
    assert!(stopped["steps"].as_u64().unwrap() < 1000, "{stopped}");

    // An evaluation finished too, then everything stops and starts again.
    let req = json!({"model": "mnist-star4", "experiment": "accuracy", "robots": [4], "horizon": 6, "seeds": [0], "samples": 150});
    let (code, e) = post_url(&b.url("/api/evaluations"), &req);
    assert_eq!(code, 202, "{e}");
    let eval_url = format!("/api/evaluations/{}", e["id"].as_str().unwrap());
    let evaluated = wait_until(&b.url(&eval_url), Duration::from_secs(120), |v| v["status"] == "done");
    let recording = |s: &ServeProcess| {
        let r = agent().get(&s.url(&format!("/api/missions/{id}/recording.rrd"))).call().unwrap();
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut r.into_reader(), &mut bytes).unwrap();
        bytes
    };
    let rrd = recording(&b);
    let file = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(file.path(), &rrd).unwrap();
    let summary = mapswarm::record::read_rrd(file.path()).unwrap();
    assert_eq!(summary.steps.len(), 120, "a recording Rerun's reader decodes, every step in it");

    w.sigterm();
    a.sigterm(Duration::from_secs(15));
    b.sigterm(Duration::from_secs(15));
    pg.stop();
    pg.run();
    a.restart();
    w.restart();
    let replay = call(agent().get(&a.url(&format!("/api/missions/{id}/events"))), None).1;
    assert_eq!(sse_events(&replay), events, "the replay after a restart is the live stream");
    assert_eq!(recording(&a), rrd, "the recording, from the other node, after a restart");
    let again = get_url(&a.url(&eval_url));
    assert_eq!(again["report"], evaluated["report"]);
    let listed = get_url(&a.url("/api/missions"));
    assert!(listed.to_string().contains(&id));
}

/// A service's `command:` in compose.yaml (written as a JSON array, which is YAML too).
fn compose_command(service: &str) -> Vec<String> {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/compose.yaml")).unwrap();
    let mut lines = text.lines().skip_while(|l| *l != format!("  {service}:")).skip(1);
    let line = lines
        .find(|l| l.trim_start().starts_with("command:") || !l.starts_with("    "))
        .filter(|l| l.trim_start().starts_with("command:"))
        .unwrap_or_else(|| panic!("no command for service {service}"));
    serde_json::from_str(line.trim_start().trim_start_matches("command:").trim()).expect("command as a JSON array")
}

#[test]
fn the_compose_files_api_node_and_worker_commands_run_a_mission_together() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let pg = Postgres::start();
    let url = pg.database("compose");
    let (api_data, worker_data) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let port = common::free_port();
    let api_cmd = compose_command("api");
    let worker_cmd = compose_command("worker");
    assert_eq!(api_cmd[..2], ["mapswarm", "serve"]);
    assert!(api_cmd.windows(2).any(|w| w == ["--workers", "0"]), "the API node runs no jobs");
    assert_eq!(worker_cmd[..2], ["mapswarm", "worker"]);
    // The commands as written; the volumes are temp dirs here, the port a free loopback one.
    let swap = |args: &[String], data: &Path| -> Vec<String> {
        args[1..]
            .iter()
            .map(|a| match a.as_str() {
                "/data" | "/home/mapswarm/scratch" => data.display().to_string(),
                "0.0.0.0:8080" => format!("127.0.0.1:{port}"),
                _ => a.clone(),
            })
            .collect()
    };
    let spawn = |args: Vec<String>| {
        Command::new(env!("CARGO_BIN_EXE_mapswarm"))
            .args(args)
            .env("MAPSWARM_DATABASE", &url)
            .env("MAPSWARM_ASSETS", concat!(env!("CARGO_MANIFEST_DIR"), "/assets"))
            .stdout(Stdio::null())
            .stderr(common::process_log())
            .spawn()
            .unwrap()
    };
    let mut api = spawn(swap(&api_cmd, api_data.path()));
    let mut worker = spawn(swap(&worker_cmd, worker_data.path()));
    let base = format!("http://127.0.0.1:{port}");
    common::wait_health(&base);
    let (code, accepted) = post_url(&format!("{base}/api/missions"), &json!({"robots": 10, "horizon": 8}));
    assert_eq!(code, 202, "{accepted}");
    let job = format!("{base}/api/missions/{}", accepted["id"].as_str().unwrap());
    let done = wait_until(&job, Duration::from_secs(60), |v| v["status"] == "done");
    assert_eq!(done["steps"], 8);
    let _ = api.kill();
    let _ = worker.kill();
    let _ = (api.wait(), worker.wait());
}

#[test]
fn the_shared_stores_disk_quota_drops_the_oldest_missions_recordings() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let pg = Postgres::start();
    let url = pg.database("quota");
    let (api_data, worker_data) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let api = api_node(api_data.path(), &url, "100");
    // Under 1 MiB: one 80-robot, 20-step mission holds ~0.8 MB (recording and step rows).
    let _w = Worker::start_with(worker_data.path(), &url, "100", &["--disk-quota-mb", "1"]);
    let mut ids = Vec::new();
    for seed in 0..3 {
        let (code, m) = post_url(&api.url("/api/missions"), &json!({"robots": 80, "horizon": 20, "seed": seed}));
        assert_eq!(code, 202, "{m}");
        let id = m["id"].as_str().unwrap().to_string();
        wait_until(&api.url(&format!("/api/missions/{id}")), Duration::from_secs(60), |v| {
            v["status"] == "done"
        });
        ids.push(id);
    }
    let status = |id: &str, what: &str| call(agent().get(&api.url(&format!("/api/missions/{id}/{what}"))), None).0;
    assert_eq!(status(&ids[2], "recording.rrd"), 200, "the newest is kept");
    assert_eq!(status(&ids[0], "recording.rrd"), 410, "the oldest is dropped");
    assert_eq!(status(&ids[0], "events"), 410, "with its step log");
    let mut db = postgres::Client::connect(&url, postgres::NoTls).unwrap();
    let bytes: i64 = db
        .query_one(
            "SELECT (SELECT coalesce(sum(octet_length(bytes)), 0) FROM recording_chunks) + (SELECT coalesce(sum(octet_length(line)), 0) FROM steps)",
            &[],
        )
        .unwrap()
        .get(0);
    assert!(bytes <= 1 << 20, "{bytes} bytes kept");
}

#[test]
fn a_recording_of_many_store_chunks_is_stored_in_chunks_and_served_whole() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let pg = Postgres::start();
    let url = pg.database("chunks");
    let (api_data, worker_data) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let api = api_node(api_data.path(), &url, "100");
    // 16 KiB chunks: a recording of a few hundred KiB spans many rows, as a 1.44 GB one
    // spans many 8 MiB rows without the test writing gigabytes.
    let _w = Worker::start_with(worker_data.path(), &url, "100", &["--store-chunk-kb", "16"]);
    let (code, m) = post_url(&api.url("/api/missions"), &json!({"robots": 40, "horizon": 30, "index": 2}));
    assert_eq!(code, 202, "{m}");
    let id = m["id"].as_str().unwrap().to_string();
    wait_until(&api.url(&format!("/api/missions/{id}")), Duration::from_secs(90), |v| {
        v["status"] == "done"
    });
    let mut db = postgres::Client::connect(&url, postgres::NoTls).unwrap();
    let row = db
        .query_one(
            "SELECT count(*), coalesce(sum(octet_length(bytes)), 0)::bigint, coalesce(max(octet_length(bytes)), 0) FROM recording_chunks WHERE job=$1",
            &[&id],
        )
        .unwrap();
    let (chunks, stored, largest): (i64, i64, i32) = (row.get(0), row.get(1), row.get(2));
    assert!(chunks > 4, "{chunks} chunks");
    assert!(largest <= 16 << 10, "a chunk of {largest} bytes");
    let resp = agent().get(&api.url(&format!("/api/missions/{id}/recording.rrd"))).call().unwrap();
    let mut served = Vec::new();
    std::io::Read::read_to_end(&mut resp.into_reader(), &mut served).unwrap();
    assert_eq!(served.len() as i64, stored, "served whole");
    let file = api_data.path().join("served.rrd");
    std::fs::write(&file, &served).unwrap();
    let summary = mapswarm::record::read_rrd(&file).unwrap();
    assert!(summary.steps.len() >= 30, "Rerun's reader reads every step: {:?}", summary.steps);
    assert!(
        !worker_data.path().join(format!("recordings/{id}.rrd")).exists(),
        "the local copy went once stored"
    );
}

#[test]
fn health_answers_503_while_postgresql_is_stopped_and_200_when_it_is_back() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let mut pg = Postgres::start();
    let url = pg.database("health");
    let api_data = tempfile::tempdir().unwrap();
    let api = api_node(api_data.path(), &url, "100");
    let health = || call(agent().get(&api.url("/api/health")), None);
    assert_eq!(health().0, 200);
    pg.stop();
    let (code, body) = health();
    assert_eq!(code, 503, "{body}");
    let body: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(body["error"]["code"], "store_unavailable", "{body}");
    pg.run();
    let start = Instant::now();
    while health().0 != 200 {
        assert!(start.elapsed() < Duration::from_secs(30), "health did not recover");
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// A dataset zip uploaded to `node` (as `common::upload` does for an in-process server).
fn upload_to(node: &ServeProcess, name: &str, append: bool, zip: &[u8]) -> (u16, serde_json::Value) {
    let url = node.url(&format!("/api/datasets?name={name}{}", if append { "&append=true" } else { "" }));
    let (code, body) = match agent().post(&url).set("content-type", "application/zip").send_bytes(zip) {
        Ok(resp) => (resp.status(), resp.into_string().unwrap()),
        Err(ureq::Error::Status(code, resp)) => (code, resp.into_string().unwrap()),
        Err(e) => panic!("transport error: {e}"),
    };
    (code, serde_json::from_str(&body).unwrap_or(serde_json::Value::Null))
}

/// The worker process (of `workers`) whose pid the lease owner `host-PID-…` names.
fn holder<'a>(workers: &'a mut [Worker], owner: &str) -> &'a mut Worker {
    workers
        .iter_mut()
        .find(|w| owner.split('-').any(|part| part == w.pid().to_string()))
        .unwrap_or_else(|| panic!("no worker holds '{owner}'"))
}

#[test]
fn a_model_trained_on_a_worker_from_an_upload_flies_everywhere_after_its_worker_is_killed() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let pg = Postgres::start();
    let url = pg.database("engine");
    let api_data = tempfile::tempdir().unwrap();
    let api = api_node(api_data.path(), &url, "40");
    let (w1_data, w2_data) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let mut workers = [Worker::start(w1_data.path(), &url, "40"), Worker::start(w2_data.path(), &url, "40")];

    // A dataset in two parts (it grows), to the node that runs no job.
    let all = common::patterns::pattern_dataset(60);
    let (first, second): (Vec<_>, Vec<_>) = all.into_iter().enumerate().partition(|(k, _)| k % 2 == 0);
    let strip = |v: Vec<(usize, (String, Vec<u8>))>| v.into_iter().map(|(_, e)| e).collect::<Vec<_>>();
    let (code, up) = upload_to(&api, "patterns", false, &common::patterns::zip_of(&strip(first)));
    assert_eq!(code, 201, "{up}");
    let (code, grown) = upload_to(&api, "patterns", true, &common::patterns::zip_of(&strip(second)));
    assert_eq!(code, 201, "{grown}");
    assert_eq!(grown["summary"]["train_counts"], json!([60, 60, 60]), "{grown}");
    assert_eq!(grown["summary"]["parts"], 2);

    let request = json!({"dataset": "patterns", "name": "patterns-star", "robots": 2, "delta": 1, "horizon": 4,
        "epochs": 6, "phase1": 3, "batch": 16, "lr": 0.01, "seed": 3, "validation": 30});
    let (code, accepted) = post_url(&api.url("/api/trainings"), &request);
    assert_eq!(code, 202, "{accepted}");
    let id = accepted["id"].as_str().unwrap().to_string();

    // Once a checkpoint is in the store, the worker running the training is killed.
    let mut db = postgres::Client::connect(&url, postgres::NoTls).unwrap();
    let start = Instant::now();
    let first_owner: String = loop {
        let row = db
            .query_opt(
                "SELECT j.lease_owner FROM jobs j JOIN checkpoints c ON c.job = j.id WHERE j.id = $1 AND c.epochs >= 1",
                &[&id],
            )
            .unwrap();
        if let Some(owner) = row.and_then(|r| r.get::<_, Option<String>>(0)) {
            break owner;
        }
        assert!(start.elapsed() < Duration::from_secs(300), "no checkpoint within 300 s");
        std::thread::sleep(Duration::from_millis(100));
    };
    holder(&mut workers, &first_owner).kill9();
    let status: String = db.query_one("SELECT status FROM jobs WHERE id = $1", &[&id]).unwrap().get(0);
    assert_eq!(status, "running", "killed before it finished");
    let done = wait_until(&api.url(&format!("/api/trainings/{id}")), Duration::from_secs(300), |v| {
        v["status"] != "queued" && v["status"] != "running"
    });
    assert_eq!(done["status"], "done", "{done}");
    assert!(done["result"]["validation_accuracy"].as_f64().unwrap() > 60.0, "{done}");
    let (code, events) = call(agent().get(&api.url(&format!("/api/trainings/{id}/events"))), None);
    assert_eq!(code, 200, "{events}");
    let epochs: Vec<u64> = sse_events(&events)
        .iter()
        .filter(|(e, _)| e == "progress")
        .map(|(_, d)| serde_json::from_str::<serde_json::Value>(d).unwrap())
        .filter(|e| e["kind"] == "epoch")
        .map(|e| e["epoch"].as_u64().unwrap())
        .collect();
    assert_eq!(epochs, (1..=6).collect::<Vec<u64>>(), "each epoch once, across the two workers");
    let checkpoints: i64 = db.query_one("SELECT count(*) FROM checkpoints", &[]).unwrap().get(0);
    assert_eq!(checkpoints, 0, "a finished training's checkpoint is dropped");
    assert!(
        !api_data.path().join("trainings").join(&id).exists(),
        "the API node at --workers 0 ran no part of it"
    );

    // The model is listed on the API node and flown by the worker left.
    let models = wait_until(&api.url("/api/models"), Duration::from_secs(30), |v| {
        v.as_array().is_some_and(|a| a.iter().any(|m| m["name"] == "patterns-star"))
    });
    let model = models.as_array().unwrap().iter().find(|m| m["name"] == "patterns-star");
    assert_eq!(model.map(|m| m["dataset"].clone()), Some(json!("patterns")), "{models}");
    let (code, m) = post_url(&api.url("/api/missions"), &json!({"model": "patterns-star", "index": 3, "seed": 1}));
    assert_eq!(code, 202, "{m}");
    let mission_url = format!("/api/missions/{}", m["id"].as_str().unwrap());
    let flown = wait_until(&api.url(&mission_url), Duration::from_secs(60), |v| {
        v["status"] != "queued" && v["status"] != "running"
    });
    assert_eq!(flown["status"], "done", "{flown}");
    let rrd = {
        let r = agent().get(&api.url(&format!("{mission_url}/recording.rrd"))).call().unwrap();
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut r.into_reader(), &mut bytes).unwrap();
        bytes
    };
    let file = api_data.path().join("flown.rrd");
    std::fs::write(&file, &rrd).unwrap();
    let steps = mapswarm::record::read_rrd(&file).unwrap().steps.len();
    assert_eq!(Some(steps as u64), flown["steps"].as_u64(), "the API node serves its recording");
    let (code, e) = post_url(
        &api.url("/api/evaluations"),
        &json!({"model": "patterns-star", "robots": [1, 2], "seeds": 1}),
    );
    assert_eq!(code, 202, "{e}");
    let evaluated = wait_until(
        &api.url(&format!("/api/evaluations/{}", e["id"].as_str().unwrap())),
        Duration::from_secs(120),
        |v| v["status"] != "queued" && v["status"] != "running",
    );
    assert_eq!(evaluated["status"], "done", "{evaluated}");
}

#[test]
fn a_mission_outlives_postgresql_stopped_for_20_s_and_requests_meanwhile_answer_503() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let mut pg = Postgres::start();
    let url = pg.database("outage");
    let api_data = tempfile::tempdir().unwrap();
    let api = api_node(api_data.path(), &url, "100");
    let w_data = tempfile::tempdir().unwrap();
    let _worker = Worker::start(w_data.path(), &url, "100");
    let (code, m) = post_url(
        &api.url("/api/missions"),
        &json!({"model": "mnist-star4", "robots": 80, "horizon": 300, "seed": 2}),
    );
    assert_eq!(code, 202, "{m}");
    let mission_url = format!("/api/missions/{}", m["id"].as_str().unwrap());
    wait_until(&api.url(&mission_url), Duration::from_secs(60), |v| {
        v["steps"].as_u64().unwrap_or(0) > 0
    });

    pg.stop();
    let started = Instant::now();
    for (method, path) in [("GET", mission_url.as_str()), ("GET", "/api/missions"), ("POST", "/api/missions")] {
        let req = agent().request(method, &api.url(path));
        let (code, body) = if method == "POST" { call(req, Some("{}")) } else { call(req, None) };
        assert_eq!(code, 503, "{method} {path}: {body}");
        let body: serde_json::Value = serde_json::from_str(&body).unwrap();
        assert_eq!(body["error"]["code"], "store_unavailable", "{body}");
    }
    std::thread::sleep(Duration::from_secs(20).saturating_sub(started.elapsed()));
    pg.run();

    let end = wait_until(&api.url(&mission_url), Duration::from_secs(120), |v| {
        v["status"] != "queued" && v["status"] != "running"
    });
    assert_eq!((end["status"].as_str(), end["steps"].as_u64()), (Some("done"), Some(300)), "{end}");
    let (_, replay) = call(agent().get(&api.url(&format!("{mission_url}/events"))), None);
    let steps = sse_events(&replay).iter().filter(|(e, _)| e == "step").count();
    assert_eq!(steps, 300, "every step once");
}

/// `mapswarm serve` on `url` that must fail to start: what it printed.
fn refused_start(url: &str) -> String {
    let data = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_mapswarm"))
        .args(["serve", "--bind", &format!("127.0.0.1:{}", common::free_port()), "--data"])
        .arg(data.path())
        .args(["--database", url, "--workers", "0", "--no-rerun-live"])
        .env("MAPSWARM_ASSETS", concat!(env!("CARGO_MANIFEST_DIR"), "/assets"))
        .output()
        .unwrap();
    assert!(!out.status.success(), "it started on {url}");
    String::from_utf8_lossy(&out.stderr).to_string()
}

#[test]
fn sslmode_verify_full_connects_encrypted_and_require_is_refused_by_a_server_without_tls() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let (pg, ca) = Postgres::start_tls();
    let url = pg.database("tls");
    let verified = format!("{url}?sslmode=verify-full&sslrootcert={}", ca.display());
    let data = tempfile::tempdir().unwrap();
    let api = ServeProcess::start(data.path(), &["--database", &verified, "--workers", "0", "--no-rerun-live"]);
    assert_eq!(call(agent().get(&api.url("/api/missions")), None).0, 200);
    let mut db = postgres::Client::connect(&url, postgres::NoTls).unwrap();
    let encrypted: i64 = db
        .query_one(
            "SELECT count(*) FROM pg_stat_ssl s JOIN pg_stat_activity a ON a.pid = s.pid WHERE a.datname = 'tls' AND s.ssl",
            &[],
        )
        .unwrap()
        .get(0);
    assert!(encrypted >= 1, "the API node's connections are TLS");

    // A certificate no trusted root signed is refused; so is TLS a server does not offer.
    let other = tempfile::tempdir().unwrap();
    let stranger = common::postgres::make_ca(other.path(), "stranger");
    let said = refused_start(&format!("{url}?sslmode=verify-full&sslrootcert={}", stranger.display()));
    assert!(said.to_lowercase().contains("certificate"), "{said}");
    let plain = Postgres::start();
    let said = refused_start(&format!("{}?sslmode=require", plain.database("plain")));
    assert!(said.to_lowercase().contains("tls") || said.to_lowercase().contains("ssl"), "{said}");
}

#[test]
fn a_mission_a_worker_flies_is_live_on_the_api_nodes_rerun_proxy() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let pg = Postgres::start();
    let url = pg.database("live");
    let api_data = tempfile::tempdir().unwrap();
    let mut args = cluster_args(&url, "100");
    args.extend(["--workers", "0"]);
    let api = ServeProcess::start(api_data.path(), &args);
    let w_data = tempfile::tempdir().unwrap();
    let _worker = Worker::start(w_data.path(), &url, "100");
    let proxy = get_url(&api.url("/api/health"))["rerun_proxy"].as_str().unwrap().to_string();
    let (code, m) = post_url(&api.url("/api/missions"), &json!({"robots": 80, "horizon": 1000, "index": 4}));
    assert_eq!(code, 202, "{m}");
    let id = m["id"].as_str().unwrap().to_string();

    common::read_live(&proxy, &id);
    let mission = get_url(&api.url(&format!("/api/missions/{id}")));
    assert_eq!(mission["status"], "running", "read while the worker flies it");
    let (code, _) = post_url(&api.url(&format!("/api/missions/{id}/cancel")), &json!({}));
    assert_eq!(code, 200);
}
