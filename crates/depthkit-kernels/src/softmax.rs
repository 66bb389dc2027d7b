//! Row-wise `softmax(scale · x)` in place, with a vectorised exponential.
//!
//! Per row: the maximum, `exp(scale · (x − max))` (the same as `exp(scale·x − max(scale·x))`
//! for `scale > 0`), their sum, and a multiplication by its reciprocal ([`exp_rows`] stops
//! before it). On AVX-512 the rows use `2^t` with `t = log₂e·scale·(x − max)`: `2ⁿ · p(f)`,
//! `n = round(t)`, `f = t − n`, `p` of degree 6 (relative error below 2e-7 on top of the
//! rounding of `t`), never subnormal. [`exp_in_place_with`]'s exponential (also GELU's) is
//! `2ⁿ · p(r)` with `n = round(x · log₂e)`, `r = x − n·ln 2` (ln 2 split in two parts) and `p`
//! the degree-7 Taylor polynomial, within 2 ulp of `f32::exp` over the range softmax uses
//! (arguments ≤ 0). AVX2 evaluates the same polynomials on 8 lanes, with `2ⁿ` built in the
//! exponent bits instead of `vscalefps`. Elsewhere `f32::exp` itself.

use crate::cpu::{self, Isa};

/// Coefficients of `e^r` (degree 7 Taylor, highest first) for the vector exponentials.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
const EXP_TAYLOR: [f32; 8] =
    [1.0 / 5040.0, 1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0];

#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
const LN2: f32 = std::f32::consts::LN_2;

/// Coefficients of `2^f = e^(f·ln 2)` (degree 6 Taylor, highest first) for the softmax rows.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
const EXP2_TAYLOR: [f32; 7] = [
    LN2 * LN2 * LN2 * LN2 * LN2 * LN2 / 720.0,
    LN2 * LN2 * LN2 * LN2 * LN2 / 120.0,
    LN2 * LN2 * LN2 * LN2 / 24.0,
    LN2 * LN2 * LN2 / 6.0,
    LN2 * LN2 / 2.0,
    LN2,
    1.0,
];

/// Applies `softmax(scale · row)` to each `cols`-long row of `data`.
///
/// `scale` must be positive (attention's `1/√d`). A row containing NaN gives NaN.
///
/// # Panics
/// If `cols` is 0 or does not divide `data.len()`.
pub fn softmax_rows(data: &mut [f32], cols: usize, scale: f32) {
    softmax_rows_with(cpu::isa(), data, cols, scale)
}

/// [`softmax_rows`] with a chosen kernel family (falls back to portable code where the CPU
/// lacks it).
///
/// # Panics
/// As [`softmax_rows`].
pub fn softmax_rows_with(isa: Isa, data: &mut [f32], cols: usize, scale: f32) {
    check(data, cols);
    for row in data.chunks_exact_mut(cols) {
        let inv = 1.0 / exp_row(isa, row, scale, None).1;
        scale_row(isa, row, inv);
    }
}

/// Softmax without its last step: replaces each `cols`-long row of `data` by
/// `exp(scale · (row − max(row)))` and writes the reciprocal of the row's sum to `inv_sums`.
/// For callers that can apply the reciprocals to a smaller result: attention scales the rows
/// of `P·V` (64 values) instead of those of `P` (thousands).
///
/// # Panics
/// If `cols` is 0 or does not divide `data.len()`, or `inv_sums` does not have one value per
/// row.
pub fn exp_rows(data: &mut [f32], cols: usize, scale: f32, inv_sums: &mut [f32]) {
    exp_rows_with(cpu::isa(), data, cols, scale, inv_sums)
}

/// [`exp_rows`] with a chosen kernel family.
///
/// # Panics
/// As [`exp_rows`].
pub fn exp_rows_with(isa: Isa, data: &mut [f32], cols: usize, scale: f32, inv_sums: &mut [f32]) {
    check(data, cols);
    assert_eq!(inv_sums.len(), data.len() / cols, "exp_rows: one sum per row");
    for (row, inv) in data.chunks_exact_mut(cols).zip(inv_sums) {
        *inv = 1.0 / exp_row(isa, row, scale, None).1;
    }
}

