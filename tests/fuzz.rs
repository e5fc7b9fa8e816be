//! A seeded fuzz of the whole router, in-process (`oneshot`, as in axum's `testing`
//! example): thousands of random requests — bodies of random JSON over the known fields and
//! beyond, extreme numbers, long strings, garbage bytes, random paths, methods, query
//! strings and content types — and not one may be answered with a 5xx or leave the
//! error shape. Accepted jobs are kept small by the server's robot-step cap.

mod common;

use axum::body::Body;
use axum::http::{Method, Request};
use http_body_util::BodyExt;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};
use tower::ServiceExt;

const MISSION_FIELDS: [&str; 14] = [
    "model", "dataset", "split", "index", "map_id", "robots", "delta", "horizon", "range", "speed", "seed", "policy", "removals", "colour",
];
const EVAL_FIELDS: [&str; 15] = [
    "model",
    "dataset",
    "split",
    "experiment",
    "robots",
    "horizon",
    "seeds",
    "samples",
    "compare",
    "central",
    "policy",
    "removed",
    "removal_step",
    "target",
    "extra",
];

fn number(rng: &mut ChaCha8Rng) -> Value {
    match rng.gen_range(0..10) {
        0 => json!(0),
        1 => json!(rng.gen_range(-5..1100)),
        2 => json!(u64::MAX),
        3 => json!(i64::MIN),
        4 => json!(1u64 << 53),
        5 => json!(1_000_000_000_000u64),
        6 => json!(rng.r#gen::<f64>() * 1e6),
        7 => json!(1e308),
        8 => json!(-0.0),
        _ => json!(rng.gen_range(1..20)),
    }
}

fn string(rng: &mut ChaCha8Rng) -> String {
    let pool = [
        "mnist",
        "campus",
        "campus-clear",
        "train",
        "test",
        "learned",
        "random",
        "greedy",
        "scale",
        "removal",
        "horizon",
        "accuracy",
        "mnist-star4",
        "mnist-central",
        "campus-star4",
        "folder:/etc",
        "../../etc/passwd",
        "map-000000000000",
        "",
        "ünïcødé ✓",
        "\u{0}",
    ];
    match rng.gen_range(0..6) {
        0 => "x".repeat(rng.gen_range(0..20_000)),
        1 => (0..rng.gen_range(0..40)).map(|_| rng.gen_range(' '..='~')).collect(),
        _ => pool[rng.gen_range(0..pool.len())].to_string(),
    }
}

fn value(rng: &mut ChaCha8Rng, depth: usize) -> Value {
    match rng.gen_range(0..if depth > 2 { 4 } else { 7 }) {
        0 => Value::Null,
        1 => json!(rng.gen_bool(0.5)),
        2 => number(rng),
        3 => json!(string(rng)),
        4 => Value::Array((0..rng.gen_range(0..6)).map(|_| value(rng, depth + 1)).collect()),
        5 => json!((0..rng.gen_range(0..3000)).collect::<Vec<u64>>()),
        _ => {
            let mut o = serde_json::Map::new();
            for _ in 0..rng.gen_range(0..4) {
                o.insert(["step", "count", "x"][rng.gen_range(0..3)].into(), value(rng, depth + 1));
            }
            Value::Object(o)
        }
    }
}

fn body(rng: &mut ChaCha8Rng, fields: &[&str]) -> Vec<u8> {
    match rng.gen_range(0..if fields.is_empty() { 3 } else { 12 }) {
        0 => (0..rng.gen_range(0..200)).map(|_| rng.r#gen::<u8>()).collect(),
        1 => b"{\"robots\": 5} trailing".to_vec(),
        2 => value(rng, 0).to_string().into_bytes(),
        _ => {
            let mut o = serde_json::Map::new();
            for _ in 0..rng.gen_range(0..6) {
                o.insert(fields[rng.gen_range(0..fields.len())].to_string(), value(rng, 0));
            }
            Value::Object(o).to_string().into_bytes()
        }
    }
}

fn path(rng: &mut ChaCha8Rng) -> String {
    let templates = [
        "/api/missions",
        "/api/missions/{}",
        "/api/missions/{}/events",
        "/api/missions/{}/recording.rrd",
        "/api/missions/{}/map.png",
        "/api/missions/{}/cancel",
        "/api/evaluations",
        "/api/evaluations/{}",
        "/api/evaluations/{}/report.csv",
        "/api/evaluations/{}/cancel",
        "/api/datasets/{}/{}/{}",
        "/api/maps/{}",
        "/api/models",
        "/api/health",
        "/{}",
    ];
    let segments = [
        "m-000000000000",
        "mnist",
        "test",
        "train",
        "0.png",
        "99999999999999999999.png",
        "..%2F..",
        "%FF%FE",
        "a%20b",
        "x.png",
        "-1.png",
        "campus",
    ];
    let mut p = templates[rng.gen_range(0..templates.len())].to_string();
    while p.contains("{}") {
        let seg = if rng.gen_bool(0.2) {
            "z".repeat(rng.gen_range(1..300))
        } else {
            segments[rng.gen_range(0..segments.len())].to_string()
        };
        p = p.replacen("{}", &seg, 1);
    }
    if rng.gen_bool(0.3) {
        let q = [
            "limit=0",
            "limit=501",
            "limit=abc",
            "limit=-1",
            "limit=18446744073709551616",
            "limit=5",
            "x=%ZZ",
        ];
        p = format!("{p}?{}", q[rng.gen_range(0..q.len())]);
    }
    p
}

#[test]
fn no_random_request_reaches_a_5xx_or_leaves_the_error_shape() {
    let data = tempfile::tempdir().unwrap();
    let mut opts = common::Server::options(data.path());
    opts.workers = 1;
    opts.limits.queue = 4;
    opts.limits.max_job_robot_steps = 20_000;
    let state = mapswarm::api::start(&opts).unwrap();
    let app = mapswarm::api::app(state.clone());
    let rt = tokio::runtime::Runtime::new().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(20261214);
    let methods = [Method::GET, Method::POST, Method::DELETE, Method::PUT, Method::PATCH, Method::HEAD];
    let content_types = ["application/json", "application/json; charset=utf-8", "text/plain", "image/png", ""];
    let mut statuses = std::collections::BTreeMap::<u16, usize>::new();
    for k in 0..3000 {
        let (method, uri, bytes) = match rng.gen_range(0..4) {
            0 => (Method::POST, "/api/missions".to_string(), body(&mut rng, &MISSION_FIELDS)),
            1 => (Method::POST, "/api/evaluations".to_string(), body(&mut rng, &EVAL_FIELDS)),
            2 => (Method::POST, "/api/maps".to_string(), body(&mut rng, &[])),
            _ => (methods[rng.gen_range(0..methods.len())].clone(), path(&mut rng), vec![]),
        };
        let content_type = content_types[if rng.gen_bool(0.8) {
            0
        } else {
            rng.gen_range(0..content_types.len())
        }];
        let mut req = Request::builder().method(method.clone()).uri(&uri).header("host", "127.0.0.1");
        if !content_type.is_empty() {
            let ct = if uri == "/api/maps" && rng.gen_bool(0.7) {
                "image/png"
            } else {
                content_type
            };
            req = req.header("content-type", ct);
        }
        let req = req.body(Body::from(bytes.clone())).unwrap();
        let resp = rt.block_on(app.clone().oneshot(req)).unwrap();
        let status = resp.status();
        let is_sse = resp
            .headers()
            .get("content-type")
            .is_some_and(|v| v.to_str().unwrap_or("").starts_with("text/event-stream"));
        let text = if is_sse {
            String::new() // a live stream does not end here; its status is what counts
        } else {
            let bytes = rt.block_on(resp.into_body().collect()).unwrap().to_bytes();
            String::from_utf8_lossy(&bytes).to_string()
        };
        *statuses.entry(status.as_u16()).or_default() += 1;
        assert!(
            !status.is_server_error(),
            "request {k}: {method} {uri} {content_type} {} → {status}: {text}",
            String::from_utf8_lossy(&bytes).chars().take(200).collect::<String>()
        );
        if status.is_client_error() && method != Method::HEAD {
            let v: Value =
                serde_json::from_str(&text).unwrap_or_else(|_| panic!("request {k}: {method} {uri} → {status}: not JSON: {text}"));
            assert!(
                v["error"]["code"].is_string() && v["error"]["message"].is_string(),
                "request {k}: {text}"
            );
        }
    }
    eprintln!("statuses: {statuses:?}");
    assert!(statuses.keys().any(|&c| c == 202), "some requests were valid");
    assert!(statuses.keys().any(|&c| c == 422), "some were refused field by field");
    state.shutdown();
}
