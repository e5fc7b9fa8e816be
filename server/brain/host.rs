//! The [`Brain`] for inference, over plain host buffers: the same networks (eqs. 2–4, the
//! star library of Algorithm 1 or the Complete-⟨N⟩ fusion, C and G2) with their weights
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

use burn::nn::Linear;
use burn::nn::conv::Conv2d;
use burn::prelude::*;
use burn::tensor::activation::relu as relu_tensor;
use std::ops::Range;

use super::fastmath::{activate_lstm_gates, activate_lstm_gates_of_sums, exp_in_place, lstm_state_rows};
use super::fusion::{complete_folds, distinct_rows};
use super::{Brain, DegreeGroup, LstmCell, Mlp, PatchEncoder, Scratch, flops};

/// A linear layer's weight `[d_in, d_out]` (row-major) and bias, on the host.
#[derive(Debug, Clone)]
pub struct HostLinear {
    weight: Vec<f32>,
    bias: Option<Vec<f32>>,
    d_in: usize,
    d_out: usize,
}

fn host_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 tensor")
}

impl HostLinear {
    pub fn new(layer: &Linear) -> Self {
        let [d_in, d_out] = layer.weight.dims();
        HostLinear {
            weight: host_vec(layer.weight.val()),
            bias: layer.bias.as_ref().map(|b| host_vec(b.val())),
            d_in,
            d_out,
        }
    }

    /// `out[r] = x[r] · W (+ b)` for `rows` rows: row r of the input is
    /// `x[r·x_stride..][..d_in]`, of the output `out[r·out_stride..][..d_out]` (strides let a
    /// product read a column range and write into a concatenation). As burn-flex computes a
    /// `Linear`: one gemm call into an unread destination, then the bias added.
    pub fn forward_into(&self, x: &[f32], x_stride: usize, rows: usize, out: &mut [f32], out_stride: usize) {
        self.product(x, x_stride, rows, out, out_stride, false);
        self.add_bias(out, out_stride, rows);
    }

    fn add_bias(&self, out: &mut [f32], out_stride: usize, rows: usize) {
        if let Some(bias) = &self.bias {
            for row in out.chunks_mut(out_stride).take(rows) {
                row[..self.d_out].iter_mut().zip(bias).for_each(|(o, b)| *o += *b);
            }
        }
    }

    /// `out[r] += x[r] · W` (no bias): gemm adds the product to what `out` holds, one
    /// rounding, as a separate `out + x·W` (burn's `input(x) + recurrent(h)`).
    pub fn add_product_into(&self, x: &[f32], x_stride: usize, rows: usize, out: &mut [f32], out_stride: usize) {
        self.product(x, x_stride, rows, out, out_stride, true);
    }

    /// One gemm call: `out = x·W`, or `out = 1·out + 1·x·W` when `accumulate`.
    fn product(&self, x: &[f32], x_stride: usize, rows: usize, out: &mut [f32], out_stride: usize, accumulate: bool) {
        if rows == 0 {
            return;
        }
        assert!(out_stride >= self.d_out, "output stride below its width");
        assert!(out.len() >= (rows - 1) * out_stride + self.d_out, "output shorter than its rows");
        // SAFETY: `out` holds every element the call writes (asserted above).
        unsafe { self.product_to(x, x_stride, rows, out.as_mut_ptr(), out_stride, accumulate) }
    }

