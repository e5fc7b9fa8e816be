//! The [`Brain`] for inference, over plain host buffers: the same networks (eqs. 2–4, the
//! star library of Algorithm 1, gnn-mean, attention or the Complete-⟨N⟩ fusion, C and G2) with their weights
//! read out of the burn modules once, each product one call of gemm — the kernel burn-flex
//! calls, with the same arguments — and every element-wise step written as burn-flex
//! computes it (the same operations in the same order), so the results are the burn
//! modules' to the bit (`tests/brain.rs`). Why: an evaluation step through burn tensors
//! spent a quarter of its time copying between tensors (`cat`, `narrow`, `select`, host
//! buffers), zero-filling and allocating (docs/PERFORMANCE.md); here rows are gathered
//! once, concatenations are written in place and the LSTM's gates are updated where the
//! product left them. Training keeps the burn modules (autodiff needs them).
//!
//! Conv encoders (campus views) run their convolutions through burn and the rest here.

use std::ops::Range;

mod crew;
mod layers;
mod mind;
mod scratch;

pub use crew::{Crew, with_crew};
pub use layers::HostLinear;
use layers::{CellOut, Gates, HostEncoder, HostLstm, HostMlp, cell_tiles};
pub use mind::HostMind;
pub use scratch::Scratch;

use super::fusion::{complete_folds, distinct_rows};
use super::kernels::fastmath::exp_in_place;
use super::mind::Hearing;
use super::{Brain, DegreeGroup};

/// H_k and H̄_k of one star degree.
#[derive(Debug, Clone)]
pub struct HostStar {
    cell: HostLstm,
    fuse: HostLinear,
}

/// Complete-⟨N⟩'s H and W.
#[derive(Debug, Clone)]
pub struct HostComplete {
    cell: HostLstm,
    fuse: HostLinear,
    /// N−1.
    pub slots: usize,
}

/// The attention fusion's W_q, W_k, W_v, W_o.
#[derive(Debug, Clone)]
pub struct HostAttention {
    query: HostLinear,
    key: HostLinear,
    value: HostLinear,
    out: HostLinear,
}

/// A [`Brain`]'s weights on the host, for inference ([`super::Exec::Infer`]).
#[derive(Debug, Clone)]
pub struct HostBrain {
    v: HostEncoder,
    g1: HostEncoder,
    memory: HostLstm,
    stars: Vec<HostStar>,
    pub complete: Option<HostComplete>,
    attention: Option<HostAttention>,
    g2: HostMlp,
    classifier: HostMlp,
    pub hidden: usize,
    pub goal_hidden: usize,
    pub classes: usize,
}

/// Rows `rows` of the `width`-wide rows of `src`, in that order.
fn gather(src: &[f32], width: usize, rows: impl ExactSizeIterator<Item = usize>, scratch: &mut Scratch) -> Vec<f32> {
    let mut out = scratch.empty(rows.len() * width);
    for r in rows {
        out.extend_from_slice(&src[r * width..(r + 1) * width]);
    }
    out
}

impl HostBrain {
    pub fn new(brain: &Brain) -> Self {
        HostBrain {
            v: HostEncoder::new(&brain.v, 0),
            g1: HostEncoder::new(&brain.g1, 2),
            memory: HostLstm::new(&brain.memory),
            stars: brain
                .stars
                .processors
                .iter()
                .map(|p| HostStar {
                    cell: HostLstm::new(&p.cell),
                    fuse: HostLinear::new(&p.fuse),
                })
                .collect(),
            complete: brain.complete.as_ref().map(|c| HostComplete {
                cell: HostLstm::new(&c.cell),
                fuse: HostLinear::new(&c.fuse),
                slots: c.slots,
            }),
            attention: brain.attention.as_ref().map(|a| HostAttention {
                query: HostLinear::new(&a.query),
                key: HostLinear::new(&a.key),
                value: HostLinear::new(&a.value),
                out: HostLinear::new(&a.out),
            }),
            g2: HostMlp::new(&brain.g2),
            classifier: HostMlp::new(&brain.classifier),
            hidden: brain.hidden,
            goal_hidden: brain.goal_hidden,
            classes: brain.classifier.fc2.weight.dims()[1],
        }
    }

    /// δ of the star library (0 for a Complete-⟨N⟩ or attention model, 1 for gnn-mean).
    pub fn delta(&self) -> usize {
        self.stars.len()
    }

