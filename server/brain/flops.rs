//! What the brain's arithmetic costs, counted from what runs: every matrix product and
//! convolution of the networks goes through [`linear`] or [`conv`], which add the
//! product's multiply-adds ×2 — from the shapes of the tensors it is given, so the count
//! follows the layers and the batch as they are — to a process-wide counter while
//! [`counted`] runs. A training backward counts its products too, where [`super::dense`]
//! registers them (`xᵀ·dy` for each weight, `dy·Wᵀ` for each input that needs a
//! gradient; a convolution's backward is not counted). Element-wise work (activations,
//! the state update, means) is not counted. Only `mapswarm bench` turns counting on; otherwise each call is one relaxed
//! load.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use burn::nn::Linear;
use burn::nn::conv::Conv2d;
use burn::prelude::*;

static COUNTING: AtomicBool = AtomicBool::new(false);
static FLOPS: AtomicU64 = AtomicU64::new(0);

fn add(flops: usize) {
    FLOPS.fetch_add(flops as u64, Ordering::Relaxed);
}

/// `layer.forward(x)` (through [`super::dense`]), counted: 2 · rows · d_in · d_out, rows being every leading dimension.
pub fn linear<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    if COUNTING.load(Ordering::Relaxed) {
        let dims = x.dims();
        let rows: usize = dims[..D - 1].iter().product();
        let [d_in, d_out] = layer.weight.dims();
        add(2 * rows * d_in * d_out);
    }
    super::dense::dense(layer, x)
}

/// Counts one product of `rows × d_in` by `d_in × d_out` (the host inference path's
/// products, [`super::host::HostLinear`]).
pub fn add_product(rows: usize, d_in: usize, d_out: usize) {
    if COUNTING.load(Ordering::Relaxed) {
        add(2 * rows * d_in * d_out);
    }
}

/// `conv.forward(x)`, counted: 2 · output elements · (input channels per group · kernel area).
pub fn conv(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let y = conv.forward(x);
    if COUNTING.load(Ordering::Relaxed) {
        let [_, c_in_per_group, kh, kw] = conv.weight.dims();
        add(2 * y.shape().num_elements() * c_in_per_group * kh * kw);
    }
    y
}

/// Runs `f` with counting on: its result and the FLOPs its products executed (on every
/// thread; run nothing else meanwhile).
pub fn counted<R>(f: impl FnOnce() -> R) -> (R, u64) {
    FLOPS.store(0, Ordering::SeqCst);
    COUNTING.store(true, Ordering::SeqCst);
    let out = f();
    COUNTING.store(false, Ordering::SeqCst);
    (out, FLOPS.swap(0, Ordering::SeqCst))
}
