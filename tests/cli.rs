//! The `mapswarm` command line as a user runs it.

use std::process::Command;

fn mapswarm(args: &[&str]) -> std::process::Output {
    let out = Command::new(env!("CARGO_BIN_EXE_mapswarm"))
        .args(args)
        .env("MAPSWARM_ASSETS", concat!(env!("CARGO_MANIFEST_DIR"), "/assets"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "mapswarm {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Runs `mapswarm` expecting it to fail; returns its stderr.
fn mapswarm_fails(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_mapswarm"))
        .args(args)
        .env("MAPSWARM_ASSETS", concat!(env!("CARGO_MANIFEST_DIR"), "/assets"))
        .output()
        .unwrap();
    assert!(!out.status.success(), "mapswarm {args:?} succeeded");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// `mapswarm dataset preview` of campus test map `index`; returns the PNG's bytes.
fn preview(dir: &std::path::Path, index: &str, clouds: bool) -> Vec<u8> {
    let out = dir.join(format!("{index}-{clouds}-{}.png", std::fs::read_dir(dir).unwrap().count()));
    let out_arg = out.display().to_string();
    let mut args = vec![
        "dataset",
        "preview",
        "--dataset",
        "campus",
        "--split",
        "test",
        "--index",
        index,
        "--out",
        &out_arg,
    ];
    if !clouds {
        args.push("--no-clouds");
    }
    mapswarm(&args);
    std::fs::read(&out).unwrap()
}

#[test]
fn dataset_preview_writes_the_same_1024x768_png_for_the_same_index() {
    let dir = tempfile::tempdir().unwrap();
    let a = preview(dir.path(), "0", true);
    assert_eq!(a, preview(dir.path(), "0", true), "same index, same bytes");
    assert_ne!(a, preview(dir.path(), "1", true), "another class");
    assert_ne!(a, preview(dir.path(), "0", false), "clouds change the map");
    let img = image::load_from_memory(&a).unwrap();
    assert_eq!((img.width(), img.height()), (1024, 768));
}

#[test]
fn dataset_stats_counts_maps_per_class() {
    let out = mapswarm(&["dataset", "stats", "--dataset", "mnist", "--split", "test"]);
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("10000 maps of 28x28x1"), "{text}");
    assert!(text.contains("1\t1135"), "{text}");
}

#[test]
fn a_mission_prints_beliefs_and_writes_a_recording() {
    let dir = tempfile::tempdir().unwrap();
    let rrd = dir.path().join("run.rrd");
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/models/mnist-star4");
    let base = [
        "mission",
        "--model",
        model,
        "--dataset",
        "mnist",
        "--split",
        "test",
        "--index",
        "3",
        "--robots",
        "10",
        "--json",
    ];
    let mut with_record = base.to_vec();
    with_record.extend(["--record", rrd.to_str().unwrap()]);
    let out = mapswarm(&with_record);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["result"]["truth"], 0);
    assert_eq!(v["result"]["final_beliefs"].as_array().unwrap().len(), 10);
    assert_eq!(v["settings"]["robots"], 10);
    let summary = mapswarm::record::read_rrd(&rrd).unwrap();
    assert!(summary.entities.contains("beliefs/robots"));
    assert_eq!(summary.steps.len(), 12);
    // The same seed gives the same mission.
    let again = mapswarm(&base);
    let w: serde_json::Value = serde_json::from_slice(&again.stdout).unwrap();
    assert_eq!(v["result"], w["result"]);
}

/// A section name the bench does not have is an error that names the sections, before any
/// work (and a quick real run of one section writes its JSON).
#[test]
fn bench_only_runs_the_named_sections_and_rejects_unknown_ones() {
    let err = mapswarm_fails(&["bench", "--only", "mission,everything"]);
    assert!(
        err.contains("invalid value 'everything'")
            && err.contains("[possible values: matmul, eval, sweeps, full, mission, train, train-scale, fusions]"),
        "{err}"
    );

    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("bench.json");
    mapswarm(&["bench", "--quick", "--only", "matmul,mission", "--out", &json.display().to_string()]);
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(r["only"], serde_json::json!(["matmul", "mission"]));
    assert!(r["mission_n80_t15_ms"].as_f64().unwrap() > 0.0, "{r}");
    for product in ["matmul_gflops_model_shape", "matmul_gflops_model_shape_host"] {
        assert!(r[product].as_f64().unwrap() > 1.0, "{product}: {r}");
    }
    assert_eq!(r["train_steps_per_s"].as_f64().unwrap(), 0.0, "train was not asked for");
}

/// `train --device` and `serve --training-device` take a backend this build lacks as a
/// clear error before any work (the GPU backend is a cargo feature, `--features wgpu`), and
/// reject a name that is no backend at all.
#[test]
fn a_device_missing_from_the_build_is_refused_with_the_feature_that_brings_it() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("model").display().to_string();
    if !cfg!(feature = "wgpu") {
        let device = "wgpu";
        let err = mapswarm_fails(&["train", "--device", device, "--out", &out_dir]);
        assert!(!err.contains("loading"), "refused before the maps are loaded: {err}");
        assert!(err.contains(&format!("--features {device}")), "{err}");
        assert!(!dir.path().join("model").join("config.json").exists(), "nothing was trained");
        let data = dir.path().join("data").display().to_string();
        let err = mapswarm_fails(&["serve", "--bind", "127.0.0.1:0", "--data", &data, "--training-device", device]);
        assert!(err.contains(&format!("--features {device}")), "{err}");
    }
    let err = mapswarm_fails(&["train", "--device", "cuda", "--out", &out_dir]);
    assert!(
        err.contains("invalid value 'cuda'") && err.contains("[possible values: flex, wgpu, ndarray]"),
        "{err}"
    );
}

/// A training of a few seconds into `out`: 2 robots, 3 steps, 48 MNIST maps; `extra` says
/// the epochs and what else the test is about.
fn train_tiny(out: &str, extra: &[&str]) -> std::process::Output {
    let tiny = "train --dataset mnist --robots 2 --horizon 3 --phase1 0 --limit 64 --validation 16 --batch 16";
    let args: Vec<&str> = tiny.split(' ').chain(extra.iter().copied()).chain(["--out", out]).collect();
    mapswarm(&args)
}

/// `train --final-belief-weight` reaches the loss through the card's settings (a resumed leg
/// may change it, and its card says so), and a weight outside [0, 1] is refused before any
/// work.
#[test]
fn the_final_belief_weight_is_recorded_and_refused_outside_the_unit_interval() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("model").display().to_string();
    let err = mapswarm_fails(&["train", "--final-belief-weight", "1.5", "--out", &out_dir]);
    assert!(err.contains("'1.5' is not a weight between 0 and 1"), "{err}");
    assert!(!dir.path().join("model").exists(), "nothing was trained");
    let settings = |extra: &[&str]| {
        train_tiny(&out_dir, &[&["--epochs", "1"][..], extra].concat());
        let card: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.path().join("model/config.json")).unwrap()).unwrap();
        card["training"]["settings"]["final_belief_weight"].as_f64().unwrap()
    };
    assert_eq!(settings(&[]), 0.5, "the default");
    assert_eq!(settings(&["--final-belief-weight", "0.75"]), 0.75);
}

