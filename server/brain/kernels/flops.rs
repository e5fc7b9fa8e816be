//! What the brain's arithmetic costs, counted from the shapes of what runs: every matrix
//! product and convolution of the networks reports its multiply-adds ×2 here
//! ([`super::dense::linear`], [`super::dense::conv`], the host path's products, a training
//! backward's `xᵀ·dy` and `dy·Wᵀ`) to a process-wide counter while [`counted`] runs; a
//! convolution's backward and element-wise work (activations, the state update, means) are
//! not counted. Only `mapswarm bench` turns counting on; otherwise each report is one
//! relaxed load. This module imports nothing of the brain: the kernels call it, never the
//! other way.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

static COUNTING: AtomicBool = AtomicBool::new(false);
static FLOPS: AtomicU64 = AtomicU64::new(0);

fn add(flops: usize) {
    FLOPS.fetch_add(flops as u64, Ordering::Relaxed);
}

/// Counts one product of `rows × d_in` by `d_in × d_out`: 2 · rows · d_in · d_out.
pub fn add_product(rows: usize, d_in: usize, d_out: usize) {
    if COUNTING.load(Ordering::Relaxed) {
        add(2 * rows * d_in * d_out);
    }
}

/// Counts one convolution: 2 · output elements · (input channels per group · kernel area).
pub fn add_convolution(output_elements: usize, inputs_per_output: usize) {
    if COUNTING.load(Ordering::Relaxed) {
        add(2 * output_elements * inputs_per_output);
    }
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
