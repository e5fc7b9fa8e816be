//! The LSTM's activations as a burn backend extension, so that training runs the same
//! vectorized kernels as inference ([`super::fastmath`]: the same bits in both). burn-flex
//! computes `sigmoid` and `tanh` one element at a time through libm, and burn's autodiff
//! computes them twice (its backward recomputes the forward from the saved input).
//!
//! [`LstmActivations`] has two ops, each with its backward: [`lstm_gate_activations`] (σ on
//! the i, f, o quarters of the last axis, tanh on g — one pass over the gates instead of a
//! narrow and an op per gate) and [`cell_tanh`]. On flex the forward runs in place with
//! the vectorized kernels, and the backward computes, element by element, burn's own
//! `sigmoid_backward` (`g·s·(1−s)`) and `tanh` backward (`g·(−t²+1)`) from the saved output
//! instead of a recomputed one (`tests/brain.rs` compares values and gradients with burn's
//! ops). Other backends — ndarray, and cubecl's GPUs in a `wgpu` build — get the
//! trait's default bodies, burn's own ops (the same up to the kernels' error, not the same bits).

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
use burn::tensor::Slice;

use super::fastmath::{activate_lstm_gates, tanh_in_place};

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
                Self::cell_tanh_backward(g.0, g.1),
                Self::sigmoid_backward(o.0, o.1),
            ],
            last,
        )
    }

    fn cell_tanh(x: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::float_tanh(x)
    }

    /// `grad·(−t²+1)`, burn's tanh backward, from the output `t`.
    fn cell_tanh_backward(output: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self> {
        let t2 = Self::float_mul(output.clone(), output);
        Self::float_mul(grad, Self::float_add_scalar(Self::float_neg(t2), 1f32.into()))
    }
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
        let four = *activated.shape().last().expect("gates have a last axis");
        let h = four / 4;
        let act = elements(&activated);
        with_elements(grad, |g| {
            for (grow, arow) in g.chunks_exact_mut(four).zip(act.chunks_exact(four)) {
                let (g_if, g_rest) = grow.split_at_mut(2 * h);
                let (g_g, g_o) = g_rest.split_at_mut(h);
                let (a_if, a_rest) = arow.split_at(2 * h);
                let (a_g, a_o) = a_rest.split_at(h);
                sigmoid_backward(g_if, a_if);
                tanh_backward(g_g, a_g);
                sigmoid_backward(g_o, a_o);
            }
        })
    }

    fn cell_tanh(x: FlexTensor) -> FlexTensor {
        with_elements(x, tanh_in_place)
    }

    fn cell_tanh_backward(output: FlexTensor, grad: FlexTensor) -> FlexTensor {
        let t = elements(&output);
        with_elements(grad, |g| tanh_backward(g, &t))
    }
}

/// `g ← g·s·(1−s)`: burn-flex's `sigmoid_backward`, same order.
fn sigmoid_backward(g: &mut [f32], s: &[f32]) {
    for (g, s) in g.iter_mut().zip(s) {
        *g = *g * s * (1.0 - s);
    }
}

/// `g ← g·(−t²+1)`: burn's tanh backward on flex (`powi(2)` is `t·t` there), same order.
fn tanh_backward(g: &mut [f32], t: &[f32]) {
    for (g, t) in g.iter_mut().zip(t) {
        *g *= -(t * t) + 1.0;
    }
}

#[cfg(feature = "ndarray")]
impl LstmActivations for burn::backend::NdArray {}

#[cfg(feature = "wgpu")]
impl LstmActivations for burn::backend::Cube {}

/// The backward of an elementwise op whose gradient is a function of its output.
#[derive(Debug)]
struct FromOutput<const GATES: bool>;

impl<B: Backend + LstmActivations, const GATES: bool> Backward<B, 1> for FromOutput<GATES> {
    type State = FloatTensor<B>;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let output = ops.state;
        unary::<B, _>(ops.parents, ops.node, grads, |grad| {
            if GATES {
                B::lstm_gate_activations_backward(output, grad)
            } else {
                B::cell_tanh_backward(output, grad)
            }
        });
    }
}

fn record<B: Backend + LstmActivations, C: CheckpointStrategy, const GATES: bool>(
    x: FloatTensor<Autodiff<B, C>>,
    forward: fn(FloatTensor<B>) -> FloatTensor<B>,
) -> FloatTensor<Autodiff<B, C>> {
    let node = x.node();
    match FromOutput::<GATES>.prepare::<C>([node]).compute_bound().stateful() {
        OpsKind::Tracked(prep) => {
            let out = forward(x.into_primitive());
            prep.finish(out.clone(), out)
        }
        OpsKind::UnTracked(prep) => prep.finish(forward(x.into_primitive())),
    }
}

impl<B: Backend + LstmActivations, C: CheckpointStrategy> LstmActivations for Autodiff<B, C> {
    fn lstm_gate_activations(gates: FloatTensor<Self>) -> FloatTensor<Self> {
        record::<B, C, true>(gates, B::lstm_gate_activations)
    }

    fn cell_tanh(x: FloatTensor<Self>) -> FloatTensor<Self> {
        record::<B, C, false>(x, B::cell_tanh)
    }
}

/// σ on the i, f, o gates, tanh on g, along the last axis (`[…, 4·hidden]`).
pub fn lstm_gate_activations<const D: usize>(gates: Tensor<D>) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as LstmActivations>::lstm_gate_activations(gates.into_dispatch()))
}

/// `tanh` through the vectorized kernel.
pub fn cell_tanh<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as LstmActivations>::cell_tanh(x.into_dispatch()))
}