    /// [`Self::product`] to raw memory (a fresh buffer need not be zeroed first: without
    /// `accumulate` gemm writes every element and reads none).
    ///
    /// # Safety
    /// `out` must be valid for writes (and, when `accumulate`, reads) of every element of
    /// `rows` rows `out_stride` apart, `d_out` wide, and not alias `x`.
    unsafe fn product_to(&self, x: &[f32], x_stride: usize, rows: usize, out: *mut f32, out_stride: usize, accumulate: bool) {
        if rows == 0 {
            return;
        }
        assert!(x_stride >= self.d_in && out_stride >= self.d_out, "strides below the widths");
        assert!(x.len() >= (rows - 1) * x_stride + self.d_in, "input shorter than its rows");
        flops::add_product(rows, self.d_in, self.d_out);
        // SAFETY: the assert keeps every element gemm reads inside `x`; `self.weight` is
        // d_in × d_out, row-major; the caller guarantees `out`.
        unsafe {
            gemm::gemm(
                rows,
                self.d_out,
                self.d_in,
                out,
                1,
                out_stride as isize,
                accumulate,
                x.as_ptr(),
                1,
                x_stride as isize,
                self.weight.as_ptr(),
                1,
                self.d_out as isize,
                if accumulate { 1.0f32 } else { 0.0 },
                1.0f32,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
    }

    /// [`Self::forward_into`] a `[rows, d_out]` buffer taken from `scratch`.
    pub fn forward(&self, x: &[f32], x_stride: usize, rows: usize, scratch: &mut Scratch) -> Vec<f32> {
        let len = rows * self.d_out;
        let mut out = scratch.empty(len);
        // SAFETY: the buffer has room for `rows` rows of d_out; gemm writes all of them
        // before `set_len` makes them readable.
        unsafe {
            self.product_to(x, x_stride, rows, out.as_mut_ptr(), self.d_out, false);
            out.set_len(len);
        }
        self.add_bias(&mut out, self.d_out, rows);
        out
    }
}

/// burn-flex's ReLU (NaN kept).
fn relu(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x = if x.is_nan() || *x > 0.0 { *x } else { 0.0 });
}

/// ReLU over the first `width` columns of each `stride`-wide row.
fn relu_columns(v: &mut [f32], stride: usize, width: usize) {
    v.chunks_mut(stride).for_each(|row| relu(&mut row[..width]));
}

/// Two linear layers with a ReLU between ([`Mlp`]).
#[derive(Debug, Clone)]
pub struct HostMlp {
    fc1: HostLinear,
    fc2: HostLinear,
}

impl HostMlp {
    fn new(mlp: &Mlp) -> Self {
        HostMlp {
            fc1: HostLinear::new(&mlp.fc1),
            fc2: HostLinear::new(&mlp.fc2),
        }
    }

    fn width(&self) -> usize {
        self.fc2.d_out
    }

    /// The MLP of columns `cols` of each `stride`-wide row of `x`: `[rows, d_out]`.
    fn forward(&self, x: &[f32], stride: usize, cols: Range<usize>, rows: usize, scratch: &mut Scratch) -> Vec<f32> {
        let mut hidden = self.fc1.forward(&x[cols.start..], stride, rows, scratch);
        relu(&mut hidden);
        let out = self.fc2.forward(&hidden, self.fc1.d_out, rows, scratch);
        scratch.give(hidden);
        out
    }
}

/// V or G1 ([`PatchEncoder`]): `relu(fc2(relu(fc1([conv(view); extra]))))`.
#[derive(Debug, Clone)]
pub struct HostEncoder {
    /// Run through burn (campus views); empty for the MLP encoders.
    convs: Vec<Conv2d>,
    fc1: HostLinear,
    fc2: HostLinear,
    extra: usize,
}

impl HostEncoder {
    /// `extra`: the inputs fc1 reads after the convolutions' output (G1's position: 2).
    fn new(enc: &PatchEncoder, extra: usize) -> Self {
        HostEncoder {
            convs: enc.convs.clone(),
            fc1: HostLinear::new(&enc.fc1),
            fc2: HostLinear::new(&enc.fc2),
            extra,
        }
    }

    /// Features of `rows` observation rows `[view pixels; position]` (`obs_stride` wide),
    /// written to columns `out_start..` of the `out_stride`-wide rows of `out`. An MLP
    /// encoder reads the first `fc1.d_in` values of each row: the view, and the position
    /// when it has extra inputs.
    #[allow(clippy::too_many_arguments)]
    fn forward_into(
        &self,
        obs: &[f32],
        obs_stride: usize,
        view_shape: [usize; 3],
        rows: usize,
        out: &mut [f32],
        out_stride: usize,
        out_start: usize,
        scratch: &mut Scratch,
    ) {
        let mut hidden = if self.convs.is_empty() {
            self.fc1.forward(obs, obs_stride, rows, scratch)
        } else {
            let input = self.conv_features(obs, obs_stride, view_shape, rows);
            self.fc1.forward(&input, self.fc1.d_in, rows, scratch)
        };
        relu(&mut hidden);
        let out = &mut out[out_start..];
        self.fc2.forward_into(&hidden, self.fc1.d_out, rows, out, out_stride);
        relu_columns(out, out_stride, self.fc2.d_out);
        scratch.give(hidden);
    }

