//! Links that fail (`world::Links`): perfect links change nothing, the same seed loses the
//! same messages, losing every message is no communication, late messages are the step
//! before's, jittered ranges are seeded, and a mission split over threads keeps its bits.

use burn::prelude::Device;
use mapswarm::brain::{LoadedModel, load_model};
use mapswarm::mission::{Comm, Exec, MissionMap, MissionSettings, Policy, Step, run_batch};
use mapswarm::world::*;

const VIEW: ViewSpec = ViewSpec { size: 4, encoder_size: 4 };

fn model(name: &str) -> LoadedModel {
    load_model(&mapswarm::assets::models_dir().join(name), &Device::flex()).unwrap()
}

fn settings(robots: usize, comm: Comm, links: Links) -> MissionSettings {
    MissionSettings {
        robots,
        horizon: 8,
        delta: 4,
        range: 10.0,
        speed: 6.0,
        view: VIEW,
        policy: Policy::Learned,
        comm,
        removals: vec![],
        links,
        seed: 4,
    }
}

fn maps(n: usize) -> Vec<(SensedMap, usize)> {
    let ds = MnistDataset::open(&mapswarm::assets::assets_dir().join("mnist"), Split::Test).unwrap();
    load_maps_with(&ds, 0..n, &|img: MapImage| SensedMap::new(&img, VIEW)).unwrap()
}

/// Every step of every map, as an observer sees it.
fn steps(exec: Exec, samples: &[(SensedMap, usize)], s: &MissionSettings) -> Vec<Step> {
    let maps = MissionMap::keyed_by_index(samples);
    let mut out = Vec::new();
    let mut obs = |_: usize, step: &Step| {
        out.push(step.clone());
        true
    };
    run_batch(exec, [7, 7], &maps, s, &Device::flex(), Some(&mut obs));
    out
}

fn belief_bits(steps: &[Step]) -> Vec<u32> {
    steps.iter().flat_map(|s| s.beliefs.iter().flatten().map(|v| v.to_bits())).collect()
}

const LOSSY: Links = Links {
    drop: 0.3,
    late: false,
    jitter: 0.0,
};

#[test]
fn perfect_links_draw_nothing_and_write_no_dropped_links() {
    let star = model("mnist-star4");
    let samples = maps(4);
    let perfect = steps(
        Exec::infer(star.host().unwrap()),
        &samples,
        &settings(10, Comm::Star, Links::default()),
    );
    assert!(perfect.iter().all(|s| s.dropped.is_empty()));
    let line = serde_json::to_string(&perfect[3]).unwrap();
    assert!(!line.contains("dropped"), "a perfect step's JSON is today's: {line}");
    // a drop rate of 0 with the other failures off is the perfect world, bit for bit
    let zero = steps(
        Exec::infer(star.host().unwrap()),
        &samples,
        &settings(10, Comm::Star, Links { drop: 0.0, ..LOSSY }),
    );
    assert_eq!(belief_bits(&zero), belief_bits(&perfect));
}

#[test]
fn the_same_seed_loses_the_same_messages_and_another_seed_others() {
    let star = model("mnist-star4");
    let samples = maps(3);
    let s = settings(20, Comm::Star, LOSSY);
    let a = steps(Exec::infer(star.host().unwrap()), &samples, &s);
    let b = steps(Exec::infer(star.host().unwrap()), &samples, &s);
    assert_eq!(a, b);
    let lost: usize = a.iter().map(|s| s.dropped.len()).sum();
    let kept: usize = a.iter().map(|s| s.links.len()).sum();
    let share = lost as f64 / (lost + kept) as f64;
    assert!((0.2..0.4).contains(&share), "{lost} lost of {} at p = 0.3", lost + kept);
    let other = steps(Exec::infer(star.host().unwrap()), &samples, &MissionSettings { seed: 5, ..s });
    assert_ne!(
        a.iter().map(|s| &s.dropped).collect::<Vec<_>>(),
        other.iter().map(|s| &s.dropped).collect::<Vec<_>>()
    );
    // a dropped link is one the robot listened to: never also delivered
    for step in &a {
        assert!(step.dropped.iter().all(|d| !step.links.contains(d)));
    }
}

