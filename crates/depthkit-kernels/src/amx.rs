//! bf16 matrix multiply on Intel AMX tiles, or with AVX512-BF16 dot products where the CPU
//! has no AMX (AMD Zen 4 and later, Intel Cooper Lake), accumulating in f32.
//!
//! `C (+)= A · B` with f32 operands in memory: A and B are rounded to bf16 (round to nearest
//! even) while they are packed, the tile unit (`tdpbf16ps`) multiplies 16 × 32 by 32 × 16 bf16
//! tiles into 16 × 16 f32 accumulators, and C stays f32. This is what PyTorch's bf16 autocast
//! and `torch.set_float32_matmul_precision("medium")` do on such CPUs.
//!
//! Layout: a micro-tile of C is 32 × 32 (four accumulator tiles, tmm0–3); per 32-step of k it
//! loads two A tiles (tmm4–5: 16 rows × 32 bf16 each) and two B tiles (tmm6–7: 16 row pairs ×
//! 16 columns × 2, the "VNNI" layout), and issues four `tdpbf16ps`. A is packed per task in
//! panels of 32 rows (`[k/32][32 rows][32]`), B per slab in panels of 32 columns
//! (`[k/32][16 pairs][32 columns][2]`); k is padded with zeros to a multiple of 32.
//!
//! The instructions are written with `asm!` (Rust has no stable AMX intrinsics); the CPU
//! features are read with `cpuid`, the OS support from XCR0, and the tile state is requested
//! from Linux once per process.
//!
//! Without AMX, the same packed panels feed an AVX512-BF16 micro-kernel ([`Engine::Avx512Bf16`]):
//! the 32 × 32 micro-tile is computed as four groups of 8 rows × 32 columns held in 16 vector
//! accumulators; per pair of k, two B vectors (16 columns × 2 bf16 each, the VNNI layout) and one
//! 32-bit broadcast of each row's A pair feed `vdpbf16ps`. Products of bf16 values are exact in
//! f32, so both engines round only when they add. Elsewhere [`available`] is false and callers
//! use the f32 path.

use crate::gemm::{Epilogue, GemmError, MatMut, MatRef, PackB};

/// How the bf16 products are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Engine {
    /// AMX tiles (`tdpbf16ps`).
    Amx,
    /// AVX512-BF16 dot products (`vdpbf16ps`) on the same packed panels.
    Avx512Bf16,
}

impl Engine {
    /// A short name for reports: `amx` or `avx512bf16`.
    pub fn name(self) -> &'static str {
        match self {
            Engine::Amx => "amx",
            Engine::Avx512Bf16 => "avx512bf16",
        }
    }
}

/// The bf16 engine of this process: AMX where the CPU and OS offer it (unless
/// `DEPTHKIT_BF16_ENGINE=avx512bf16` asks for the other), else AVX512-BF16, else none.
pub fn engine() -> Option<Engine> {
    imp::engine()
}

/// Whether this process can multiply in bf16 at all ([`engine`] is not `None`).
pub fn available() -> bool {
    engine().is_some()
}

/// `C (+)= A · B` in bf16 × bf16 → f32 on AMX tiles.
///
/// # Errors
/// On mismatched shapes, or if [`available`] is false.
pub fn gemm_bf16<B: PackB>(
    a: MatRef<'_>,
    b: &B,
    c: MatMut<'_>,
    accumulate: bool,
    parallel: bool,
) -> Result<(), GemmError> {
    imp::run(a, &imp::OnTheFly(b), c, accumulate, parallel, &Epilogue::NONE)
}

/// A right-hand operand rounded to bf16 and packed once for [`gemm_bf16_prepacked`].
#[cfg_attr(not(all(target_arch = "x86_64", target_os = "linux")), allow(dead_code))]
pub struct PackedBf16 {
    k: usize,
    n: usize,
    data: Vec<u16>,
    offsets: Vec<usize>,
}

impl std::fmt::Debug for PackedBf16 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PackedBf16({}×{})", self.k, self.n)
    }
}

impl PackedBf16 {
    /// Packs `b` (on rayon's pool when `parallel`).
    pub fn new<B: PackB>(b: &B, parallel: bool) -> Self {
        imp::pack_all(b, parallel)
    }

    /// Rows (`k`).
    pub fn rows(&self) -> usize {
        self.k
    }

    /// Columns (`n`).
    pub fn cols(&self) -> usize {
        self.n
    }
}

