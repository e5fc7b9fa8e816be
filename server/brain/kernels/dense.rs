//! Training's linear layers (`y = x·W + b`) as a burn backend extension, one product a
//! call each way. Why: burn-flex runs a `Linear` as a matmul into a fresh tensor from
//! `FlexTensor::empty` — a zero-filled `Vec<u8>` that cubecl then copies again to align it
//! (it records the byte vector's alignment, 1) — and then adds the bias as a second op; its
//! backward makes two more such products. In training that allocation was ~19 % of a step
//! (docs/PERFORMANCE.md). Here the product writes straight into an uninitialised
//! `Vec<f32>` that becomes the tensor without a copy, and the bias is added in place.
//!
//! The forward is burn-flex's to the bit: the same gemm call (operands, strides, α = 0,
//! β = 1; on the calling thread, as the binary keeps every product — gemm splits the
//! output, never the sums, so threads would not change a bit), then `out + b` element by
//! element. The backward is
//! `dx = dy·Wᵀ`, `dW = xᵀ·dy` and `db = Σ_rows dy` (burn's formulas, the sums in gemm's
//! order, so the gradients equal burn's up to rounding; `tests/brain.rs` compares them).
//! For `dx` the backward keeps Wᵀ, made once a rollout for each weight ([`kept_weight`])
//! and read by gemm in place, where gemm packed a copy of W for every step's product —
//! a cost of a training step that does not shrink with its batch; the sums are the same,
//! so the gradients keep their bits.
//! Other backends (ndarray; cubecl in a `wgpu` build) take the trait's default bodies,
//! burn's own `linear` and its backward.

#![cfg_attr(feature = "ndarray", allow(deprecated))]

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::nn::Linear;
use burn::nn::conv::Conv2d;
use burn::prelude::*;

use std::any::Any;
use std::cell::RefCell;
use std::collections::VecDeque;

use burn::backend::autodiff::NodeId;

use super::activations::elements;

#[backend_extension(
    Flex,
    Autodiff,
    NdArray: cfg(feature = "ndarray"),
    Cube: cfg(feature = "wgpu")
)]
pub trait Dense: Backend {
    /// `x·W + b` over the last axis of `x` (`[…, d_in]` by `[d_in, d_out]`).
    fn dense(x: FloatTensor<Self>, weight: FloatTensor<Self>, bias: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::linear(x, weight, Some(bias))
    }

    /// `x·W`, a layer without bias.
    fn dense_unbiased(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::linear(x, weight, None)
    }

    /// What the backward keeps beside W for the input's gradient, made once for every use
    /// of one weight tensor in a rollout ([`kept_weight`]): W itself unless a backend's
    /// [`Self::dense_x_backward`] reads another layout.
    fn kept_weight(weight: FloatTensor<Self>) -> FloatTensor<Self> {
        weight
    }

    /// `dy·Wᵀ` from W or what [`Self::kept_weight`] made of it: the input's gradient, shaped
    /// as the input.
    fn dense_x_backward(weight: FloatTensor<Self>, _kept: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::linear_x_backward(weight, grad)
    }

    /// `xᵀ·dy` over every leading axis: the weight's gradient `[d_in, d_out]`.
    fn dense_weight_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::linear_weight_backward(x, grad)
    }

    /// `Σ dy` over every leading axis: the bias's gradient `[d_out]`.
    fn dense_bias_backward(grad: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::linear_bias_backward(grad)
    }
}

/// One operand of [`product`]: element (r, c) is `data[r·row + c·col]`.
#[derive(Clone, Copy)]
struct Operand<'a> {
    data: &'a [f32],
    row: usize,
    col: usize,
}

impl<'a> Operand<'a> {
    /// A row-major matrix `width` wide.
    fn rows(data: &'a [f32], width: usize) -> Self {
        Operand { data, row: width, col: 1 }
    }

    /// The transpose of a row-major matrix `width` wide: element (r, c) is its (c, r).
    fn transposed(data: &'a [f32], width: usize) -> Self {
        Operand { data, row: 1, col: width }
    }

