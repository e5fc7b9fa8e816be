//! The FLOP counter of `mapswarm bench` (`brain::kernels::flops`), alone in its binary: the counter
//! is process-wide, so no other test's products may run while it counts, and the tests
//! here take turns ([`one_at_a_time`]).

use burn::prelude::*;
use mapswarm::brain::kernels::flops;
use mapswarm::brain::*;

/// Held by each test while it counts: the counter is one for the process.
fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static COUNTER: std::sync::Mutex<()> = std::sync::Mutex::new(());
    COUNTER.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Robots in each test's step.
const ROWS: usize = 3;

/// One step's input for [`ROWS`] robots: random 4×4 views, zero positions.
fn step_input(device: &Device) -> (Tensor<4>, Tensor<2>) {
    let views = Tensor::<4>::random([ROWS, 1, 4, 4], burn::tensor::Distribution::Uniform(0.0, 1.0), device);
    (views, Tensor::<2>::zeros([ROWS, 2], device))
}

/// A zero memory (m, w) given as data, for [`ROWS`] robots of [`tiny_brain`].
fn zero_memory(device: &Device) -> Option<(Tensor<2>, Tensor<2>)> {
    Some((Tensor::zeros([ROWS, 32], device), Tensor::zeros([ROWS, 32], device)))
}

/// The FLOPs of one product of `layer` over [`ROWS`] rows.
fn product(layer: &burn::nn::Linear) -> u64 {
    let [d_in, d_out] = layer.weight.dims();
    (2 * ROWS * d_in * d_out) as u64
}

fn tiny_brain(device: &Device, fusion: FusionKind) -> Brain {
    device.seed(7);
    BrainConfig::new(4, 1, 10, 4, [7, 7], fusion)
        .with_hidden(32)
        .with_goal_hidden(8)
        .init(device)
}

#[test]
fn counted_flops_are_every_product_that_runs_once_and_change_no_result() {
    let _turn = one_at_a_time();
    let device = Device::flex();
    let brain = tiny_brain(&device, FusionKind::Star);
    let (views, positions) = step_input(&device);
    let ((m, _), flops) = flops::counted(|| brain.observe(views.clone(), positions.clone(), zero_memory(&device)));
    // V and G1 (4×4 views: no convolutions), then F's input and recurrent projections.
    let layers = [
        &brain.v.fc1,
        &brain.v.fc2,
        &brain.g1.fc1,
        &brain.g1.fc2,
        &brain.memory.input,
        &brain.memory.recurrent,
    ];
    assert_eq!(flops, layers.iter().map(|l| product(l)).sum::<u64>());
    // The inference path (host buffers) counts the same products.
    let host = HostBrain::new(&brain);
    let pixels: Vec<f32> = views.clone().into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
    let obs: Vec<f32> = pixels.chunks(16).flat_map(|v| v.iter().copied().chain([0.0, 0.0])).collect();
    let zeros = vec![0.0f32; ROWS * 32];
    let (_, host_flops) = flops::counted(|| host.observe(&obs, [1, 4, 4], ROWS, Some((&zeros, &zeros)), &mut Scratch::default()));
    assert_eq!(host_flops, flops, "the host path counts what it multiplies");
    // A first step (the zero memory) skips the recurrent product, and counts without it.
    let (_, first) = flops::counted(|| brain.observe(views.clone(), positions.clone(), None));
    let (_, host_first) = flops::counted(|| host.observe(&obs, [1, 4, 4], ROWS, None, &mut Scratch::default()));
    let recurrent = product(&brain.memory.recurrent);
    assert_eq!(
        (first, host_first),
        (flops - recurrent, flops - recurrent),
        "no recurrent product from the zero memory"
    );
    let (m_again, _) = brain.observe(views, positions, zero_memory(&device));
    assert_eq!(m.into_data(), m_again.into_data(), "counting changes no bit");
    let (_, idle) = flops::counted(|| ());
    assert_eq!(idle, 0, "nothing counted outside");
}

/// A training step's backward counts the products it runs: `xᵀ·dy` for every layer's
/// weight and `dy·Wᵀ` only where the layer's input needs a gradient (not the views and
/// positions, not a state that is data).
#[test]
fn a_backward_counts_each_weights_product_and_an_inputs_only_where_it_is_tracked() {
    let _turn = one_at_a_time();
    let device = Device::flex().autodiff();
    let brain = tiny_brain(&device, FusionKind::Star);
    let (views, positions) = step_input(&device);
    let ((m, _), forward) = flops::counted(|| brain.observe(views, positions, zero_memory(&device)));
    let (_, backward) = flops::counted(|| m.sum().backward());
    // The first layers of V and G1 read the views (and positions), F's recurrent layer the given state.
    let untracked_inputs = [&brain.v.fc1, &brain.g1.fc1, &brain.memory.recurrent];
    assert_eq!(backward, 2 * forward - untracked_inputs.iter().map(|l| product(l)).sum::<u64>());
}