#[test]
fn losing_every_message_is_no_communication() {
    // five robots with δ = 4 never draw for the cap, and gnn-mean never does: the mission's
    // own stream is the same with and without communication
    for (name, robots, comm) in [("mnist-star4", 5, Comm::Star), ("mnist-gnn-mean", 20, Comm::InRange)] {
        let m = model(name);
        let samples = maps(4);
        let lost = steps(
            Exec::infer(m.host().unwrap()),
            &samples,
            &settings(robots, comm, Links { drop: 1.0, ..LOSSY }),
        );
        let off = steps(
            Exec::infer(m.host().unwrap()),
            &samples,
            &settings(robots, Comm::Off, Links::default()),
        );
        assert_eq!(belief_bits(&lost), belief_bits(&off), "{name}");
        assert!(lost.iter().all(|s| s.links.is_empty()));
        assert!(lost.iter().any(|s| !s.dropped.is_empty()), "{name}: there were links to lose");
        let heard = steps(Exec::infer(m.host().unwrap()), &samples, &settings(robots, comm, Links::default()));
        assert_ne!(belief_bits(&heard), belief_bits(&off), "{name}: hearing changes beliefs");
    }
}

#[test]
fn late_messages_arrive_from_the_step_before_and_none_at_the_start() {
    let star = model("mnist-star4");
    let samples = maps(3);
    let late = Links {
        late: true,
        ..Links::default()
    };
    let on_time = steps(
        Exec::infer(star.host().unwrap()),
        &samples,
        &settings(10, Comm::Star, Links::default()),
    );
    let delayed = steps(Exec::infer(star.host().unwrap()), &samples, &settings(10, Comm::Star, late));
    let first: Vec<&Step> = delayed.iter().filter(|s| s.t == 0).collect();
    assert!(first.iter().all(|s| s.links.is_empty() && !s.dropped.is_empty()));
    // the first step is then a step without communication
    let off = steps(
        Exec::infer(star.host().unwrap()),
        &samples,
        &settings(10, Comm::Off, Links::default()),
    );
    let at0 = |v: &[Step]| belief_bits(&v.iter().filter(|s| s.t == 0).cloned().collect::<Vec<_>>());
    assert_eq!(at0(&delayed), at0(&off));
    assert_ne!(belief_bits(&delayed), belief_bits(&on_time));
    assert!(delayed.iter().filter(|s| s.t > 0).all(|s| s.dropped.is_empty()));
}

#[test]
fn jittered_ranges_are_seeded_and_change_who_is_in_range() {
    let star = model("mnist-star4");
    let samples = maps(3);
    let jitter = Links {
        jitter: 0.5,
        ..Links::default()
    };
    let s = settings(20, Comm::Star, jitter);
    let a = steps(Exec::infer(star.host().unwrap()), &samples, &s);
    assert_eq!(a, steps(Exec::infer(star.host().unwrap()), &samples, &s));
    let perfect = steps(
        Exec::infer(star.host().unwrap()),
        &samples,
        &settings(20, Comm::Star, Links::default()),
    );
    let links = |v: &[Step]| v.iter().map(|s| s.links.clone()).collect::<Vec<_>>();
    assert_ne!(links(&a), links(&perfect));
}

#[test]
fn failing_links_keep_their_bits_when_a_mission_is_split_over_threads() {
    let all = Links {
        drop: 0.3,
        late: true,
        jitter: 0.2,
    };
    for (name, comm) in [
        ("mnist-star4", Comm::Star),
        ("mnist-attention", Comm::InRange),
        ("mnist-complete5", Comm::Complete),
    ] {
        let m = model(name);
        let brain = m.host().unwrap();
        let samples = maps(2);
        let s = settings(40, comm, all);
        let one = steps(Exec::infer(brain), &samples, &s);
        let split = steps(Exec::Infer { brain, threads: 3 }, &samples, &s);
        assert_eq!(belief_bits(&split), belief_bits(&one), "{name}");
        assert_eq!(split, one, "{name}");
    }
}