    /// The largest index element (rows − 1, cols − 1) reads.
    fn fits(&self, rows: usize, cols: usize) -> bool {
        rows == 0 || cols == 0 || (rows - 1) * self.row + (cols - 1) * self.col < self.data.len()
    }
}

/// `lhs·rhs` (`m × k` by `k × n`) into a new row-major `m × n` buffer, as burn-flex calls
/// gemm for a matmul (an unread destination, α = 0, β = 1).
fn product(m: usize, k: usize, n: usize, lhs: Operand, rhs: Operand) -> Vec<f32> {
    assert!(lhs.fits(m, k) && rhs.fits(k, n), "operands shorter than their shapes");
    let mut out = Vec::with_capacity(m * n);
    if k == 0 {
        out.resize(m * n, 0.0);
        return out;
    }
    // SAFETY: the assert keeps every element gemm reads inside the operands; `out` has room
    // for m·n elements, which gemm writes (it reads none: `read_dst` is false) before
    // `set_len` makes them readable.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            false,
            lhs.data.as_ptr(),
            lhs.col as isize,
            lhs.row as isize,
            rhs.data.as_ptr(),
            rhs.col as isize,
            rhs.row as isize,
            0.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
        out.set_len(m * n);
    }
    out
}

/// The most output elements for which gemm runs its small-matrix kernel (`m·n ≤ 16·16`);
/// that kernel's order of sums, and its matrix-vector one's, depend on the operands' strides.
const SMALL_PRODUCT: usize = 16 * 16;

/// The transpose of a row-major `rows × cols` matrix, row-major `cols × rows`, in tiles that
/// stay in L1 both ways.
fn transposed_copy(a: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    const TILE: usize = 16;
    let mut t = vec![0.0f32; rows * cols];
    for r0 in (0..rows).step_by(TILE) {
        for c0 in (0..cols).step_by(TILE) {
            for r in r0..(r0 + TILE).min(rows) {
                for c in c0..(c0 + TILE).min(cols) {
                    t[c * rows + r] = a[r * cols + c];
                }
            }
        }
    }
    t
}

fn tensor(values: Vec<f32>, dims: Vec<usize>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, dims))
}

/// `(rows, last)`: every leading axis folded into the rows.
fn rows_and_width(dims: &[usize]) -> (usize, usize) {
    let last = *dims.last().expect("at least one axis");
    (dims[..dims.len() - 1].iter().product(), last)
}

fn flex_dense(x: &FlexTensor, weight: &FlexTensor, bias: Option<&FlexTensor>) -> FlexTensor {
    let (rows, d_in) = rows_and_width(&x.shape());
    let (w_in, d_out) = (weight.shape()[0], weight.shape()[1]);
    assert_eq!(d_in, w_in, "dense: input width {d_in} for a weight of {w_in} rows");
    let (xs, ws) = (elements(x), elements(weight));
    let mut out = product(rows, d_in, d_out, Operand::rows(&xs, d_in), Operand::rows(&ws, d_out));
    if let Some(bias) = bias {
        let b = elements(bias);
        for row in out.chunks_exact_mut(d_out) {
            row.iter_mut().zip(b.iter()).for_each(|(o, b)| *o += *b);
        }
    }
    let mut dims = x.shape().to_vec();
    *dims.last_mut().expect("an axis") = d_out;
    tensor(out, dims)
}

impl Dense for Flex {
    fn dense(x: FlexTensor, weight: FlexTensor, bias: FlexTensor) -> FlexTensor {
        flex_dense(&x, &weight, Some(&bias))
    }

    fn dense_unbiased(x: FlexTensor, weight: FlexTensor) -> FlexTensor {
        flex_dense(&x, &weight, None)
    }

