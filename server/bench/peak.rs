//! The machine's FP32 ceiling, measured in the same run as the figures it bounds: a loop of
//! fused multiply-adds on registers only (independent chains, enough of them to cover the
//! instruction's latency on every FMA port), on every core at once. No real kernel can
//! execute more FLOPs a second than this; gemm's 1024³ product is the other yardstick.

use std::hint::black_box;
use std::time::Instant;

use crate::machine::FmaKernel;

impl FmaKernel {
    /// Runs `iters` rounds on this thread; returns the FLOPs executed (and a value the
    /// optimiser must keep).
    fn run(self, iters: u64) -> (f64, f32) {
        match self {
            // SAFETY: `detect` found the features each kernel is compiled for.
            #[cfg(target_arch = "x86_64")]
            FmaKernel::Avx512 => (iters as f64 * AVX512_FLOPS, unsafe { fma_avx512(iters) }),
            #[cfg(target_arch = "x86_64")]
            FmaKernel::Avx2 => (iters as f64 * AVX2_FLOPS, unsafe { fma_avx2(iters) }),
            _ => (iters as f64 * SCALAR_FLOPS, fma_scalar(iters)),
        }
    }
}

/// FLOPs a round: chains × lanes × 2.
const AVX512_FLOPS: f64 = (24 * 16 * 2) as f64;
const AVX2_FLOPS: f64 = (12 * 8 * 2) as f64;
const SCALAR_FLOPS: f64 = (8 * 2) as f64;

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn fma_avx512(iters: u64) -> f32 {
    use std::arch::x86_64::*;
    let (a, b) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
    let mut acc = [_mm512_set1_ps(1.0); 24];
    for _ in 0..iters {
        for x in acc.iter_mut() {
            *x = _mm512_fmadd_ps(*x, a, b);
        }
    }
    let sum = acc.iter().fold(_mm512_setzero_ps(), |s, x| _mm512_add_ps(s, *x));
    _mm512_reduce_add_ps(sum)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn fma_avx2(iters: u64) -> f32 {
    use std::arch::x86_64::*;
    let (a, b) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
    let mut acc = [_mm256_set1_ps(1.0); 12];
    for _ in 0..iters {
        for x in acc.iter_mut() {
            *x = _mm256_fmadd_ps(*x, a, b);
        }
    }
    let sum = acc.iter().fold(_mm256_setzero_ps(), |s, x| _mm256_add_ps(s, *x));
    let mut lanes = [0f32; 8];
    // SAFETY: `lanes` holds the 8 floats the store writes.
    unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), sum) };
    lanes.iter().sum()
}

fn fma_scalar(iters: u64) -> f32 {
    let mut acc = [1.0f32; 8];
    for _ in 0..iters {
        for x in acc.iter_mut() {
            *x = x.mul_add(0.999_999, 1e-7);
        }
    }
    acc.iter().sum()
}

/// The FMA peak of `threads` cores at once, GFLOP/s: the best of three rounds of `iters`
/// each a thread.
pub fn fma_peak_gflops(kernel: FmaKernel, threads: usize, iters: u64) -> f64 {
    let mut best = 0.0f64;
    for _ in 0..3 {
        let started = Instant::now();
        let done = crate::on_threads((0..threads.max(1)).collect(), |_| kernel.run(black_box(iters)));
        let seconds = started.elapsed().as_secs_f64();
        let flops: f64 = done.iter().map(|(f, keep)| black_box((f, keep)).0).sum();
        best = best.max(flops / seconds / 1e9);
    }
    best
}
