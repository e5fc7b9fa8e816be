//! The LSTM's activations, `tanh` and `sigmoid`, vectorized, and softmax's `exp`. Why: one
//! libm call per element was over 40 % of an evaluation (docs/PERFORMANCE.md), and a
//! branch-free copy of glibc's `tanhf` (every path of fdlibm's `expm1f` for every lane)
//! still a third.
//!
//! `tanh` and `sigmoid` are this module's own approximations, cheap enough to be a few
//! multiply-adds and one division a lane: `tanh` an odd rational function of the clamped
//! input, `sigmoid` `1/(1 + e^−x)` with `e^x = 2^n·e^r` and a polynomial for `e^r`. Within
//! 3.3e−7 of the true `tanh` (5 ulp near ±1) and 9e−8 of the true `sigmoid` (2 ulp), on
//! every float (`tests/brain.rs`). Training (the [`super::activations`] backend extension)
//! and inference ([`super::host`]) both call them, so the two compute the same bits; every
//! path (AVX-512, AVX2, portable) runs the same IEEE operations, fused multiply-adds
//! included, so the bits do not depend on the CPU either.
//!
//! `exp` stays glibc's to the bit (the softmax of the goal head, whose training runs burn's
//! `exp`): glibc 2.36's FMA `expf`, a double-precision 2^(k/32) table and a cubic.