    /// m̂ of the rows `part` by the model's fusion ([`Brain::fuse`]): `m` holds every row the
    /// hearing names, `w` the step's rows.
    pub fn fuse_rows(&self, m: &[f32], w: &[f32], hearing: &Hearing, part: Range<usize>, scratch: &mut Scratch) -> Vec<f32> {
        let hidden = self.hidden;
        match (hearing, &self.attention) {
            (Hearing::Off, _) => {
                let mut own = scratch.empty(part.len() * hidden);
                own.extend_from_slice(&m[part.start * hidden..part.end * hidden]);
                own
            }
            (Hearing::Complete(slots), _) => self.fuse_complete_rows(m, w, slots, part, scratch),
            (Hearing::Star(groups), Some(attention)) => attention.fuse_rows(m, groups, part, hidden, scratch),
            (Hearing::Star(groups), None) => self.fuse_star_rows(m, w, groups, part, scratch),
        }
    }

    /// Eqs. 2–4 ([`Brain::observe`]): `obs` holds `rows` rows of `[view pixels; position]`
    /// (the view `[channels, side, side]`), `memory` is `(m, w)`, each `[rows, hidden]`, or
    /// `None` for the zero memory of a mission's first step (no recurrent product, as
    /// [`super::LstmCell::step_from_zero`]); returns `(m, w)`. Every buffer this and the
    /// other steps below return is taken from `scratch`: give it back when done.
    pub fn observe(
        &self,
        obs: &[f32],
        view_shape: [usize; 3],
        rows: usize,
        memory: Option<(&[f32], &[f32])>,
        scratch: &mut Scratch,
    ) -> (Vec<f32>, Vec<f32>) {
        let stride = view_shape.iter().product::<usize>() + 2;
        let (a, b) = (self.v.fc2.d_out, self.g1.fc2.d_out);
        let mut x = scratch.to_overwrite(rows * (a + b)); // [v; u] a row, both encoders write all of it
        self.v.forward_into(obs, stride, view_shape, rows, &mut x, a + b, 0, scratch);
        self.g1.forward_into(obs, stride, view_shape, rows, &mut x, a + b, a, scratch);
        let mut gates = self.memory.input.forward(&x, a + b, rows, scratch);
        let hidden = self.hidden;
        let mut zero_w = Vec::new();
        let w = match memory {
            Some((m, w)) => {
                self.memory.recurrent.add_product_into(m, hidden, rows, &mut gates, 4 * hidden);
                w
            }
            None => {
                zero_w = scratch.zeros(rows * hidden);
                &zero_w[..]
            }
        };
        let state = cell_tiles(rows, Gates::InPlace(&mut gates), w, 1, hidden, CellOut::States, scratch);
        scratch.give_all([x, gates, zero_w]);
        state
    }

    /// m̂ of the rows `part` by the star library ([`super::StarLibrary::fuse_rows`]): `m`
    /// and `w` hold every row of the step, the groups the centres inside `part`.
    pub fn fuse_star_rows(&self, m: &[f32], w: &[f32], groups: &[DegreeGroup], part: Range<usize>, scratch: &mut Scratch) -> Vec<f32> {
        let hidden = self.hidden;
        let mut m_hat = scratch.empty(part.len() * hidden);
        m_hat.extend_from_slice(&m[part.start * hidden..part.end * hidden]);
        if groups.is_empty() {
            return m_hat; // as burn's `fuse_rows`: the rows as they are
        }
        // burn adds a zero-filled delta to m: `m + (0 + d)`, the same as `m + d` except for a
        // d of -0 (kept here as burn computes it)
        let mut delta = scratch.zeros(part.len() * hidden);
        for g in groups {
            let (k, n) = (g.degree, g.rows.len());
            let star = if self.stars.len() == 1 {
                &self.stars[0]
            } else {
                &self.stars[k - 1]
            }; // gnn-mean shares one
            let rows = g.rows.iter().map(|&r| r as usize);
            let neighbours: Vec<usize> = g.neighbours.iter().map(|&r| r as usize).collect();
            // H_k's input projection depends on the neighbour only: once per distinct row
            let (distinct, slot) = distinct_rows(&neighbours);
            let neighbour_m = gather(m, hidden, distinct.iter().copied(), scratch);
            let proj = star.cell.input.forward(&neighbour_m, hidden, distinct.len(), scratch);
            let own_m = gather(m, hidden, rows.clone(), scratch);
            let own_w = gather(w, hidden, rows.clone(), scratch);
            let mean = star
                .cell
                .shared_cell(&proj, &slot, &own_m, &own_w, n, k, CellOut::MeanOfGroups, scratch); // [n, hidden]
            let fused = star.fuse.forward(&mean, hidden, n, scratch);
            for (r, d) in rows.zip(fused.chunks_exact(hidden)) {
                let out = &mut delta[(r - part.start) * hidden..(r - part.start + 1) * hidden];
                out.iter_mut().zip(d).for_each(|(o, d)| *o += *d);
            }
            scratch.give_all([neighbour_m, proj, own_m, own_w, mean, fused]);
        }
        m_hat.iter_mut().zip(&delta).for_each(|(m, d)| *m += *d);
        scratch.give(delta);
        m_hat
    }

