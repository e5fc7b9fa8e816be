//! Message processors (Algorithm 1). [`StarLibrary`] holds one processor per star degree
//! k = 1..δ: `H_k`, one LSTM cell applied to each neighbour's message `m(j,t)` from the
//! robot's own state `(m(i,t), w(i,t))`, and `H̄_k`, a linear map of the *mean* of those k
//! outputs. The mean makes the fusion truly permutation invariant (the paper's concat +
//! linear is not, unless weights are tied). `m̂ = m + H̄_k(mean_j H_k(m_j; m_i, w_i))`, with
//! `H̄_k` starting at zero, so switching communication on (phase 2) starts from the
//! phase-1 team and only adds to it. A robot with no neighbour keeps `m̂ = m`.
//!
//! `gnn-mean` is the same formula with one processor shared across every degree and no δ cap:
//! `m̂ = m + H̄(mean_{j∈N(i)} H(m_j; m_i, w_i))` over every neighbour in range, a plain
//! graph network (a one-processor [`StarLibrary`], [`StarLibrary::processor`]).
//!
//! [`AttentionFusion`] weighs every neighbour in range by a learned query·key softmax
//! (TarMAC-style, one head): `α_ij = softmax_j((W_q m_i)·(W_k m_j)/√d)`,
//! `m̂ = m + W_o Σ_j α_ij W_v m_j`, `W_o` starting at zero. Both are permutation invariant
//! and take any number of neighbours.
//!
//! [`CompleteFusion`] is the Complete-⟨N⟩ baseline: N−1 fixed slots in robot order,
//! concatenated, so it is order dependent and sized for one team: with more robots, the
//! extra neighbours fold onto the slots cyclically (or, the second variant, only the first
//! N−1 are heard, [`crate::world::CompleteHearing`]).

