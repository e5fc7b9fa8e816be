//! The fusions beyond the paper — gnn-mean (one shared processor, every neighbour in range)
//! and attention (a query·key softmax over the neighbours) — are permutation invariant, take
//! any number of neighbours, and give the same bits on the host engine as on the burn
//! modules that train them.

mod common;

use burn::prelude::*;
use common::rollouts::{host, tiny_brain};
use mapswarm::brain::*;

fn randn(rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    Tensor::random([rows, cols], burn::tensor::Distribution::Normal(0.0, 1.0), device)
}

/// A tiny brain of `fusion` whose zero-started output maps are given weights, so that
/// hearing changes m̂ and the tests can fail.
fn hearing_brain(fusion: FusionKind, device: &Device) -> Brain {
    let mut brain = tiny_brain(device, fusion);
    for p in brain.stars.processors.iter_mut() {
        p.fuse = burn::nn::LinearConfig::new(32, 32).init(device);
    }
    if let Some(a) = brain.attention.as_mut() {
        a.out = burn::nn::LinearConfig::new(32, 32).init(device);
    }
    brain
}

/// Rows 0, 1 and 2 of an 80-robot team hear 1, 7 and all 79 others; `order` permutes each
/// list (reversed when true).
fn groups(reversed: bool) -> Vec<DegreeGroup> {
    [(0i64, 1usize), (1, 7), (2, 79)]
        .into_iter()
        .map(|(row, k)| {
            let mut heard: Vec<i64> = (0..80).filter(|&j| j != row).take(k).collect();
            if reversed {
                heard.reverse();
            }
            DegreeGroup {
                degree: k,
                rows: vec![row],
                neighbours: heard,
            }
        })
        .collect()
}

const BEYOND_THE_PAPER: [FusionKind; 2] = [FusionKind::GnnMean, FusionKind::Attention];

#[test]
fn gnn_mean_and_attention_are_invariant_to_the_order_of_neighbours_at_any_degree() {
    let device = Device::flex();
    for fusion in BEYOND_THE_PAPER {
        let brain = hearing_brain(fusion, &device);
        let (m, w) = (randn(80, 32, &device), randn(80, 32, &device));
        let fused = |reversed| host(brain.fuse(m.clone(), w.clone(), &Hearing::Star(groups(reversed)), 0..80));
        let (a, b) = (fused(false), fused(true));
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-5, "{fusion:?} changed under a permutation: {x} vs {y}");
        }
        let own = host(m);
        for row in 0..3 {
            let changed = (row * 32..row * 32 + 32).any(|k| (a[k] - own[k]).abs() > 1e-4);
            assert!(changed, "{fusion:?}: row {row} heard its neighbours and kept m");
        }
        assert_eq!(&a[3 * 32..], &own[3 * 32..], "{fusion:?}: rows that hear nobody keep m");
    }
}

#[test]
fn gnn_mean_shares_one_processor_across_every_degree() {
    let device = Device::flex();
    let brain = tiny_brain(&device, FusionKind::GnnMean);
    assert_eq!(brain.stars.delta(), 1, "one processor, whatever δ the team has");
    assert!(brain.complete.is_none() && brain.attention.is_none());
    let attention = tiny_brain(&device, FusionKind::Attention);
    assert_eq!(attention.stars.delta(), 0);
    assert!(attention.attention.is_some());
}

#[test]
fn the_host_engine_gives_the_burn_bits_for_gnn_mean_and_attention() {
    let device = Device::flex();
    for fusion in BEYOND_THE_PAPER {
        let brain = hearing_brain(fusion, &device);
        let engine = HostBrain::new(&brain);
        let (m, w) = (randn(80, 32, &device), randn(80, 32, &device));
        // a part of the rows: centres inside it, neighbours anywhere, degrees 1, 7 and 79
        let part = 0..40;
        let hearing = Hearing::Star(groups(false));
        let burn_hat = host(brain.fuse(m.clone(), w.clone(), &hearing, part.clone()));
        let mut scratch = Scratch::default();
        scratch.give_all((0..Scratch::KEPT).map(|k| vec![f32::NAN; 64 << (k % 12)]));
        let host_hat = engine.fuse_rows(&host(m), &host(w), &hearing, part, &mut scratch);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&host_hat), bits(&burn_hat), "{fusion:?}");
    }
}
