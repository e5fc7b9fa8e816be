//! The brain: permutation-invariant fusion, save → load, learning beats chance, determinism.

mod common;

use burn::prelude::*;
use common::rollouts::{VIEW, host, mnist_test_maps, small_options, star_rollout, tiny_brain};
use mapswarm::brain::kernels::dense;
use mapswarm::brain::*;
use mapswarm::eval::{EvalControl, EvalRequest, run_eval};
use mapswarm::mission::{Comm, Exec, MissionMap, MissionSettings, Policy, run_batch};
use mapswarm::train::{Quiet, TrainOptions, train_team};
use mapswarm::world::*;

fn randn(rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    Tensor::random([rows, cols], burn::tensor::Distribution::Normal(0.0, 1.0), device)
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

/// At inference the star fusion projects each distinct neighbour once and gathers; on an
/// autodiff device (training) it projects every (robot, neighbour) pair. Same bits.
#[test]
fn projecting_each_neighbour_once_equals_projecting_every_pair() {
    use rand::{Rng, SeedableRng};
    let device = Device::flex();
    let mut brain = tiny_brain(&device, FusionKind::Star);
    for p in brain.stars.processors.iter_mut() {
        p.fuse = burn::nn::LinearConfig::new(32, 32).init(&device);
    }
    let rows = 40;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let groups: Vec<DegreeGroup> = (1..=4)
        .map(|degree| {
            let centres: Vec<i64> = (0..rows as i64).filter(|r| r % 4 == degree as i64 - 1).collect();
            let neighbours = centres
                .iter()
                .flat_map(|_| (0..degree).map(|_| rng.gen_range(0..rows as i64)).collect::<Vec<_>>())
                .collect();
            DegreeGroup {
                degree,
                rows: centres,
                neighbours,
            }
        })
        .collect();
    let m = randn(rows, 32, &device);
    let w = randn(rows, 32, &device);
    // inference (the host path) projects each distinct neighbour once; training every pair
    let host = HostBrain::new(&brain);
    let host_of = |t: &Tensor<2>| t.to_data().convert::<f32>().try_into_vec::<f32>().unwrap();
    let inference: Vec<u32> = host
        .fuse_star_rows(&host_of(&m), &host_of(&w), &groups, 0..rows, &mut Scratch::default())
        .iter()
        .map(|x| x.to_bits())
        .collect();
    let ad = device.autodiff();
    let trained = brain.stars.clone().fork(&ad);
    let on_ad = |t: &Tensor<2>| Tensor::<2>::from_data(t.to_data(), &ad);
    let training = bits(trained.fuse(on_ad(&m), on_ad(&w), &groups));
    assert_eq!(inference, training);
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

#[test]
fn complete_fusion_hears_every_neighbour_folded_onto_its_slots() {
    // Four neighbours on two slots: slot 1 sums H(m_1) + H(m_3), slot 2 H(m_2) + H(m_4), so
    // the update is the two halves' updates added (the fuse layer is linear, its bias once).
    let device = Device::flex();
    let mut brain = tiny_brain(&device, FusionKind::Complete);
    let c = brain.complete.as_mut().unwrap();
    c.slots = 2;
    c.fuse = burn::nn::LinearConfig::new(32 * 2, 32).init(&device);
    let m = randn(5, 32, &device);
    let w = randn(5, 32, &device);
    let update = |heard: &[i64]| {
        let own = host(m.clone().narrow(0, 0, 1));
        let fused = host(c.fuse_rows(m.clone(), w.clone(), heard, 0..1));
        fused.iter().zip(own).map(|(f, o)| f - o).collect::<Vec<f32>>()
    };
    let all = update(&[1, 2, 3, 4]);
    let (a, b) = (update(&[1, 2]), update(&[3, 4]));
    let bias = host(c.fuse.bias.as_ref().unwrap().val().reshape([1, 32]));
    for k in 0..32 {
        assert!(
            (all[k] - (a[k] + b[k] - bias[k])).abs() < 1e-4,
            "slot sums at {k}: {} vs {}",
            all[k],
            a[k] + b[k] - bias[k]
        );
    }
    assert!(all.iter().zip(&a).any(|(x, y)| (x - y).abs() > 1e-3), "the second fold is heard");
    // An empty entry of a fold adds nothing.
    assert_eq!(update(&[1, 2, -1, -1]), a);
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
        links: Default::default(),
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
    let a = run_batch(Exec::infer(&HostBrain::new(&brain)), [7, 7], &mm, &s, &device, None);
    let b = run_batch(Exec::infer(loaded.host().unwrap()), [7, 7], &mm, &s, &device, None);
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
    train_team(&small_options(out, epochs, resume), &mut Quiet).unwrap()
}

#[test]
fn a_short_training_run_clearly_beats_chance_and_evaluation_is_deterministic() {
    let dir = tempfile::tempdir().unwrap();
    let card = small_training(dir.path(), 3);
    let val = card.training.validation_accuracy.unwrap();
    // 10 classes: chance is 10 %. 6,000 maps, 3 epochs, 3 robots, 6 glimpses of 4×4.
    assert!(val > 30.0, "validation accuracy {val:.1}% does not beat chance clearly");
    assert_eq!(card.training.epochs_done, 3);
    assert_eq!(card.training.shards, 2, "config.json records the shard count");
    let shipped = read_card(&mapswarm::assets::models_dir().join("mnist-star4")).unwrap();
    assert_eq!(shipped.training.shards, 1, "a model from before --shards reads as one shard");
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
        samples: Some(300),
        ..EvalRequest::accuracy("mnist", Split::Test, vec![1, 3], 6, vec![0, 1])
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
    let first = small_training(dir.path(), 1);
    let card = small_training_opts(dir.path(), 2, true);
    assert_eq!(card.training.epochs_done, 2);
    let here = vec![mapswarm::machine::describe()];
    assert_eq!(first.training.machines, here, "the card names the machine it trained on");
    assert_eq!(card.training.machines, here, "a run resumed on the same machine names it once");
    let csv = std::fs::read_to_string(dir.path().join("training.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "one header and two epochs, the first not repeated:\n{csv}");
}

/// Validation accuracy of each epoch in a run folder's training.csv.
fn validation_curve(dir: &std::path::Path) -> Vec<f64> {
    let csv = std::fs::read_to_string(dir.join("training.csv")).unwrap();
    csv.lines().skip(1).map(|l| l.split(',').nth(4).unwrap().parse().unwrap()).collect()
}

#[test]
fn keep_best_leaves_the_best_epoch_in_the_folder_and_the_last_in_the_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let run = |epochs: usize, lr: f64, resume: bool| {
        let mut opts = small_options(dir.path(), epochs, resume);
        opts.settings.training = opts.settings.training.clone().with_keep(KeptEpoch::Best).with_lr(lr);
        train_team(&opts, &mut Quiet).unwrap()
    };
    // Epochs 1–2 are phase 1, scored with communication off: epoch 3 is kept whatever they scored.
    let good = run(3, 3e-3, false);
    assert_eq!(good.training.kept_epoch, Some(3));
    let weights = std::fs::read(dir.path().join("model.bpk")).unwrap();
    // A rate that wrecks the weights makes a worse epoch 4, which must not replace epoch 3.
    let card = run(4, 0.5, true);
    let curve = validation_curve(dir.path());
    assert!(curve[3] < curve[2] || curve[3].is_nan(), "epoch 4 should have got worse: {curve:?}");
    assert_eq!(card.training.epochs_done, 4);
    assert_eq!(card.training.kept_epoch, Some(3), "{curve:?}");
    assert_eq!(card.training.validation_accuracy, good.training.validation_accuracy);
    assert_eq!(
        read_card(dir.path()).unwrap().training.kept_epoch,
        Some(3),
        "config.json says which epoch it holds"
    );
    assert!(
        std::fs::read(dir.path().join("model.bpk")).unwrap() == weights,
        "model.bpk was replaced by a worse epoch"
    );
    let checkpoint = read_card(&dir.path().join("checkpoint")).unwrap().training;
    assert_eq!(checkpoint.epochs_done, 4, "the checkpoint resumes from the last epoch");
    assert!((checkpoint.validation_accuracy.unwrap() - curve[3]).abs() < 1e-3);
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

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

fn bits_of(v: &[f32]) -> Vec<u32> {
    v.iter().map(|v| v.to_bits()).collect()
}

/// The bit patterns of a tensor's values.
fn bits<const D: usize>(t: Tensor<D>) -> Vec<u32> {
    bits_of(&values(t))
}

/// The LSTM cell written with burn's tensor ops, its activations given: the reference
/// the gate ops must equal.
fn cell_with(
    gates: Tensor<2>,
    c: Tensor<2>,
    sigmoid: fn(Tensor<2>) -> Tensor<2>,
    tanh: fn(Tensor<2>) -> Tensor<2>,
) -> (Tensor<2>, Tensor<2>) {
    let [i, f, g, o]: [Tensor<2>; 4] = gates.chunk(4, 1).try_into().unwrap();
    let c = sigmoid(f) * c + sigmoid(i) * tanh(g);
    (sigmoid(o) * tanh(c.clone()), c)
}

fn shared_cell_with(gates: Tensor<3>, c: Tensor<2>, sigmoid: fn(Tensor<3>) -> Tensor<3>, tanh: fn(Tensor<3>) -> Tensor<3>) -> Tensor<3> {
    let [i, f, g, o]: [Tensor<3>; 4] = gates.chunk(4, 2).try_into().unwrap();
    let c = sigmoid(f) * c.unsqueeze_dim::<3>(1) + sigmoid(i) * tanh(g);
    sigmoid(o) * tanh(c)
}

/// A function applied element by element on the host (no gradient).
fn each<const D: usize>(t: Tensor<D>, f: fn(f32) -> f32) -> Tensor<D> {
    let (device, shape) = (t.device(), t.dims());
    let v: Vec<f32> = t.into_data().try_into_vec::<f32>().unwrap().into_iter().map(f).collect();
    Tensor::from_data(TensorData::new(v, shape), &device)
}

/// The cell with fastmath's scalar activations, one element at a time.
fn lane_cell(gates: Tensor<2>, c: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
    use mapswarm::brain::kernels::fastmath::{sigmoid_lane, tanh_lane};
    cell_with(gates, c, |t| each(t, sigmoid_lane), |t| each(t, tanh_lane))
}

fn lane_shared_cell(gates: Tensor<3>, c: Tensor<2>) -> Tensor<3> {
    use mapswarm::brain::kernels::fastmath::{sigmoid_lane, tanh_lane};
    shared_cell_with(gates, c, |t| each(t, sigmoid_lane), |t| each(t, tanh_lane))
}

/// The cell with burn's own activations (libm's through burn-flex) and their gradients.
fn burn_cell(gates: Tensor<2>, c: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
    use burn::tensor::activation::{sigmoid, tanh};
    cell_with(gates, c, sigmoid, tanh)
}

fn burn_shared_cell(gates: Tensor<3>, c: Tensor<2>) -> Tensor<3> {
    use burn::tensor::activation::{sigmoid, tanh};
    shared_cell_with(gates, c, sigmoid, tanh)
}

fn tensor<const D: usize>(values: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

#[test]
fn the_lstm_gate_ops_equal_the_cell_with_the_scalar_activations_bit_for_bit() {
    let device = Device::flex();
    let (rows, k, hidden) = (37, 3, 16);
    let g2 = tensor(gate_inputs(rows * 4 * hidden, 1), [rows, 4 * hidden], &device);
    let c2 = tensor(gate_inputs(rows * hidden, 2), [rows, hidden], &device);
    let (h_ref, c_ref) = lane_cell(g2.clone(), c2.clone());
    let (h_ops, c_ops) = gate_ops(g2, c2.clone());
    assert_eq!(bits(h_ref), bits(h_ops));
    assert_eq!(bits(c_ref), bits(c_ops));

    let g3 = tensor(gate_inputs(rows * k * 4 * hidden, 3), [rows, k, 4 * hidden], &device);
    let reference = bits(lane_shared_cell(g3.clone(), c2.clone()));
    assert_eq!(reference, bits(shared_gate_ops(g3, c2)));
}

/// Within `tol·(1 + |reference|)` of the reference, element by element.
fn close(a: &[Vec<f32>], reference: &[Vec<f32>], names: &[&str], tol: f32) {
    for ((x, y), name) in a.iter().zip(reference).zip(names) {
        assert_eq!(x.len(), y.len(), "{name}: lengths");
        let off = |(p, q): (&f32, &f32)| (p - q).abs() > tol * (1.0 + q.abs());
        if let Some(k) = x.iter().zip(y).position(off) {
            let n = x.iter().zip(y).filter(|&pq| off(pq)).count();
            panic!("{name}: {n} of {} differ, first at {k}: {} vs {}", x.len(), x[k], y[k]);
        }
    }
}

/// Training's gates (the `activations` backend extension: the vectorized activations, their
/// backward from the saved output) give the values of the cell with the scalar activations
/// to the bit, and burn's own ops' values and gradients up to the activations' error.
#[test]
fn the_training_gates_have_the_lane_values_and_burns_gradients_up_to_the_activations_error() {
    let device = Device::flex().autodiff();
    let (rows, k, hidden) = (29, 3, 16);
    let leaf = |v: Vec<f32>, shape: [usize; 2]| tensor(v, shape, &device).require_grad();
    let weights = |len: usize, seed: u64| gate_inputs(len, seed).into_iter().map(|v| v * 0.1).collect::<Vec<f32>>();

    // one state per row: loss = Σ h·a + Σ c'·b
    let run2 = |cell: fn(Tensor<2>, Tensor<2>) -> (Tensor<2>, Tensor<2>)| {
        let gates = leaf(gate_inputs(rows * 4 * hidden, 4), [rows, 4 * hidden]);
        let c = leaf(gate_inputs(rows * hidden, 5), [rows, hidden]);
        let (h, c_new) = cell(gates.clone(), c.clone());
        let a = tensor(weights(rows * hidden, 6), [rows, hidden], &device);
        let b = tensor(weights(rows * hidden, 7), [rows, hidden], &device);
        let loss = (h.clone() * a).sum() + (c_new.clone() * b).sum();
        let grads = loss.backward();
        [
            values(h),
            values(c_new),
            values(gates.grad(&grads).expect("gates grad")),
            values(c.grad(&grads).expect("c grad")),
        ]
    };
    let ours = run2(gate_ops);
    close(&ours, &run2(burn_cell), &["h'", "c'", "∂gates", "∂c"], 2e-6);
    let (g, c) = (gate_inputs(rows * 4 * hidden, 4), gate_inputs(rows * hidden, 5));
    let lanes = lane_cell(
        tensor(g, [rows, 4 * hidden], &Device::flex()),
        tensor(c, [rows, hidden], &Device::flex()),
    );
    assert_eq!([bits_of(&ours[0]), bits_of(&ours[1])], [bits(lanes.0), bits(lanes.1)], "h', c'");

    // k rows sharing a state: loss = Σ h·a
    let run3 = |cell: fn(Tensor<3>, Tensor<2>) -> Tensor<3>| {
        let gates = tensor(gate_inputs(rows * k * 4 * hidden, 8), [rows, k, 4 * hidden], &device).require_grad();
        let c = leaf(gate_inputs(rows * hidden, 9), [rows, hidden]);
        let h = cell(gates.clone(), c.clone());
        let a = tensor(weights(rows * k * hidden, 10), [rows, k, hidden], &device);
        let grads = (h.clone() * a).sum().backward();
        [
            values(h),
            values(gates.grad(&grads).expect("gates grad")),
            values(c.grad(&grads).expect("c grad")),
        ]
    };
    close(&run3(shared_gate_ops), &run3(burn_shared_cell), &["h'", "∂gates", "∂c"], 2e-6);
}

/// Complete-⟨N⟩'s pair op (`brain::kernels::pairs`: a tile of pairs gathered, activated
/// and updated in cache, the backward recomputing them) gives the values of the op chain
/// it replaced to the bit — the gathered projections plus the broadcast recurrent product,
/// the gate ops, the mask — and that chain's gradients of the projections, the recurrent
/// product and the state up to rounding; with empty slots and a row heard twice.
#[test]
fn the_complete_pair_op_has_the_op_chains_bits_and_its_gradients() {
    use mapswarm::brain::kernels::activations::lstm_pair_cells;
    use mapswarm::brain::kernels::pairs::Pairs;
    let device = Device::flex().autodiff();
    let (rows, per_row, distinct, hidden) = (37, 5, 11, 16);
    let slot: Vec<usize> = (0..rows * per_row).map(|j| (j * 7 + j / 3) % distinct).collect();
    let heard: Vec<bool> = (0..rows * per_row).map(|j| j % 4 != 3).collect();
    let leaf = |v: Vec<f32>, shape: [usize; 2]| tensor(v, shape, &device).require_grad();
    let run = |fused: bool| {
        let proj = leaf(gate_inputs(distinct * 4 * hidden, 11), [distinct, 4 * hidden]);
        let rec = leaf(gate_inputs(rows * 4 * hidden, 12), [rows, 4 * hidden]);
        let c = leaf(gate_inputs(rows * hidden, 13), [rows, hidden]);
        let h = if fused {
            lstm_pair_cells(
                proj.clone(),
                rec.clone(),
                c.clone(),
                Pairs::new(slot.clone(), heard.clone(), per_row),
            )
        } else {
            let index: Vec<i64> = slot.iter().map(|&s| s as i64).collect();
            let index = Tensor::<1, Int>::from_data(TensorData::new(index, [rows * per_row]), &device);
            let x = proj.clone().select(0, index).reshape([rows, per_row, 4 * hidden]);
            let gates = x + rec.clone().unsqueeze_dim::<3>(1);
            let mask: Vec<f32> = heard.iter().map(|&h| if h { 1.0 } else { 0.0 }).collect();
            let mask = tensor(mask, [rows, per_row, 1], &device);
            (shared_gate_ops(gates, c.clone()) * mask).reshape([rows, per_row * hidden])
        };
        let a = tensor(gate_inputs(rows * per_row * hidden, 14), [rows, per_row * hidden], &device);
        let grads = (h.clone() * a).sum().backward();
        [
            values(h),
            values(proj.grad(&grads).expect("proj grad")),
            values(rec.grad(&grads).expect("rec grad")),
            values(c.grad(&grads).expect("c grad")),
        ]
    };
    let (fused, chain) = (run(true), run(false));
    assert_eq!(bits_of(&fused[0]), bits_of(&chain[0]), "h'");
    assert!(
        fused[0].iter().filter(|&&x| x == 0.0).count() >= rows * per_row / 4 * hidden,
        "empty slots are zero"
    );
    close(&fused[1..], &chain[1..], &["∂proj", "∂rec", "∂c"], 2e-6);
}

/// Training's linear layers (`brain::kernels::dense`: one gemm call into a buffer that becomes the
/// tensor, the bias added in place) give burn's `Linear::forward` to the bit, and its
/// gradients of x, W and b up to rounding: with and without bias, on a 3-D input, on a
/// strided one (a column range, as the heads read m̂) and on a product of the memory
/// cell's size.
#[test]
fn the_dense_layers_give_burns_linear_bits_and_its_gradients() {
    use burn::nn::{Linear, LinearConfig};
    let device = Device::flex().autodiff();
    let check = |layer: &Linear, x: Tensor<2>, name: &str| {
        let run = |forward: &dyn Fn(Tensor<2>) -> Tensor<2>| {
            let x = x.clone().detach().require_grad();
            let y = forward(x.clone());
            let a = tensor(gate_inputs(y.shape().num_elements(), 11), y.dims(), &device);
            let grads = (y.clone() * a).sum().backward();
            let mut out = vec![values(y), values(x.grad(&grads).expect("x grad"))];
            out.push(values(layer.weight.grad(&grads).expect("W grad")));
            if let Some(b) = &layer.bias {
                out.push(values(b.grad(&grads).expect("b grad")));
            }
            out
        };
        let ours = run(&|x| dense::linear(layer, x));
        let burns = run(&|x| layer.forward(x));
        assert_eq!(bits_of(&ours[0]), bits_of(&burns[0]), "{name}: y");
        close(&ours[1..], &burns[1..], &["∂x", "∂W", "∂b"], 1e-5);
    };
    let x = |rows: usize, cols: usize, seed: u64| tensor(gate_inputs(rows * cols, seed), [rows, cols], &device);
    let biased = LinearConfig::new(37, 23).init(&device);
    let unbiased = LinearConfig::new(37, 23).with_bias(false).init(&device);
    check(&biased, x(29, 37, 1), "biased");
    check(&unbiased, x(29, 37, 2), "unbiased");
    check(&biased, x(29, 50, 3).narrow(1, 13, 37), "strided input");
    check(
        &LinearConfig::new(128, 512).init(&device),
        x(300, 128, 4),
        "a memory-cell-sized product",
    );
    // a 3-D input: every leading axis is a row
    let layer3 = LinearConfig::new(37, 23).init(&device);
    let x3 = tensor(gate_inputs(5 * 7 * 37, 5), [5, 7, 37], &device);
    let y3 = |forward: &dyn Fn(Tensor<3>) -> Tensor<3>| {
        let x = x3.clone().require_grad();
        let y = forward(x.clone());
        let grads = y.clone().sum().backward();
        vec![
            values(y),
            values(x.grad(&grads).expect("x grad")),
            values(layer3.weight.grad(&grads).expect("W grad")),
        ]
    };
    let (ours, burns) = (y3(&|x| dense::linear(&layer3, x)), y3(&|x| layer3.forward(x)));
    assert_eq!(bits_of(&ours[0]), bits_of(&burns[0]), "3-D: y");
    close(&ours[1..], &burns[1..], &["∂x", "∂W"], 1e-5);
}

/// Every `step`-th f32 bit pattern, in buffers of 2^16.
fn sweep(step: usize, mut each_buffer: impl FnMut(&[f32])) {
    let mut start = 0u64;
    while start < 1 << 32 {
        let buf: Vec<f32> = (0..1u64 << 16)
            .map(|k| start + k * step as u64)
            .filter(|b| *b < 1 << 32)
            .map(|b| f32::from_bits(b as u32))
            .collect();
        each_buffer(&buf);
        start += (1u64 << 16) * step as u64;
    }
}

/// The inputs on which a vectorized function's bits differ from its scalar reference's.
fn mismatches(step: usize, fast: fn(&mut [f32]), reference: fn(f32) -> f32) -> Vec<u32> {
    let mut bad = Vec::new();
    sweep(step, |xs| {
        let mut got = xs.to_vec();
        fast(&mut got);
        for (x, got) in xs.iter().zip(got) {
            let want = reference(*x);
            if got.to_bits() != want.to_bits() && !(got.is_nan() && want.is_nan()) {
                bad.push(x.to_bits());
            }
        }
    });
    bad
}

/// The largest distance from the true function (in f64) over the finite inputs, and where.
fn worst_error(step: usize, f: fn(f32) -> f32, truth: fn(f64) -> f64) -> (f64, f32) {
    let mut worst = (0.0, 0.0);
    sweep(step, |xs| {
        for x in xs.iter().filter(|x| x.is_finite()) {
            let err = (f(*x) as f64 - truth(*x as f64)).abs();
            if err > worst.0 || err.is_nan() {
                worst = (err, *x);
            }
        }
    });
    worst
}

/// tanh and sigmoid: the vectorized kernels give their scalar lane functions' bits (here
/// compiled for the baseline CPU: `mul_add` through libm) and stay within the bounds
/// fastmath states; `exp` gives libm's bits.
fn check_activations(step: usize) {
    use mapswarm::brain::kernels::fastmath::{exp_in_place, sigmoid_in_place, sigmoid_lane, tanh_in_place, tanh_lane};
    for (name, bad) in [
        ("tanh", mismatches(step, tanh_in_place, tanh_lane)),
        ("sigmoid", mismatches(step, sigmoid_in_place, sigmoid_lane)),
        ("exp", mismatches(step, exp_in_place, f32::exp)),
    ] {
        assert!(bad.is_empty(), "{name}: {} mismatches, first at bits {:#x}", bad.len(), bad[0]);
    }
    for (name, f, truth, bound) in [
        ("tanh", tanh_lane as fn(f32) -> f32, f64::tanh as fn(f64) -> f64, 3.3e-7),
        ("sigmoid", sigmoid_lane, |x| 1.0 / (1.0 + (-x).exp()), 9e-8),
    ] {
        let (err, at) = worst_error(step, f, truth);
        assert!(err <= bound, "{name}: {err:e} from the true value at {at}");
    }
    for (x, tanh, sigmoid) in [(f32::INFINITY, 1.0, 1.0), (f32::NEG_INFINITY, -1.0, 0.0), (0.0, 0.0, 0.5)] {
        assert_eq!(tanh_lane(x), tanh, "tanh({x})");
        assert!((sigmoid_lane(x) - sigmoid).abs() < 1e-38, "sigmoid({x})");
    }
    assert!(tanh_lane(f32::NAN).is_nan() && sigmoid_lane(f32::NAN).is_nan());
}

#[test]
fn the_vectorized_activations_equal_their_lanes_and_stay_within_their_bounds_on_a_sweep() {
    check_activations(61);
}

/// All 2^32 inputs (a few minutes): `cargo test --release --test brain -- --ignored`.
#[test]
#[ignore]
fn the_vectorized_activations_equal_their_lanes_and_stay_within_their_bounds_on_every_float() {
    check_activations(1);
}

/// Regression: the gate kernel once reached the vectorized sigmoid and tanh as function
/// values, which compiled them for the baseline CPU, every `mul_add` a libm call — the
/// same bits, 3× slower evaluations. Its cost must stay that of the separate kernels it is
/// made of (with that bug it was 14× theirs; the bound is 2×, the best of 15 interleaved rounds each).
#[test]
fn the_gate_activations_cost_what_the_separate_sigmoid_and_tanh_kernels_cost() {
    use mapswarm::brain::kernels::fastmath::{activate_lstm_gates, sigmoid_in_place, tanh_in_place};
    let hidden = 128;
    let gates: Vec<f32> = (0..4 * hidden * 512).map(|i| ((i * 7919) % 2001) as f32 / 250.0 - 4.0).collect();
    let time = |f: &dyn Fn(&mut [f32])| {
        let mut v = gates.clone();
        let t = std::time::Instant::now();
        f(&mut v);
        std::hint::black_box(&v);
        t.elapsed()
    };
    let together = |v: &mut [f32]| activate_lstm_gates(v, hidden);
    let separate = |v: &mut [f32]| {
        for row in v.chunks_exact_mut(4 * hidden) {
            let (ifg, o) = row.split_at_mut(3 * hidden);
            let (i_f, g) = ifg.split_at_mut(2 * hidden);
            sigmoid_in_place(i_f);
            tanh_in_place(g);
            sigmoid_in_place(o);
        }
    };
    // rounds interleaved, so that a busy moment of the machine slows both sides alike
    let rounds: Vec<_> = (0..15).map(|_| (time(&together), time(&separate))).collect();
    let together = rounds.iter().map(|r| r.0).min().unwrap();
    let separate = rounds.iter().map(|r| r.1).min().unwrap();
    assert!(together <= 2 * separate, "gate kernel {together:?}, its parts {separate:?}");
}

/// The state update runs a tile of 32 gate rows at a time, and with degree 3 a tile can
/// start inside a group of rows sharing a state (rows 30, 31 and 32 share state 10): each
/// row must still read its own state, whatever tile it is in.
#[test]
fn a_tile_that_starts_inside_a_shared_state_reads_that_state() {
    use mapswarm::brain::kernels::fastmath::{lstm_state_rows, tanh_lane};
    let (hidden, k, rows): (usize, usize, usize) = (16, 3, 66);
    let act: Vec<f32> = (0..rows * 4 * hidden).map(|i| ((i * 7919) % 1999) as f32 / 1999.0).collect();
    let c: Vec<f32> = (0..rows.div_ceil(k) * hidden)
        .map(|i| ((i * 104_729) % 997) as f32 / 250.0 - 2.0)
        .collect();
    // the reference, written out plainly: row j from its quarters and state row j / k
    let (mut want_h, mut want_c) = (vec![0.0f32; rows * hidden], vec![0.0f32; rows * hidden]);
    for j in 0..rows {
        let a = &act[j * 4 * hidden..];
        for q in 0..hidden {
            let (si, sf, tg, so) = (a[q], a[hidden + q], a[2 * hidden + q], a[3 * hidden + q]);
            let c_new = sf * c[(j / k) * hidden + q] + si * tg;
            want_c[j * hidden + q] = c_new;
            want_h[j * hidden + q] = tanh_lane(c_new) * so;
        }
    }
    let (mut h, mut c_new) = (vec![f32::NAN; rows * hidden], vec![f32::NAN; rows * hidden]);
    for first in (0..rows).step_by(32) {
        let end = (first + 32).min(rows);
        let (h, c_new) = (&mut h[first * hidden..end * hidden], &mut c_new[first * hidden..end * hidden]);
        lstm_state_rows(&act[first * 4 * hidden..end * 4 * hidden], &c, k, first, hidden, h, c_new);
    }
    assert_eq!(bits_of(&h), bits_of(&want_h), "h'");
    assert_eq!(bits_of(&c_new), bits_of(&want_c), "c'");
    let mut h_only = vec![f32::NAN; rows * hidden];
    lstm_state_rows(&act, &c, k, 0, hidden, &mut h_only, &mut []);
    assert_eq!(bits_of(&h_only), bits_of(&want_h), "h' without c'");
}

/// `train --shards 2` computes a batch's gradient in two halves on two threads: the same
/// gradient as one shard up to float rounding (the loss is the same function of the batch),
/// and exactly the same on every run.
#[test]
fn gradients_in_two_shards_equal_one_shard_up_to_rounding_and_repeat_exactly() {
    use mapswarm::train::batch_gradients;
    let ad = Device::flex().autodiff();
    let brain = tiny_brain(&ad, FusionKind::Star);
    let samples = mnist_test_maps(12);
    let maps = MissionMap::keyed_by_index(&samples);
    let s = star_rollout(5);
    // batch_gradients reads the goal grid and the shard count of the options
    let opts = |shards| TrainOptions {
        shards,
        ..small_options(&std::env::temp_dir(), 1, false)
    };
    let grad = |shards| {
        let g = batch_gradients(&brain, &opts(shards), &maps, &s, &ad);
        let of = |p: &burn::module::Param<Tensor<2>>| host(g.grads.get::<2>(p.id).expect("a gradient"));
        (
            of(&brain.memory.input.weight),
            of(&brain.stars.processors[1].fuse.weight),
            of(&brain.g2.fc1.weight),
            g.loss,
        )
    };
    let (one, two, again) = (grad(1), grad(2), grad(2));
    assert_eq!(two, again, "two shards, twice: the same bits");
    assert!((one.3 - two.3).abs() < 1e-5, "loss {} vs {}", one.3, two.3);
    for (name, a, b) in [("F", &one.0, &two.0), ("H̄_2", &one.1, &two.1), ("G2", &one.2, &two.2)] {
        let scale = a.iter().fold(0f32, |m, v| m.max(v.abs()));
        assert!(scale > 0.0, "{name}: a gradient flows");
        let worst = a.iter().zip(b.iter()).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(worst <= 1e-4 * scale, "{name}: one shard vs two differ by {worst} (scale {scale})");
    }
}

#[test]
fn a_run_stops_at_its_validation_target_or_its_time_limit_and_epochs_draw_epoch_maps() {
    // Short epochs of 64 maps (2 batches): a target already met after epoch 1 stops the run
    // there; so does a time limit of zero; without either, the run goes on to its last epoch.
    let run = |stop_at_validation: Option<f64>, time_limit_s: Option<f64>| {
        let dir = tempfile::tempdir().unwrap();
        let mut opts = small_options(dir.path(), 4, false);
        opts.settings.training = opts.settings.training.with_epoch_maps(Some(64)).with_phase1_epochs(1);
        opts.stop_at_validation = stop_at_validation;
        opts.time_limit_s = time_limit_s;
        let mut batches = BatchesPerEpoch(0);
        let card = train_team(&opts, &mut batches).unwrap();
        assert_eq!(batches.0, 2, "an epoch of 64 maps is 2 batches of 32, of the 6,000 maps");
        let csv = std::fs::read_to_string(dir.path().join("training.csv")).unwrap();
        (card, csv.lines().count() - 1)
    };
    let (card, epochs) = run(Some(0.0), None);
    assert_eq!((card.training.epochs_done, epochs), (1, 1));
    assert_eq!(
        card.training.settings.as_ref().unwrap().epoch_maps,
        Some(64),
        "config.json records it"
    );
    let (_, epochs) = run(None, Some(0.0));
    assert_eq!(epochs, 1);
    let (card, epochs) = run(Some(101.0), Some(3600.0));
    assert_eq!((card.training.epochs_done, epochs), (4, 4));
}

/// The batches of an epoch, as the trainer reports them.
struct BatchesPerEpoch(usize);

impl mapswarm::train::TrainProgress for BatchesPerEpoch {
    fn batch(&mut self, _epoch: usize, _done: usize, total: usize, _loss: f64, _accuracy: f64) {
        self.0 = total;
    }
}

#[test]
fn a_report_summed_from_shards_equals_the_one_process_report() {
    use mapswarm::eval::{EvalModels, EvalTallies, Experiment, add_shard, assemble_report, eval_shards, plan_eval, run_shard};
    let device = Device::flex();
    let models_dir = mapswarm::assets::models_dir();
    let model = load_model(&models_dir.join("mnist-star4"), &device).unwrap();
    let central = load_model(&models_dir.join("mnist-central"), &device).unwrap();
    let ds = MnistDataset::open(&mapswarm::assets::assets_dir().join("mnist"), Split::Test).unwrap();
    let req = EvalRequest {
        samples: Some(130),
        offset: 17,
        ..EvalRequest::accuracy("mnist", Split::Test, vec![1, 6], 5, vec![3, 4])
    };
    let ctl = EvalControl {
        progress: &|_| {},
        cancel: &|| false,
    };
    let whole = run_eval(&model, &[], Some(&central), &ds, &req, &ctl).unwrap();

    let models = EvalModels {
        model: &model,
        compare: &[],
        central: Some(&central),
    };
    let plan = plan_eval(models, ds.len(), &req).unwrap();
    // 130 maps in shards of 40: 40 + 40 + 40 + 10, for 2 rows × 2 seeds, and the CNN's.
    let shards = eval_shards(&plan, &req, true, 40);
    assert_eq!(shards.len(), 2 * 2 * 4 + 4);
    let mut tallies = EvalTallies::default();
    // Shards in reverse order, each on one thread: the order and the split do not matter.
    for shard in shards.iter().rev() {
        let result = run_shard(models, &ds, &req, &plan, shard, &ctl, 1).unwrap();
        add_shard(&mut tallies, shard, &result).unwrap();
    }
    let merged = assemble_report(models, ds.map_size(), &req, &plan, &tallies, 1.0).unwrap();
    assert_eq!(merged.experiment, Experiment::Accuracy);
    assert_eq!(merged.rows, whole.rows, "rows bit for bit");
    assert_eq!(merged.centralized, whole.centralized);
    assert_eq!(merged.robot_steps, whole.robot_steps);
    assert_eq!(merged.samples, 130);
    // A shard missing: the report says so instead of counting fewer maps.
    let mut short = tallies.clone();
    short.team.remove(&(1, 0));
    assert!(assemble_report(models, ds.map_size(), &req, &plan, &short, 1.0).is_err());
}

/// campus-central was saved before the central CNN's hidden width and dropout were
/// settings; its card lacked them, so the server skipped it at start and did not serve it.
#[test]
fn every_shipped_model_loads_including_a_central_one_saved_before_hidden_and_dropout() {
    let device = Device::flex();
    let dir = mapswarm::assets::models_dir();
    let mut loaded = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.join("config.json").is_file() {
            load_model(&path, &device).unwrap_or_else(|e| panic!("{e}"));
            loaded += 1;
        }
    }
    assert_eq!(loaded, 12, "every model folder in assets/models");
    let campus = load_model(&dir.join("campus-central"), &device).unwrap();
    let central = campus.card.central.as_ref().unwrap();
    assert_eq!((central.hidden, central.dropout), (128, 0.0));
}

/// Host buffers of `len` values uniform in [lo, hi), seeded.
fn uniform(len: usize, lo: f32, hi: f32, seed: u64) -> Vec<f32> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..len).map(|_| rng.gen_range(lo..hi)).collect()
}

fn host_bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn host_of<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap()
}

/// Every team model `assets/models` ships (MLP and conv encoders, star, Complete-⟨N⟩,
/// gnn-mean and attention).
const SHIPPED_TEAM_MODELS: [&str; 6] = [
    "mnist-star4",
    "mnist-complete5",
    "campus-star4",
    "campus-complete5",
    "mnist-gnn-mean",
    "mnist-attention",
];

/// `rows` random observations for a model: its views and positions as tensors, and the
/// same as the host rows `[view pixels; position]` the mission loop writes. Seeds `seed`
/// (views) and `seed + 1` (positions).
struct Observations {
    views: Tensor<4>,
    positions: Tensor<2>,
    host_rows: Vec<f32>,
    shape: [usize; 3],
}

fn observations(model: &LoadedModel, rows: usize, seed: u64, device: &Device) -> Observations {
    let cfg = model.card.brain.as_ref().unwrap();
    let e = model.card.team.view.encoder_size;
    let patch = cfg.channels * e * e;
    let views = uniform(rows * patch, 0.0, 1.0, seed);
    let locs = uniform(rows * 2, -1.0, 1.0, seed + 1);
    let host_rows = (0..rows)
        .flat_map(|r| {
            views[r * patch..(r + 1) * patch]
                .iter()
                .chain(&locs[r * 2..r * 2 + 2])
                .copied()
                .collect::<Vec<_>>()
        })
        .collect();
    Observations {
        views: Tensor::from_data(TensorData::new(views, [rows, cfg.channels, e, e]), device),
        positions: Tensor::from_data(TensorData::new(locs, [rows, 2]), device),
        host_rows,
        shape: [cfg.channels, e, e],
    }
}

/// A mission's first step starts from the zero memory and skips the recurrent product
/// (`0·W_h`); that must change no bit of (m, w) against multiplying the zeros out, on the
/// burn modules (training) and the host path (inference), for every shipped team model.
#[test]
fn a_first_step_without_the_recurrent_product_gives_the_zero_states_bits() {
    let device = Device::flex();
    let rows = 23;
    for name in SHIPPED_TEAM_MODELS {
        let model = load_model(&mapswarm::assets::models_dir().join(name), &device).unwrap();
        let (brain, host) = (model.brain().unwrap(), model.host().unwrap());
        let hidden = brain.hidden;
        let o = observations(&model, rows, 5, &device);
        let zeros = vec![0.0f32; rows * hidden];
        let zero_t = || Tensor::<2>::zeros([rows, hidden], &device);
        let (m_zero, w_zero) = brain.observe(o.views.clone(), o.positions.clone(), Some((zero_t(), zero_t())));
        let (m_first, w_first) = brain.observe(o.views, o.positions, None);
        let bits = |t: &Tensor<2>| host_bits(&host_of(t.clone()));
        assert_eq!(bits(&m_first), bits(&m_zero), "{name}: burn, m");
        assert_eq!(bits(&w_first), bits(&w_zero), "{name}: burn, w");
        let (m_host_zero, w_host_zero) = host.observe(&o.host_rows, o.shape, rows, Some((&zeros, &zeros)), &mut Scratch::default());
        let (m_host, w_host) = host.observe(&o.host_rows, o.shape, rows, None, &mut Scratch::default());
        assert_eq!(host_bits(&m_host), host_bits(&m_host_zero), "{name}: host, m");
        assert_eq!(host_bits(&w_host), host_bits(&w_host_zero), "{name}: host, w");
        assert_eq!(host_bits(&m_host), bits(&m_first), "{name}: host against burn, m");
    }
}

/// The inference path (`HostBrain`, plain buffers and gemm) must compute what the burn
/// modules compute, to the bit, for every shipped team model — MLP and conv encoders, star
/// and Complete-⟨N⟩ fusion, folded slots, empty slots, a part of the rows — so that speeding
/// it up never moves a result.
#[test]
fn the_host_brain_computes_the_burn_modules_bits_for_every_shipped_team_model() {
    let device = Device::flex();
    let rows = 37;
    for name in SHIPPED_TEAM_MODELS {
        let model = load_model(&mapswarm::assets::models_dir().join(name), &device).unwrap();
        let (brain, host) = (model.brain().unwrap(), model.host().unwrap());
        let hidden = brain.hidden;
        let o = observations(&model, rows, 1, &device);
        let (m0, w0) = (uniform(rows * hidden, -1.0, 1.0, 3), uniform(rows * hidden, -1.0, 1.0, 4));
        let tensor2 = |v: &[f32], width: usize| Tensor::<2>::from_data(TensorData::new(v.to_vec(), [rows, width]), &device);
        let (m_t, w_t) = brain.observe(o.views, o.positions, Some((tensor2(&m0, hidden), tensor2(&w0, hidden))));
        // buffers left full of NaN by an earlier user: a value the host steps read before
        // writing it would show in the bits
        let mut scratch = Scratch::default();
        scratch.give_all((0..Scratch::KEPT).map(|k| vec![f32::NAN; 64 << (k % 12)]));
        let (m, w) = host.observe(&o.host_rows, o.shape, rows, Some((&m0, &w0)), &mut scratch);
        assert_eq!(host_bits(&m), host_bits(&host_of(m_t.clone())), "{name}: observe, m");
        assert_eq!(host_bits(&w), host_bits(&host_of(w_t.clone())), "{name}: observe, w");

        let part = 5..rows - 3;
        let (burn_hat, host_hat) = if let Some(fusion) = &brain.complete {
            // two folds of the slots a row, some empty; a row may hear itself's neighbours twice
            let per_row = 2 * fusion.slots;
            let heard: Vec<i64> = (0..part.len() * per_row)
                .map(|k| if k % 7 == 3 { -1 } else { ((k * 13) % rows) as i64 })
                .collect();
            (
                fusion.fuse_rows(m_t, w_t, &heard, part.clone()),
                host.fuse_complete_rows(&m, &w, &heard, part.clone(), &mut scratch),
            )
        } else {
            // every degree 1..=δ (1..=7 when every neighbour in range is heard), centres
            // inside the part, neighbours anywhere
            let cfg = model.card.brain.as_ref().unwrap();
            let most = if cfg.fusion.hears_all_in_range() { 7 } else { brain.stars.delta() };
            let groups: Vec<DegreeGroup> = (1..=most)
                .map(|degree| {
                    let centres: Vec<i64> = part.clone().filter(|r| r % most == degree - 1).map(|r| r as i64).collect();
                    let neighbours = centres
                        .iter()
                        .flat_map(|&c| (1..=degree).map(move |j| (c + 3 * j as i64) % rows as i64))
                        .collect();
                    DegreeGroup {
                        degree,
                        rows: centres,
                        neighbours,
                    }
                })
                .collect();
            let hearing = Hearing::Star(groups);
            (
                brain.fuse(m_t, w_t, &hearing, part.clone()),
                host.fuse_rows(&m, &w, &hearing, part.clone(), &mut scratch),
            )
        };
        assert_eq!(host_bits(&host_hat), host_bits(&host_of(burn_hat.clone())), "{name}: fusion");
        let n = part.len();
        let q = host_of(burn::tensor::activation::softmax(brain.class_logits(burn_hat.clone()), 1));
        assert_eq!(
            host_bits(&host.beliefs(&host_hat, n, &mut scratch)),
            host_bits(&q),
            "{name}: beliefs"
        );
        let p = host_of(burn::tensor::activation::log_softmax(brain.goal_logits(burn_hat), 1).exp());
        assert_eq!(
            host_bits(&host.goal_probs(&host_hat, n, &mut scratch)),
            host_bits(&p),
            "{name}: goal distribution"
        );
    }
}