/// [`exp_rows`] that also writes each row's maximum to `maxes`: the statistics attention's
/// backward recomputes the probabilities from ([`exp_rows_given`]).
///
/// # Panics
/// As [`exp_rows`], or if `maxes` does not have one value per row.
pub fn exp_rows_stats(
    data: &mut [f32],
    cols: usize,
    scale: f32,
    inv_sums: &mut [f32],
    maxes: &mut [f32],
) {
    let isa = cpu::isa();
    check(data, cols);
    let rows = data.len() / cols;
    assert!(inv_sums.len() == rows && maxes.len() == rows, "exp_rows_stats: one value per row");
    for ((row, inv), m) in data.chunks_exact_mut(cols).zip(inv_sums).zip(maxes) {
        let (max, sum) = exp_row(isa, row, scale, None);
        (*inv, *m) = (1.0 / sum, max);
    }
}

/// The probabilities again from saved statistics: `row ← exp(scale · (row − maxes[i])) ·
/// inv_sums[i]`, with the exponential of [`exp_rows`] (so scores equal to the forward's give
/// its probabilities).
///
/// # Panics
/// As [`exp_rows_stats`].
pub fn exp_rows_given(data: &mut [f32], cols: usize, scale: f32, maxes: &[f32], inv_sums: &[f32]) {
    let isa = cpu::isa();
    check(data, cols);
    let rows = data.len() / cols;
    assert!(inv_sums.len() == rows && maxes.len() == rows, "exp_rows_given: one value per row");
    for ((row, &inv), &m) in data.chunks_exact_mut(cols).zip(inv_sums).zip(maxes) {
        exp_row(isa, row, scale, Some(m));
        scale_row(isa, row, inv);
    }
}

fn check(data: &[f32], cols: usize) {
    assert!(
        cols > 0 && data.len().is_multiple_of(cols),
        "softmax: {} values in rows of {cols}",
        data.len()
    );
}

/// `row ← exp(scale · (row − max))` with `max` the row's maximum unless `given`; returns the
/// max used and the sum.
fn exp_row(isa: Isa, row: &mut [f32], scale: f32, given: Option<f32>) -> (f32, f32) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU supports AVX-512F (checked just before the call).
        Isa::Avx512 if cpu::supported(Isa::Avx512) => unsafe { x86::exp_row(row, scale, given) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU supports AVX2 and FMA (checked just before the call).
        Isa::Avx512 | Isa::Avx2Fma if cpu::supported(Isa::Avx2Fma) => unsafe {
            avx2::exp_row(row, scale, given)
        },
        _ => {
            let max = given.unwrap_or_else(|| row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v)));
            // An f64 running sum: a sequential f32 sum of thousands of terms drifts by
            // ~√n ulp (2e-6 on a 1815-wide attention row); the vector path sums 16 lanes.
            let mut sum = 0f64;
            for v in row.iter_mut() {
                *v = ((*v - max) * scale).exp();
                sum += f64::from(*v);
            }
            (max, sum as f32)
        }
    }
}

