//! The LSTM's element-wise half as a burn backend extension, so that training runs the
//! same vectorized kernels as inference ([`super::fastmath`]: the same bits in both) and
//! records two ops a cell where burn's tensor ops recorded a dozen. burn-flex computes
//! `sigmoid` and `tanh` one element at a time through libm, burn's autodiff computes them
//! twice (its backward recomputes the forward from the saved input), and the backward of
//! `chunk` zero-fills a gates-sized gradient for each of the four gates.
//!
//! [`LstmActivations`] has two ops, each with its backward: [`lstm_gate_activations`] (σ on
//! the i, f, o quarters of the last axis, tanh on g, in place; its backward, burn's own
//! `sigmoid_backward` `g·s·(1−s)` and `tanh` backward `g·(−t²+1)`, from the saved output)
//! and [`lstm_state_update`] (`c' = σf·c + σi·g̃`, `h' = σo·tanh(c')` for gate rows sharing
//! a state row, in burn's order of operations: the same bits as burn's ops and the host
//! path; its backward recomputes `tanh(c')` and writes the gates' and the state's
//! gradients in one pass). `tests/brain.rs` compares values and gradients with burn's ops.
//! Other backends — ndarray, and cubecl's GPUs in a `wgpu` build — get the trait's default
//! bodies, burn's own ops (the same up to the kernels' error, not the same bits).

// burn 0.22 deprecates ndarray; it is here only for `bench --backend ndarray`
#![cfg_attr(feature = "ndarray", allow(deprecated))]

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, unary};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::prelude::*;
use burn::tensor::{FloatDType, IndexingUpdateOp, Slice};

use super::fastmath::{activate_lstm_gates, gate_activations_backward, lstm_state_rows, lstm_state_rows_backward};
use super::pairs::{Pairs, pair_cells, pair_cells_backward};

#[backend_extension(
    Flex,
    Autodiff,
    NdArray: cfg(feature = "ndarray"),
    Cube: cfg(feature = "wgpu")
)]
pub trait LstmActivations: Backend {
    /// σ on the first, second and fourth quarter of the last axis, tanh on the third.
    fn lstm_gate_activations(gates: FloatTensor<Self>) -> FloatTensor<Self> {
        let parts = quarters::<Self>(&gates);
        let [i, f, g, o] = parts.map(|s| Self::float_slice(gates.clone(), &s));
        Self::float_cat(
            vec![Self::sigmoid(i), Self::sigmoid(f), Self::float_tanh(g), Self::sigmoid(o)],
            gates.rank() - 1,
        )
    }

