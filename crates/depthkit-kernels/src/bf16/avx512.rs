//! The AVX512-BF16 instructions: the dot-product engine's 32 × 32 micro-tile (`vdpbf16ps`)
//! and the f32 → bf16 conversions (`vcvtne2ps2bf16`) the packing uses for both engines (CPUs
//! with AMX have AVX512-BF16 too).

use std::sync::OnceLock;

/// Whether the CPU has AVX512-F, AVX512-BW and AVX512-BF16: the dot-product engine and the
/// vector conversions.
pub(super) fn available() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(|| {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512bf16")
    })
}

/// The AMX engine's micro-tile with AVX512-BF16 dot products: four groups of 8 rows × 32
/// columns in 16 accumulators; per pair of k, two B vectors (16 columns × 2 bf16 each, the VNNI
/// layout) and one 32-bit broadcast of each row's A pair.
///
/// # Safety
/// The CPU must have AVX512-F and AVX512-BF16; `a` holds `kb · 32 · 32` bf16 (panel layout),
/// `b` the same (VNNI panel layout); `c` a 32 × 32 f32 tile with row stride `ldc` elements.
#[target_feature(enable = "avx512f,avx512bf16")]
pub(super) unsafe fn micro(
    kb: usize,
    a: *const u16,
    b: *const u16,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
) {
    use std::arch::x86_64::*;
    // SAFETY (whole body): reads stay inside the two panels (kb·1024 bf16 each), writes
    // inside the 32 × 32 tile of C.
    unsafe {
        for g in 0..4 {
            let mut acc = [[_mm512_setzero_ps(); 2]; 8];
            if accumulate {
                for (r, row) in acc.iter_mut().enumerate() {
                    let cr = c.add((g * 8 + r) * ldc);
                    *row = [_mm512_loadu_ps(cr), _mm512_loadu_ps(cr.add(16))];
                }
            }
            for blk in 0..kb {
                let ap = a.add(blk * 1024 + g * 8 * 32);
                let bp = b.add(blk * 1024);
                for p in 0..16 {
                    let b0: __m512bh =
                        std::mem::transmute(_mm512_loadu_si512(bp.add(p * 64).cast()));
                    let b1: __m512bh =
                        std::mem::transmute(_mm512_loadu_si512(bp.add(p * 64 + 32).cast()));
                    for (r, row) in acc.iter_mut().enumerate() {
                        let pair = (ap.add(r * 32 + 2 * p) as *const i32).read_unaligned();
                        let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair));
                        row[0] = _mm512_dpbf16_ps(row[0], av, b0);
                        row[1] = _mm512_dpbf16_ps(row[1], av, b1);
                    }
                }
            }
            for (r, row) in acc.iter().enumerate() {
                let cr = c.add((g * 8 + r) * ldc);
                _mm512_storeu_ps(cr, row[0]);
                _mm512_storeu_ps(cr.add(16), row[1]);
            }
        }
    }
}

/// Up to 32 floats → 32 bf16 (zero past `src.len()`), rounding to nearest even like
/// `to_bf16` but with denormal inputs flushed to zero.
///
/// # Safety
/// [`available`] must be true; `dst.len() == 32`, `src.len() ≤ 32`.
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
pub(super) unsafe fn convert32(src: &[f32], dst: &mut [u16]) {
    use std::arch::x86_64::*;
    let n = src.len().min(32);
    let (m0, m1) = (mask16(n), mask16(n.saturating_sub(16)));
    // SAFETY: masked loads read only the n values of `src`; the store writes 32 × u16.
    unsafe {
        let a = _mm512_maskz_loadu_ps(m0, src.as_ptr());
        let b = _mm512_maskz_loadu_ps(m1, src.as_ptr().wrapping_add(16));
        let r = _mm512_cvtne2ps_pbh(b, a);
        _mm512_storeu_si512(dst.as_mut_ptr().cast(), std::mem::transmute::<__m512bh, __m512i>(r));
    }
}

/// The first `n` (≤ 16) lanes.
fn mask16(n: usize) -> u16 {
    if n >= 16 {
        u16::MAX
    } else {
        ((1u32 << n) - 1) as u16
    }
}

/// Two rows of 32 floats → 32 pairs `(r0[j], r1[j])` of bf16, the VNNI layout.
///
/// # Safety
/// As [`convert32`], with `r0`, `r1` of 32 values and `out` of 64.
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
pub(super) unsafe fn interleave32(r0: &[f32], r1: &[f32], out: &mut [u16]) {
    use std::arch::x86_64::*;
    // SAFETY: 32 values read from each row, 64 × u16 written.
    unsafe {
        let lo =
            _mm512_cvtne2ps_pbh(_mm512_loadu_ps(r0.as_ptr().add(16)), _mm512_loadu_ps(r0.as_ptr()));
        let hi =
            _mm512_cvtne2ps_pbh(_mm512_loadu_ps(r1.as_ptr().add(16)), _mm512_loadu_ps(r1.as_ptr()));
        let lo = std::mem::transmute::<__m512bh, __m512i>(lo);
        let hi = std::mem::transmute::<__m512bh, __m512i>(hi);
        // Lane 2j ← r0[j], 2j + 1 ← r1[j]: indices 0..32 pick from `lo`, 32..64 from `hi`.
        let first: [i16; 32] = std::array::from_fn(|t| ((t / 2) + 32 * (t % 2)) as i16);
        let second: [i16; 32] = std::array::from_fn(|t| ((t / 2) + 16 + 32 * (t % 2)) as i16);
        let i0 = _mm512_loadu_si512(first.as_ptr().cast());
        let i1 = _mm512_loadu_si512(second.as_ptr().cast());
        _mm512_storeu_si512(out.as_mut_ptr().cast(), _mm512_permutex2var_epi16(lo, i0, hi));
        _mm512_storeu_si512(out.as_mut_ptr().add(32).cast(), _mm512_permutex2var_epi16(lo, i1, hi));
    }
}