    /// m̂ of the rows `part` by Complete-⟨N⟩ ([`super::CompleteFusion::fuse_rows`]): `heard`
    /// lists `folds · slots` neighbour rows a row of `part` (`-1` = nobody).
    pub fn fuse_complete_rows(&self, m: &[f32], w: &[f32], heard: &[i64], part: Range<usize>, scratch: &mut Scratch) -> Vec<f32> {
        let fusion = self.complete.as_ref().expect("a Complete-⟨N⟩ model");
        let hidden = self.hidden;
        let (rows, s) = (part.len(), fusion.slots);
        let folds = complete_folds(heard.len(), rows, s);
        let per_row = folds * s;
        let nb: Vec<usize> = heard.iter().map(|&j| j.max(0) as usize).collect();
        let (distinct, slot) = distinct_rows(&nb);
        let neighbour_m = gather(m, hidden, distinct.iter().copied(), scratch);
        let proj = fusion.cell.input.forward(&neighbour_m, hidden, distinct.len(), scratch);
        let own = &m[part.start * hidden..part.end * hidden];
        let own_w = &w[part.start * hidden..part.end * hidden];
        let mut h = fusion
            .cell
            .shared_cell(&proj, &slot, own, own_w, rows, per_row, CellOut::Hidden, scratch); // [rows·F·s, hidden]
        scratch.give_all([neighbour_m, proj]);
        for (h_row, &j) in h.chunks_exact_mut(hidden).zip(heard) {
            let mask = if j >= 0 { 1.0f32 } else { 0.0 };
            h_row.iter_mut().for_each(|x| *x *= mask);
        }
        let width = s * hidden;
        if folds > 1 {
            let summed = sum_of_folds(&h, rows, folds, width, scratch);
            scratch.give(std::mem::replace(&mut h, summed));
        }
        let mut m_hat = fusion.fuse.forward(&h, width, rows, scratch);
        m_hat.iter_mut().zip(own).for_each(|(x, o)| *x += *o); // own + W·h (addition commutes)
        scratch.give(h);
        m_hat
    }

    /// q = softmax(C(v̂)) of `rows` fused states `[rows, hidden]`, as burn-flex's softmax.
    pub fn beliefs(&self, m_hat: &[f32], rows: usize, scratch: &mut Scratch) -> Vec<f32> {
        let split = self.hidden - self.goal_hidden;
        let mut logits = self.classifier.forward(m_hat, self.hidden, 0..split, rows, scratch);
        for row in logits.chunks_exact_mut(self.classifier.width()) {
            softmax_row(row);
        }
        logits
    }

    /// π = exp(log_softmax(G2(û))) of `rows` fused states, as burn's log-softmax on flex.
    pub fn goal_probs(&self, m_hat: &[f32], rows: usize, scratch: &mut Scratch) -> Vec<f32> {
        let split = self.hidden - self.goal_hidden;
        let mut logits = self.g2.forward(m_hat, self.hidden, split..self.hidden, rows, scratch);
        let cells = self.g2.width();
        // burn: shifted = x − max; logp = shifted − ln(Σ exp(shifted)), the sum burn-flex's
        // SIMD row sum; then exp(logp)
        for row in logits.chunks_exact_mut(cells) {
            let max = row.iter().fold(f32::NEG_INFINITY, |m, &x| if x > m { x } else { m });
            row.iter_mut().for_each(|x| *x -= max);
        }
        let mut exps = scratch.empty(logits.len());
        exps.extend_from_slice(&logits);
        exp_in_place(&mut exps);
        let mut sums = scratch.zeros(rows);
        burn_flex::simd::kernels::sum_rows_f32(&exps, &mut sums, rows, cells);
        for (row, sum) in logits.chunks_exact_mut(cells).zip(&sums) {
            let lse = sum.ln();
            row.iter_mut().for_each(|x| *x -= lse);
        }
        exp_in_place(&mut logits);
        scratch.give_all([exps, sums]);
        logits
    }
}

