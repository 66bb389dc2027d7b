//! Element-wise activations, vectorised.
//!
//! [`gelu_erf_in_place`] is the exact (erf) GELU, `x/2 · (1 + erf(x/√2))`, written through
//! `erfc`: for `x < 0` it is `x/2 · erfc(|x|/√2)`, for `x ≥ 0` `x/2 · (2 − erfc(x/√2))`, with
//! `erfc(z) = t·exp(−z² + P(t))`, `t = 1/(1 + z/2)` and `P` the degree-9 Chebyshev fit of
//! Numerical Recipes (fractional error below 1.2e-7 for every z ≥ 0). Result: absolute error
//! below 4e-7 on [−10, 10], relative error below 2e-6 (on the negative tail any f32 erfc
//! inherits the rounding of −z²). Below x = −12 the result (|GELU| < 1e-32) is 0: computing
//! it would pass through subnormal numbers, which cost the CPU a microcode assist per
//! instruction (GELU over a layer's activations ran 8× slower with a few such values in each
//! vector).

use crate::cpu::{self, Isa};

// The published coefficients, as printed (more digits than f32 holds).
#[allow(clippy::excessive_precision)]
const P: [f32; 10] = [
    -1.265_512_2,
    1.000_023_7,
    0.374_091_96,
    0.096_784_18,
    -0.186_288_06,
    0.278_868_07,
    -1.135_203_98,
    1.488_515_87,
    -0.822_152_23,
    0.170_872_77,
];

/// [`P`] highest power first (for the AVX2 code's Estrin evaluation).
#[cfg(target_arch = "x86_64")]
const P_HIGH_FIRST: [f32; 10] = [P[9], P[8], P[7], P[6], P[5], P[4], P[3], P[2], P[1], P[0]];

/// `erfc(z)` for `z ≥ 0` (scalar form of the vector code).
fn erfc_pos(z: f32) -> f32 {
    let t = 1.0 / (1.0 + 0.5 * z);
    let mut p = P[9];
    for c in P[..9].iter().rev() {
        p = p * t + c;
    }
    t * (-z * z + p).exp()
}

/// Below this the GELU is taken as 0 (see the module docs).
const FLUSH_BELOW: f32 = -12.0;

fn gelu_scalar(x: f32) -> f32 {
    if x < FLUSH_BELOW {
        return 0.0;
    }
    let e = erfc_pos(x.abs().min(-FLUSH_BELOW) * std::f32::consts::FRAC_1_SQRT_2);
    let half = 0.5 * x;
    if x < 0.0 {
        half * e
    } else {
        half * (2.0 - e)
    }
}

/// The exact GELU of every value, in place (rayon-free: callers split the work).
pub fn gelu_erf_in_place(v: &mut [f32]) {
    gelu_erf_in_place_with(cpu::isa(), v)
}

