//! `tanh` and `sigmoid` over a slice, vectorized, equal bit for bit to what burn-flex
//! computes per element through glibc's scalar `tanhf` and `expf`. Why: the LSTM gates' `tanh` was over 40 % of an evaluation
//! (profile in docs/PERFORMANCE.md), one libm call per element. glibc 2.36's `tanhf` is
//! fdlibm's (`tanh(x) = ±(1 − 2/(expm1(2|x|) + 2))`, or `−t/(t + 2)` with `t = expm1(−2|x|)`
//! below 1), whose `expm1f` is plain single-precision arithmetic with integer exponent
//! tricks. Written here branch-free, every path computed for every lane and the right one
//! selected, the same operations in the same order (Rust never fuses a multiply-add), so
//! the compiler can vectorize it and the results do not change. `expf` (sigmoid's) is
//! glibc's FMA variant, the one its dispatcher picks on this CPU: a double-precision
//! 2^(k/32) table and a cubic, each step the same fused multiply-add as its machine code.
//! `tests/brain.rs` compares both with libm over a dense sweep of all floats (and, ignored
//! by default, over every float).

/// `pub fn NAME(args)` running the `#[inline(always)]` body `CHUNKS(args)` compiled for
/// AVX-512 or AVX2 (each with FMA), whichever the CPU has, else `FALLBACK(args)`. The
/// results do not depend on the path: every path does the same IEEE operations.
macro_rules! simd_dispatch {
    ($(#[$doc:meta])* pub fn $name:ident($($arg:ident: $ty:ty),*) => $chunks:ident, else $fallback:ident) => {
        $(#[$doc])*
        pub fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,fma")]
                unsafe fn avx512($($arg: $ty),*) {
                    $chunks($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) {
                    $chunks($($arg),*)
                }
                let fma = std::arch::is_x86_feature_detected!("fma");
                if fma && std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has AVX-512F and FMA (checked just above).
                    return unsafe { avx512($($arg),*) };
                }
                if fma && std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU has AVX2 and FMA (checked just above).
                    return unsafe { avx2($($arg),*) };
                }
            }
            $fallback($($arg),*)
        }
    };
}

/// Lanes a vectorized loop iteration takes: two AVX-512 registers, so that two independent
/// chains of the long `tanh`/`exp` arithmetic (two divisions each) are in flight at once.
const LANES: usize = 32;

const LN2_HI: f32 = f32::from_bits(0x3f31_7180); // 6.9313812256e-1
const LN2_LO: f32 = f32::from_bits(0x3717_f7d1); // 9.0580006145e-6
const INV_LN2: f32 = f32::from_bits(0x3fb8_aa3b); // 1.4426950216
const Q1: f32 = f32::from_bits(0xbd08_8889); // -3.3333335072e-2
const Q2: f32 = f32::from_bits(0x3ad0_0d01); // 1.5873016091e-3
const Q3: f32 = f32::from_bits(0xb8a6_70cd); // -7.9365076090e-5
const Q4: f32 = f32::from_bits(0x3686_7e54); // 4.0082177293e-6
const Q5: f32 = f32::from_bits(0xb457_edbb); // -2.0109921195e-7