    /// The gradient of the pre-activations from the activated gates and their gradient.
    fn lstm_gate_activations_backward(activated: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self> {
        let parts = quarters::<Self>(&activated);
        let last = activated.rank() - 1;
        let [i, f, g, o] = parts.map(|s| (Self::float_slice(activated.clone(), &s), Self::float_slice(grad.clone(), &s)));
        Self::float_cat(
            vec![
                Self::sigmoid_backward(i.0, i.1),
                Self::sigmoid_backward(f.0, f.1),
                tanh_from_output_backward::<Self>(g.0, g.1),
                Self::sigmoid_backward(o.0, o.1),
            ],
            last,
        )
    }

    /// The cell's state update from activated gate rows `[σi, σf, g̃, σo]` (`[rows,
    /// 4·hidden]`) whose row r shares the cell state `c[r / k]` (`c`: `[rows / k, hidden]`):
    /// `c' = σf·c + σi·g̃`, `h' = σo·tanh(c')`. Returns h' `[rows, hidden]`, or, when
    /// `with_c`, h' stacked over c' `[2·rows, hidden]` (each half a contiguous block, so
    /// the ops that read them need no copy).
    fn lstm_state_update(act: FloatTensor<Self>, c: FloatTensor<Self>, with_c: bool) -> FloatTensor<Self> {
        let (rows, hidden) = (act.shape()[0], act.shape()[1] / 4);
        let states = c.shape()[0];
        let [i, f, g, o] = state_quarters::<Self>(act, &c);
        let c3 = Self::float_reshape(c, [states, 1, hidden].into());
        let c_new = Self::float_add(Self::float_mul(f, c3), Self::float_mul(i, g));
        let h = Self::float_mul(o, Self::float_tanh(c_new.clone()));
        let h = Self::float_reshape(h, [rows, hidden].into());
        if with_c {
            Self::float_cat(vec![h, Self::float_reshape(c_new, [rows, hidden].into())], 0)
        } else {
            h
        }
    }

    /// The gradients of [`Self::lstm_state_update`]'s `act` and `c` from its output's.
    fn lstm_state_update_backward(
        act: FloatTensor<Self>,
        c: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        with_c: bool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let (rows, hidden) = (act.shape()[0], act.shape()[1] / 4);
        let states = c.shape()[0];
        let [i, f, g, o] = state_quarters::<Self>(act, &c);
        let c3 = Self::float_reshape(c, [states, 1, hidden].into());
        let c_new = Self::float_add(Self::float_mul(f.clone(), c3.clone()), Self::float_mul(i.clone(), g.clone()));
        let t = Self::float_tanh(c_new);
        let k = rows / states.max(1);
        let half = |a: usize| {
            let rows_a_to_b = [Slice::new(a as isize, Some((a + rows) as isize), 1), Slice::new(0, None, 1)];
            Self::float_reshape(Self::float_slice(grad.clone(), &rows_a_to_b), [states, k, hidden].into())
        };
        let dh = half(0);
        let one_minus_t2 = Self::float_add_scalar(Self::float_neg(Self::float_mul(t.clone(), t.clone())), 1f32.into());
        let mut dc_new = Self::float_mul(Self::float_mul(dh.clone(), o), one_minus_t2);
        if with_c {
            dc_new = Self::float_add(dc_new, half(rows));
        }
        let d_act = Self::float_cat(
            vec![
                Self::float_mul(dc_new.clone(), g),
                Self::float_mul(dc_new.clone(), c3),
                Self::float_mul(dc_new.clone(), i),
                Self::float_mul(dh, t),
            ],
            2,
        );
        let dc = Self::float_sum_dim(Self::float_mul(dc_new, f), 1);
        (
            Self::float_reshape(d_act, [rows, 4 * hidden].into()),
            Self::float_reshape(dc, [states, hidden].into()),
        )
    }

    /// Complete-⟨N⟩'s cell over every pair ([`super::pairs`]): pair j of row r has the gates
    /// `proj[slot j] + rec[r]` and the state `c[r]`; returns its h', zero where nobody fills
    /// the slot, `[rows, per_row·hidden]`. (`proj`: `[distinct, 4·hidden]`, `rec`: `[rows,
    /// 4·hidden]`, `c`: `[rows, hidden]`.) The default body is the op chain it replaces.
    fn lstm_pair_cells(proj: FloatTensor<Self>, rec: FloatTensor<Self>, c: FloatTensor<Self>, pairs: Pairs) -> FloatTensor<Self> {
        let (rows, hidden) = (c.shape()[0], c.shape()[1]);
        let act = pair_gates_by_ops::<Self>(proj, rec, &pairs);
        let h = Self::lstm_state_update(act, c, false); // [pairs, hidden]
        let mask = Self::float_from_data(TensorData::new(pairs.mask(), [pairs.len(), 1]), &h.device());
        Self::float_reshape(Self::float_mul(h, mask), [rows, pairs.per_row() * hidden].into())
    }

    /// The gradients of [`Self::lstm_pair_cells`]' `proj`, `rec` and `c` from its output's.
    fn lstm_pair_cells_backward(
        proj: FloatTensor<Self>,
        rec: FloatTensor<Self>,
        c: FloatTensor<Self>,
        pairs: Pairs,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (rows, hidden) = (c.shape()[0], c.shape()[1]);
        let (distinct, four) = (proj.shape()[0], proj.shape()[1]);
        let device = proj.device();
        let act = pair_gates_by_ops::<Self>(proj, rec, &pairs);
        let mask = Self::float_from_data(TensorData::new(pairs.mask(), [pairs.len(), 1]), &device);
        let g_h = Self::float_mul(Self::float_reshape(grad, [pairs.len(), hidden].into()), mask);
        let (d_act, dc) = Self::lstm_state_update_backward(act.clone(), c, g_h, false);
        let d_gates = Self::lstm_gate_activations_backward(act, d_act); // [pairs, 4·hidden]
        let per_rows = Self::float_reshape(d_gates.clone(), [rows, pairs.per_row(), four].into());
        let d_rec = Self::float_reshape(Self::float_sum_dim(per_rows, 1), [rows, four].into());
        let slot = Self::int_from_data(TensorData::new(pairs.slot_indices(), [pairs.len()]), &device);
        let zeros = Self::float_zeros([distinct, four].into(), &device, FloatDType::F32);
        let d_proj = Self::float_select_assign(zeros, 0, slot, d_gates, IndexingUpdateOp::Add);
        (d_proj, d_rec, dc)
    }
}

/// The activated gates of every pair, `[pairs, 4·hidden]`, by burn's ops.
fn pair_gates_by_ops<B: LstmActivations>(proj: FloatTensor<B>, rec: FloatTensor<B>, pairs: &Pairs) -> FloatTensor<B> {
    let (rows, four) = (rec.shape()[0], rec.shape()[1]);
    let slot = B::int_from_data(TensorData::new(pairs.slot_indices(), [pairs.len()]), &proj.device());
    let x = B::float_reshape(B::float_select(proj, 0, slot), [rows, pairs.per_row(), four].into());
    let gates = B::float_add(x, B::float_reshape(rec, [rows, 1, four].into()));
    B::float_reshape(B::lstm_gate_activations(gates), [pairs.len(), four].into())
}

/// `grad·(−t²+1)`, burn's tanh backward, from the output `t`.
fn tanh_from_output_backward<B: Backend>(output: FloatTensor<B>, grad: FloatTensor<B>) -> FloatTensor<B> {
    let t2 = B::float_mul(output.clone(), output);
    B::float_mul(grad, B::float_add_scalar(B::float_neg(t2), 1f32.into()))
}

/// Slices of the four gates `[i, f, g, o]` along the last axis.
fn quarters<B: Backend>(t: &FloatTensor<B>) -> [Vec<Slice>; 4] {
    let dims = t.shape().to_vec();
    let last = dims.len() - 1;
    let h = dims[last] / 4;
    std::array::from_fn(|q| {
        dims.iter()
            .enumerate()
            .map(|(d, &n)| {
                let (a, b) = if d == last { (q * h, (q + 1) * h) } else { (0, n) };
                Slice::new(a as isize, Some(b as isize), 1)
            })
            .collect()
    })
}

/// The activated gates `[rows, 4·hidden]` as `[states, k, hidden]` quarters, `states` the
/// rows of `c`.
fn state_quarters<B: Backend>(act: FloatTensor<B>, c: &FloatTensor<B>) -> [FloatTensor<B>; 4] {
    let (rows, four) = (act.shape()[0], act.shape()[1]);
    let states = c.shape()[0];
    let act = B::float_reshape(act, [states, rows / states.max(1), four].into());
    quarters::<B>(&act).map(|s| B::float_slice(act.clone(), &s))
}

/// The tensor's elements as one mutable contiguous slice (copied first if shared or strided).
fn with_elements(t: FlexTensor, f: impl FnOnce(&mut [f32])) -> FlexTensor {
    let mut t = if t.is_contiguous() { t } else { t.to_contiguous() };
    let (start, end) = t.layout().contiguous_offsets().expect("contiguous");
    f(&mut t.storage_mut::<f32>()[start..end]);
    t
}

pub(super) fn elements(t: &FlexTensor) -> std::borrow::Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(s) => std::borrow::Cow::Borrowed(s),
        None => std::borrow::Cow::Owned(t.to_contiguous().as_slice::<f32>().expect("contiguous").to_vec()),
    }
}