/// `row ← row · s`.
fn scale_row(isa: Isa, row: &mut [f32], s: f32) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU supports AVX-512F (checked just before the call).
        Isa::Avx512 if cpu::supported(Isa::Avx512) => unsafe { x86::scale_row(row, s) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU supports AVX2 (checked just before the call).
        Isa::Avx512 | Isa::Avx2Fma if cpu::supported(Isa::Avx2Fma) => unsafe {
            avx2::scale_row(row, s)
        },
        _ => row.iter_mut().for_each(|v| *v *= s),
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86 {
    use std::arch::x86_64::*;

    /// `e^x` for 16 lanes (x ≤ 88.7; very negative x flushes to 0).
    #[target_feature(enable = "avx512f")]
    pub(crate) fn exp16(x: __m512) -> __m512 {
        let x = _mm512_max_ps(x, _mm512_set1_ps(-87.336_55));
        let x = _mm512_min_ps(x, _mm512_set1_ps(88.722_83));
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E)),
        );
        // r = x − n·ln2, with ln2 = 0.693359375 + (−2.12194440e-4) (Cody–Waite).
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693_359_4), x);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.121_944_4e-4), r);
        let mut p = _mm512_set1_ps(super::EXP_TAYLOR[0]);
        for &c in &super::EXP_TAYLOR[1..] {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
        }
        _mm512_scalef_ps(p, n)
    }

    /// `2^t` for `t ≤ 0` (16 lanes): `2ⁿ · p(f)` with `n = round(t)`, `f = t − n ∈ [−½, ½]` and
    /// `p` the degree-6 Taylor polynomial of `e^(f·ln 2)` (relative error below 2e-7). `t` is
    /// clamped at −126, so nothing is subnormal: arguments below give 2⁻¹²⁶ ≈ 1.2e-38.
    #[target_feature(enable = "avx512f")]
    fn exp2_16(t: __m512) -> __m512 {
        let t = _mm512_max_ps(t, _mm512_set1_ps(-126.0));
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(t);
        let f = _mm512_sub_ps(t, n);
        let mut p = _mm512_set1_ps(super::EXP2_TAYLOR[0]);
        for c in &super::EXP2_TAYLOR[1..] {
            p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(*c));
        }
        _mm512_scalef_ps(p, n)
    }

    /// `row ← exp(scale · (row − max))` (the row's maximum unless `given`), returning the max
    /// and the sum.
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn exp_row(row: &mut [f32], scale: f32, given: Option<f32>) -> (f32, f32) {
        let n = row.len();
        let full = n / 16 * 16;
        let tail: __mmask16 = ((1u32 << (n - full)) - 1) as __mmask16;
        let ptr = row.as_mut_ptr();
        // SAFETY (whole body): every access is to ptr[i..i + 16] with i + 16 ≤ full ≤ n, or a
        // masked access to the n − full lanes of the tail.
        unsafe {
            // With a given maximum the scan is skipped.
            let scan = if given.is_some() { 0 } else { full };
            let mut vmax = _mm512_set1_ps(f32::NEG_INFINITY);
            for i in (0..scan).step_by(16) {
                vmax = _mm512_max_ps(vmax, _mm512_loadu_ps(ptr.add(i)));
            }
            let t = _mm512_mask_loadu_ps(_mm512_set1_ps(f32::NEG_INFINITY), tail, ptr.add(full));
            let max = given.unwrap_or_else(|| _mm512_reduce_max_ps(_mm512_max_ps(vmax, t)));
            // log₂e·scale·(x − max): exactly 0, so exactly 1 after exp, at the maximum.
            let c = scale * std::f32::consts::LOG2_E;
            let (vmax, vc) = (_mm512_set1_ps(max), _mm512_set1_ps(c));
            let mut vsum = _mm512_setzero_ps();
            for i in (0..full).step_by(16) {
                let x = _mm512_loadu_ps(ptr.add(i));
                let e = exp2_16(_mm512_mul_ps(_mm512_sub_ps(x, vmax), vc));
                _mm512_storeu_ps(ptr.add(i), e);
                vsum = _mm512_add_ps(vsum, e);
            }
            if full < n {
                let x = _mm512_maskz_loadu_ps(tail, ptr.add(full));
                let e = exp2_16(_mm512_mul_ps(_mm512_sub_ps(x, vmax), vc));
                let e = _mm512_maskz_mov_ps(tail, e);
                _mm512_mask_storeu_ps(ptr.add(full), tail, e);
                vsum = _mm512_add_ps(vsum, e);
            }
            (max, _mm512_reduce_add_ps(vsum))
        }
    }

    /// `row ← row · s`.
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn scale_row(row: &mut [f32], s: f32) {
        let n = row.len();
        let full = n / 16 * 16;
        let tail: __mmask16 = ((1u32 << (n - full)) - 1) as __mmask16;
        let ptr = row.as_mut_ptr();
        let vs = _mm512_set1_ps(s);
        // SAFETY: accesses as in `exp_row`.
        unsafe {
            for i in (0..full).step_by(16) {
                _mm512_storeu_ps(ptr.add(i), _mm512_mul_ps(_mm512_loadu_ps(ptr.add(i)), vs));
            }
            if full < n {
                let v = _mm512_maskz_loadu_ps(tail, ptr.add(full));
                _mm512_mask_storeu_ps(ptr.add(full), tail, _mm512_mul_ps(v, vs));
            }
        }
    }

    /// `exp` of each value (for tests).
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn exp_slice(v: &mut [f32]) {
        for c in v.chunks_mut(16) {
            let mask: __mmask16 = ((1u32 << c.len()) - 1) as __mmask16;
            // SAFETY: masked access to the chunk's c.len() ≤ 16 values.
            unsafe {
                let x = _mm512_maskz_loadu_ps(mask, c.as_ptr());
                _mm512_mask_storeu_ps(c.as_mut_ptr(), mask, exp16(x));
            }
        }
    }
}