use burn::nn::{Initializer, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::softmax;

use super::kernels::dense::linear;
use super::kernels::pairs::Pairs;
use burn::tensor::IndexingUpdateOp;
use std::ops::Range;

use super::lstm::{LstmCell, LstmCellConfig};

#[derive(Config, Debug)]
pub struct StarLibraryConfig {
    pub hidden: usize,
    /// δ: the largest star the library has a processor for.
    pub delta: usize,
}

#[derive(Module, Debug)]
pub struct StarProcessor {
    /// H_k
    pub cell: LstmCell,
    /// H̄_k
    pub fuse: Linear,
}

/// `{H_k, H̄_k}` for k = 1..δ, the look-up library of the paper.
#[derive(Module, Debug)]
pub struct StarLibrary {
    pub processors: Vec<StarProcessor>,
}

impl StarLibraryConfig {
    pub fn init(&self, device: &Device) -> StarLibrary {
        StarLibrary {
            processors: (0..self.delta)
                .map(|_| StarProcessor {
                    cell: LstmCellConfig::new(self.hidden, self.hidden).init(device),
                    fuse: LinearConfig::new(self.hidden, self.hidden)
                        .with_initializer(Initializer::Zeros)
                        .init(device),
                })
                .collect(),
        }
    }
}

/// The rows of one star degree in a step, as flat index lists.
pub struct DegreeGroup {
    pub degree: usize,
    /// Rows (robots) whose star has this degree.
    pub rows: Vec<i64>,
    /// For each of those rows, its `degree` neighbour rows, concatenated.
    pub neighbours: Vec<i64>,
}

/// The distinct values of `rows` (ascending) and, for each entry of `rows`, its position
/// among them.
pub(super) fn distinct_rows<T: Ord + Copy>(rows: &[T]) -> (Vec<T>, Vec<usize>) {
    let mut distinct = rows.to_vec();
    distinct.sort_unstable();
    distinct.dedup();
    let slot = rows.iter().map(|r| distinct.binary_search(r).expect("present")).collect();
    (distinct, slot)
}

/// Folds of the slots in `heard` (`rows` rows of `folds · slots` entries each); panics when
/// `heard` is not a whole number of folds a row.
pub(super) fn complete_folds(heard: usize, rows: usize, slots: usize) -> usize {
    let per_row = heard / rows.max(1);
    assert!(
        per_row >= slots && per_row.is_multiple_of(slots) && per_row * rows == heard,
        "{per_row} heard a row for {slots} slots"
    );
    per_row / slots
}

fn index(values: &[i64], device: &Device) -> Tensor<1, Int> {
    Tensor::from_data(TensorData::new(values.to_vec(), [values.len()]), device)
}

impl StarLibrary {
    pub fn delta(&self) -> usize {
        self.processors.len()
    }

    /// `(H_k, H̄_k)` of a star of degree `k`; a library of one processor (gnn-mean) shares it
    /// across every degree.
    pub fn processor(&self, k: usize) -> &StarProcessor {
        if self.processors.len() == 1 {
            &self.processors[0]
        } else {
            &self.processors[k - 1]
        }
    }

    /// Fuses the messages of every robot of a step. `groups` cover the rows with degree
    /// ≥ 1; all other rows keep their `m`. `H_k` runs once per degree over
    /// `[rows_k · k, hidden]`.
    ///
    /// # Shapes
    /// - m, w: `[rows, hidden]`; returns m̂ `[rows, hidden]`
    pub fn fuse(&self, m: Tensor<2>, w: Tensor<2>, groups: &[DegreeGroup]) -> Tensor<2> {
        let rows = m.dims()[0];
        self.fuse_rows(m, w, groups, 0..rows)
    }

    /// [`Self::fuse`] for the robots of the rows `part` only (their neighbours may be any
    /// row): the groups hold only centre rows inside `part`. Each row's arithmetic is the
    /// same as in [`Self::fuse`], so the parts of a step can run on separate threads.
    ///
    /// # Shapes
    /// - m, w: `[rows, hidden]`; returns m̂ of the part `[part.len(), hidden]`
    pub fn fuse_rows(&self, m: Tensor<2>, w: Tensor<2>, groups: &[DegreeGroup], part: Range<usize>) -> Tensor<2> {
        let device = m.device();
        let hidden = m.dims()[1];
        let own = m.clone().narrow(0, part.start, part.len()); // [part, hidden]
        if groups.is_empty() {
            return own;
        }
        let mut updates = Vec::new();
        let mut updated_rows = Vec::new();
        for g in groups {
            let (k, n) = (g.degree, g.rows.len());
            let proc = self.processor(k);
            let rows_t = index(&g.rows, &device);
            let m_own = m.clone().select(0, rows_t.clone()); // [rows_k, hidden]
            let w_own = w.clone().select(0, rows_t);
            // H_k's input projection depends on the neighbour only: project each distinct
            // neighbour once and gather the projections (at N = 5 with δ = 4 every robot is
            // heard by four: a quarter of the product, and of its backward)
            let (distinct, slot) = distinct_rows(&g.neighbours);
            let proj = linear(&proc.cell.input, m.clone().select(0, index(&distinct, &device))); // [distinct, 4·hidden]
            let h = proc.cell.step_pairs(proj, m_own, w_own, Pairs::new(slot, vec![true; n * k], k)); // [rows_k, k·hidden]
            let mean: Tensor<2> = h.reshape([n, k, hidden]).mean_dim(1).reshape([n, hidden]); // [rows_k, hidden]
            updates.push(linear(&proc.fuse, mean)); // [rows_k, hidden]
            updated_rows.extend(g.rows.iter().map(|r| r - part.start as i64));
        }
        scattered(own, updates, &updated_rows)
    }
}

/// `own` plus each group's deltas at its rows (relative to the part): zeros for rows without
/// neighbours.
fn scattered(own: Tensor<2>, updates: Vec<Tensor<2>>, updated_rows: &[i64]) -> Tensor<2> {
    let device = own.device();
    let delta = Tensor::cat(updates, 0); // [updated, hidden]
    let delta = Tensor::<2>::zeros(own.dims(), &device).select_assign(0, index(updated_rows, &device), delta, IndexingUpdateOp::Add);
    own + delta
}

#[derive(Config, Debug)]
pub struct AttentionFusionConfig {
    pub hidden: usize,
    /// d, the width of queries and keys.
    #[config(default = 32)]
    pub key: usize,
}

/// One head of attention over the neighbours heard: W_q, W_k, W_v, W_o.
#[derive(Module, Debug)]
pub struct AttentionFusion {
    pub query: Linear,
    pub key: Linear,
    pub value: Linear,
    /// W_o, zero at the start, so phase 2 starts from the phase-1 team.
    pub out: Linear,
}

impl AttentionFusionConfig {
    pub fn init(&self, device: &Device) -> AttentionFusion {
        AttentionFusion {
            query: LinearConfig::new(self.hidden, self.key).init(device),
            key: LinearConfig::new(self.hidden, self.key).init(device),
            value: LinearConfig::new(self.hidden, self.hidden).init(device),
            out: LinearConfig::new(self.hidden, self.hidden)
                .with_initializer(Initializer::Zeros)
                .init(device),
        }
    }
}

impl AttentionFusion {
    /// d, the width of queries and keys.
    pub fn key_width(&self) -> usize {
        self.query.weight.dims()[1]
    }

    /// m̂ of the rows `part` (the groups hold the centre rows inside `part`, their neighbours
    /// any row of `m`): per degree k, `[rows_k, k]` scores, a softmax over the k, the weighted
    /// sum of the values. Each distinct neighbour's key and value are projected once.
    ///
    /// # Shapes
    /// - m: `[rows, hidden]`; returns m̂ of the part `[part.len(), hidden]`
    pub fn fuse_rows(&self, m: Tensor<2>, groups: &[DegreeGroup], part: Range<usize>) -> Tensor<2> {
        let device = m.device();
        let hidden = m.dims()[1];
        let d = self.key_width();
        let own = m.clone().narrow(0, part.start, part.len()); // [part, hidden]
        if groups.is_empty() {
            return own;
        }
        let scale = 1.0 / (d as f32).sqrt();
        let mut updates = Vec::new();
        let mut updated_rows = Vec::new();
        for g in groups {
            let (k, n) = (g.degree, g.rows.len());
            let query = linear(&self.query, m.clone().select(0, index(&g.rows, &device))); // [rows_k, d]
            let (distinct, slot) = distinct_rows(&g.neighbours);
            let heard = m.clone().select(0, index(&distinct, &device)); // [distinct, hidden]
            let slot: Vec<i64> = slot.into_iter().map(|s| s as i64).collect();
            let slot = index(&slot, &device);
            let keys = linear(&self.key, heard.clone()).select(0, slot.clone()).reshape([n, k, d]);
            let values = linear(&self.value, heard).select(0, slot).reshape([n, k, hidden]);
            let scores = (keys * query.reshape([n, 1, d])).sum_dim(2).reshape([n, k]) * scale; // [rows_k, k]
            let alpha = softmax(scores, 1).reshape([n, k, 1]);
            let context = (values * alpha).sum_dim(1).reshape([n, hidden]); // [rows_k, hidden]
            updates.push(linear(&self.out, context));
            updated_rows.extend(g.rows.iter().map(|r| r - part.start as i64));
        }
        scattered(own, updates, &updated_rows)
    }
}

#[derive(Config, Debug)]
pub struct CompleteFusionConfig {
    pub hidden: usize,
    /// N−1 of the team it is trained with.
    pub slots: usize,
}

/// Complete-⟨N⟩: `m̂ = m + W·[H(m_j1); …; H(m_j(N−1))]`, empty slots zeroed.
#[derive(Module, Debug)]
pub struct CompleteFusion {
    pub cell: LstmCell,
    pub fuse: Linear,
    pub slots: usize,
}

impl CompleteFusionConfig {
    pub fn init(&self, device: &Device) -> CompleteFusion {
        CompleteFusion {
            cell: LstmCellConfig::new(self.hidden, self.hidden).init(device),
            fuse: LinearConfig::new(self.slots * self.hidden, self.hidden)
                .with_initializer(Initializer::Zeros)
                .init(device),
            slots: self.slots,
        }
    }
}

impl CompleteFusion {
    /// `heard[r]`: row r's neighbour rows, `folds · self.slots` of them (`-1` = nobody).
    ///
    /// # Shapes
    /// - m, w: `[rows, hidden]`; returns m̂ `[rows, hidden]`
    pub fn fuse(&self, m: Tensor<2>, w: Tensor<2>, heard: &[i64]) -> Tensor<2> {
        let rows = m.dims()[0];
        self.fuse_rows(m, w, heard, 0..rows)
    }

    /// [`Self::fuse`] for the rows `part` only; `heard` are theirs, `folds · slots` a row.
    /// Neighbour number r of a row goes to slot `r mod slots`, and a slot holding several
    /// neighbours sums their `H` outputs: `W·[Σ H(m_j∈slot 1); …]` = `Σ_j W_slot(j) H(m_j)`,
    /// the paper's `W·[H(m_j1); …; H(m_j(N−1))]` for N−1 neighbours, and every neighbour
    /// heard when there are more (see [`crate::world::complete_slots`]).
    ///
    /// # Shapes
    /// - m, w: `[rows, hidden]`; returns m̂ of the part `[part.len(), hidden]`
    pub fn fuse_rows(&self, m: Tensor<2>, w: Tensor<2>, heard: &[i64], part: Range<usize>) -> Tensor<2> {
        let device = m.device();
        let hidden = m.dims()[1];
        let (rows, s) = (part.len(), self.slots);
        let folds = complete_folds(heard.len(), rows, s);
        let per_row = folds * s;
        let nb: Vec<i64> = heard.iter().map(|&j| j.max(0)).collect();
        // H's input projection depends on the neighbour only: project each distinct row heard
        // once and gather (at 80 robots every row is heard by 79), as the star library does.
        let (distinct, slot) = distinct_rows(&nb);
        let proj = linear(&self.cell.input, m.clone().select(0, index(&distinct, &device))); // [distinct, 4·hidden]
        let own = m.narrow(0, part.start, rows); // [rows, hidden]
        let w = w.narrow(0, part.start, rows);
        let pairs = Pairs::new(slot, heard.iter().map(|&j| j >= 0).collect(), per_row);
        let h = self.cell.step_pairs(proj, own.clone(), w, pairs); // [rows, F·s·hidden]
        let h = if folds == 1 {
            h
        } else {
            h.reshape([rows, folds, s * hidden]).sum_dim(1).reshape([rows, s * hidden]) // [rows, s·hidden]
        };
        own + linear(&self.fuse, h)
    }
}