    /// Wᵀ, row-major `[d_out, d_in]`: gemm reads it in place, where it packed a copy of W
    /// for each of a rollout's products (a copy of every weight at every step, the cost of
    /// a step that does not shrink with the batch: docs/PERFORMANCE.md).
    fn kept_weight(weight: FlexTensor) -> FlexTensor {
        let (d_in, d_out) = (weight.shape()[0], weight.shape()[1]);
        let ws = elements(&weight);
        tensor(transposed_copy(&ws, d_in, d_out), vec![d_out, d_in])
    }

    fn dense_x_backward(weight: FlexTensor, kept: FlexTensor, grad: FlexTensor) -> FlexTensor {
        let (rows, d_out) = rows_and_width(&grad.shape());
        let d_in = weight.shape()[0];
        let gs = elements(&grad);
        // gemm sums a single row or a product this small in another order when Wᵀ is read in
        // place, so those read W, as the packed path did: the gradients keep its bits
        let dx = if rows <= 1 || rows * d_in <= SMALL_PRODUCT {
            product(
                rows,
                d_out,
                d_in,
                Operand::rows(&gs, d_out),
                Operand::transposed(&elements(&weight), d_out),
            )
        } else {
            product(rows, d_out, d_in, Operand::rows(&gs, d_out), Operand::rows(&elements(&kept), d_in))
        };
        let mut dims = grad.shape().to_vec();
        *dims.last_mut().expect("an axis") = d_in;
        tensor(dx, dims)
    }

    fn dense_weight_backward(x: FlexTensor, grad: FlexTensor) -> FlexTensor {
        let (rows, d_in) = rows_and_width(&x.shape());
        let (_, d_out) = rows_and_width(&grad.shape());
        let (xs, gs) = (elements(&x), elements(&grad));
        let dw = product(d_in, rows, d_out, Operand::transposed(&xs, d_in), Operand::rows(&gs, d_out));
        tensor(dw, vec![d_in, d_out])
    }

    fn dense_bias_backward(grad: FlexTensor) -> FlexTensor {
        let (_, d_out) = rows_and_width(&grad.shape());
        let gs = elements(&grad);
        let mut db = vec![0.0f32; d_out];
        for row in gs.chunks_exact(d_out) {
            db.iter_mut().zip(row).for_each(|(s, g)| *s += *g);
        }
        tensor(db, vec![d_out])
    }
}

#[cfg(feature = "ndarray")]
impl Dense for burn::backend::NdArray {}

#[cfg(feature = "wgpu")]
impl Dense for burn::backend::Cube {}

/// The backward of [`Dense::dense`]: x is kept for W's gradient, W for x's.
#[derive(Debug)]
struct DenseBackward;

/// x for W's gradient; W and its [`Dense::kept_weight`] for x's.
type Kept<B> = (Option<FloatTensor<B>>, Option<(FloatTensor<B>, FloatTensor<B>)>);

fn register_grads<B: Backend + Dense, const N: usize>(ops: Ops<Kept<B>, N>, grads: &mut Gradients) {
    let grad = grads.consume::<B>(&ops.node);
    let (x, weight) = ops.state;
    let [node_x, node_w, node_b] = std::array::from_fn(|i| ops.parents.get(i).cloned().flatten());
    // dy is [rows, d_out], W [d_in, d_out]: the products below, counted as they run.
    let (rows, d_out) = rows_and_width(&grad.shape());
    if let Some(node) = node_x {
        let (weight, kept) = weight.expect("kept for x");
        super::flops::add_product(rows, d_out, weight.shape()[0]);
        grads.register::<B>(node.id, B::dense_x_backward(weight, kept, grad.clone()));
    }
    if let Some(node) = node_w {
        let x = x.expect("kept for W");
        super::flops::add_product(rows_and_width(&x.shape()).1, rows, d_out);
        grads.register::<B>(node.id, B::dense_weight_backward(x, grad.clone()));
    }
    if let Some(node) = node_b {
        grads.register::<B>(node.id, B::dense_bias_backward(grad));
    }
}