/// fdlibm's `expm1f` for the arguments `tanhf` passes it: `|a| < 44`, not NaN.
#[inline(always)]
fn expm1_lane(a: f32) -> f32 {
    let bits = a.to_bits();
    let neg = bits >> 31 != 0;
    let hx = bits & 0x7fff_ffff;
    // argument reduction: a = k·ln2 + x (+ c, the rounding error of the reduction)
    let reduce = hx > 0x3eb1_7218; // |a| > ln2/2
    let near = hx < 0x3f85_1592; // |a| < 1.5·ln2
    let half = if neg { -0.5f32 } else { 0.5 };
    // C's (int) truncation; clamped first so that the conversion is one vector instruction
    // (`as` saturates lane by lane). Lanes that use k_far have |k_far| < 64.
    // SAFETY: the clamped value is finite and within i32.
    let k_far: i32 = unsafe { (INV_LN2 * a + half).clamp(-256.0, 256.0).to_int_unchecked() };
    let t_far = k_far as f32;
    let (hi, lo, k) = if near {
        if neg { (a + LN2_HI, -LN2_LO, -1) } else { (a - LN2_HI, LN2_LO, 1) }
    } else {
        (a - t_far * LN2_HI, t_far * LN2_LO, k_far)
    };
    let xr_red = hi - lo;
    let c = (hi - xr_red) - lo;
    let (x, k) = if reduce { (xr_red, k) } else { (a, 0) };
    // x is now in the primary range
    let hfx = 0.5f32 * x;
    let hxs = x * hfx;
    let r1 = 1.0f32 + hxs * (Q1 + hxs * (Q2 + hxs * (Q3 + hxs * (Q4 + hxs * Q5))));
    let t = 3.0f32 - r1 * hfx;
    let e = hxs * ((r1 - t) / (6.0f32 - x * t));
    let k0 = x - (x * e - hxs);
    let e = x * (e - c) - c;
    let e = e - hxs;
    let km1 = 0.5f32 * (x - e) - 0.5f32;
    let k1 = if x < -0.25f32 {
        -2.0f32 * (e - (x + 0.5f32))
    } else {
        1.0f32 + 2.0f32 * (x - e)
    };
    let add_exp = |y: f32| f32::from_bits((y.to_bits() as i32).wrapping_add(k.wrapping_shl(23)) as u32);
    let wide = add_exp(1.0f32 - (e - x)) - 1.0f32; // k <= -2 or k > 56
    let t_small = f32::from_bits(0x3f80_0000u32.wrapping_sub(0x0100_0000u32.wrapping_shr(k as u32 & 31)));
    let small = add_exp(t_small - (e - x)); // 2 <= k < 23
    let t_large = f32::from_bits(((0x7f - k) as u32).wrapping_shl(23));
    let large = add_exp((x - (e + t_large)) + 1.0f32); // 23 <= k <= 56
    let r = if k == 0 {
        k0
    } else if k == -1 {
        km1
    } else if k == 1 {
        k1
    } else if k <= -2 || k > 56 {
        wide
    } else if k < 23 {
        small
    } else {
        large
    };
    if !reduce && hx < 0x3300_0000 { a } else { r } // |a| < 2^-25: a itself
}

/// glibc's `tanhf` for one finite lane.
#[inline(always)]
fn tanh_lane(x: f32) -> f32 {
    let jx = x.to_bits();
    let ix = jx & 0x7fff_ffff;
    let ax = f32::from_bits(ix);
    let big = ix >= 0x3f80_0000; // |x| >= 1
    // ±2|x| as a sign bit on 2|x| (−2·|x| is exactly −(2·|x|)): written as a select of two
    // products, LLVM pushed the select down through expm1 and computed it twice
    let a = f32::from_bits((2.0f32 * ax).to_bits() | ((!big as u32) << 31));
    let t = expm1_lane(a);
    // one division for both branches (a vector divide is the costliest instruction here);
    // the numerator is blended with a bit mask, or LLVM splits the division in two again
    let keep = (big as u32).wrapping_neg();
    let num = f32::from_bits((2.0f32.to_bits() & keep) | ((-t).to_bits() & !keep));
    let q = num / (t + 2.0f32);
    let z = if big { 1.0f32 - q } else { q };
    let z = if ix >= 0x41b0_0000 { 1.0f32 } else { z }; // |x| >= 22
    let z = if jx >> 31 != 0 { -z } else { z };
    if ix < 0x2400_0000 { x * (1.0f32 + x) } else { z } // |x| < 2^-55, and ±0
}

simd_dispatch! {
    /// `v[i] = tanh(v[i])`, as `f32::tanh` computes it on glibc 2.36.
    pub fn tanh_in_place(v: &mut [f32]) => tanh_chunks, else tanh_portable
}

