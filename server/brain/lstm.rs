//! One LSTM step with explicit state, gates fused into two matmuls (input and recurrent
//! projections to `4·hidden`), because robots exchange their states between steps.

use burn::module::Param;
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::{sigmoid, tanh};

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
        let gates = self.input.forward(x) + self.recurrent.forward(h); // [rows, 4·hidden]
        let [i, f, g, o]: [Tensor<2>; 4] = gates.chunk(4, 1).try_into().expect("four gates");
        let c = sigmoid(f) * c + sigmoid(i) * tanh(g); // [rows, hidden]
        let h = sigmoid(o) * tanh(c.clone()); // [rows, hidden]
        (h, c)
    }
}

impl LstmCell {
    /// One step of `k` inputs that share one state: the recurrent projection of the state is
    /// computed once per row and broadcast over its `k` inputs (a star's neighbours).
    ///
    /// # Shapes
    /// - x: `[rows, k, d_input]`, h and c: `[rows, d_hidden]`
    /// - returns h': `[rows, k, d_hidden]`
    pub fn step_shared_state(&self, x: Tensor<3>, h: Tensor<2>, c: Tensor<2>) -> Tensor<3> {
        let gates = self.input.forward(x) + self.recurrent.forward(h).unsqueeze_dim::<3>(1); // [rows, k, 4·hidden]
        let [i, f, g, o]: [Tensor<3>; 4] = gates.chunk(4, 2).try_into().expect("four gates");
        let c = sigmoid(f) * c.unsqueeze_dim::<3>(1) + sigmoid(i) * tanh(g); // [rows, k, hidden]
        sigmoid(o) * tanh(c) // [rows, k, hidden]
    }
}