/// burn-flex's f32 softmax of one row: max, then `e = exp(x − max)` summed in order, then
/// `e · (1/sum)`.
fn softmax_row(row: &mut [f32]) {
    let max = row.iter().fold(f32::NEG_INFINITY, |m, &x| if x > m { x } else { m });
    row.iter_mut().for_each(|x| *x -= max);
    exp_in_place(row);
    let mut sum = 0.0f32;
    for e in row.iter() {
        sum += *e;
    }
    let inv = 1.0f32 / sum;
    row.iter_mut().for_each(|x| *x *= inv);
}

/// burn-flex's `sum_dim(1)` of `[rows, folds, width]`, in order from 0.
fn sum_of_folds(h: &[f32], rows: usize, folds: usize, width: usize, scratch: &mut Scratch) -> Vec<f32> {
    let mut out = scratch.zeros(rows * width);
    for (r, acc) in out.chunks_exact_mut(width).enumerate() {
        for f in 0..folds {
            let row = &h[(r * folds + f) * width..(r * folds + f + 1) * width];
            acc.iter_mut().zip(row).for_each(|(a, x)| *a += *x);
        }
    }
    out
}

impl HostAttention {
    /// [`super::AttentionFusion::fuse_rows`] on host rows, each step as burn-flex computes
    /// it: the products by gemm, the score of a neighbour burn-flex's SIMD row sum of
    /// `key ⊙ query`, the softmax [`softmax_row`], the context summed over the neighbours in
    /// order from 0.
    fn fuse_rows(&self, m: &[f32], groups: &[DegreeGroup], part: Range<usize>, hidden: usize, scratch: &mut Scratch) -> Vec<f32> {
        let mut m_hat = scratch.empty(part.len() * hidden);
        m_hat.extend_from_slice(&m[part.start * hidden..part.end * hidden]);
        if groups.is_empty() {
            return m_hat;
        }
        let d = self.query.d_out;
        let scale = 1.0 / (d as f32).sqrt();
        let mut delta = scratch.zeros(part.len() * hidden);
        for g in groups {
            let (k, n) = (g.degree, g.rows.len());
            let rows = g.rows.iter().map(|&r| r as usize);
            let own_m = gather(m, hidden, rows.clone(), scratch);
            let query = self.query.forward(&own_m, hidden, n, scratch); // [n, d]
            let neighbours: Vec<usize> = g.neighbours.iter().map(|&r| r as usize).collect();
            let (distinct, slot) = distinct_rows(&neighbours);
            let heard = gather(m, hidden, distinct.iter().copied(), scratch);
            let keys = self.key.forward(&heard, hidden, distinct.len(), scratch); // [distinct, d]
            let values = self.value.forward(&heard, hidden, distinct.len(), scratch); // [distinct, hidden]
            let mut products = scratch.empty(n * k * d);
            for (pair, &j) in slot.iter().enumerate() {
                let q = &query[(pair / k) * d..(pair / k + 1) * d];
                products.extend(keys[j * d..(j + 1) * d].iter().zip(q).map(|(key, q)| key * q));
            }
            let mut scores = scratch.zeros(n * k);
            burn_flex::simd::kernels::sum_rows_f32(&products, &mut scores, n * k, d);
            scores.iter_mut().for_each(|x| *x *= scale);
            for row in scores.chunks_exact_mut(k) {
                softmax_row(row);
            }
            let mut context = scratch.zeros(n * hidden);
            for (pair, &j) in slot.iter().enumerate() {
                let (alpha, acc) = (scores[pair], &mut context[(pair / k) * hidden..(pair / k + 1) * hidden]);
                acc.iter_mut()
                    .zip(&values[j * hidden..(j + 1) * hidden])
                    .for_each(|(a, v)| *a += v * alpha);
            }
            let fused = self.out.forward(&context, hidden, n, scratch);
            for (r, d) in rows.zip(fused.chunks_exact(hidden)) {
                let out = &mut delta[(r - part.start) * hidden..(r - part.start + 1) * hidden];
                out.iter_mut().zip(d).for_each(|(o, d)| *o += *d);
            }
            scratch.give_all([own_m, query, heard, keys, values, products, scores, context, fused]);
        }
        m_hat.iter_mut().zip(&delta).for_each(|(m, d)| *m += *d);
        scratch.give(delta);
        m_hat
    }
}
