//! An LSTM cell over every (listener, heard neighbour) pair as one op each way
//! ([`super::activations::LstmActivations::lstm_pair_cells`]): Complete-⟨N⟩'s `H` and the
//! star library's processors. At 80 robots a step has
//! 80 · 79 pairs: as tensor ops they were a gathered `[pairs, 4·hidden]` projection, its
//! sum with the broadcast recurrent product, the activations, the state update and the
//! mask, each a fresh pairs-sized buffer kept for the backward (most of a training step's
//! time, in page faults, copies and passes over memory; docs/PERFORMANCE.md). Here the
//! forward gathers, activates and updates a tile of pairs while it is in cache and keeps
//! only its small inputs; the backward recomputes a listener's pairs from them and sums
//! their gradients into the projections and the state directly.
//!
//! Pair (r, p)'s gates are `proj[slot[r·P + p]] + rec[r]`, its state `c[r]`:
//! `h' = σo·tanh(σf·c + σi·g̃)`, times 0 for a slot nobody fills — the op chain's values to
//! the bit ([`super::fastmath`]'s kernels, the same ones the host engine's Complete-⟨N⟩
//! runs); the gradients are burn's formulas, summed pair by pair in row order.

use std::sync::Arc;

use super::fastmath::{activate_lstm_gates_of_sums, gate_activations_backward, lstm_state_rows, lstm_state_rows_backward};

/// Which projected row each pair reads and whether anyone fills it, `per_row` pairs a row.
#[derive(Clone, Debug)]
pub struct Pairs(Arc<PairIndex>);

#[derive(Debug)]
struct PairIndex {
    slot: Vec<usize>,
    heard: Vec<bool>,
    per_row: usize,
}

impl Pairs {
    /// `slot[j]`: the projection row pair j reads; `heard[j]`: whether a neighbour fills it.
    pub fn new(slot: Vec<usize>, heard: Vec<bool>, per_row: usize) -> Self {
        assert_eq!(slot.len(), heard.len(), "one heard flag a pair");
        assert!(
            per_row > 0 && slot.len().is_multiple_of(per_row),
            "{} pairs of {per_row} a row",
            slot.len()
        );
        Pairs(Arc::new(PairIndex { slot, heard, per_row }))
    }

    pub fn per_row(&self) -> usize {
        self.0.per_row
    }

    pub fn len(&self) -> usize {
        self.0.slot.len()
    }

    pub fn is_empty(&self) -> bool {
        self.0.slot.is_empty()
    }

    pub fn slot_indices(&self) -> Vec<i64> {
        self.0.slot.iter().map(|&s| s as i64).collect()
    }

    /// 1 for a pair a neighbour fills, 0 for an empty slot.
    pub fn mask(&self) -> Vec<f32> {
        self.0.heard.iter().map(|&h| if h { 1.0 } else { 0.0 }).collect()
    }
}

/// Pairs a tile: 32 pairs' gates are 64 KB at hidden 128, in cache for the state update.
const TILE: usize = 32;

/// h' of every pair `[pairs, hidden]`, masked (the forward).
pub fn pair_cells(proj: &[f32], rec: &[f32], c: &[f32], pairs: &Pairs, hidden: usize) -> Vec<f32> {
    let PairIndex { slot, heard, per_row } = &*pairs.0;
    let (n, four) = (slot.len(), 4 * hidden);
    let mut h = vec![0.0f32; n * hidden];
    let mut tile = vec![0.0f32; TILE.min(n) * four];
    for first in (0..n).step_by(TILE) {
        let end = (first + TILE).min(n);
        let act = &mut tile[..(end - first) * four];
        activate_lstm_gates_of_sums(act, proj, slot, rec, *per_row, first, hidden);
        let out = &mut h[first * hidden..end * hidden];
        lstm_state_rows(act, c, *per_row, first, hidden, out, &mut []);
        for (row, &on) in out.chunks_exact_mut(hidden).zip(&heard[first..end]) {
            let mask = if on { 1.0f32 } else { 0.0 };
            row.iter_mut().for_each(|x| *x *= mask);
        }
    }
    h
}

/// The gradients of `proj`, `rec` and `c` from h''s (`grad`, `[pairs, hidden]`): a block
/// of listeners' pairs at a time (at least one listener, about a [`TILE`] of pairs),
/// recomputed, then `∂rec[r] = Σ_p ∂gates` and `∂proj[slot] += ∂gates`.
pub fn pair_cells_backward(
    proj: &[f32],
    rec: &[f32],
    c: &[f32],
    pairs: &Pairs,
    hidden: usize,
    grad: &[f32],
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let PairIndex { slot, heard, per_row } = &*pairs.0;
    let (p, four) = (*per_row, 4 * hidden);
    let rows = slot.len() / p;
    let block = (TILE / p).max(1);
    let (mut d_proj, mut d_rec, mut dc) = (vec![0.0f32; proj.len()], vec![0.0f32; rows * four], vec![0.0f32; rows * hidden]);
    let (mut act, mut d_act, mut g_h) = (
        vec![0.0f32; block * p * four],
        vec![0.0f32; block * p * four],
        vec![0.0f32; block * p * hidden],
    );
    for first in (0..rows).step_by(block) {
        let listeners = first..(first + block).min(rows);
        let pairs_b = listeners.start * p..listeners.end * p;
        let n = pairs_b.len();
        let (act, d_act, g_h) = (&mut act[..n * four], &mut d_act[..n * four], &mut g_h[..n * hidden]);
        activate_lstm_gates_of_sums(act, proj, slot, rec, p, pairs_b.start, hidden);
        let upstream = grad[pairs_b.start * hidden..pairs_b.end * hidden].chunks_exact(hidden);
        for ((g, upstream), &on) in g_h.chunks_exact_mut(hidden).zip(upstream).zip(&heard[pairs_b.clone()]) {
            let mask = if on { 1.0f32 } else { 0.0 };
            g.iter_mut().zip(upstream).for_each(|(g, u)| *g = u * mask);
        }
        let states = listeners.start * hidden..listeners.end * hidden;
        lstm_state_rows_backward(act, &c[states.clone()], p, hidden, g_h, &[], d_act, &mut dc[states]);
        gate_activations_backward(d_act, act, hidden);
        for (j, (d_gates, &s)) in d_act.chunks_exact(four).zip(&slot[pairs_b.clone()]).enumerate() {
            let r = pairs_b.start / p + j / p;
            d_rec[r * four..][..four].iter_mut().zip(d_gates).for_each(|(a, d)| *a += d);
            d_proj[s * four..][..four].iter_mut().zip(d_gates).for_each(|(a, d)| *a += d);
        }
    }
    (d_proj, d_rec, dc)
}