/// [`gemm_bf16`] with B packed beforehand.
///
/// # Errors
/// As [`gemm_bf16`].
pub fn gemm_bf16_prepacked(
    a: MatRef<'_>,
    b: &PackedBf16,
    c: MatMut<'_>,
    accumulate: bool,
    parallel: bool,
) -> Result<(), GemmError> {
    gemm_bf16_prepacked_with(a, b, c, accumulate, parallel, &Epilogue::NONE)
}

/// [`gemm_bf16_prepacked`] followed by `epi` on every value of C (see
/// [`crate::gemm::gemm_prepacked_with`]).
///
/// # Errors
/// As [`gemm_bf16`], and when the bias does not have one value per column of C.
pub fn gemm_bf16_prepacked_with(
    a: MatRef<'_>,
    b: &PackedBf16,
    c: MatMut<'_>,
    accumulate: bool,
    parallel: bool,
    epi: &Epilogue<'_>,
) -> Result<(), GemmError> {
    epi.check(a.rows(), b.n)?;
    imp::run(a, &imp::Prepacked(b), c, accumulate, parallel, epi)
}

/// f32 → bf16, rounding to nearest even (NaN stays NaN).
#[inline(always)]
pub fn to_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        ((b >> 16) as u16) | 0x40
    } else {
        ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
    }
}

/// bf16 → f32 (exact).
#[inline(always)]
pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
mod imp {
    use super::*;

    pub(super) fn engine() -> Option<Engine> {
        None
    }

    // The operands are only read by the x86-64 engine.
    #[allow(dead_code)]
    pub(super) struct OnTheFly<'a, B>(pub &'a B);
    #[allow(dead_code)]
    pub(super) struct Prepacked<'a>(pub &'a PackedBf16);

    pub(super) fn run<S>(
        _a: MatRef<'_>,
        _b: &S,
        _c: MatMut<'_>,
        _accumulate: bool,
        _parallel: bool,
        _epi: &Epilogue<'_>,
    ) -> Result<(), GemmError> {
        Err(GemmError::new("AMX is not available on this platform".into()))
    }

    pub(super) fn pack_all<B: PackB>(b: &B, _parallel: bool) -> PackedBf16 {
        PackedBf16 { k: b.rows(), n: b.cols(), data: Vec::new(), offsets: Vec::new() }
    }
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
mod imp {
    use super::*;
    use std::arch::asm;
    use std::cell::RefCell;
    use std::sync::OnceLock;

    use rayon::prelude::*;

    use crate::tile::{SharedOut, Task, TaskGrid};

    /// Inner-dimension slab (a multiple of 32): one B panel is 32 KiB of bf16.
    const KC: usize = 512;
    /// Columns per packed block of B.
    const NC: usize = 2048;
    /// Rows per task (8 panels of 32).
    const MC: usize = 256;

    pub(super) fn engine() -> Option<Engine> {
        static ENGINE: OnceLock<Option<Engine>> = OnceLock::new();
        *ENGINE.get_or_init(|| {
            let dp = std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512bw")
                && std::arch::is_x86_feature_detected!("avx512bf16");
            let forced = crate::switches::switches().bf16_dot_products;
            if amx_available() && !forced {
                Some(Engine::Amx)
            } else if dp {
                Some(Engine::Avx512Bf16)
            } else {
                None
            }
        })
    }

    fn amx_available() -> bool {
        static OK: OnceLock<bool> = OnceLock::new();
        *OK.get_or_init(|| {
            let (max, l7) = (std::arch::x86_64::__cpuid(0).eax, std::arch::x86_64::__cpuid_count(7, 0));
            let amx = max >= 7 && (l7.edx >> 22) & 1 == 1 && (l7.edx >> 24) & 1 == 1;
            // OSXSAVE (cpuid 1, ecx bit 27), then XCR0 bits 17–18 (tile config and data).
            let os = amx
                && (std::arch::x86_64::__cpuid(1).ecx >> 27) & 1 == 1
                && {
                    let (lo, _hi): (u32, u32);
                    // SAFETY: OSXSAVE is set, so xgetbv(0) is defined.
                    unsafe { asm!("xgetbv", in("ecx") 0, out("eax") lo, out("edx") _hi, options(nomem, nostack)) };
                    (lo >> 17) & 3 == 3
                };
            // ARCH_REQ_XCOMP_PERM (0x1023) for XFEATURE_XTILEDATA (18).
            // SAFETY: a plain syscall with integer arguments.
            os && unsafe { libc::syscall(libc::SYS_arch_prctl, 0x1023, 18) } == 0
        })
    }

