//! One LSTM step with explicit state, gates fused into two matmuls (input and recurrent
//! projections to `4·hidden`), because robots exchange their states between steps.

use burn::module::Param;
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;

use super::exact_ops::{exact_tanh, lstm_gate_activations};
use super::fastmath::{activate_lstm_gates, tanh_in_place};
use super::flops::linear;

#[derive(Config, Debug)]
pub struct LstmCellConfig {
    pub d_input: usize,
    pub d_hidden: usize,
}

/// `(h, c) ← LSTM(x, (h, c))`.
#[derive(Module, Debug)]
pub struct LstmCell {
    /// x → [i, f, g, o] pre-activations.
    pub input: Linear,
    /// h → [i, f, g, o] pre-activations (no bias: `input` has it).
    pub recurrent: Linear,
}

impl LstmCellConfig {
    pub fn init(&self, device: &Device) -> LstmCell {
        let mut input = LinearConfig::new(self.d_input, 4 * self.d_hidden).init(device);
        // Forget-gate bias 1: the cell starts out remembering, which speeds up learning.
        let h = self.d_hidden;
        let bias: Vec<f32> = (0..4 * h).map(|k| if (h..2 * h).contains(&k) { 1.0 } else { 0.0 }).collect();
        input.bias = Some(Param::from_tensor(Tensor::from_data(TensorData::new(bias, [4 * h]), device)));
        LstmCell {
            input,
            recurrent: LinearConfig::new(h, 4 * h).with_bias(false).init(device),
        }
    }
}

impl LstmCell {
    /// # Shapes
    /// - x: `[rows, d_input]`, h and c: `[rows, d_hidden]`
    /// - returns `(h', c')`, each `[rows, d_hidden]`
    pub fn step(&self, x: Tensor<2>, h: Tensor<2>, c: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let gates = linear(&self.input, x) + linear(&self.recurrent, h); // [rows, 4·hidden]
        if gates.is_autodiff() {
            gate_ops(gates, c)
        } else {
            gate_fused(gates, c)
        }
    }

    /// One step of `k` inputs that share one state: the recurrent projection of the state is
    /// computed once per row and broadcast over its `k` inputs (a star's neighbours).
    ///
    /// # Shapes
    /// - x: `[rows, k, d_input]`, h and c: `[rows, d_hidden]`
    /// - returns h': `[rows, k, d_hidden]`
    pub fn step_shared_state(&self, x: Tensor<3>, h: Tensor<2>, c: Tensor<2>) -> Tensor<3> {
        self.step_shared_state_projected(linear(&self.input, x), h, c)
    }

    /// [`Self::step_shared_state`] from the inputs' projections `input(x)` (with its bias).
    ///
    /// # Shapes
    /// - x_proj: `[rows, k, 4·d_hidden]`, h and c: `[rows, d_hidden]`
    /// - returns h': `[rows, k, d_hidden]`
    pub fn step_shared_state_projected(&self, x_proj: Tensor<3>, h: Tensor<2>, c: Tensor<2>) -> Tensor<3> {
        let gates = x_proj + linear(&self.recurrent, h).unsqueeze_dim::<3>(1); // [rows, k, 4·hidden]
        if gates.is_autodiff() {
            shared_gate_ops(gates, c)
        } else {
            shared_gate_fused(gates, c)
        }
    }
}

/// The LSTM's element-wise half as tensor ops (training: autodiff records them). The
/// activations are the [`super::exact_ops`] extension ops: burn's values and gradients,
/// vectorized.
///
/// # Shapes
/// - gates: `[rows, 4·hidden]` pre-activations [i, f, g, o]; c: `[rows, hidden]`
/// - returns `(h', c')`, each `[rows, hidden]`
pub fn gate_ops(gates: Tensor<2>, c: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
    let [i, f, g, o]: [Tensor<2>; 4] = lstm_gate_activations(gates).chunk(4, 1).try_into().expect("four gates");
    let c = f * c + i * g; // [rows, hidden]
    let h = o * exact_tanh(c.clone()); // [rows, hidden]
    (h, c)
}