#[inline(always)]
fn tanh_portable(v: &mut [f32]) {
    for x in v.iter_mut() {
        *x = if x.is_finite() { tanh_lane(*x) } else { x.tanh() };
    }
}

/// Chunks of [`LANES`] lanes with no branch inside (vectorized); a chunk holding a NaN or an
/// infinity goes through libm.
#[inline(always)]
fn tanh_chunks(v: &mut [f32]) {
    let mut chunks = v.chunks_exact_mut(LANES);
    for chunk in &mut chunks {
        let finite = chunk.iter().fold(true, |ok, x| ok & x.is_finite());
        if finite {
            for x in chunk.iter_mut() {
                *x = tanh_lane(*x);
            }
        } else {
            tanh_portable(chunk);
        }
    }
    tanh_portable(chunks.into_remainder());
}

// glibc 2.36 `__expf_fma`: constants and the 2^(i/32) table (`__exp2f_data`), read from
// its machine code and data.
const INV_LN2_N: f64 = f64::from_bits(0x4047_1547_652b_82fe); // 32 / ln 2
const SHIFT: f64 = f64::from_bits(0x4338_0000_0000_0000); // 1.5 · 2^52
const EXP_C0: f64 = f64::from_bits(0x3ebc_6af8_4b91_2394);
const EXP_C1: f64 = f64::from_bits(0x3f2e_bfce_50fa_c4f3);
const EXP_C2: f64 = f64::from_bits(0x3f96_2e42_ff0c_52d6);
const EXP2F_TABLE: [u64; 32] = [
    0x3ff0000000000000,
    0x3fefd9b0d3158574,
    0x3fefb5586cf9890f,
    0x3fef9301d0125b51,
    0x3fef72b83c7d517b,
    0x3fef54873168b9aa,
    0x3fef387a6e756238,
    0x3fef1e9df51fdee1,
    0x3fef06fe0a31b715,
    0x3feef1a7373aa9cb,
    0x3feedea64c123422,
    0x3feece086061892d,
    0x3feebfdad5362a27,
    0x3feeb42b569d4f82,
    0x3feeab07dd485429,
    0x3feea47eb03a5585,
    0x3feea09e667f3bcd,
    0x3fee9f75e8ec5f74,
    0x3feea11473eb0187,
    0x3feea589994cce13,
    0x3feeace5422aa0db,
    0x3feeb737b0cdc5e5,
    0x3feec49182a3f090,
    0x3feed503b23e255d,
    0x3feee89f995ad3ad,
    0x3feeff76f2fb5e47,
    0x3fef199bdd85529c,
    0x3fef3720dcef9069,
    0x3fef5818dcfba487,
    0x3fef7c97337b9b5f,
    0x3fefa4afa2a490da,
    0x3fefd0765b6e4540,
];

/// glibc's `expf` for `|x| < 88` (its fast path: `(bits >> 20) & 0x7ff <= 0x42a`).
#[inline(always)]
fn exp_lane(x: f32) -> f32 {
    let xd = x as f64;
    let kd = INV_LN2_N.mul_add(xd, SHIFT);
    let ki = kd.to_bits();
    let kd = kd - SHIFT;
    let r = INV_LN2_N.mul_add(xd, -kd);
    let s = f64::from_bits(EXP2F_TABLE[(ki & 31) as usize].wrapping_add(ki << 47));
    let z = r.mul_add(EXP_C0, EXP_C1);
    let r2 = r * r;
    let y = r.mul_add(EXP_C2, 1.0);
    let y = z.mul_add(r2, y);
    (y * s) as f32
}

/// Whether `x` takes `exp_lane`'s path (finite, |x| below about 88).
#[inline(always)]
fn exp_fast_path(x: f32) -> bool {
    (x.to_bits() >> 20) & 0x7ff <= 0x42a
}

