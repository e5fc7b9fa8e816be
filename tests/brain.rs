//! The brain: permutation-invariant fusion, save → load, learning beats chance, determinism.

use burn::prelude::*;
use mapswarm::brain::*;
use mapswarm::eval::{EvalControl, EvalRequest, Experiment, run_eval};
use mapswarm::mission::{Comm, MissionMap, MissionSettings, Policy, run_batch};
use mapswarm::train::{Quiet, TrainOptions, train_team};
use mapswarm::world::*;

/// MNIST's 4×4 views.
const VIEW: ViewSpec = ViewSpec { size: 4, encoder_size: 4 };

fn tiny_brain(device: &Device, fusion: FusionKind) -> Brain {
    device.seed(7);
    BrainConfig::new(4, 1, 10, 4, [7, 7], fusion)
        .with_hidden(32)
        .with_goal_hidden(8)
        .init(device)
}

fn randn(rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    Tensor::random([rows, cols], burn::tensor::Distribution::Normal(0.0, 1.0), device)
}

fn host(t: Tensor<2>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec().unwrap()
}

#[test]
fn star_fusion_is_invariant_to_the_order_of_neighbours() {
    let device = Device::flex();
    let mut brain = tiny_brain(&device, FusionKind::Star);
    // Give H̄_k non-zero weights (they start at zero), so the test can fail.
    brain.stars = StarLibraryConfig::new(32, 4).init(&device);
    for p in brain.stars.processors.iter_mut() {
        p.fuse = burn::nn::LinearConfig::new(32, 32).init(&device);
    }
    let m = randn(6, 32, &device);
    let w = randn(6, 32, &device);
    let orders: [[i64; 4]; 4] = [[1, 2, 3, 4], [4, 3, 2, 1], [2, 4, 1, 3], [3, 1, 4, 2]];
    let mut outs = Vec::new();
    for order in orders {
        // row 0 hears 4 robots in the given order; row 5 hears robot 0 and 1 (order swapped too)
        let pair = if order[0] % 2 == 0 { vec![0, 1] } else { vec![1, 0] };
        let groups = vec![
            DegreeGroup {
                degree: 2,
                rows: vec![5],
                neighbours: pair,
            },
            DegreeGroup {
                degree: 4,
                rows: vec![0],
                neighbours: order.to_vec(),
            },
        ];
        outs.push(host(brain.stars.fuse(m.clone(), w.clone(), &groups)));
    }
    for o in &outs[1..] {
        for (a, b) in outs[0].iter().zip(o) {
            assert!((a - b).abs() < 1e-5, "fusion changed under a permutation: {a} vs {b}");
        }
    }
    // Rows without neighbours keep m̂ = m; rows with neighbours change.
    let m_host = host(m);
    assert_eq!(&outs[0][32..64], &m_host[32..64]);
    assert!(outs[0][..32].iter().zip(&m_host[..32]).any(|(a, b)| (a - b).abs() > 1e-4));
}

#[test]
fn complete_fusion_depends_on_slot_order() {
    // The baseline the paper compares with is not invariant: a check that the invariance
    // test above can tell the difference.
    let device = Device::flex();
    let mut brain = tiny_brain(&device, FusionKind::Complete);
    let c = brain.complete.as_mut().unwrap();
    c.fuse = burn::nn::LinearConfig::new(32 * 4, 32).init(&device);
    let m = randn(5, 32, &device);
    let w = randn(5, 32, &device);
    let a = host(c.fuse(m.clone(), w.clone(), &[1, 2, 3, 4, 0, 2, 3, 4, 0, 1, 3, 4, 0, 1, 2, 4, 0, 1, 2, 3]));
    let b = host(c.fuse(m, w, &[4, 3, 2, 1, 0, 2, 3, 4, 0, 1, 3, 4, 0, 1, 2, 4, 0, 1, 2, 3]));
    assert!(a[..32].iter().zip(&b[..32]).any(|(x, y)| (x - y).abs() > 1e-4));
}

fn card(brain_cfg: BrainConfig) -> ModelCard {
    ModelCard {
        kind: ModelKind::Team,
        dataset: "mnist".into(),
        classes: (0..10).map(|d| d.to_string()).collect(),
        brain: Some(brain_cfg),
        central: None,
        team: TeamSettings {
            robots: 3,
            delta: 4,
            horizon: 4,
            view: VIEW,
            range: 10.0,
            speed: 6.0,
            map_size: [28, 28],
        },
        training: TrainingRecord::default(),
    }
}