/// [`gate_ops`] for `k` gate rows sharing one cell state. Returns h': `[rows, k, hidden]`.
pub fn shared_gate_ops(gates: Tensor<3>, c: Tensor<2>) -> Tensor<3> {
    let [i, f, g, o]: [Tensor<3>; 4] = lstm_gate_activations(gates).chunk(4, 2).try_into().expect("four gates");
    let c = f * c.unsqueeze_dim::<3>(1) + i * g; // [rows, k, hidden]
    o * exact_tanh(c) // [rows, k, hidden]
}

/// [`gate_ops`] over host memory, for inference: the same scalar arithmetic in the same
/// order (vectorized `sigmoid` and `tanh` equal to burn-flex's through
/// libm, see [`super::fastmath`]), so results are bit-identical, without the nine tensor ops, their
/// buffers and passes.
pub fn gate_fused(gates: Tensor<2>, c: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
    let device = gates.device();
    let [rows, four] = gates.dims();
    let hidden = four / 4;
    let mut g = host(gates);
    let c = host(c);
    let (h_out, c_out) = cell_rows(&mut g, &c, rows, 1, hidden, true);
    (
        Tensor::from_data(TensorData::new(h_out, [rows, hidden]), &device),
        Tensor::from_data(TensorData::new(c_out, [rows, hidden]), &device),
    )
}

/// [`shared_gate_ops`] over host memory (see [`gate_fused`]).
pub fn shared_gate_fused(gates: Tensor<3>, c: Tensor<2>) -> Tensor<3> {
    let device = gates.device();
    let [rows, k, four] = gates.dims();
    let hidden = four / 4;
    let mut g = host(gates);
    let c = host(c);
    let (h_out, _) = cell_rows(&mut g, &c, rows, k, hidden, false);
    Tensor::from_data(TensorData::new(h_out, [rows, k, hidden]), &device)
}

/// Gate rows a tile of [`cell_rows`]: 32 rows of 4·128 gates are 64 KB, so the four
/// passes over a tile (activations, c', tanh(c'), ·σ(o)) read it from cache, not memory.
const TILE_ROWS: usize = 32;

/// The cell update of `rows × k` gate rows `[i, f, g, o]` (each `4·hidden`), row r's `k`
/// rows sharing cell state `c[r]`: `c' = σ(f)·c + σ(i)·tanh(g)`, `h' = σ(o)·tanh(c')`.
/// The gates are activated in place, a tile of rows at a time (each element's arithmetic
/// is the same in any order). Returns (h', c') as `[rows·k, hidden]` (c' empty unless
/// `keep_c`).
pub(super) fn cell_rows(g: &mut [f32], c: &[f32], rows: usize, k: usize, hidden: usize, keep_c: bool) -> (Vec<f32>, Vec<f32>) {
    let n = rows * k;
    let four = 4 * hidden;
    let mut h = Vec::with_capacity(n * hidden);
    let mut c_new = Vec::with_capacity(if keep_c { n * hidden } else { 0 });
    for (t, tile) in g[..n * four].chunks_mut(TILE_ROWS * four).enumerate() {
        activate_lstm_gates(tile, hidden);
        // c' row by row into h's buffer (kept aside when asked for), then h' = tanh(c')·σ(o)
        let start = h.len();
        for (jt, row) in tile.chunks_exact(four).enumerate() {
            let j = t * TILE_ROWS + jt;
            let c_row = &c[(j / k) * hidden..(j / k + 1) * hidden];
            let (si, rest) = row.split_at(hidden);
            let (sf, rest) = rest.split_at(hidden);
            let tg = &rest[..hidden];
            h.extend((0..hidden).map(|q| sf[q] * c_row[q] + si[q] * tg[q]));
        }
        if keep_c {
            c_new.extend_from_slice(&h[start..]);
        }
        tanh_in_place(&mut h[start..]);
        for (row, hv) in tile.chunks_exact(four).zip(h[start..].chunks_exact_mut(hidden)) {
            for (h, o) in hv.iter_mut().zip(&row[3 * hidden..]) {
                *h *= *o; // o·h = h·o exactly
            }
        }
    }
    (h, c_new)
}

fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().expect("f32 tensor")
}
