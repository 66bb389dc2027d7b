//! Micro-kernels: `C[MR × NR] (+)= Ã · B̃` over `k` steps of packed panels.
//!
//! A packed A panel holds `k` groups of `MR` values (column `p` of `MR` consecutive rows), a
//! packed B panel `k` groups of `NR` values (row `p` of `NR` consecutive columns). Each step
//! broadcasts the `MR` values of A and multiplies them with the `NR` values of B, accumulating
//! an `MR × NR` tile held in registers; the tile is written (or added) to C at the end.

/// The signature every micro-kernel shares.
///
/// # Safety
/// `a` must point to `k · MR` readable floats, `b` to `k · NR`, and `c` to an `MR × NR` tile
/// with row stride `ldc` that no other thread touches during the call; the CPU must support
/// the kernel's instruction set.
pub(crate) type MicroKernel =
    unsafe fn(k: usize, a: *const f32, b: *const f32, c: *mut f32, ldc: usize, accumulate: bool);

/// The same with A read in place from a row-major matrix: step `p` of row `i` is
/// `a[i·lda + p]` (no packing of A).
///
/// # Safety
/// As [`MicroKernel`], with `a[i·lda + p]` readable for `i < MR`, `p < k`.
pub(crate) type MicroKernelRowMajorA = unsafe fn(
    k: usize,
    a: *const f32,
    lda: usize,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
);

/// A micro-kernel and its tile shape.
#[derive(Clone, Copy)]
pub(crate) struct Kernel {
    pub mr: usize,
    pub nr: usize,
    pub run: MicroKernel,
    pub run_rm: MicroKernelRowMajorA,
}

/// The portable kernel: plain loops over fixed-size arrays (LLVM vectorises them for whatever
/// the target has).
pub(crate) const PORTABLE: Kernel =
    Kernel { mr: 4, nr: 8, run: portable_4x8, run_rm: portable_4x8_rm };

/// # Safety
/// See [`MicroKernelRowMajorA`].
unsafe fn portable_4x8_rm(
    k: usize,
    a: *const f32,
    lda: usize,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
) {
    const MR: usize = 4;
    let mut packed = [0f32; 4 * 256];
    let mut p0 = 0;
    // Pack 256 steps at a time on the stack and reuse the packed kernel.
    while p0 < k {
        let kc = 256.min(k - p0);
        for p in 0..kc {
            for i in 0..MR {
                // SAFETY: the caller guarantees a[i·lda + p] for i < MR, p < k.
                packed[p * MR + i] = unsafe { *a.add(i * lda + p0 + p) };
            }
        }
        // SAFETY: `packed` holds kc·MR values; b and c as guaranteed by the caller.
        unsafe { portable_4x8(kc, packed.as_ptr(), b.add(p0 * 8), c, ldc, accumulate || p0 > 0) };
        p0 += kc;
    }
    if k == 0 && !accumulate {
        for i in 0..MR {
            // SAFETY: the tile is the caller's.
            unsafe { std::slice::from_raw_parts_mut(c.add(i * ldc), 8) }.fill(0.0);
        }
    }
}