#[test]
fn save_then_load_gives_identical_outputs() {
    let device = Device::flex();
    let cfg = BrainConfig::new(4, 1, 10, 4, [7, 7], FusionKind::Star)
        .with_hidden(32)
        .with_goal_hidden(8);
    device.seed(3);
    let mut brain = cfg.init(&device);
    for p in brain.stars.processors.iter_mut() {
        p.fuse = burn::nn::LinearConfig::new(32, 32).init(&device);
    }
    let dir = tempfile::tempdir().unwrap();
    save_model(dir.path(), &card(cfg), &Net::Team(brain.clone())).unwrap();
    let loaded = load_model(dir.path(), &device).unwrap();
    let ds = MnistDataset::open(&mapswarm::assets::assets_dir().join("mnist"), Split::Test).unwrap();
    let maps: Vec<_> = (0..4).map(|i| SensedMap::new(&ds.get(i).unwrap().image, VIEW)).collect();
    let labels: Vec<usize> = (0..4).map(|i| ds.get(i).unwrap().label).collect();
    let mm: Vec<MissionMap> = maps
        .iter()
        .enumerate()
        .map(|(k, m)| MissionMap {
            sensed: m,
            label: labels[k],
            key: k as u64,
        })
        .collect();
    let s = MissionSettings {
        robots: 3,
        horizon: 4,
        delta: 4,
        range: 10.0,
        speed: 6.0,
        view: VIEW,
        policy: Policy::Learned,
        comm: Comm::Star,
        removals: vec![],
        seed: 1,
    };
    let a = run_batch(&brain, [7, 7], &mm, &s, &device, false, None);
    let b = run_batch(loaded.brain().unwrap(), [7, 7], &mm, &s, &device, false, None);
    assert_eq!(a.final_beliefs, b.final_beliefs);
}

#[test]
fn corrupt_model_files_are_errors() {
    let device = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    assert!(load_model(dir.path(), &device).is_err()); // nothing there
    std::fs::write(dir.path().join("config.json"), "{ not json").unwrap();
    let e = load_model(dir.path(), &device).unwrap_err().to_string();
    assert!(e.contains("config.json"), "{e}");
    let cfg = BrainConfig::new(4, 1, 10, 4, [7, 7], FusionKind::Star)
        .with_hidden(32)
        .with_goal_hidden(8);
    std::fs::write(dir.path().join("config.json"), serde_json::to_string(&card(cfg)).unwrap()).unwrap();
    std::fs::write(dir.path().join("model.bpk"), b"garbage bytes, not a burnpack").unwrap();
    let e = load_model(dir.path(), &device).unwrap_err().to_string();
    assert!(e.contains("model.bpk"), "{e}");
}

fn small_training(out: &std::path::Path, epochs: usize) -> ModelCard {
    small_training_opts(out, epochs, false)
}

fn small_training_opts(out: &std::path::Path, epochs: usize, resume: bool) -> ModelCard {
    let opts = TrainOptions {
        dataset: DatasetSpec::Mnist,
        out: out.to_path_buf(),
        robots: 3,
        delta: 2,
        horizon: 6,
        obs: 4,
        encoder_size: 4,
        range: 10.0,
        speed: 6.0,
        goal_grid: [7, 7],
        fusion: FusionKind::Star,
        epochs,
        phase1_epochs: 2,
        batch: 32,
        lr: 3e-3,
        seed: 11,
        limit: Some(6500),
        validation: 500,
        resume,
        command: "test".into(),
    };
    train_team(&opts, &mut Quiet).unwrap()
}

#[test]
fn a_short_training_run_clearly_beats_chance_and_evaluation_is_deterministic() {
    let dir = tempfile::tempdir().unwrap();
    let card = small_training(dir.path(), 3);
    let val = card.training.validation_accuracy.unwrap();
    // 10 classes: chance is 10 %. 6,000 maps, 3 epochs, 3 robots, 6 glimpses of 4×4.
    assert!(val > 30.0, "validation accuracy {val:.1}% does not beat chance clearly");
    assert_eq!(card.training.epochs_done, 3);
    let csv = std::fs::read_to_string(dir.path().join("training.csv")).unwrap();
    assert_eq!(csv.lines().count(), 4, "{csv}");
    // Every star degree 0..=δ was met in phase 2.
    assert!(
        card.training.degree_histogram.iter().all(|&c| c > 0),
        "{:?}",
        card.training.degree_histogram
    );

    let device = Device::flex();
    let model = load_model(dir.path(), &device).unwrap();
    let ds = MnistDataset::open(&mapswarm::assets::assets_dir().join("mnist"), Split::Test).unwrap();
    let req = EvalRequest {
        experiment: Experiment::Accuracy,
        dataset: "mnist".into(),
        split: Split::Test,
        robots: vec![1, 3],
        horizon: 6,
        seeds: vec![0, 1],
        samples: Some(300),
        offset: 0,
        policy: Policy::Learned,
        delta: None,
        range: None,
        speed: None,
        removed: vec![],
        removal_step: None,
        target: 90.0,
    };
    let ctl = EvalControl {
        progress: &|_| {},
        cancel: &|| false,
    };
    let a = run_eval(&model, &[], None, &ds, &req, &ctl).unwrap();
    let b = run_eval(&model, &[], None, &ds, &req, &ctl).unwrap();
    assert_eq!(a.rows, b.rows, "same seeds, same numbers");
    assert_eq!(a.seeds, vec![0, 1]);
    assert!(a.rows.iter().all(|r| r.accuracy > 25.0), "{:?}", a.rows);
}