/// `exp` of each value with the chosen family's exponential (exposed for the accuracy test).
pub fn exp_in_place_with(isa: Isa, v: &mut [f32]) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU supports AVX-512F (checked just before the call).
        Isa::Avx512 if cpu::supported(Isa::Avx512) => unsafe { x86::exp_slice(v) },
        _ => v.iter_mut().for_each(|x| *x = x.exp()),
    }
}

/// The AVX2 + FMA forms of the AVX-512 code above (8 lanes; row tails through a small buffer).
#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2 {
    use std::arch::x86_64::*;

    /// `2ⁿ` for integral `n` in `[−126, 127]`, built in the exponent field.
    #[target_feature(enable = "avx2,fma")]
    fn pow2i(n: __m256) -> __m256 {
        let e = _mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127));
        _mm256_castsi256_ps(_mm256_slli_epi32::<23>(e))
    }

    /// `e^x` for 8 lanes, as `x86::exp16` (Cody–Waite reduction, degree-7 Taylor polynomial)
    /// for `x ≤ 88` (larger arguments are clamped there; GELU's are below 1); very negative
    /// `x` gives about 1e-38 or less.
    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn exp8(x: __m256) -> __m256 {
        let x = _mm256_max_ps(x, _mm256_set1_ps(-87.336_55));
        let x = _mm256_min_ps(x, _mm256_set1_ps(88.0));
        let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm256_mul_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E)),
        );
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693_359_4), x);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.121_944_4e-4), r);
        _mm256_mul_ps(estrin(&super::EXP_TAYLOR, r), pow2i(n))
    }

    /// `Σ c[i]·x^(N−1−i)` (coefficients highest first, `N` of them, 1 ≤ N ≤ 10) by Estrin's
    /// scheme: pairs `c·x + c'`, then pairs of pairs with `x²`, `x⁴`, `x⁸`; four dependent
    /// FMAs deep for degree 7 instead of Horner's seven. An exponential or a GELU is one long
    /// dependency chain, and its latency, not the FMA count, bounds the loops that use them.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub(crate) fn estrin<const N: usize>(c: &[f32; N], x: __m256) -> __m256 {
        let k = |i: usize| _mm256_set1_ps(c[N - 1 - i]); // coefficient of x^i
        let pair = |i: usize| {
            if i + 1 < N {
                _mm256_fmadd_ps(k(i + 1), x, k(i))
            } else {
                k(i)
            }
        };
        let x2 = _mm256_mul_ps(x, x);
        let x4 = _mm256_mul_ps(x2, x2);
        let quad = |i: usize| {
            if i + 2 < N {
                _mm256_fmadd_ps(pair(i + 2), x2, pair(i))
            } else {
                pair(i)
            }
        };
        let oct = |i: usize| {
            if i + 4 < N {
                _mm256_fmadd_ps(quad(i + 4), x4, quad(i))
            } else {
                quad(i)
            }
        };
        if N > 8 {
            _mm256_fmadd_ps(oct(8), _mm256_mul_ps(x4, x4), oct(0))
        } else {
            oct(0)
        }
    }

    /// `2^t` for `t ≤ 0`, as `x86::exp2_16` (clamped at −126).
    #[target_feature(enable = "avx2,fma")]
    fn exp2_8(t: __m256) -> __m256 {
        let t = _mm256_max_ps(t, _mm256_set1_ps(-126.0));
        let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(t);
        let f = _mm256_sub_ps(t, n);
        _mm256_mul_ps(estrin(&super::EXP2_TAYLOR, f), pow2i(n))
    }

    /// Horizontal sum of 8 lanes.
    #[target_feature(enable = "avx2,fma")]
    fn hsum(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps::<1>(s, s)))
    }

    /// `row ← exp(scale · (row − max))` (the row's maximum unless `given`), returning the max
    /// and the sum: 32 values a step in four
    /// accumulators (an exponential is a chain of ~15 dependent operations; four chains side
    /// by side keep the FMA pipes busy where two left them waiting), then single vectors,
    /// then the tail.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn exp_row(row: &mut [f32], scale: f32, given: Option<f32>) -> (f32, f32) {
        let n = row.len();
        let full = n / 8 * 8;
        let quads = n / 32 * 32;
        let ptr = row.as_mut_ptr();
        // SAFETY (whole body): every vector access is to ptr[i..i + 8] with i + 8 ≤ full ≤ n;
        // the tail goes through `buf`.
        unsafe {
            // With a given maximum the scan is skipped.
            let (sq, sf) = if given.is_some() { (0, 0) } else { (quads, full) };
            let mut vmax = [_mm256_set1_ps(f32::NEG_INFINITY); 4];
            for i in (0..sq).step_by(32) {
                for (k, m) in vmax.iter_mut().enumerate() {
                    *m = _mm256_max_ps(*m, _mm256_loadu_ps(ptr.add(i + 8 * k)));
                }
            }
            for i in (sq..sf).step_by(8) {
                vmax[0] = _mm256_max_ps(vmax[0], _mm256_loadu_ps(ptr.add(i)));
            }
            let vm =
                _mm256_max_ps(_mm256_max_ps(vmax[0], vmax[1]), _mm256_max_ps(vmax[2], vmax[3]));
            let mut lanes = [0f32; 8];
            _mm256_storeu_ps(lanes.as_mut_ptr(), vm);
            let max = given.unwrap_or_else(|| {
                lanes.iter().chain(&row[full..]).fold(f32::NEG_INFINITY, |m, &v| m.max(v))
            });
            let c = scale * std::f32::consts::LOG2_E;
            let (vmax, vc) = (_mm256_set1_ps(max), _mm256_set1_ps(c));
            let step = |x: __m256| exp2_8(_mm256_mul_ps(_mm256_sub_ps(x, vmax), vc));
            let mut sums = [_mm256_setzero_ps(); 4];
            for i in (0..quads).step_by(32) {
                let x = [0, 8, 16, 24].map(|o| _mm256_loadu_ps(ptr.add(i + o)));
                let e = [step(x[0]), step(x[1]), step(x[2]), step(x[3])];
                for (k, e) in e.into_iter().enumerate() {
                    _mm256_storeu_ps(ptr.add(i + 8 * k), e);
                    sums[k] = _mm256_add_ps(sums[k], e);
                }
            }
            for i in (quads..full).step_by(8) {
                let e = step(_mm256_loadu_ps(ptr.add(i)));
                _mm256_storeu_ps(ptr.add(i), e);
                sums[0] = _mm256_add_ps(sums[0], e);
            }
            let total =
                _mm256_add_ps(_mm256_add_ps(sums[0], sums[1]), _mm256_add_ps(sums[2], sums[3]));
            let mut sum = hsum(total);
            if full < n {
                let mut buf = [max; 8];
                buf[..n - full].copy_from_slice(&row[full..]);
                _mm256_storeu_ps(buf.as_mut_ptr(), step(_mm256_loadu_ps(buf.as_ptr())));
                row[full..].copy_from_slice(&buf[..n - full]);
                sum += buf[..n - full].iter().sum::<f32>();
            }
            (max, sum)
        }
    }

    /// `row ← row · s`.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn scale_row(row: &mut [f32], s: f32) {
        let mut chunks = row.chunks_exact_mut(8);
        let vs = _mm256_set1_ps(s);
        for c in &mut chunks {
            // SAFETY: c holds exactly 8 values.
            unsafe {
                _mm256_storeu_ps(c.as_mut_ptr(), _mm256_mul_ps(_mm256_loadu_ps(c.as_ptr()), vs))
            };
        }
        chunks.into_remainder().iter_mut().for_each(|v| *v *= s);
    }
}