impl LstmActivations for Flex {
    fn lstm_gate_activations(gates: FlexTensor) -> FlexTensor {
        let hidden = *gates.shape().last().expect("gates have a last axis") / 4;
        with_elements(gates, |v| activate_lstm_gates(v, hidden))
    }

    fn lstm_gate_activations_backward(activated: FlexTensor, grad: FlexTensor) -> FlexTensor {
        let h = *activated.shape().last().expect("gates have a last axis") / 4;
        let act = elements(&activated);
        with_elements(grad, |g| gate_activations_backward(g, &act, h))
    }

    fn lstm_state_update(act: FlexTensor, c: FlexTensor, with_c: bool) -> FlexTensor {
        let (rows, hidden) = (act.shape()[0], act.shape()[1] / 4);
        let k = rows / c.shape()[0].max(1);
        let stacked = if with_c { 2 * rows } else { rows };
        // c' = σf·c + σi·g̃ (burn: `f * c + i * g`), then h' = σo·tanh(c') (`o * tanh(c')`)
        let mut out = vec![0.0f32; stacked * hidden];
        let (h, c_new) = out.split_at_mut(rows * hidden);
        lstm_state_rows(&elements(&act), &elements(&c), k, 0, hidden, h, c_new);
        FlexTensor::from_data(TensorData::new(out, [stacked, hidden]))
    }