impl<B: Backend + Dense> Backward<B, 3> for DenseBackward {
    type State = Kept<B>;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        register_grads::<B, 3>(ops, grads);
    }
}

impl<B: Backend + Dense> Backward<B, 2> for DenseBackward {
    type State = Kept<B>;

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        register_grads::<B, 2>(ops, grads);
    }
}

impl<B: Backend + Dense, C: CheckpointStrategy> Dense for Autodiff<B, C> {
    fn dense(x: FloatTensor<Self>, weight: FloatTensor<Self>, bias: FloatTensor<Self>) -> FloatTensor<Self> {
        let nodes = [x.node(), weight.node(), bias.node()];
        let keep = KeptFor::new::<B, C>(&x, &weight);
        let weight_id = weight.id();
        let (x, weight, bias) = (x.into_primitive(), weight.into_primitive(), bias.into_primitive());
        match <DenseBackward as Backward<B, 3>>::prepare::<C>(DenseBackward, nodes)
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let state = keep.state::<B>(&x, &weight, weight_id);
                prep.finish(state, B::dense(x, weight, bias))
            }
            OpsKind::UnTracked(prep) => prep.finish(B::dense(x, weight, bias)),
        }
    }

    fn dense_unbiased(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self> {
        let nodes = [x.node(), weight.node()];
        let keep = KeptFor::new::<B, C>(&x, &weight);
        let weight_id = weight.id();
        let (x, weight) = (x.into_primitive(), weight.into_primitive());
        match <DenseBackward as Backward<B, 2>>::prepare::<C>(DenseBackward, nodes)
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let state = keep.state::<B>(&x, &weight, weight_id);
                prep.finish(state, B::dense_unbiased(x, weight))
            }
            OpsKind::UnTracked(prep) => prep.finish(B::dense_unbiased(x, weight)),
        }
    }
}

/// Which operands the backward keeps: x only for W's gradient, W only for x's.
struct KeptFor {
    x: bool,
    weight: bool,
}

impl KeptFor {
    fn new<B: Backend, C: CheckpointStrategy>(x: &FloatTensor<Autodiff<B, C>>, weight: &FloatTensor<Autodiff<B, C>>) -> KeptFor {
        KeptFor {
            x: weight.is_tracked(),
            weight: x.is_tracked(),
        }
    }

    fn state<B: Backend + Dense>(&self, x: &FloatTensor<B>, weight: &FloatTensor<B>, weight_id: NodeId) -> Kept<B> {
        let weight = self.weight.then(|| (weight.clone(), kept_weight::<B>(weight_id, weight)));
        (self.x.then(|| x.clone()), weight)
    }
}

/// How many weights' [`Dense::kept_weight`] a thread remembers: more than a brain has
/// layers, so each is made once a rollout (a rollout's end forgets them all).
const KEPT_WEIGHTS: usize = 32;

thread_local! {
    /// The latest weights' [`Dense::kept_weight`], by the weight's autodiff node. A node's
    /// id is never reused and its tensor never changes, so an entry cannot go stale; the
    /// oldest is dropped when the list is full.
    static KEPT: RefCell<VecDeque<(NodeId, Box<dyn Any>)>> = const { RefCell::new(VecDeque::new()) };
}

/// Drops this thread's [`Dense::kept_weight`]s (a training rollout's end: its weights'
/// nodes are its own). The ops that use one keep their own reference.
pub fn forget_kept_weights() {
    KEPT.with_borrow_mut(VecDeque::clear);
}

/// [`Dense::kept_weight`] of the weight of node `id`, made on its first use on this thread.
fn kept_weight<B: Backend + Dense>(id: NodeId, weight: &FloatTensor<B>) -> FloatTensor<B> {
    KEPT.with_borrow_mut(|kept| {
        if let Some(t) = kept
            .iter()
            .find(|(k, _)| *k == id)
            .and_then(|(_, t)| t.downcast_ref::<FloatTensor<B>>())
        {
            return t.clone();
        }
        let t = B::kept_weight(weight.clone());
        if kept.len() == KEPT_WEIGHTS {
            kept.pop_front();
        }
        kept.push_back((id, Box::new(t.clone())));
        t
    })
}

