//! One LSTM step with explicit state, gates fused into two matmuls (input and recurrent
//! projections to `4·hidden`), because robots exchange their states between steps.

use burn::module::Param;
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;

use super::kernels::activations::{lstm_gate_activations, lstm_pair_cells, lstm_state_update};
use super::kernels::dense::linear;
use super::kernels::pairs::Pairs;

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
        gate_ops(gates, c)
    }

    /// [`Self::step`] from the zero state (h = c = 0, a mission's first step) without the
    /// recurrent product: `0·W_h` is +0, and adding +0 changes no gate's value (a −0 gate
    /// pre-activation would become +0, which σ, tanh and `c' = σf·0 + σi·g̃` map to the
    /// same bits), so the step is [`Self::step`]'s to the bit, and its W_h gradient, a
    /// product of zeros, is not computed.
    ///
    /// # Shapes
    /// - x: `[rows, d_input]`; returns `(h', c')`, each `[rows, d_hidden]`
    pub fn step_from_zero(&self, x: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let rows = x.dims()[0];
        let hidden = self.recurrent.weight.dims()[0];
        let gates = linear(&self.input, x); // [rows, 4·hidden]
        let c = Tensor::zeros([rows, hidden], &gates.device());
        gate_ops(gates, c)
    }

    /// One step of the pairs of [`Pairs`]: `P` inputs a row sharing the row's state (a
    /// star's or Complete-⟨N⟩'s neighbours), from the projections `input(x)` (with its bias)
    /// of the distinct inputs, which the fusions compute once each; the recurrent product of
    /// a state is computed once and added to each of its pairs
    /// ([`super::kernels::pairs`]).
    ///
    /// # Shapes
    /// - proj: `[distinct, 4·d_hidden]`, h and c: `[rows, d_hidden]`
    /// - returns h' of every pair, zero where nobody is heard: `[rows, P·d_hidden]`
    pub fn step_pairs(&self, proj: Tensor<2>, h: Tensor<2>, c: Tensor<2>, pairs: Pairs) -> Tensor<2> {
        lstm_pair_cells(proj, linear(&self.recurrent, h), c, pairs)
    }
}

/// The LSTM's element-wise half as tensor ops (training records them; inference computes
/// the same on host buffers, [`super::HostBrain`]): the [`super::kernels::activations`] extension's
/// gate activations (fastmath's kernels, burn's backward formulas), then its state update
/// (`c' = σf·c + σi·g̃`, `h' = σo·tanh(c')` in one op with its own backward, where burn's ops
/// recorded seven, and the backward of `chunk` zero-filled a gates-sized gradient for each
/// quarter).
///
/// # Shapes
/// - gates: `[rows, 4·hidden]` pre-activations [i, f, g, o]; c: `[rows, hidden]`
/// - returns `(h', c')`, each `[rows, hidden]`
pub fn gate_ops(gates: Tensor<2>, c: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
    let rows = gates.dims()[0];
    let hc = lstm_state_update(lstm_gate_activations(gates), c, true); // [h'; c']: [2·rows, hidden]
    (hc.clone().narrow(0, 0, rows), hc.narrow(0, rows, rows))
}

/// [`gate_ops`] for `k` gate rows sharing one cell state. Returns h': `[rows, k, hidden]`.
pub fn shared_gate_ops(gates: Tensor<3>, c: Tensor<2>) -> Tensor<3> {
    let [rows, k, four] = gates.dims();
    let act = lstm_gate_activations(gates).reshape([rows * k, four]);
    lstm_state_update(act, c, false).reshape([rows, k, four / 4])
}
