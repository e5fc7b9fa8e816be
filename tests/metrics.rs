//! `GET /metrics` scraped over TCP as Prometheus would, with the bearer token, and read back
//! by a Prometheus text-format parser (`prometheus-parse`).

mod common;

use std::time::Duration;

use common::{Server, agent, call};
use prometheus_parse::{Sample, Scrape, Value};
use serde_json::json;

const TOKEN: &str = "metrics-token";

fn with_token(req: ureq::Request) -> ureq::Request {
    req.set("authorization", &format!("Bearer {TOKEN}"))
}

fn scrape(s: &Server) -> Scrape {
    let (code, text) = call(with_token(agent().get(&s.url("/metrics"))), None);
    assert_eq!(code, 200, "{text}");
    Scrape::parse(text.lines().map(|l| Ok(l.to_string()))).expect("the Prometheus text format")
}

/// The one sample of `name` whose label `kind` is `kind` (and `status`, when given).
fn sample<'a>(scrape: &'a Scrape, name: &str, kind: Option<&str>, status: Option<&str>) -> &'a Sample {
    let matching: Vec<&Sample> = scrape
        .samples
        .iter()
        .filter(|s| s.metric == name)
        .filter(|s| kind.is_none() || s.labels.get("kind") == kind)
        .filter(|s| status.is_none() || s.labels.get("status") == status)
        .collect();
    assert_eq!(matching.len(), 1, "{name} {kind:?} {status:?}: {:?}", scrape.samples);
    matching[0]
}

fn number(s: &Sample) -> f64 {
    match &s.value {
        Value::Counter(v) | Value::Gauge(v) | Value::Untyped(v) => *v,
        Value::Histogram(buckets) => buckets.last().map_or(0.0, |b| b.count),
        Value::Summary(_) => panic!("{} is a summary", s.metric),
    }
}

#[test]
fn metrics_report_jobs_durations_workers_and_robot_steps_behind_the_token() {
    let data = tempfile::tempdir().unwrap();
    let s = Server::start(data.path(), 1, 4, Some(TOKEN));
    let (code, _) = call(agent().get(&s.url("/metrics")), None);
    assert_eq!(code, 401, "no token, no metrics");

    let body = json!({"model": "mnist-star4", "index": 2, "robots": 3, "horizon": 5});
    let (code, text) = call(with_token(agent().post(&s.url("/api/missions"))), Some(&body.to_string()));
    assert_eq!(code, 202, "{text}");
    let id = serde_json::from_str::<serde_json::Value>(&text).unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let start = std::time::Instant::now();
    loop {
        let (_, text) = call(with_token(agent().get(&s.url(&format!("/api/missions/{id}")))), None);
        if serde_json::from_str::<serde_json::Value>(&text).unwrap()["status"] == "done" {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(60), "the mission did not finish: {text}");
        std::thread::sleep(Duration::from_millis(100));
    }

    let m = scrape(&s);
    assert_eq!(number(sample(&m, "mapswarm_jobs", Some("mission"), Some("done"))), 1.0);
    assert_eq!(number(sample(&m, "mapswarm_workers_alive", None, None)), 1.0);
    assert_eq!(
        number(sample(&m, "mapswarm_robot_steps_total", Some("mission"), None)),
        15.0,
        "3 robots × 5 steps"
    );
    assert_eq!(number(sample(&m, "mapswarm_store_errors_total", None, None)), 0.0);
    let durations = m
        .samples
        .iter()
        .find(|x| x.metric == "mapswarm_job_duration_seconds" && x.labels.get("kind") == Some("mission"))
        .expect("a duration histogram for missions");
    assert_eq!(number(durations), 1.0, "one finished mission observed");

    // A queued job shows as the queue's depth.
    let long = json!({"model": "mnist-star4", "index": 4, "robots": 80, "horizon": 200});
    let (first, _) = call(with_token(agent().post(&s.url("/api/missions"))), Some(&long.to_string()));
    let (second, _) = call(with_token(agent().post(&s.url("/api/missions"))), Some(&long.to_string()));
    assert_eq!((first, second), (202, 202));
    let m = scrape(&s);
    let waiting = number(sample(&m, "mapswarm_jobs", Some("mission"), Some("queued")));
    let running = m
        .samples
        .iter()
        .filter(|x| x.metric == "mapswarm_jobs" && x.labels.get("kind") == Some("mission") && x.labels.get("status") == Some("running"))
        .map(number)
        .sum::<f64>();
    assert_eq!(waiting + running, 2.0, "both long missions are counted, queued or running");
    assert!(waiting >= 1.0, "one worker: the second waits");
    s.stop();
}
