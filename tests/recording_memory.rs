//! A regression test in a binary of its own (so that no other test's memory moves its
//! numbers): making a mission's recording leaves nothing behind. Each `Blueprint::send` of
//! the Rerun SDK 0.36 allocated an in-memory recording that was never freed (~0.1 MB), so a
//! server grew with every mission; the blueprint's messages are now made once.

fn rss_kib() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status.lines().find(|l| l.starts_with("VmRSS:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

#[test]
fn making_a_recording_no_longer_leaks_its_blueprint() {
    mapswarm::keep_freed_memory();
    let dir = tempfile::tempdir().unwrap();
    let map = mapswarm::world::MapImage::decode(
        &std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/campus-clear.png")).unwrap(),
        1,
    )
    .unwrap()
    .resized(28, 28);
    let settings: mapswarm::mission::MissionSettings = serde_json::from_value(serde_json::json!({
        "robots": 80, "horizon": 15, "delta": 4, "range": 10.0, "speed": 6.0,
        "view": {"size": 4, "encoder_size": 4}, "policy": "learned", "comm": "star", "removals": [], "seed": 0
    }))
    .unwrap();
    let step = mapswarm::mission::Step {
        t: 0,
        positions: vec![[5.0, 5.0]; 80],
        active: vec![true; 80],
        view: 4,
        links: vec![[0, 1]; 300],
        stars: vec![vec![1, 2, 3, 4]; 80],
        dropped: vec![],
        goals: vec![[6.0, 6.0]; 80],
        beliefs: vec![vec![0.1; 10]; 80],
    };
    let mut rss = Vec::new();
    for k in 0..300 {
        let header = mapswarm::record::MissionHeader {
            id: format!("m-{k}"),
            model: "mnist-star4".into(),
            map: "mnist test #0".into(),
            settings: settings.clone(),
        };
        let path = dir.path().join(format!("{}.rrd", k % 3));
        let mut recorder = mapswarm::record::Recorder::create(&path, &header, &map, Some(1), None).unwrap();
        for t in 0..15 {
            recorder.step(&mapswarm::mission::Step { t, ..step.clone() }).unwrap();
        }
        recorder.finish().unwrap();
        mapswarm::release_freed_memory();
        if k == 49 || k == 299 {
            rss.push(rss_kib());
        }
    }
    eprintln!("VmRSS after 50 recordings {} KiB, after 300 {} KiB", rss[0], rss[1]);
    // The leak was ~25 MB over these 250 recordings.
    assert!(rss[1] < rss[0] + 8 * 1024, "{rss:?}");
    assert!(mapswarm::record::read_rrd(&dir.path().join("0.rrd")).unwrap().blueprint);
}