/// `layer.forward(x)` through [`Dense`], its products counted from the shapes
/// ([`super::flops`]): 2 · rows · d_in · d_out, rows being every leading dimension.
pub fn linear<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    let dims = x.dims();
    let [d_in, d_out] = layer.weight.dims();
    super::flops::add_product(dims[..D - 1].iter().product(), d_in, d_out);
    dense(layer, x)
}

/// `conv.forward(x)` (burn's convolution), counted: 2 · output elements · (input channels
/// per group · kernel area).
pub fn conv(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let y = conv.forward(x);
    let [_, c_in_per_group, kh, kw] = conv.weight.dims();
    super::flops::add_convolution(y.shape().num_elements(), c_in_per_group * kh * kw);
    y
}

/// `layer.forward(x)` through [`Dense`].
pub fn dense<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    let (x, weight) = (x.into_dispatch(), layer.weight.val().into_dispatch());
    Tensor::from_dispatch(match &layer.bias {
        Some(bias) => <Dispatch as Dense>::dense(x, weight, bias.val().into_dispatch()),
        None => <Dispatch as Dense>::dense_unbiased(x, weight),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn matrix(rows: usize, cols: usize, seed: f32) -> Vec<f32> {
        (0..rows * cols).map(|i| (i as f32 * 0.37 + seed).sin() * 3.0).collect()
    }

    #[test]
    fn transposed_moves_every_element_across_partial_tiles() {
        let (rows, cols) = (19, 37);
        let a = matrix(rows, cols, 0.5);
        let t = transposed_copy(&a, rows, cols);
        for r in 0..rows {
            for c in 0..cols {
                assert_eq!(t[c * rows + r], a[r * cols + c], "({r}, {c})");
            }
        }
    }

    #[test]
    fn a_weight_is_transposed_once_until_the_rollout_forgets_it() {
        let w = tensor(matrix(8, 24, 0.1), vec![8, 24]);
        let (id, other) = (NodeId::new(), NodeId::new());
        let address = |t: &FlexTensor| elements(t).as_ptr();
        let first = kept_weight::<Flex>(id, &w);
        assert_eq!(first.shape().to_vec(), vec![24, 8]);
        assert_eq!(address(&kept_weight::<Flex>(id, &w)), address(&first), "the same node reuses it");
        assert_ne!(
            address(&kept_weight::<Flex>(other, &w)),
            address(&first),
            "another node has its own"
        );
        forget_kept_weights();
        let again = kept_weight::<Flex>(id, &w);
        assert_ne!(address(&again), address(&first), "made anew after the rollout forgot it");
        assert_eq!(elements(&again), elements(&first));
    }

    #[test]
    fn input_gradient_from_the_kept_transpose_is_the_packed_products_to_the_bit() {
        // shapes of a training shard: rows not a multiple of the vector width, d_in either way
        for (rows, d_in, d_out) in [
            (160, 96, 512),
            (37, 128, 40),
            (3, 17, 5),
            (16, 16, 9),
            (16, 17, 9),
            (1, 300, 40),
            (2, 300, 40),
        ] {
            let (w, dy) = (matrix(d_in, d_out, 1.0), matrix(rows, d_out, 2.0));
            let packed = product(rows, d_out, d_in, Operand::rows(&dy, d_out), Operand::transposed(&w, d_out));
            let weight = tensor(w.clone(), vec![d_in, d_out]);
            let kept = Flex::kept_weight(weight.clone());
            let dx = Flex::dense_x_backward(weight, kept, tensor(dy.clone(), vec![rows, d_out]));
            assert_eq!(dx.shape().to_vec(), vec![rows, d_in]);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&elements(&dx)), bits(&packed), "{rows} × {d_out} by {d_out} × {d_in}");
        }
    }
}