/// `pub fn NAME(args)` running the `#[inline(always)]` body `CHUNKS(args)` compiled for
/// AVX-512 or AVX2 (each with FMA), whichever the CPU has, else `FALLBACK(args)`. The
/// results do not depend on the path: every path does the same IEEE operations.
macro_rules! simd_dispatch {
    ($(#[$doc:meta])* pub fn $name:ident($($arg:ident: $ty:ty),*) => $chunks:ident, else $fallback:ident) => {
        $(#[$doc])*
        #[allow(clippy::too_many_arguments)]
        pub fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx512($($arg: $ty),*) {
                    $chunks($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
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
/// chains of the arithmetic (and their divisions) are in flight at once.
const LANES: usize = 32;

// tanh as the odd [13/6] rational interpolant of Eigen's `generic_fast_tanh_float` (its
// coefficients), x clamped to ±7.99881 (where, with fused multiply-adds, it reaches ±1),
// x itself below 4e-4.
const TANH_CLAMP: f32 = 7.998_811_7;
const TANH_TINY: f32 = 0.0004;
const TANH_P: [f32; 7] = [
    -2.760_768_4e-16,
    2.000_188e-13,
    -8.604_672e-11,
    5.122_297_3e-8,
    1.485_722_35e-5,
    6.372_619_5e-4,
    4.893_524_6e-3,
];
const TANH_Q: [f32; 4] = [1.198_258_4e-6, 1.185_347_1e-4, 2.268_434_7e-3, 4.893_525e-3];

/// Horner's rule with fused multiply-adds, highest coefficient first.
#[inline(always)]
fn horner<const K: usize>(x: f32, c: [f32; K]) -> f32 {
    c[1..].iter().fold(c[0], |acc, &ci| acc.mul_add(x, ci))
}

/// tanh(x): NaN for NaN, ±1 for ±∞.
#[inline(always)]
pub fn tanh_lane(x: f32) -> f32 {
    let xc = x.clamp(-TANH_CLAMP, TANH_CLAMP);
    let x2 = xc * xc;
    let r = xc * horner(x2, TANH_P) / horner(x2, TANH_Q);
    if x.abs() < TANH_TINY { x } else { r }
}

// e^x as 2^n·e^r, n = round(x/ln 2), |r| ≤ ln2/2, e^r = 1 + r + r²·P(r) (Cephes' expf).
const EXP_LN2_HI: f32 = 0.693_359_4;
const EXP_LN2_LO: f32 = -2.121_944_4e-4;
const EXP_P: [f32; 6] = [1.987_569_1e-4, 1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_66, 0.5];
const ROUND_MAGIC: f32 = 12_582_912.0; // 1.5·2^23: adding and subtracting it rounds to an integer

/// e^x for x clamped to [−87, 88] (2^n stays a normal float); NaN for NaN.
#[inline(always)]
fn exp_fast_lane(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * std::f32::consts::LOG2_E + ROUND_MAGIC;
    let n = shifted - ROUND_MAGIC;
    let r = n.mul_add(-EXP_LN2_HI, x);
    let r = n.mul_add(-EXP_LN2_LO, r);
    let e_r = horner(r, EXP_P).mul_add(r * r, r) + 1.0;
    // n as an integer from the low bits of the shifted sum (defined for every input)
    let n_int = (shifted.to_bits() as i32).wrapping_sub(ROUND_MAGIC.to_bits() as i32);
    e_r * f32::from_bits((n_int.wrapping_add(127) as u32).wrapping_shl(23))
}

/// σ(x) = 1/(1 + e^−x): NaN for NaN, 1 for +∞, 6e−39 for −∞.
#[inline(always)]
pub fn sigmoid_lane(x: f32) -> f32 {
    1.0 / (1.0 + exp_fast_lane(-x))
}

simd_dispatch! {
    /// `v[i] = tanh(v[i])`, [`tanh_lane`] on every element.
    pub fn tanh_in_place(v: &mut [f32]) => tanh_chunks, else tanh_portable
}

#[inline(always)]
fn tanh_portable(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x = tanh_lane(*x));
}

/// Chunks of [`LANES`] lanes with no branch inside (vectorized).
#[inline(always)]
fn tanh_chunks(v: &mut [f32]) {
    let mut chunks = v.chunks_exact_mut(LANES);
    for chunk in &mut chunks {
        chunk.iter_mut().for_each(|x| *x = tanh_lane(*x));
    }
    tanh_portable(chunks.into_remainder());
}

simd_dispatch! {
    /// `v[i] = sigmoid(v[i])`, [`sigmoid_lane`] on every element.
    pub fn sigmoid_in_place(v: &mut [f32]) => sigmoid_chunks, else sigmoid_portable
}

/// Without an FMA unit each `mul_add` is a libm call: slow, and the same bits.
fn sigmoid_portable(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x = sigmoid_lane(*x));
}

/// Chunks of [`LANES`] lanes, vectorized.
#[inline(always)]
fn sigmoid_chunks(v: &mut [f32]) {
    let mut chunks = v.chunks_exact_mut(LANES);
    for chunk in &mut chunks {
        chunk.iter_mut().for_each(|x| *x = sigmoid_lane(*x));
    }
    sigmoid_portable(chunks.into_remainder());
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
/// FMA, and every `mul_add` became a libm call — 3× slower evaluations), else the portable
/// loops (the same bits).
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

/// A gate row's `(σi, σf, g̃, σo)`, each `hidden` wide.
#[inline(always)]
fn quarters(row: &[f32], hidden: usize) -> (&[f32], &[f32], &[f32], &[f32]) {
    let (si, rest) = row.split_at(hidden);
    let (sf, rest) = rest.split_at(hidden);
    let (tg, so) = rest.split_at(hidden);
    (si, sf, tg, so)
}

simd_dispatch! {
    /// The LSTM's state update of activated gate rows `act` (`[i, f, g, o]`, `4·hidden`
    /// each) that are rows `first..` of a step, row j sharing state row `c[j / k]`:
    /// `c' = σf·c + σi·g̃` (burn's `f * c + i * g`, no fused multiply-add), `h' = tanh(c')·σo`,
    /// row by row while the row is in cache. Writes h' into `h` and, unless `c_out` is
    /// empty, c' into `c_out` (both a row of `hidden` for each row of `act`).
    pub fn lstm_state_rows(act: &[f32], c: &[f32], k: usize, first: usize, hidden: usize, h: &mut [f32], c_out: &mut [f32]) => state_rows_body, else state_rows_body
}

#[inline(always)]
fn state_rows_body(act: &[f32], c: &[f32], k: usize, first: usize, hidden: usize, h: &mut [f32], c_out: &mut [f32]) {
    let keep_c = !c_out.is_empty();
    for (r, (row, h_row)) in act.chunks_exact(4 * hidden).zip(h.chunks_exact_mut(hidden)).enumerate() {
        let c_row = &c[((first + r) / k) * hidden..][..hidden];
        let (si, sf, tg, so) = quarters(row, hidden);
        for (q, out) in h_row.iter_mut().enumerate() {
            *out = sf[q] * c_row[q] + si[q] * tg[q];
        }
        if keep_c {
            c_out[r * hidden..][..hidden].copy_from_slice(h_row);
        }
        for (out, o) in h_row.iter_mut().zip(so) {
            *out = tanh_lane(*out) * *o;
        }
    }
}

simd_dispatch! {
    /// Gate rows `first..first + rows` of a step whose row j is `proj[slot[j]] + rec[j / k]`
    /// (a neighbour's input projection plus its listener's recurrent product, both `4·hidden`
    /// wide), summed into `out` and activated there as [`activate_lstm_gates`] does, a row
    /// at a time (the sum is still in cache when it is activated).
    pub fn activate_lstm_gates_of_sums(out: &mut [f32], proj: &[f32], slot: &[usize], rec: &[f32], k: usize, first: usize, hidden: usize) => gates_of_sums_simd, else gates_of_sums_portable
}

#[inline(always)]
fn gates_of_sums<const SIMD: bool>(out: &mut [f32], proj: &[f32], slot: &[usize], rec: &[f32], k: usize, first: usize, hidden: usize) {
    let four = 4 * hidden;
    for (jt, row) in out.chunks_exact_mut(four).enumerate() {
        let j = first + jt;
        let (p, r) = (&proj[slot[j] * four..][..four], &rec[(j / k) * four..][..four]);
        for ((o, p), r) in row.iter_mut().zip(p).zip(r) {
            *o = p + r;
        }
        each_gate_row::<SIMD>(row, hidden);
    }
}

#[inline(always)]
fn gates_of_sums_simd(out: &mut [f32], proj: &[f32], slot: &[usize], rec: &[f32], k: usize, first: usize, hidden: usize) {
    gates_of_sums::<true>(out, proj, slot, rec, k, first, hidden)
}

fn gates_of_sums_portable(out: &mut [f32], proj: &[f32], slot: &[usize], rec: &[f32], k: usize, first: usize, hidden: usize) {
    gates_of_sums::<false>(out, proj, slot, rec, k, first, hidden)
}

simd_dispatch! {
    /// The backward of [`lstm_state_rows`] (rows from 0): from the gradients of h' (`g_h`)
    /// and of c' (`g_c`, empty when c' was not an output), the gradients of the activated
    /// gates into `d_act` (`[rows, 4·hidden]`) and, summed over the rows that share a state,
    /// of the state into `dc` (zeros on entry). tanh(c') is recomputed; with
    /// `δc' = δh·σo·(1 − t²) + δc'_out`: `δi = δc'·g̃`, `δf = δc'·c`, `δg̃ = δc'·σi`, `δo = δh·t`,
    /// `δc += δc'·σf` — burn's ops' products, in their order.
    pub fn lstm_state_rows_backward(act: &[f32], c: &[f32], k: usize, hidden: usize, g_h: &[f32], g_c: &[f32], d_act: &mut [f32], dc: &mut [f32]) => state_backward_body, else state_backward_body
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn state_backward_body(act: &[f32], c: &[f32], k: usize, hidden: usize, g_h: &[f32], g_c: &[f32], d_act: &mut [f32], dc: &mut [f32]) {
    // without a gradient of c', burn adds a zero one
    let no_gradient = vec![0.0f32; if g_c.is_empty() { hidden } else { 0 }];
    for (r, ((row, dh), d_row)) in act
        .chunks_exact(4 * hidden)
        .zip(g_h.chunks_exact(hidden))
        .zip(d_act.chunks_exact_mut(4 * hidden))
        .enumerate()
    {
        let state = (r / k) * hidden;
        let c_row = &c[state..][..hidden];
        let dc_row = &mut dc[state..][..hidden];
        let g_c_row = if g_c.is_empty() {
            &no_gradient[..]
        } else {
            &g_c[r * hidden..][..hidden]
        };
        let (si, sf, tg, so) = quarters(row, hidden);
        let (d_i, rest) = d_row.split_at_mut(hidden);
        let (d_f, rest) = rest.split_at_mut(hidden);
        let (d_g, d_o) = rest.split_at_mut(hidden);
        let (dh, so, d_o) = (&dh[..hidden], &so[..hidden], &mut d_o[..hidden]);
        for q in 0..hidden {
            let t = tanh_lane(sf[q] * c_row[q] + si[q] * tg[q]);
            let dc_new = dh[q] * so[q] * (-(t * t) + 1.0) + g_c_row[q];
            d_i[q] = dc_new * tg[q];
            d_f[q] = dc_new * c_row[q];
            d_g[q] = dc_new * si[q];
            d_o[q] = dh[q] * t;
            dc_row[q] += dc_new * sf[q];
        }
    }
}

/// The gradient of the gate pre-activations, in place of the activated gates' gradient
/// `g`, from the activated gates `act` (both `[rows, 4·hidden]`).
pub fn gate_activations_backward(g: &mut [f32], act: &[f32], hidden: usize) {
    for (grow, arow) in g.chunks_exact_mut(4 * hidden).zip(act.chunks_exact(4 * hidden)) {
        let (g_if, g_rest) = grow.split_at_mut(2 * hidden);
        let (g_g, g_o) = g_rest.split_at_mut(hidden);
        let (a_if, a_rest) = arow.split_at(2 * hidden);
        let (a_g, a_o) = a_rest.split_at(hidden);
        sigmoid_backward(g_if, a_if);
        tanh_backward(g_g, a_g);
        sigmoid_backward(g_o, a_o);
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
