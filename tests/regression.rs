//! Results that must not move when the code gets faster: a mission does not depend on the
//! batch it runs in, and the shipped model's accuracy and predictions on a fixed slice of the
//! test split equal the committed golden values to the last digit.

use burn::prelude::Device;
use mapswarm::brain::load_model;
use mapswarm::mission::{Comm, Exec, MissionMap, MissionSettings, Policy, Step, run_batch};
use mapswarm::world::*;

/// MNIST's 4×4 views.
const VIEW: ViewSpec = ViewSpec { size: 4, encoder_size: 4 };

fn model_dir() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/models/mnist-star4")
}

fn settings(robots: usize, seed: u64) -> MissionSettings {
    MissionSettings {
        links: Default::default(),
        robots,
        horizon: 12,
        delta: 4,
        range: 10.0,
        speed: 6.0,
        view: VIEW,
        policy: Policy::Learned,
        comm: Comm::Star,
        removals: vec![],
        seed,
    }
}

#[test]
fn a_mission_does_not_depend_on_the_batch_it_runs_in() {
    let device = Device::flex();
    let model = load_model(&model_dir(), &device).unwrap();
    let brain = model.host().unwrap();
    let ds = MnistDataset::open(&mapswarm::assets::assets_dir().join("mnist"), Split::Test).unwrap();
    let samples = load_maps_with(&ds, 0..24, &|img: MapImage| SensedMap::new(&img, VIEW)).unwrap();
    let maps = MissionMap::keyed_by_index(&samples);
    let s = settings(10, 3);
    let together = run_batch(Exec::infer(brain), [7, 7], &maps, &s, &device, None);
    for (i, m) in maps.iter().enumerate().step_by(5) {
        let alone = run_batch(Exec::infer(brain), [7, 7], std::slice::from_ref(m), &s, &device, None);
        for (a, b) in alone.final_beliefs[0].iter().zip(&together.final_beliefs[i]) {
            for (x, y) in a.iter().zip(b) {
                assert!((x - y).abs() <= 1e-5, "map {i}: {x} alone vs {y} in a batch");
            }
        }
    }
}

/// Every step's beliefs and goals, as the observer sees them.
fn stream(maps: &[MissionMap], s: &MissionSettings, exec: Exec) -> (Vec<Step>, Vec<u64>) {
    let mut steps = Vec::new();
    let mut obs = |_: usize, step: &Step| {
        steps.push(step.clone());
        true
    };
    let out = run_batch(exec, [7, 7], maps, s, &Device::flex(), Some(&mut obs));
    (steps, out.degree_histogram)
}

/// A mission's rows split over threads (the server's missions: `Exec::all_cores`) give the
/// same bits as on one thread: beliefs, goals, links, every step.
#[test]
fn a_mission_split_over_threads_gives_the_same_bits_as_on_one_thread() {
    let device = Device::flex();
    let star = load_model(&model_dir(), &device).unwrap();
    let complete = load_model(&model_dir().with_file_name("mnist-complete5"), &device).unwrap();
    let ds = MnistDataset::open(&mapswarm::assets::assets_dir().join("mnist"), Split::Test).unwrap();
    let samples = load_maps_with(&ds, 0..3, &|img: MapImage| SensedMap::new(&img, VIEW)).unwrap();
    let maps = MissionMap::keyed_by_index(&samples);
    for (model, comm, robots, batch) in [
        (&star, Comm::Star, 80, 1),
        (&star, Comm::Star, 40, 3),
        (&star, Comm::Off, 80, 1),
        (&complete, Comm::Complete, 80, 1),
    ] {
        let brain = model.host().unwrap();
        let s = MissionSettings {
            links: Default::default(),
            horizon: 6,
            comm,
            ..settings(robots, 2)
        };
        let case = format!("{comm:?}, {robots} robots on {batch} map(s)");
        let one = stream(&maps[..batch], &s, Exec::infer(brain));
        for threads in [2, 3] {
            let split = stream(&maps[..batch], &s, Exec::Infer { brain, threads });
            assert_eq!(split.1, one.1, "{case}, {threads} threads: degree histogram");
            assert_eq!(split.0.len(), one.0.len());
            for (a, b) in split.0.iter().zip(&one.0) {
                let belief_bits = |st: &Step| st.beliefs.iter().flatten().map(|v| v.to_bits()).collect::<Vec<_>>();
                assert_eq!(belief_bits(a), belief_bits(b), "{case}, {threads} threads, step {}", a.t);
                assert_eq!(a.goals, b.goals);
                assert_eq!(a.links, b.links);
            }
        }
        if comm != Comm::Off {
            assert!(one.1[4] > 0, "{case}: some robots heard 4 (the fusion ran)");
        }
    }
}