    fn lstm_state_update_backward(act: FlexTensor, c: FlexTensor, grad: FlexTensor, with_c: bool) -> (FlexTensor, FlexTensor) {
        let (rows, hidden) = (act.shape()[0], act.shape()[1] / 4);
        let states = c.shape()[0];
        let k = rows / states.max(1);
        let mut d_act = vec![0.0f32; rows * 4 * hidden];
        let mut dc = vec![0.0f32; states * hidden];
        // the gradient of h' (rows 0..rows) and, when `with_c`, of c' (rows rows..2·rows)
        let g = elements(&grad);
        let (g_h, g_c) = g.split_at(rows * hidden);
        let g_c = if with_c { g_c } else { &[][..] };
        lstm_state_rows_backward(&elements(&act), &elements(&c), k, hidden, g_h, g_c, &mut d_act, &mut dc);
        (
            FlexTensor::from_data(TensorData::new(d_act, [rows, 4 * hidden])),
            FlexTensor::from_data(TensorData::new(dc, [states, hidden])),
        )
    }

    fn lstm_pair_cells(proj: FlexTensor, rec: FlexTensor, c: FlexTensor, pairs: Pairs) -> FlexTensor {
        let (rows, hidden) = (c.shape()[0], c.shape()[1]);
        let h = pair_cells(&elements(&proj), &elements(&rec), &elements(&c), &pairs, hidden);
        FlexTensor::from_data(TensorData::new(h, [rows, pairs.per_row() * hidden]))
    }

    fn lstm_pair_cells_backward(
        proj: FlexTensor,
        rec: FlexTensor,
        c: FlexTensor,
        pairs: Pairs,
        grad: FlexTensor,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        let (shape_proj, shape_rec, shape_c) = (proj.shape().to_vec(), rec.shape().to_vec(), c.shape().to_vec());
        let hidden = shape_c[1];
        let (d_proj, d_rec, dc) = pair_cells_backward(&elements(&proj), &elements(&rec), &elements(&c), &pairs, hidden, &elements(&grad));
        let tensor = |v: Vec<f32>, shape: Vec<usize>| FlexTensor::from_data(TensorData::new(v, shape));
        (tensor(d_proj, shape_proj), tensor(d_rec, shape_rec), tensor(dc, shape_c))
    }
}

#[cfg(feature = "ndarray")]
impl LstmActivations for burn::backend::NdArray {}

#[cfg(feature = "wgpu")]
impl LstmActivations for burn::backend::Cube {}

/// The backward of the gate activations: the gradient is a function of their output.
#[derive(Debug)]
struct GatesFromOutput;

impl<B: Backend + LstmActivations> Backward<B, 1> for GatesFromOutput {
    type State = FloatTensor<B>;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let output = ops.state;
        unary::<B, _>(ops.parents, ops.node, grads, |grad| B::lstm_gate_activations_backward(output, grad));
    }
}

/// The backward of [`LstmActivations::lstm_state_update`]: it keeps the activated gates
/// and the cell state, and recomputes `tanh(c')`.
#[derive(Debug)]
struct StateUpdate {
    with_c: bool,
}