#[test]
fn resume_continues_from_the_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    small_training(dir.path(), 1);
    let card = small_training_opts(dir.path(), 2, true);
    assert_eq!(card.training.epochs_done, 2);
    let csv = std::fs::read_to_string(dir.path().join("training.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "one header and two epochs, the first not repeated:\n{csv}");
}

/// Gate pre-activations over the range the gates meet (and past it), with exact zeros.
fn gate_inputs(len: usize, seed: u64) -> Vec<f32> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..len)
        .map(|k| match k % 7 {
            0 => 0.0,
            1 => rng.gen_range(-30.0..30.0),
            _ => rng.gen_range(-4.0..4.0),
        })
        .collect()
}

/// The bit patterns of a tensor's values.
fn bits<const D: usize>(t: Tensor<D>) -> Vec<u32> {
    t.into_data().try_into_vec::<f32>().unwrap().iter().map(|v| v.to_bits()).collect()
}

#[test]
fn the_fused_lstm_gates_equal_the_tensor_ops_bit_for_bit() {
    let device = Device::flex();
    let (rows, k, hidden) = (37, 3, 16);
    let gates = gate_inputs(rows * 4 * hidden, 1);
    let c = gate_inputs(rows * hidden, 2);
    let g2 = Tensor::<2>::from_data(TensorData::new(gates, [rows, 4 * hidden]), &device);
    let c2 = Tensor::<2>::from_data(TensorData::new(c, [rows, hidden]), &device);
    let (h_ops, c_ops) = gate_ops(g2.clone(), c2.clone());
    let (h_fused, c_fused) = gate_fused(g2, c2.clone());
    assert_eq!(bits(h_ops), bits(h_fused));
    assert_eq!(bits(c_ops), bits(c_fused));

    let shared = gate_inputs(rows * k * 4 * hidden, 3);
    let g3 = Tensor::<3>::from_data(TensorData::new(shared, [rows, k, 4 * hidden]), &device);
    assert_eq!(bits(shared_gate_ops(g3.clone(), c2.clone())), bits(shared_gate_fused(g3, c2)));
}

/// Compares a vectorized activation with its scalar libm reference over every `step`-th
/// f32 bit pattern; returns the mismatching bit patterns.
fn mismatches(step: usize, fast: fn(&mut [f32]), reference: fn(f32) -> f32) -> Vec<u32> {
    let mut bad = Vec::new();
    let mut buf = Vec::with_capacity(1 << 16);
    let mut start = 0u64;
    while start < 1 << 32 {
        buf.clear();
        buf.extend(
            (0..1u64 << 16)
                .map(|k| start + k * step as u64)
                .filter(|b| *b < 1 << 32)
                .map(|b| f32::from_bits(b as u32)),
        );
        let want: Vec<f32> = buf.iter().map(|x| reference(*x)).collect();
        fast(&mut buf);
        for (k, (got, want)) in buf.iter().zip(&want).enumerate() {
            if got.to_bits() != want.to_bits() && !(got.is_nan() && want.is_nan()) {
                bad.push((start + k as u64 * step as u64) as u32);
            }
        }
        start += (1u64 << 16) * step as u64;
    }
    bad
}

fn check_activations(step: usize) {
    use mapswarm::brain::fastmath::{sigmoid_in_place, sigmoid_scalar, tanh_in_place};
    for (name, bad) in [
        ("tanh", mismatches(step, tanh_in_place, f32::tanh)),
        ("sigmoid", mismatches(step, sigmoid_in_place, sigmoid_scalar)),
    ] {
        assert!(bad.is_empty(), "{name}: {} mismatches, first at bits {:#x}", bad.len(), bad[0]);
    }
}

#[test]
fn the_vectorized_activations_equal_libm_on_a_sweep_of_all_floats() {
    check_activations(61);
}

/// All 2^32 inputs (a few minutes): `cargo test --release --test brain -- --ignored`.
#[test]
#[ignore]
fn the_vectorized_activations_equal_libm_on_every_float() {
    check_activations(1);
}