/// # Safety
/// See [`MicroKernel`].
unsafe fn portable_4x8(
    k: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
) {
    const MR: usize = 4;
    const NR: usize = 8;
    // SAFETY: the caller guarantees k·MR floats at `a`, k·NR at `b`.
    let (a, b) =
        unsafe { (std::slice::from_raw_parts(a, k * MR), std::slice::from_raw_parts(b, k * NR)) };
    let mut acc = [[0f32; NR]; MR];
    for (ap, bp) in a.chunks_exact(MR).zip(b.chunks_exact(NR)) {
        for i in 0..MR {
            for j in 0..NR {
                acc[i][j] += ap[i] * bp[j];
            }
        }
    }
    for (i, row) in acc.iter().enumerate() {
        // SAFETY: the caller guarantees an MR × NR tile at `c` with row stride `ldc`.
        let out = unsafe { std::slice::from_raw_parts_mut(c.add(i * ldc), NR) };
        for (o, v) in out.iter_mut().zip(row) {
            *o = if accumulate { *o + v } else { *v };
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86 {
    use super::Kernel;
    use std::arch::x86_64::*;

    /// AVX-512F: a 14 × 32 tile in 28 zmm accumulators, two B vectors and one broadcast.
    pub(crate) const AVX512: Kernel =
        Kernel { mr: 14, nr: 32, run: avx512_14x32::<false>, run_rm: avx512_14x32_rm };

    /// AVX2 + FMA: a 6 × 16 tile in 12 ymm accumulators.
    pub(crate) const AVX2: Kernel =
        Kernel { mr: 6, nr: 16, run: avx2_6x16::<false>, run_rm: avx2_6x16_rm };

    /// # Safety
    /// See [`super::MicroKernelRowMajorA`]; the CPU must have AVX-512F.
    unsafe fn avx512_14x32_rm(
        k: usize,
        a: *const f32,
        lda: usize,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        // SAFETY: forwarded from the caller.
        unsafe { avx512_14x32_impl::<true>(k, a, lda, b, c, ldc, accumulate) }
    }

    /// # Safety
    /// See [`super::MicroKernel`]; the CPU must have AVX-512F.
    unsafe fn avx512_14x32<const ROW_MAJOR: bool>(
        k: usize,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        // SAFETY: forwarded from the caller.
        unsafe { avx512_14x32_impl::<ROW_MAJOR>(k, a, 0, b, c, ldc, accumulate) }
    }

    /// The AVX-512 tile; A is packed (`a[p·14 + i]`) or, with `ROW_MAJOR`, read in place
    /// (`a[i·lda + p]`).
    ///
    /// # Safety
    /// As the two wrappers above.
    #[target_feature(enable = "avx512f")]
    unsafe fn avx512_14x32_impl<const ROW_MAJOR: bool>(
        k: usize,
        a: *const f32,
        lda: usize,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        const MR: usize = 14;
        let mut lo = [_mm512_setzero_ps(); MR];
        let mut hi = [_mm512_setzero_ps(); MR];
        let mut bp = b;
        // SAFETY (whole body): the caller guarantees the A values (k·14 packed, or
        // a[i·lda + p] for i < 14, p < k), k·32 floats at `b` and a 14 × 32 tile at `c`.
        unsafe {
            prefetch_tile::<MR, 32>(c, ldc);
            for p in 0..k {
                let b0 = _mm512_loadu_ps(bp);
                let b1 = _mm512_loadu_ps(bp.add(16));
                for i in 0..MR {
                    let av = if ROW_MAJOR { *a.add(i * lda + p) } else { *a.add(p * MR + i) };
                    let ai = _mm512_set1_ps(av);
                    lo[i] = _mm512_fmadd_ps(ai, b0, lo[i]);
                    hi[i] = _mm512_fmadd_ps(ai, b1, hi[i]);
                }
                bp = bp.add(32);
            }
            store_tile_avx512(c, ldc, &lo, &hi, accumulate);
        }
    }

    /// # Safety
    /// See [`super::MicroKernelRowMajorA`]; the CPU must have AVX2 and FMA.
    unsafe fn avx2_6x16_rm(
        k: usize,
        a: *const f32,
        lda: usize,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        // SAFETY: forwarded from the caller.
        unsafe { avx2_6x16_impl::<true>(k, a, lda, b, c, ldc, accumulate) }
    }

    /// # Safety
    /// See [`super::MicroKernel`]; the CPU must have AVX2 and FMA.
    unsafe fn avx2_6x16<const ROW_MAJOR: bool>(
        k: usize,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        // SAFETY: forwarded from the caller.
        unsafe { avx2_6x16_impl::<ROW_MAJOR>(k, a, 0, b, c, ldc, accumulate) }
    }

    /// The AVX2 tile, A packed or in place as in `avx512_14x32_impl`.
    ///
    /// # Safety
    /// As the two wrappers above, for a 6 × 16 tile.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn avx2_6x16_impl<const ROW_MAJOR: bool>(
        k: usize,
        a: *const f32,
        lda: usize,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        const MR: usize = 6;
        let mut lo = [_mm256_setzero_ps(); MR];
        let mut hi = [_mm256_setzero_ps(); MR];
        // In place, one pointer per row: each step's broadcasts then address `row + 4·p`
        // with no arithmetic of their own (Zen 2 issues this loop at 4+ instructions a cycle).
        let rows: [*const f32; MR] =
            std::array::from_fn(|i| a.wrapping_add(if ROW_MAJOR { i * lda } else { i }));
        let step = if ROW_MAJOR { 1 } else { MR };
        // SAFETY (whole body): as in `avx512_14x32_impl`, for a 6 × 16 tile.
        unsafe {
            prefetch_tile::<MR, 16>(c, ldc);
            let mut fma = |p: usize| {
                let b0 = _mm256_loadu_ps(b.add(p * 16));
                let b1 = _mm256_loadu_ps(b.add(p * 16 + 8));
                for i in 0..MR {
                    let ai = _mm256_broadcast_ss(&*rows[i].add(p * step));
                    lo[i] = _mm256_fmadd_ps(ai, b0, lo[i]);
                    hi[i] = _mm256_fmadd_ps(ai, b1, hi[i]);
                }
            };
            // Two steps a trip halves the loop's own instructions.
            let mut p = 0;
            while p + 2 <= k {
                fma(p);
                fma(p + 1);
                p += 2;
            }
            if p < k {
                fma(p);
            }
            store_tile_avx2(c, ldc, &lo, &hi, accumulate);
        }
    }

    /// Asks for the cache lines of an `MR × NR` tile of C (rows `ldc` apart) before the k
    /// loop, so that its loads and stores at the end do not wait for them: C is swept once
    /// per inner slab, and between two slabs of a large product its tiles leave the L2.
    ///
    /// # Safety
    /// None beyond x86-64's SSE: a prefetch never faults, and `c`, `ldc` only enter address
    /// arithmetic.
    #[inline(always)]
    unsafe fn prefetch_tile<const MR: usize, const NR: usize>(c: *const f32, ldc: usize) {
        for i in 0..MR {
            let row = c.wrapping_add(i * ldc);
            // A row of NR floats spans at most NR / 16 + 1 lines of 64 bytes. (Plain counted
            // loops, which unroll; an iterator chain here compiled to a loop with branches.)
            let mut j = 0;
            while j < NR {
                // SAFETY: a prefetch is a hint; any address is allowed.
                unsafe { _mm_prefetch::<_MM_HINT_T0>(row.wrapping_add(j).cast()) };
                j += 16;
            }
            // SAFETY: as above.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(row.wrapping_add(NR - 1).cast()) };
        }
    }

    /// Writes (or, with `accumulate`, adds) an `MR × 16` tile held in `lo` (columns 0..8) and
    /// `hi` (8..16) to `c`, rows `ldc` apart. Shared by the GEMM and the direct convolution.
    ///
    /// # Safety
    /// `c` must point to an `MR × 16` tile with row stride `ldc` that is the caller's alone;
    /// the CPU must have AVX2.
    // Always inlined, without a `target_feature` of its own (the two cannot go together):
    // called only from kernels that enable the feature, into which it is inlined, so the
    // accumulators stay in registers instead of going through memory.
    #[inline(always)]
    pub(crate) unsafe fn store_tile_avx2<const MR: usize>(
        c: *mut f32,
        ldc: usize,
        lo: &[__m256; MR],
        hi: &[__m256; MR],
        accumulate: bool,
    ) {
        for i in 0..MR {
            // SAFETY: row i of the caller's tile.
            unsafe {
                let row = c.add(i * ldc);
                let (mut l, mut h) = (lo[i], hi[i]);
                if accumulate {
                    l = _mm256_add_ps(l, _mm256_loadu_ps(row));
                    h = _mm256_add_ps(h, _mm256_loadu_ps(row.add(8)));
                }
                _mm256_storeu_ps(row, l);
                _mm256_storeu_ps(row.add(8), h);
            }
        }
    }

    /// [`store_tile_avx2`] for an `MR × 32` tile of AVX-512 accumulators.
    ///
    /// # Safety
    /// As [`store_tile_avx2`], for an `MR × 32` tile; the CPU must have AVX-512F.
    // Always inlined, without a `target_feature` of its own (the two cannot go together):
    // called only from kernels that enable the feature, into which it is inlined, so the
    // accumulators stay in registers instead of going through memory.
    #[inline(always)]
    pub(crate) unsafe fn store_tile_avx512<const MR: usize>(
        c: *mut f32,
        ldc: usize,
        lo: &[__m512; MR],
        hi: &[__m512; MR],
        accumulate: bool,
    ) {
        for i in 0..MR {
            // SAFETY: row i of the caller's tile.
            unsafe {
                let row = c.add(i * ldc);
                let (mut l, mut h) = (lo[i], hi[i]);
                if accumulate {
                    l = _mm512_add_ps(l, _mm512_loadu_ps(row));
                    h = _mm512_add_ps(h, _mm512_loadu_ps(row.add(16)));
                }
                _mm512_storeu_ps(row, l);
                _mm512_storeu_ps(row.add(16), h);
            }
        }
    }
}
