//! The layers of the host networks: a linear layer as one gemm call, the MLP heads, the
//! encoders, and the LSTM cell's update over tiles of gate rows.

use burn::nn::Linear;
use burn::nn::conv::Conv2d;
use burn::prelude::*;
use burn::tensor::activation::relu as relu_tensor;
use std::ops::Range;

use super::Scratch;
use crate::brain::kernels::fastmath::{activate_lstm_gates, activate_lstm_gates_of_sums, lstm_state_rows};
use crate::brain::kernels::flops;
use crate::brain::{LstmCell, Mlp, PatchEncoder};

/// A linear layer's weight `[d_in, d_out]` (row-major) and bias, on the host.
#[derive(Debug, Clone)]
pub struct HostLinear {
    pub(super) weight: Vec<f32>,
    pub(super) bias: Option<Vec<f32>>,
    pub(super) d_in: usize,
    pub(super) d_out: usize,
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

    pub(super) fn add_bias(&self, out: &mut [f32], out_stride: usize, rows: usize) {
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
    pub(super) fn product(&self, x: &[f32], x_stride: usize, rows: usize, out: &mut [f32], out_stride: usize, accumulate: bool) {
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
    pub(super) unsafe fn product_to(&self, x: &[f32], x_stride: usize, rows: usize, out: *mut f32, out_stride: usize, accumulate: bool) {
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
    pub(super) fc1: HostLinear,
    pub(super) fc2: HostLinear,
}

impl HostMlp {
    pub(super) fn new(mlp: &Mlp) -> Self {
        HostMlp {
            fc1: HostLinear::new(&mlp.fc1),
            fc2: HostLinear::new(&mlp.fc2),
        }
    }

    pub(super) fn width(&self) -> usize {
        self.fc2.d_out
    }

    /// The MLP of columns `cols` of each `stride`-wide row of `x`: `[rows, d_out]`.
    pub(super) fn forward(&self, x: &[f32], stride: usize, cols: Range<usize>, rows: usize, scratch: &mut Scratch) -> Vec<f32> {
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
    pub(super) convs: Vec<Conv2d>,
    pub(super) fc1: HostLinear,
    pub(super) fc2: HostLinear,
    pub(super) extra: usize,
}

impl HostEncoder {
    /// `extra`: the inputs fc1 reads after the convolutions' output (G1's position: 2).
    pub(super) fn new(enc: &PatchEncoder, extra: usize) -> Self {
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
    pub(super) fn forward_into(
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
    pub(super) fn conv_features(&self, obs: &[f32], obs_stride: usize, [ch, h, w]: [usize; 3], rows: usize) -> Vec<f32> {
        let patch = ch * h * w;
        let device = self.convs[0].weight.device();
        let views = gather_columns(obs, obs_stride, 0..patch, rows);
        let mut x = (Tensor::<4>::from_data(TensorData::new(views, [rows, ch, h, w]), &device) - 0.5) * 2.0;
        for conv in &self.convs {
            x = relu_tensor(crate::brain::kernels::dense::conv(conv, x));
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
    pub(super) input: HostLinear,
    pub(super) recurrent: HostLinear,
}

impl HostLstm {
    pub(super) fn new(cell: &LstmCell) -> Self {
        HostLstm {
            input: HostLinear::new(&cell.input),
            recurrent: HostLinear::new(&cell.recurrent),
        }
    }

    pub(super) fn hidden(&self) -> usize {
        self.recurrent.d_in
    }

    /// h' of `rows × k` inputs sharing a state row (h[r], c[r]): input (r, j)'s gates are
    /// `proj[slot[r·k + j]] + h[r] · W_rec` — burn's `x_proj + rec` (the recurrent product
    /// broadcast over the k inputs) — gathered a tile at a time and updated while in cache
    /// ([`cell_tiles`]).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn shared_cell(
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

/// Gate rows a tile of [`cell_tiles`]: 32 rows of 4·128 gates are 64 KB, so the four
/// passes over a tile (activations, c', tanh(c'), ·σ(o)) read it from cache, not memory.
const TILE_ROWS: usize = 32;

/// Where [`cell_tiles`] reads a tile's pre-activations.
pub(super) enum Gates<'a> {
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
pub(super) enum CellOut {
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
pub(super) fn cell_tiles(
    n: usize,
    mut gates: Gates,
    c: &[f32],
    k: usize,
    hidden: usize,
    out: CellOut,
    scratch: &mut Scratch,
) -> (Vec<f32>, Vec<f32>) {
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