/// burn-flex's f32 sigmoid: `1/(1 + e^−x)` for x ≥ 0, `e^x/(1 + e^x)` below; both use
/// `e^−|x|`.
#[inline(always)]
fn sigmoid_lane(x: f32) -> f32 {
    let e = exp_lane(-x.abs());
    (if x >= 0.0 { 1.0 } else { e }) / (1.0 + e) // one division for both branches
}

/// The scalar reference: burn-flex's sigmoid through libm.
#[inline(always)]
pub fn sigmoid_scalar(x: f32) -> f32 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

simd_dispatch! {
    /// `v[i] = sigmoid(v[i])`, as burn-flex computes it with glibc 2.36's `expf`.
    pub fn sigmoid_in_place(v: &mut [f32]) => sigmoid_chunks, else sigmoid_portable
}

/// Without an FMA unit `mul_add` would be a libm call; libm's own `expf` is then faster.
fn sigmoid_portable(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x = sigmoid_scalar(*x));
}

/// Chunks of [`LANES`] lanes, vectorized; a chunk with a lane off the fast path goes through libm.
#[inline(always)]
fn sigmoid_chunks(v: &mut [f32]) {
    let mut chunks = v.chunks_exact_mut(LANES);
    for chunk in &mut chunks {
        let fast = chunk.iter().fold(true, |ok, x| ok & exp_fast_path(-x.abs()));
        if fast {
            for x in chunk.iter_mut() {
                *x = sigmoid_lane(*x);
            }
        } else {
            chunk.iter_mut().for_each(|x| *x = sigmoid_scalar(*x));
        }
    }
    chunks.into_remainder().iter_mut().for_each(|x| *x = sigmoid_scalar(*x));
}

simd_dispatch! {
    /// `v[i] = exp(v[i])`, as `f32::exp` computes it on glibc 2.36 (softmax's exponentials).
    pub fn exp_in_place(v: &mut [f32]) => exp_chunks, else exp_portable
}

fn exp_portable(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x = x.exp());
}

/// Chunks of [`LANES`] lanes, vectorized; a chunk with a lane off the fast path goes through libm.
#[inline(always)]
fn exp_chunks(v: &mut [f32]) {
    let mut chunks = v.chunks_exact_mut(LANES);
    for chunk in &mut chunks {
        if chunk.iter().fold(true, |ok, x| ok & exp_fast_path(*x)) {
            chunk.iter_mut().for_each(|x| *x = exp_lane(*x));
        } else {
            exp_portable(chunk);
        }
    }
    exp_portable(chunks.into_remainder());
}

simd_dispatch! {
    /// The LSTM's gate activations over rows `[i, f, g, o]` of `4·hidden` each, in place: σ
    /// on i, f and o, tanh on g (one dispatch for all rows).
    pub fn activate_lstm_gates(gates: &mut [f32], hidden: usize) => lstm_gates_chunks, else lstm_gates_portable
}

/// σ on the i, f and o stripes of each gate row, tanh on g: the vectorized kernels when
/// `SIMD` (called directly, so they are compiled inside the caller's `target_feature`
/// function; passed as function values they were compiled for the baseline CPU, without
/// FMA, and every `mul_add` became a libm call — 3× slower evaluations), else libm's.
#[inline(always)]
fn each_gate_row<const SIMD: bool>(gates: &mut [f32], hidden: usize) {
    for row in gates.chunks_exact_mut(4 * hidden) {
        let (ifg, o) = row.split_at_mut(3 * hidden);
        let (i_f, g) = ifg.split_at_mut(2 * hidden);
        if SIMD {
            sigmoid_chunks(i_f);
            tanh_chunks(g);
            sigmoid_chunks(o);
        } else {
            sigmoid_portable(i_f);
            tanh_portable(g);
            sigmoid_portable(o);
        }
    }
}

#[inline(always)]
fn lstm_gates_chunks(gates: &mut [f32], hidden: usize) {
    each_gate_row::<true>(gates, hidden)
}

fn lstm_gates_portable(gates: &mut [f32], hidden: usize) {
    each_gate_row::<false>(gates, hidden)
}