    /// `[flatten(conv(view)); extra]` a row, the convolutions through burn as
    /// [`PatchEncoder::forward`] runs them.
    fn conv_features(&self, obs: &[f32], obs_stride: usize, [ch, h, w]: [usize; 3], rows: usize) -> Vec<f32> {
        let patch = ch * h * w;
        let device = self.convs[0].weight.device();
        let views = gather_columns(obs, obs_stride, 0..patch, rows);
        let mut x = (Tensor::<4>::from_data(TensorData::new(views, [rows, ch, h, w]), &device) - 0.5) * 2.0;
        for conv in &self.convs {
            x = relu_tensor(flops::conv(conv, x));
        }
        let flat = host_vec(x.flatten::<2>(1, 3));
        let width = self.fc1.d_in - self.extra;
        let mut input = Vec::with_capacity(rows * self.fc1.d_in);
        for r in 0..rows {
            input.extend_from_slice(&flat[r * width..(r + 1) * width]);
            input.extend_from_slice(&obs[r * obs_stride + patch..r * obs_stride + patch + self.extra]);
        }
        input
    }
}

/// Columns `cols` of `rows` rows `stride` wide, packed.
fn gather_columns(src: &[f32], stride: usize, cols: Range<usize>, rows: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows * cols.len());
    for r in 0..rows {
        out.extend_from_slice(&src[r * stride + cols.start..r * stride + cols.end]);
    }
    out
}

/// One LSTM cell ([`LstmCell`]): input and recurrent projections to `4·hidden`.
#[derive(Debug, Clone)]
pub struct HostLstm {
    input: HostLinear,
    recurrent: HostLinear,
}

impl HostLstm {
    fn new(cell: &LstmCell) -> Self {
        HostLstm {
            input: HostLinear::new(&cell.input),
            recurrent: HostLinear::new(&cell.recurrent),
        }
    }

    fn hidden(&self) -> usize {
        self.recurrent.d_in
    }

    /// h' of `rows × k` inputs sharing a state row (h[r], c[r]): input (r, j)'s gates are
    /// `proj[slot[r·k + j]] + h[r] · W_rec` — burn's `x_proj + rec` (the recurrent product
    /// broadcast over the k inputs) — gathered a tile at a time and updated while in cache
    /// ([`cell_tiles`]).
    #[allow(clippy::too_many_arguments)]
    fn shared_cell(
        &self,
        proj: &[f32],
        slot: &[usize],
        h: &[f32],
        c: &[f32],
        rows: usize,
        k: usize,
        out: CellOut,
        scratch: &mut Scratch,
    ) -> Vec<f32> {
        let rec = self.recurrent.forward(h, self.hidden(), rows, scratch);
        let gates = Gates::Gathered { proj, slot, rec: &rec };
        let (h_new, _) = cell_tiles(rows * k, gates, c, k, self.hidden(), out, scratch);
        scratch.give(rec);
        h_new
    }
}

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