#[test]
fn shipped_model_results_equal_the_golden_values() {
    let device = Device::flex();
    let model = load_model(&model_dir(), &device).unwrap();
    let brain = model.host().unwrap();
    let ds = MnistDataset::open(&mapswarm::assets::assets_dir().join("mnist"), Split::Test).unwrap();
    let samples = load_maps_with(&ds, 0..200, &|img: MapImage| SensedMap::new(&img, VIEW)).unwrap();
    let maps = MissionMap::keyed_by_index(&samples);
    let out = run_batch(Exec::infer(brain), [7, 7], &maps, &settings(5, 0), &device, None);
    let predictions: Vec<Vec<usize>> = out
        .final_beliefs
        .iter()
        .map(|qs| qs.iter().map(|q| mapswarm::mission::argmax(q)).collect())
        .collect();
    let correct: usize = predictions
        .iter()
        .zip(&maps)
        .map(|(p, m)| p.iter().filter(|&&x| x == m.label).count())
        .sum();
    let accuracy = format!("{:.4}", 100.0 * correct as f64 / (maps.len() * 5) as f64);
    let golden_path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/golden/mnist-star4-n5-seed0.json");
    let current = serde_json::json!({ "accuracy": accuracy, "predictions": predictions });
    if std::env::var("MAPSWARM_BLESS").is_ok() {
        std::fs::create_dir_all(golden_path.parent().unwrap()).unwrap();
        std::fs::write(&golden_path, serde_json::to_string(&current).unwrap() + "\n").unwrap();
    }
    let golden: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&golden_path).expect("golden file (MAPSWARM_BLESS=1 writes it)")).unwrap();
    assert_eq!(current["accuracy"], golden["accuracy"]);
    assert_eq!(current["predictions"], golden["predictions"]);
}

#[test]
fn the_full_test_evaluation_equals_the_committed_report_after_the_speed_ups() {
    // assets/models/mnist-star4/report.json was measured before the fused LSTM gates, the
    // vectorized activations (since round 4 fastmath's own tanh and sigmoid, a few ulp off
    // libm's, so beliefs move in their last bits), sensed maps, the allocator setting, the shared neighbour
    // projections and one-core matmuls; seed 1 of its 10-robot row over all 10,000 test
    // maps must come out the same to the last digit. Run as the binary runs: every product
    // on its calling thread (results must not depend on it).
    mapswarm::one_core_matmuls();
    let device = Device::flex();
    let model = load_model(&model_dir(), &device).unwrap();
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(model_dir().join("report.json")).unwrap()).unwrap();
    let row = report["rows"].as_array().unwrap().iter().find(|r| r["robots"] == 10).unwrap();
    let seeds: Vec<u64> = report["seeds"].as_array().unwrap().iter().map(|s| s.as_u64().unwrap()).collect();
    let k = seeds.iter().position(|s| *s == 1).unwrap();
    let committed = row["per_seed"][k].as_f64().unwrap();
    let ds = MnistDataset::open(&mapswarm::assets::assets_dir().join("mnist"), Split::Test).unwrap();
    let horizon = report["request"]["horizon"].as_u64().unwrap() as usize;
    let req = mapswarm::eval::EvalRequest::accuracy("mnist", Split::Test, vec![10], horizon, vec![1]);
    let ctl = mapswarm::eval::EvalControl {
        progress: &|_| {},
        cancel: &|| false,
    };
    let now = mapswarm::eval::run_eval(&model, &[], None, &ds, &req, &ctl).unwrap();
    assert_eq!(now.rows[0].per_seed[0], committed, "10 robots, seed 1, all 10,000 test maps");
}