    /// The tile configuration: eight 16-row × 64-byte tiles.
    #[repr(C, align(64))]
    struct TileConfig {
        palette: u8,
        start_row: u8,
        reserved: [u8; 14],
        colsb: [u16; 16],
        rows: [u8; 16],
    }

    static CONFIG: TileConfig = TileConfig {
        palette: 1,
        start_row: 0,
        reserved: [0; 14],
        colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
        rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
    };

    /// Loads the tile configuration on this thread and releases it when dropped.
    struct Tiles;

    impl Tiles {
        fn configure() -> Tiles {
            // SAFETY: only called for the AMX engine (CPU, OS and permission checked); CONFIG is a valid palette-1
            // configuration, 64-byte aligned.
            unsafe {
                asm!("ldtilecfg [{}]", in(reg) &CONFIG as *const TileConfig, options(nostack))
            };
            Tiles
        }
    }

    impl Drop for Tiles {
        fn drop(&mut self) {
            // SAFETY: releases the tile state this thread configured.
            unsafe { asm!("tilerelease", options(nostack)) };
        }
    }

    /// One 32 × 32 micro-tile: `c (+)= Ã · B̃` over `kb` blocks of 32.
    ///
    /// # Safety
    /// Tiles configured on this thread; `a` holds `kb · 32 · 32` bf16 (panel layout), `b` the
    /// same (VNNI panel layout); `c` a 32 × 32 f32 tile with row stride `ldc` elements.
    unsafe fn micro(
        kb: usize,
        a: *const u16,
        b: *const u16,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        let cs = ldc * 4;
        // SAFETY (whole body): every tile access stays inside the buffers described above.
        unsafe {
            if accumulate {
                asm!(
                    "tileloadd tmm0, [{c} + {s}*1]",
                    "tileloadd tmm1, [{c1} + {s}*1]",
                    "tileloadd tmm2, [{c2} + {s}*1]",
                    "tileloadd tmm3, [{c3} + {s}*1]",
                    c = in(reg) c, c1 = in(reg) c.add(16), c2 = in(reg) c.add(16 * ldc),
                    c3 = in(reg) c.add(16 * ldc + 16), s = in(reg) cs, options(nostack)
                );
            } else {
                asm!(
                    "tilezero tmm0",
                    "tilezero tmm1",
                    "tilezero tmm2",
                    "tilezero tmm3",
                    options(nostack)
                );
            }
            for i in 0..kb {
                let ap = a.add(i * 1024);
                let bp = b.add(i * 1024);
                asm!(
                    "tileloadd tmm4, [{a} + {s64}*1]",
                    "tileloadd tmm5, [{a1} + {s64}*1]",
                    "tileloadd tmm6, [{b} + {s128}*1]",
                    "tileloadd tmm7, [{b1} + {s128}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    a = in(reg) ap, a1 = in(reg) ap.add(512), b = in(reg) bp, b1 = in(reg) bp.add(32),
                    s64 = in(reg) 64usize, s128 = in(reg) 128usize, options(nostack)
                );
            }
            asm!(
                "tilestored [{c} + {s}*1], tmm0",
                "tilestored [{c1} + {s}*1], tmm1",
                "tilestored [{c2} + {s}*1], tmm2",
                "tilestored [{c3} + {s}*1], tmm3",
                c = in(reg) c, c1 = in(reg) c.add(16), c2 = in(reg) c.add(16 * ldc),
                c3 = in(reg) c.add(16 * ldc + 16), s = in(reg) cs, options(nostack)
            );
        }
    }

    /// A 32 × 32 micro-tile kernel (see [`micro`]).
    type Micro = unsafe fn(usize, *const u16, *const u16, *mut f32, usize, bool);