impl<B: Backend + LstmActivations> Backward<B, 2> for StateUpdate {
    type State = (FloatTensor<B>, FloatTensor<B>);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = grads.consume::<B>(&ops.node);
        let (act, c) = ops.state;
        let (d_act, dc) = B::lstm_state_update_backward(act, c, grad, self.with_c);
        let [node_act, node_c] = ops.parents;
        if let Some(node) = node_act {
            grads.register::<B>(node.id, d_act);
        }
        if let Some(node) = node_c {
            grads.register::<B>(node.id, dc);
        }
    }
}

/// The backward of [`LstmActivations::lstm_pair_cells`]: it keeps the op's inputs (a few
/// rows each) and recomputes the pairs.
#[derive(Debug)]
struct PairCellsBackward {
    pairs: Pairs,
}

impl<B: Backend + LstmActivations> Backward<B, 3> for PairCellsBackward {
    type State = (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = grads.consume::<B>(&ops.node);
        let (proj, rec, c) = ops.state;
        let (d_proj, d_rec, dc) = B::lstm_pair_cells_backward(proj, rec, c, self.pairs, grad);
        for (node, d) in ops.parents.into_iter().zip([d_proj, d_rec, dc]) {
            if let Some(node) = node {
                grads.register::<B>(node.id, d);
            }
        }
    }
}

impl<B: Backend + LstmActivations, C: CheckpointStrategy> LstmActivations for Autodiff<B, C> {
    fn lstm_gate_activations(gates: FloatTensor<Self>) -> FloatTensor<Self> {
        let node = gates.node();
        match GatesFromOutput.prepare::<C>([node]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let out = B::lstm_gate_activations(gates.into_primitive());
                prep.finish(out.clone(), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::lstm_gate_activations(gates.into_primitive())),
        }
    }

    fn lstm_state_update(act: FloatTensor<Self>, c: FloatTensor<Self>, with_c: bool) -> FloatTensor<Self> {
        let nodes = [act.node(), c.node()];
        let (act, c) = (act.into_primitive(), c.into_primitive());
        match (StateUpdate { with_c }).prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let state = (act.clone(), c.clone());
                prep.finish(state, B::lstm_state_update(act, c, with_c))
            }
            OpsKind::UnTracked(prep) => prep.finish(B::lstm_state_update(act, c, with_c)),
        }
    }

    fn lstm_pair_cells(proj: FloatTensor<Self>, rec: FloatTensor<Self>, c: FloatTensor<Self>, pairs: Pairs) -> FloatTensor<Self> {
        let nodes = [proj.node(), rec.node(), c.node()];
        let (proj, rec, c) = (proj.into_primitive(), rec.into_primitive(), c.into_primitive());
        match (PairCellsBackward { pairs: pairs.clone() })
            .prepare::<C>(nodes)
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let state = (proj.clone(), rec.clone(), c.clone());
                prep.finish(state, B::lstm_pair_cells(proj, rec, c, pairs))
            }
            OpsKind::UnTracked(prep) => prep.finish(B::lstm_pair_cells(proj, rec, c, pairs)),
        }
    }
}

/// σ on the i, f, o gates, tanh on g, along the last axis (`[…, 4·hidden]`).
pub fn lstm_gate_activations<const D: usize>(gates: Tensor<D>) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as LstmActivations>::lstm_gate_activations(gates.into_dispatch()))
}

/// [`LstmActivations::lstm_state_update`]: h' `[rows, hidden]` (or `[h'; c']`) of activated
/// gate rows `[rows, 4·hidden]` sharing the state rows `c` `[rows / k, hidden]`.
pub fn lstm_state_update(act: Tensor<2>, c: Tensor<2>, with_c: bool) -> Tensor<2> {
    Tensor::from_dispatch(<Dispatch as LstmActivations>::lstm_state_update(
        act.into_dispatch(),
        c.into_dispatch(),
        with_c,
    ))
}

/// [`LstmActivations::lstm_pair_cells`]: h' of every (row, slot) pair `[rows, per_row·hidden]`.
pub fn lstm_pair_cells(proj: Tensor<2>, rec: Tensor<2>, c: Tensor<2>, pairs: Pairs) -> Tensor<2> {
    Tensor::from_dispatch(<Dispatch as LstmActivations>::lstm_pair_cells(
        proj.into_dispatch(),
        rec.into_dispatch(),
        c.into_dispatch(),
        pairs,
    ))
}