/// A [`Brain`]'s weights on the host, for inference ([`crate::mission::Exec::Infer`]).
#[derive(Debug, Clone)]
pub struct HostBrain {
    v: HostEncoder,
    g1: HostEncoder,
    memory: HostLstm,
    stars: Vec<HostStar>,
    pub complete: Option<HostComplete>,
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
            g2: HostMlp::new(&brain.g2),
            classifier: HostMlp::new(&brain.classifier),
            hidden: brain.hidden,
            goal_hidden: brain.goal_hidden,
            classes: brain.classifier.fc2.weight.dims()[1],
        }
    }

    /// δ of the star library (0 for a Complete-⟨N⟩ model).
    pub fn delta(&self) -> usize {
        self.stars.len()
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
            let star = &self.stars[k - 1];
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

/// Gate rows a tile of [`cell_tiles`]: 32 rows of 4·128 gates are 64 KB, so the four
/// passes over a tile (activations, c', tanh(c'), ·σ(o)) read it from cache, not memory.
const TILE_ROWS: usize = 32;

/// Where [`cell_tiles`] reads a tile's pre-activations.
enum Gates<'a> {
    /// Gate rows already computed: activated and updated where they are.
    InPlace(&'a mut [f32]),
    /// Gate row j is `proj[slot[j]] + rec[j / k]` (its state's recurrent product), gathered
    /// into a tile buffer.
    Gathered {
        proj: &'a [f32],
        slot: &'a [usize],
        rec: &'a [f32],
    },
}

/// What [`cell_tiles`] returns of the updated cells.
#[derive(Clone, Copy, PartialEq)]
enum CellOut {
    /// h' and c' of every gate row.
    States,
    /// h' of every gate row (c' empty).
    Hidden,
    /// The mean of h' over each group of `k` consecutive gate rows (the rows sharing a
    /// state), `[n / k, hidden]`, in burn-flex's `mean_dim(1)` order `(0 + h_1 + … + h_k) / k`,
    /// summed while a tile's h' is in cache (c' empty).
    MeanOfGroups,
}

/// The cell update of `n` gate rows `[i, f, g, o]` (each `4·hidden`), gate row j sharing
/// cell state `c[j / k]`: `c' = σ(f)·c + σ(i)·tanh(g)`, `h' = σ(o)·tanh(c')`, a tile of
/// [`TILE_ROWS`] rows at a time, activated in place (each element's arithmetic is the same
/// in any order). Returns (h', c') as [`CellOut`] asks.
fn cell_tiles(n: usize, mut gates: Gates, c: &[f32], k: usize, hidden: usize, out: CellOut, scratch: &mut Scratch) -> (Vec<f32>, Vec<f32>) {
    let four = 4 * hidden;
    let mean = out == CellOut::MeanOfGroups;
    // a mean's h' lives a tile at a time in `h_tile`; its groups' means in `h`
    let mut h = scratch.to_overwrite(if mean { n / k } else { n } * hidden);
    let mut h_tile = if mean {
        scratch.to_overwrite(TILE_ROWS.min(n) * hidden)
    } else {
        Vec::new()
    };
    let mut c_new = if out == CellOut::States {
        scratch.to_overwrite(n * hidden)
    } else {
        Vec::new()
    };
    let mut buffer = match gates {
        Gates::Gathered { .. } => scratch.to_overwrite(TILE_ROWS.min(n) * four),
        Gates::InPlace(_) => Vec::new(),
    };
    for first in (0..n).step_by(TILE_ROWS) {
        let end = (first + TILE_ROWS).min(n);
        let tile: &mut [f32] = match &mut gates {
            Gates::InPlace(g) => {
                let tile = &mut g[first * four..end * four];
                activate_lstm_gates(tile, hidden);
                tile
            }
            Gates::Gathered { proj, slot, rec } => {
                let tile = &mut buffer[..(end - first) * four];
                activate_lstm_gates_of_sums(tile, proj, slot, rec, k, first, hidden);
                tile
            }
        };
        let c_out = if out == CellOut::States {
            &mut c_new[first * hidden..end * hidden]
        } else {
            &mut [][..]
        };
        let h_out = if mean {
            &mut h_tile[..(end - first) * hidden]
        } else {
            &mut h[first * hidden..end * hidden]
        };
        lstm_state_rows(tile, c, k, first, hidden, h_out, c_out);
        if mean {
            add_to_means(&h_tile[..(end - first) * hidden], first, k, hidden, &mut h);
        }
    }
    scratch.give_all([buffer, h_tile]);
    (h, c_new)
}

/// Adds h' of gate rows `first..` to their groups' means (`means[j / k]`), as burn-flex's
/// `mean_dim(1)`: a group's first row starts its sum at `0 + h` (written `h + 0.0`, the same
/// sum, so no mean needs zeroing first), and its last divides it by k.
fn add_to_means(h: &[f32], first: usize, k: usize, hidden: usize, means: &mut [f32]) {
    for (jt, row) in h.chunks_exact(hidden).enumerate() {
        let j = first + jt;
        let mean = &mut means[(j / k) * hidden..][..hidden];
        if j.is_multiple_of(k) {
            mean.iter_mut().zip(row).for_each(|(m, x)| *m = *x + 0.0);
        } else {
            mean.iter_mut().zip(row).for_each(|(m, x)| *m += *x);
        }
        if j % k == k - 1 {
            mean.iter_mut().for_each(|m| *m /= k as f32);
        }
    }
}