    /// [`micro`] with AVX512-BF16 dot products: four groups of 8 rows × 32 columns.
    ///
    /// # Safety
    /// As [`micro`], but instead of configured tiles the CPU must have AVX512-F and
    /// AVX512-BF16.
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn micro_dp(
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

    thread_local! {
        static PACK_A: RefCell<Vec<u16>> = const { RefCell::new(Vec::new()) };
    }

    /// Converts `src` to bf16 into `dst[..src.len()]` and zeroes the rest of `dst`.
    #[inline(always)]
    fn convert(src: &[f32], dst: &mut [u16]) {
        if dst.len() == 32 && vector_bf16() {
            // SAFETY: the CPU has AVX512-BF16 and BW (checked); 32 outputs, ≤ 32 inputs.
            unsafe { convert32(src, dst) };
            return;
        }
        for (o, &v) in dst.iter_mut().zip(src) {
            *o = to_bf16(v);
        }
        dst[src.len()..].fill(0);
    }

    /// Whether `vcvtne2ps2bf16` (round to nearest even, like [`to_bf16`] but with denormal
    /// inputs flushed to zero) and AVX512-BW's 16-bit permutes are there.
    fn vector_bf16() -> bool {
        static OK: OnceLock<bool> = OnceLock::new();
        *OK.get_or_init(|| {
            std::arch::is_x86_feature_detected!("avx512bf16")
                && std::arch::is_x86_feature_detected!("avx512bw")
        })
    }

    /// Up to 32 floats → 32 bf16 (zero past `src.len()`).
    ///
    /// # Safety
    /// The CPU must have AVX512-BF16 and AVX512-BW; `dst.len() == 32`, `src.len() ≤ 32`.
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn convert32(src: &[f32], dst: &mut [u16]) {
        use std::arch::x86_64::*;
        let n = src.len().min(32);
        let (m0, m1) = (mask16(n), mask16(n.saturating_sub(16)));
        // SAFETY: masked loads read only the n values of `src`; the store writes 32 × u16.
        unsafe {
            let a = _mm512_maskz_loadu_ps(m0, src.as_ptr());
            let b = _mm512_maskz_loadu_ps(m1, src.as_ptr().wrapping_add(16));
            let r = _mm512_cvtne2ps_pbh(b, a);
            _mm512_storeu_si512(
                dst.as_mut_ptr().cast(),
                std::mem::transmute::<__m512bh, __m512i>(r),
            );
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
    unsafe fn interleave32(r0: &[f32], r1: &[f32], out: &mut [u16]) {
        use std::arch::x86_64::*;
        // SAFETY: 32 values read from each row, 64 × u16 written.
        unsafe {
            let lo = _mm512_cvtne2ps_pbh(
                _mm512_loadu_ps(r0.as_ptr().add(16)),
                _mm512_loadu_ps(r0.as_ptr()),
            );
            let hi = _mm512_cvtne2ps_pbh(
                _mm512_loadu_ps(r1.as_ptr().add(16)),
                _mm512_loadu_ps(r1.as_ptr()),
            );
            let lo = std::mem::transmute::<__m512bh, __m512i>(lo);
            let hi = std::mem::transmute::<__m512bh, __m512i>(hi);
            // Lane 2j ← r0[j], 2j + 1 ← r1[j]: indices 0..32 pick from `lo`, 32..64 from `hi`.
            let first: [i16; 32] = std::array::from_fn(|t| ((t / 2) + 32 * (t % 2)) as i16);
            let second: [i16; 32] = std::array::from_fn(|t| ((t / 2) + 16 + 32 * (t % 2)) as i16);
            let i0 = _mm512_loadu_si512(first.as_ptr().cast());
            let i1 = _mm512_loadu_si512(second.as_ptr().cast());
            _mm512_storeu_si512(out.as_mut_ptr().cast(), _mm512_permutex2var_epi16(lo, i0, hi));
            _mm512_storeu_si512(
                out.as_mut_ptr().add(32).cast(),
                _mm512_permutex2var_epi16(lo, i1, hi),
            );
        }
    }

    /// One A panel: rows `row0..row0+32` (zero at and past `end`), inner indices
    /// `p0..p0+kc` padded to `kb·32`, as `[kb][32 rows][32]` bf16.
    fn pack_a_panel(
        a: MatRef<'_>,
        row0: usize,
        end: usize,
        p0: usize,
        kc: usize,
        kb: usize,
        dst: &mut [u16],
    ) {
        for i in 0..32 {
            let row = row0 + i;
            for blk in 0..kb {
                let out = &mut dst[blk * 1024 + i * 32..blk * 1024 + i * 32 + 32];
                let (s0, s1) = (blk * 32, (blk * 32 + 32).min(kc));
                if row >= end {
                    out.fill(0);
                } else if let Some(src) = a.row_slice(row, p0 + s0, s1 - s0) {
                    convert(src, out);
                } else {
                    for (t, o) in out.iter_mut().enumerate() {
                        *o = if s0 + t < kc { to_bf16(a.at(row, p0 + s0 + t)) } else { 0 };
                    }
                }
            }
        }
    }

    /// One B panel of 32 columns from `first` (`live` of them real), inner indices `p0..p0+kc`
    /// padded to `kb·32`, in the VNNI layout `[kb][16 pairs][32 columns][2]`.
    #[allow(clippy::too_many_arguments)]
    fn pack_b_panel<B: PackB>(
        b: &B,
        p0: usize,
        kc: usize,
        kb: usize,
        first: usize,
        live: usize,
        dst: &mut [u16],
        tmp: &mut Vec<f32>,
    ) {
        tmp.resize(kb * 32 * 32, 0.0);
        b.pack_panel(p0, kc, first, live, 32, &mut tmp[..kc * 32]);
        tmp[kc * 32..].fill(0.0);
        for blk in 0..kb {
            let out = &mut dst[blk * 1024..(blk + 1) * 1024];
            let src = &tmp[blk * 1024..(blk + 1) * 1024];
            for pair in 0..16 {
                let (r0, r1) = (&src[2 * pair * 32..][..32], &src[(2 * pair + 1) * 32..][..32]);
                let o = &mut out[pair * 64..pair * 64 + 64];
                if vector_bf16() {
                    // SAFETY: checked CPU features; 32 + 32 values in, 64 out.
                    unsafe { interleave32(r0, r1, o) };
                    continue;
                }
                for j in 0..32 {
                    o[2 * j] = to_bf16(r0[j]);
                    o[2 * j + 1] = to_bf16(r1[j]);
                }
            }
        }
    }

    /// Where `run` gets each packed bf16 slab of B.
    pub(super) trait Source: Sync {
        fn dims(&self) -> (usize, usize);
        #[allow(clippy::too_many_arguments)]
        fn slab<'s>(
            &'s self,
            block: usize,
            j0: usize,
            nc: usize,
            p0: usize,
            kc: usize,
            scratch: &'s mut Vec<u16>,
            threads: usize,
        ) -> &'s [u16];
    }

    pub(super) struct OnTheFly<'a, B>(pub &'a B);
    pub(super) struct Prepacked<'a>(pub &'a PackedBf16);