/// `train --weight-average d` keeps the moving average of the weights in the model folder
/// (the checkpoint's `model.bpk` stays the live weights, which Adam goes on from), carries the
/// average in the checkpoint so a resumed leg goes on with it, and refuses a decay outside
/// (0, 1) before any work; a leg without it drops the checkpoint's average, now stale.
#[test]
fn the_weight_average_is_what_the_folder_keeps_and_a_resume_goes_on_with() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("model");
    let out_dir = out.display().to_string();
    let err = mapswarm_fails(&["train", "--weight-average", "1", "--out", &out_dir]);
    assert!(err.contains("'1' is not a decay between 0 and 1"), "{err}");
    assert!(!out.exists(), "nothing was trained");
    let train = |extra: &[&str]| train_tiny(&out_dir, extra);
    let bytes = |file: &str| std::fs::read(out.join(file)).unwrap();

    train(&["--epochs", "1"]);
    assert_eq!(
        bytes("model.bpk"),
        bytes("checkpoint/model.bpk"),
        "without an average the folder keeps the weights"
    );
    assert!(!out.join("checkpoint/average.bpk").exists());

    let started = train(&["--epochs", "1", "--weight-average", "0.5"]);
    assert!(String::from_utf8_lossy(&started.stderr).contains("the weight average starts at the weights of epoch 0"));
    assert_eq!(bytes("model.bpk"), bytes("checkpoint/average.bpk"), "the folder keeps the average");
    assert_ne!(
        bytes("model.bpk"),
        bytes("checkpoint/model.bpk"),
        "the average is not the live weights"
    );
    let card: serde_json::Value = serde_json::from_slice(&bytes("config.json")).unwrap();
    assert_eq!(card["training"]["settings"]["weight_average"], 0.5);

    let resumed = train(&["--epochs", "2", "--weight-average", "0.5", "--resume"]);
    assert!(
        !String::from_utf8_lossy(&resumed.stderr).contains("the weight average starts"),
        "it went on with the checkpoint's"
    );
    assert_eq!(bytes("model.bpk"), bytes("checkpoint/average.bpk"));

    train(&["--epochs", "3", "--resume"]);
    assert!(
        !out.join("checkpoint/average.bpk").exists(),
        "a leg without an average leaves no stale one to resume from"
    );
}