/// [`gelu_erf_in_place`] with a chosen kernel family.
pub fn gelu_erf_in_place_with(isa: Isa, v: &mut [f32]) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU supports AVX-512F (checked just before the call).
        Isa::Avx512 if cpu::supported(Isa::Avx512) => unsafe { x86::gelu(v) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU supports AVX2 and FMA (checked just before the call).
        Isa::Avx512 | Isa::Avx2Fma if cpu::supported(Isa::Avx2Fma) => unsafe { x86::gelu_avx2(v) },
        _ => v.iter_mut().for_each(|x| *x = gelu_scalar(*x)),
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86 {
    use super::{FLUSH_BELOW, P, P_HIGH_FIRST};
    use crate::mat::Act;
    use crate::softmax::avx2::{estrin, exp8};
    use crate::softmax::x86::exp16;
    use std::arch::x86_64::*;

    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn gelu(v: &mut [f32]) {
        for c in v.chunks_mut(16) {
            let mask: __mmask16 = ((1u32 << c.len()) - 1) as __mmask16;
            // SAFETY: masked access to the chunk's c.len() ≤ 16 values.
            unsafe {
                let x = _mm512_maskz_loadu_ps(mask, c.as_ptr());
                _mm512_mask_storeu_ps(c.as_mut_ptr(), mask, gelu16(x));
            }
        }
    }

    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn gelu_avx2(v: &mut [f32]) {
        // Four vectors a step: one GELU is a chain of ~25 dependent operations (~80 cycles),
        // longer than the FP scheduler's window; four chains written side by side keep both
        // FMA pipes busy (two ran at ~56 cycles a vector).
        let mut quads = v.chunks_exact_mut(32);
        for c in &mut quads {
            let p = c.as_mut_ptr();
            // SAFETY: c holds exactly 32 values.
            unsafe {
                let x = [0, 8, 16, 24].map(|o| _mm256_loadu_ps(p.add(o)));
                let y = [gelu8(x[0]), gelu8(x[1]), gelu8(x[2]), gelu8(x[3])];
                for (o, y) in [0, 8, 16, 24].into_iter().zip(y) {
                    _mm256_storeu_ps(p.add(o), y);
                }
            }
        }
        let mut chunks = quads.into_remainder().chunks_exact_mut(8);
        for c in &mut chunks {
            // SAFETY: c holds exactly 8 values.
            unsafe { _mm256_storeu_ps(c.as_mut_ptr(), gelu8(_mm256_loadu_ps(c.as_ptr()))) };
        }
        let tail = chunks.into_remainder();
        if !tail.is_empty() {
            let mut buf = [0f32; 8];
            buf[..tail.len()].copy_from_slice(tail);
            // SAFETY: buf holds 8 values.
            unsafe { _mm256_storeu_ps(buf.as_mut_ptr(), gelu8(_mm256_loadu_ps(buf.as_ptr()))) };
            let n = tail.len();
            tail.copy_from_slice(&buf[..n]);
        }
    }

    /// The whole epilogue of one output tile with AVX2, in place: `tile[i, j] =
    /// act(tile[i, j] + bias) · scale[j] + residual[i, j]`, each step where given, in the
    /// order and with the roundings of [`crate::gemm::Epilogue`]'s scalar code (a product,
    /// then a sum: no fused multiply-add). The tile is `rows × cols` at `p` (rows `ld` apart,
    /// `cols` a multiple of 8); the bias has one value per column (`col_bias[j]`) or per row
    /// (`row_bias[i]`); `residual` is the tile's own block of the residual with its row
    /// stride. Four vectors a step, as in [`gelu_avx2`] (GELU is a long dependency chain).
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA; the tile must be writable and the caller's alone;
    /// `col_bias` and `scale` hold `cols` values, `row_bias` `rows`, and `residual` reaches
    /// `(rows − 1)·ld + cols` values.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn epilogue_tile_avx2(
        p: *mut f32,
        ld: usize,
        rows: usize,
        cols: usize,
        col_bias: Option<&[f32]>,
        row_bias: Option<&[f32]>,
        act: Act,
        scale: Option<&[f32]>,
        residual: Option<(&[f32], usize)>,
    ) {
        let per_row = cols / 8;
        let total = rows * per_row;
        // The address, row and column of vector `v`, and its value with the bias added.
        let at = |v: usize| {
            let (i, j) = (v / per_row, 8 * (v % per_row));
            // SAFETY: i < rows, j + 8 ≤ cols: inside the caller's tile and biases.
            unsafe {
                let ptr = p.add(i * ld + j);
                let mut x = _mm256_loadu_ps(ptr);
                if let Some(b) = col_bias {
                    x = _mm256_add_ps(x, _mm256_loadu_ps(b.as_ptr().add(j)));
                }
                if let Some(b) = row_bias {
                    x = _mm256_add_ps(x, _mm256_set1_ps(*b.get_unchecked(i)));
                }
                (ptr, i, j, x)
            }
        };
        let act8 = |x: __m256| match act {
            Act::None => x,
            Act::Relu => _mm256_max_ps(x, _mm256_setzero_ps()),
            Act::GeluErf => gelu8(x),
        };
        let store = |(ptr, i, j, _): (*mut f32, usize, usize, __m256), mut y: __m256| {
            // SAFETY: `ptr` is one of the tile's vectors and (i, j) its place (see `at`);
            // the scale holds `cols` values and the residual reaches row i, columns j..j+8.
            unsafe {
                if let Some(s) = scale {
                    y = _mm256_mul_ps(y, _mm256_loadu_ps(s.as_ptr().add(j)));
                }
                if let Some((r, rld)) = residual {
                    y = _mm256_add_ps(y, _mm256_loadu_ps(r.as_ptr().add(i * rld + j)));
                }
                _mm256_storeu_ps(ptr, y);
            }
        };
        let mut v = 0;
        while v + 4 <= total {
            let x = [at(v), at(v + 1), at(v + 2), at(v + 3)];
            let y = [act8(x[0].3), act8(x[1].3), act8(x[2].3), act8(x[3].3)];
            for (x, y) in x.into_iter().zip(y) {
                store(x, y);
            }
            v += 4;
        }
        while v < total {
            let x = at(v);
            store(x, act8(x.3));
            v += 1;
        }
    }

    /// [`gelu16`] on 8 lanes with AVX2 (a true division for `t`: AVX2's reciprocal estimate
    /// has 12 bits, not 14).
    #[target_feature(enable = "avx2,fma")]
    fn gelu8(x: __m256) -> __m256 {
        let abs = _mm256_andnot_ps(_mm256_set1_ps(-0.0), x);
        let ax = _mm256_min_ps(abs, _mm256_set1_ps(-FLUSH_BELOW));
        let z = _mm256_mul_ps(ax, _mm256_set1_ps(std::f32::consts::FRAC_1_SQRT_2));
        let one = _mm256_set1_ps(1.0);
        let t = _mm256_div_ps(one, _mm256_fmadd_ps(z, _mm256_set1_ps(0.5), one));
        let p = estrin(&P_HIGH_FIRST, t);
        let arg = _mm256_fnmadd_ps(z, z, p);
        let e = _mm256_mul_ps(t, exp8(arg));
        let half = _mm256_mul_ps(x, _mm256_set1_ps(0.5));
        let neg = _mm256_cmp_ps::<_CMP_LT_OQ>(x, _mm256_setzero_ps());
        let pos = _mm256_sub_ps(_mm256_set1_ps(2.0), e);
        let g = _mm256_mul_ps(half, _mm256_blendv_ps(pos, e, neg));
        let far = _mm256_cmp_ps::<_CMP_LT_OQ>(x, _mm256_set1_ps(FLUSH_BELOW));
        _mm256_blendv_ps(g, _mm256_setzero_ps(), far)
    }

    #[target_feature(enable = "avx512f")]
    fn gelu16(x: __m512) -> __m512 {
        // |x| capped at 12: no lane ever reaches the subnormal range (the capped lanes are
        // exactly x for x > 12 and flushed to 0 for x < −12).
        let ax = _mm512_min_ps(_mm512_abs_ps(x), _mm512_set1_ps(-FLUSH_BELOW));
        let z = _mm512_mul_ps(ax, _mm512_set1_ps(std::f32::consts::FRAC_1_SQRT_2));
        let one = _mm512_set1_ps(1.0);
        // t = 1/(1 + z/2): the 14-bit reciprocal and one Newton step (2⁻²⁸ relative), cheaper
        // than a division.
        let d = _mm512_fmadd_ps(z, _mm512_set1_ps(0.5), one);
        let r = _mm512_rcp14_ps(d);
        let t = _mm512_fmadd_ps(_mm512_fnmadd_ps(d, r, one), r, r);
        let mut p = _mm512_set1_ps(P[9]);
        for c in P[..9].iter().rev() {
            p = _mm512_fmadd_ps(p, t, _mm512_set1_ps(*c));
        }
        let arg = _mm512_fnmadd_ps(z, z, p); // −z² + P(t)
        let e = _mm512_mul_ps(t, exp16(arg));
        let half = _mm512_mul_ps(x, _mm512_set1_ps(0.5));
        let neg = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, _mm512_setzero_ps());
        let pos = _mm512_sub_ps(_mm512_set1_ps(2.0), e);
        let g = _mm512_mul_ps(half, _mm512_mask_blend_ps(neg, pos, e));
        let far = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, _mm512_set1_ps(FLUSH_BELOW));
        _mm512_mask_mov_ps(g, far, _mm512_setzero_ps())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// erf in f64 by its Taylor series (|x| ≤ 3) or the continued fraction of erfc (beyond).
    fn erf64(x: f64) -> f64 {
        let a = x.abs();
        let r = if a <= 3.0 {
            let (mut term, mut sum, mut n) = (a, a, 0.0);
            loop {
                n += 1.0;
                term *= -a * a / n;
                let add = term / (2.0 * n + 1.0);
                sum += add;
                if add.abs() < 1e-17 {
                    break;
                }
            }
            sum * 2.0 / std::f64::consts::PI.sqrt()
        } else {
            let mut f = 0.0;
            for k in (1..60).rev() {
                f = (k as f64 / 2.0) / (a + f);
            }
            1.0 - (-a * a).exp() / (std::f64::consts::PI.sqrt() * (a + f))
        };
        r.copysign(x)
    }

    #[test]
    fn gelu_matches_f64_on_both_tails() {
        for isa in
            [Isa::Avx512, Isa::Avx2Fma, Isa::Portable].into_iter().filter(|&i| cpu::supported(i))
        {
            let xs: Vec<f32> = (0..=40_000)
                .map(|i| -10.0 + 20.0 * i as f32 / 40_000.0)
                .chain([0.0, -0.0, 1e-6, -1e-6])
                .chain((0..400).map(|i| -40.0 + i as f32 * 0.075)) // the far negative tail
                .chain([12.5, 40.0])
                .collect();
            let mut y = xs.clone();
            gelu_erf_in_place_with(isa, &mut y[..40_001]);
            gelu_erf_in_place_with(isa, &mut y[40_001..]);
            let (mut worst_abs, mut worst_rel) = (0f64, 0f64);
            // Never a subnormal output (they are flushed to 0 below x = −12).
            assert!(y.iter().all(|g| !g.is_subnormal()), "{isa:?}: subnormal output");
            assert_eq!(y[y.len() - 2..], [12.5, 40.0]);
            for (&x, &g) in xs.iter().zip(&y) {
                let x64 = x as f64;
                let want = 0.5 * x64 * (1.0 + erf64(x64 / std::f64::consts::SQRT_2));
                let err = (g as f64 - want).abs();
                worst_abs = worst_abs.max(err);
                if want.abs() > 1e-3 {
                    worst_rel = worst_rel.max(err / want.abs());
                }
            }
            // Absolute: a few f32 ulps of the inputs' scale. Relative, on the negative tail: any
            // f32 evaluation of erfc(z) inherits the rounding of −z² (conditioning ≈ 2z²·ε,
            // 1e-6 at z = 3), so the bound is 2e-6 where |GELU| > 1e-3.
            assert!(
                worst_abs < 5e-7 && worst_rel < 2e-6,
                "{isa:?}: abs {worst_abs:e}, rel {worst_rel:e}"
            );
        }
    }
}
