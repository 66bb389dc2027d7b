//! Row-wise `softmax(scale · x)` in place, with a vectorised exponential.
//!
//! Per row: the maximum, `exp(scale · (x − max))` (the same as `exp(scale·x − max(scale·x))`
//! for `scale > 0`), their sum, and a multiplication by its reciprocal. The AVX-512 exponential
//! is `2ⁿ · p(r)` with `n = round(x · log₂e)`, `r = x − n·ln 2` (ln 2 split in two parts) and
//! `p` the degree-7 Taylor polynomial, within 2 ulp of `f32::exp` over the range softmax uses
//! (arguments ≤ 0); elsewhere `f32::exp` itself.

use crate::cpu::{self, Isa};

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
    assert!(
        cols > 0 && data.len().is_multiple_of(cols),
        "softmax_rows: {} values in rows of {cols}",
        data.len()
    );
    for row in data.chunks_exact_mut(cols) {
        match isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU supports AVX-512F (checked just before the call).
            Isa::Avx512 if cpu::supported(Isa::Avx512) => unsafe { x86::softmax_row(row, scale) },
            _ => portable_row(row, scale),
        }
    }
}

fn portable_row(row: &mut [f32], scale: f32) {
    let max = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    let mut sum = 0f32;
    for v in row.iter_mut() {
        *v = ((*v - max) * scale).exp();
        sum += *v;
    }
    let inv = 1.0 / sum;
    row.iter_mut().for_each(|v| *v *= inv);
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
        let mut p = _mm512_set1_ps(1.0 / 5040.0);
        for c in [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
        }
        _mm512_scalef_ps(p, n)
    }

    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn softmax_row(row: &mut [f32], scale: f32) {
        let n = row.len();
        let full = n / 16 * 16;
        let tail: __mmask16 = ((1u32 << (n - full)) - 1) as __mmask16;
        let ptr = row.as_mut_ptr();
        // SAFETY (whole body): every access is to ptr[i..i + 16] with i + 16 ≤ full ≤ n, or a
        // masked access to the n − full lanes of the tail.
        unsafe {
            let mut vmax = _mm512_set1_ps(f32::NEG_INFINITY);
            for i in (0..full).step_by(16) {
                vmax = _mm512_max_ps(vmax, _mm512_loadu_ps(ptr.add(i)));
            }
            let t = _mm512_mask_loadu_ps(_mm512_set1_ps(f32::NEG_INFINITY), tail, ptr.add(full));
            let max = _mm512_reduce_max_ps(_mm512_max_ps(vmax, t));
            let (vmax, vscale) = (_mm512_set1_ps(max), _mm512_set1_ps(scale));
            let mut vsum = _mm512_setzero_ps();
            for i in (0..full).step_by(16) {
                let e =
                    exp16(_mm512_mul_ps(_mm512_sub_ps(_mm512_loadu_ps(ptr.add(i)), vmax), vscale));
                _mm512_storeu_ps(ptr.add(i), e);
                vsum = _mm512_add_ps(vsum, e);
            }
            if full < n {
                let v = _mm512_maskz_loadu_ps(tail, ptr.add(full));
                let e = exp16(_mm512_mul_ps(_mm512_sub_ps(v, vmax), vscale));
                let e = _mm512_maskz_mov_ps(tail, e);
                _mm512_mask_storeu_ps(ptr.add(full), tail, e);
                vsum = _mm512_add_ps(vsum, e);
            }
            let inv = _mm512_set1_ps(1.0 / _mm512_reduce_add_ps(vsum));
            for i in (0..full).step_by(16) {
                _mm512_storeu_ps(ptr.add(i), _mm512_mul_ps(_mm512_loadu_ps(ptr.add(i)), inv));
            }
            if full < n {
                let v = _mm512_maskz_loadu_ps(tail, ptr.add(full));
                _mm512_mask_storeu_ps(ptr.add(full), tail, _mm512_mul_ps(v, inv));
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