    fn pack_slab<B: PackB>(
        b: &B,
        j0: usize,
        nc: usize,
        p0: usize,
        kc: usize,
        dst: &mut [u16],
        threads: usize,
    ) {
        let kb = kc.div_ceil(32);
        let pack = |(q, dst): (usize, &mut [u16]), tmp: &mut Vec<f32>| {
            let first = j0 + q * 32;
            pack_b_panel(b, p0, kc, kb, first, 32.min(j0 + nc - first), dst, tmp);
        };
        if threads > 1 && nc > 32 {
            dst.par_chunks_mut(kb * 1024).enumerate().for_each_init(Vec::new, |t, x| pack(x, t));
        } else {
            let mut tmp = Vec::new();
            dst.chunks_mut(kb * 1024).enumerate().for_each(|x| pack(x, &mut tmp));
        }
    }

    impl<B: PackB> Source for OnTheFly<'_, B> {
        fn dims(&self) -> (usize, usize) {
            (self.0.rows(), self.0.cols())
        }

        fn slab<'s>(
            &'s self,
            _block: usize,
            j0: usize,
            nc: usize,
            p0: usize,
            kc: usize,
            scratch: &'s mut Vec<u16>,
            threads: usize,
        ) -> &'s [u16] {
            scratch.resize(nc.div_ceil(32) * kc.div_ceil(32) * 1024, 0);
            pack_slab(self.0, j0, nc, p0, kc, scratch, threads);
            scratch
        }
    }

    impl Source for Prepacked<'_> {
        fn dims(&self) -> (usize, usize) {
            (self.0.k, self.0.n)
        }

        fn slab<'s>(
            &'s self,
            block: usize,
            _j0: usize,
            nc: usize,
            _p0: usize,
            kc: usize,
            _scratch: &'s mut Vec<u16>,
            _threads: usize,
        ) -> &'s [u16] {
            &self.0.data[self.0.offsets[block]..][..nc.div_ceil(32) * kc.div_ceil(32) * 1024]
        }
    }

    pub(super) fn pack_all<B: PackB>(b: &B, parallel: bool) -> PackedBf16 {
        let (k, n) = (b.rows(), b.cols());
        let threads = if parallel { rayon::current_num_threads() } else { 1 };
        let (mut data, mut offsets) = (Vec::new(), Vec::new());
        for j0 in (0..n).step_by(NC) {
            let nc = NC.min(n - j0);
            for p0 in (0..k).step_by(KC) {
                let kc = KC.min(k - p0);
                offsets.push(data.len());
                let start = data.len();
                data.resize(start + nc.div_ceil(32) * kc.div_ceil(32) * 1024, 0);
                pack_slab(b, j0, nc, p0, kc, &mut data[start..], threads);
            }
        }
        PackedBf16 { k, n, data, offsets }
    }

    pub(super) fn run<S: Source>(
        a: MatRef<'_>,
        b: &S,
        c: MatMut<'_>,
        accumulate: bool,
        parallel: bool,
        epi: &Epilogue<'_>,
    ) -> Result<(), GemmError> {
        let Some(engine) = engine() else {
            return Err(GemmError::new(
                "this CPU or OS offers neither AMX nor AVX512-BF16 for bf16 products".into(),
            ));
        };
        let micro: Micro = match engine {
            Engine::Amx => micro,
            Engine::Avx512Bf16 => micro_dp,
        };
        let (m, k) = (a.rows(), a.cols());
        let (kb_rows, n) = b.dims();
        let (c_rows, c_cols, ld, c_data) = c.parts();
        if kb_rows != k || c_rows != m || c_cols != n {
            return Err(GemmError::new(format!(
                "gemm_bf16: A is {m}×{k}, B is {kb_rows}×{n}, C is {c_rows}×{c_cols}"
            )));
        }
        if m == 0 || n == 0 {
            return Ok(());
        }
        if k == 0 {
            for i in 0..m {
                let row = &mut c_data[i * ld..i * ld + n];
                if !accumulate {
                    row.fill(0.0);
                }
                epi.apply(row, i, 0);
            }
            return Ok(());
        }
        let threads = if parallel { rayon::current_num_threads().max(1) } else { 1 };
        let out = SharedOut::new(c_data);
        let mut packed_b: Vec<u16> = Vec::new();
        let mut block = 0;
        for j0 in (0..n).step_by(NC) {
            let nc = NC.min(n - j0);
            let panels = nc.div_ceil(32);
            for p0 in (0..k).step_by(KC) {
                let kc = KC.min(k - p0);
                let kb = kc.div_ceil(32);
                let acc = accumulate || p0 > 0;
                let last = p0 + kc == k;
                let pb = b.slab(block, j0, nc, p0, kc, &mut packed_b, threads);
                block += 1;
                let grid = TaskGrid::new(m, MC, 32, panels, 32, threads);
                grid.run(threads, |Task { i0, rows, q0, q1 }| {
                    let row_panels = rows.div_ceil(32);
                    PACK_A.with(|buf| {
                        let mut buf = buf.borrow_mut();
                        buf.resize(row_panels * kb * 1024, 0);
                        for r in 0..row_panels {
                            let dst = &mut buf[r * kb * 1024..(r + 1) * kb * 1024];
                            pack_a_panel(a, i0 + r * 32, i0 + rows, p0, kc, kb, dst);
                        }
                        let _tiles = (engine == Engine::Amx).then(Tiles::configure);
                        let mut tile = [0f32; 32 * 32];
                        for q in q0..q1 {
                            let col = j0 + q * 32;
                            let cols = 32.min(j0 + nc - col);
                            let bp = pb[q * kb * 1024..].as_ptr();
                            for r in 0..row_panels {
                                let row = i0 + r * 32;
                                let nrows = 32.min(i0 + rows - row);
                                let ap = buf[r * kb * 1024..].as_ptr();
                                if nrows == 32 && cols == 32 {
                                    // SAFETY: tiles configured; the panels hold kb·1024 bf16;
                                    // the 32 × 32 tile of C at (row, col) is inside C and this
                                    // task's alone.
                                    unsafe { micro(kb, ap, bp, out.at(row * ld + col), ld, acc) };
                                } else {
                                    // SAFETY: as above, into the local 32 × 32 buffer.
                                    unsafe { micro(kb, ap, bp, tile.as_mut_ptr(), 32, false) };
                                    // SAFETY: row + nrows ≤ m, col + cols ≤ n: inside C, this
                                    // task's tiles.
                                    unsafe {
                                        out.write_tile(
                                            row * ld + col,
                                            ld,
                                            &tile,
                                            32,
                                            nrows,
                                            cols,
                                            acc,
                                        )
                                    };
                                }
                                if last {
                                    // SAFETY: the same tile, inside C and this task's; the
                                    // bias has n values (checked by the caller).
                                    unsafe {
                                        out.finish(row * ld + col, ld, row, nrows, col, cols, epi)
                                    };
                                }
                            }
                        }
                    });
                });
            }
        }
        Ok(())
    }
}
