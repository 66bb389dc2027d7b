//! Direct stride-1 convolution: the GEMM micro-kernel with B read straight from the input.
//!
//! For stride 1, row `(ci, ky, kx)` of the im2col matrix restricted to `NR` consecutive output
//! pixels of one output row is just `NR` consecutive values of input plane `ci`, starting at
//! `(y + ky − pad, x + kx − pad)`. So no packing of B is needed: the micro-kernel walks a table
//! of per-tap offsets into the input, read in place. Only tiles whose window touches the
//! padding (the image's border) read a small packed, zero-filled copy of their window, so the
//! padded image is never built. The weights are packed once per call into panels of `MR`
//! output channels, and the taps run in slabs of whole input channels, so that a slab's window
//! stays in L1 while the weight panels stream past. Work is split over output rows of all
//! images.
//!
//! The same kernel computes the input gradient of a stride-1 convolution (a convolution of the
//! output gradient with the flipped, transposed weights and padding `k − 1 − p`).

use rayon::prelude::*;

use crate::cpu::{self, Isa};
use crate::mat::{Bias, Epilogue, KernelError};
use crate::tile::SharedOut;

use super::geometry::ConvGeometry;
use super::pad::pad_planes;

/// Taps (`c_in · kh · kw` rows of the implicit im2col matrix) per slab, rounded down to whole
/// input channels: one slab's B strip (its taps × 32 pixels, a few KiB of scattered rows) stays
/// in L1 while the weight panels stream past it.
const KC_TAPS: usize = 256;

/// The micro-kernel for tiles of `mr` output channels (`nr` = 32 pixels on AVX-512, 16 on
/// AVX2, 8 on the portable path).
pub(crate) type Micro = unsafe fn(
    k: usize,
    a: *const f32,
    b: *const f32,
    offsets: *const usize,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
);

/// Channels per weight panel, pixels per tile and the kernel for them: on AVX-512 the fewest
/// 14-row panels that hold `c_out`, each as full as possible (32 channels: 3 panels of 11
/// rather than 14 + 14 + 4), 32 pixels wide; on AVX2 (16 registers) the same with 6-row panels,
/// 16 pixels wide.
fn kernel(isa: Isa, c_out: usize) -> (usize, usize, Micro) {
    let even = |max: usize| c_out.div_ceil(c_out.div_ceil(max).max(1)).clamp(1, max);
    #[cfg(target_arch = "x86_64")]
    match isa {
        Isa::Avx512 => {
            let mr = even(14);
            return (mr, 32, x86::for_rows(mr));
        }
        Isa::Avx2Fma => {
            let mr = even(6);
            return (mr, 16, x86::for_rows_avx2(mr));
        }
        Isa::Portable => {}
    }
    let _ = (isa, even);
    (4, 8, portable_4x8)
}

/// Output pixels per tile of the direct convolution on this CPU (tiles run along output rows,
/// so rows much narrower than this waste most of each tile).
pub fn tile_width() -> usize {
    kernel(cpu::available(cpu::isa()), 1).1
}

/// `y = conv(x, weight)` (no bias), stride 1, NCHW, into a fresh buffer.
///
/// # Errors
/// If the slices do not have the sizes the geometry gives, or the kernel is larger than the
/// padded input.
pub fn conv2d_s1(g: &ConvGeometry, x: &[f32], weight: &[f32]) -> Result<Vec<f32>, KernelError> {
    conv2d_s1_with(cpu::isa(), g, x, weight, &Epilogue::NONE)
}

/// [`conv2d_s1`] followed by `epi` on each output value while its tile is in cache (typically
/// `Bias::Rows` with one bias per output channel, and a ReLU).
///
/// # Errors
/// As [`conv2d_s1`], and when a row bias does not have `c_out` values; column biases, scales
/// and residuals are refused (the output is not one matrix with fixed columns).
pub fn conv2d_s1_fused(
    g: &ConvGeometry,
    x: &[f32],
    weight: &[f32],
    epi: &Epilogue<'_>,
) -> Result<Vec<f32>, KernelError> {
    conv2d_s1_with(cpu::isa(), g, x, weight, epi)
}

/// [`conv2d_s1_fused`] with a chosen kernel family (AVX-512, AVX2 or portable; one the CPU
/// lacks falls back to the next).
///
/// # Errors
/// As [`conv2d_s1_fused`].
pub fn conv2d_s1_with(
    isa: Isa,
    g: &ConvGeometry,
    x: &[f32],
    weight: &[f32],
    epi: &Epilogue<'_>,
) -> Result<Vec<f32>, KernelError> {
    let (ho, wo) = (g.ho, g.wo);
    let k = g.c_in * g.kh * g.kw;
    if g.stride != 1 {
        return Err(KernelError::shape("conv2d_s1", "stride 1", format!("{g:?}")));
    }
    if x.len() != g.b * g.c_in * g.h * g.w || weight.len() != g.c_out * k {
        return Err(KernelError::shape(
            "conv2d_s1",
            format!(
                "an input of {} and a weight of {} values",
                g.b * g.c_in * g.h * g.w,
                g.c_out * k
            ),
            format!("{} and {} for {g:?}", x.len(), weight.len()),
        ));
    }
    if g.h + 2 * g.padding < g.kh || g.w + 2 * g.padding < g.kw || g.kh == 0 || g.kw == 0 {
        return Err(KernelError::shape(
            "conv2d_s1",
            "a kernel no larger than the padded input",
            format!("{g:?}"),
        ));
    }
    if matches!(epi.bias, Bias::Columns(_)) || epi.scale.is_some() || epi.residual.is_some() {
        return Err(KernelError::unsupported(
            "conv2d_s1: fusing a column bias, a scale or a residual (only a per-channel bias and an activation)",
        ));
    }
    epi.check(g.c_out, 0)?;
    let (mr, nr, micro) = kernel(cpu::available(isa), g.c_out);
    let len = g.b * g.c_out * ho * wo;
    if len == 0 || k == 0 {
        let mut out = vec![0f32; len];
        for (r, row) in out.chunks_mut((ho * wo).max(1)).enumerate() {
            epi.apply(row, r % g.c_out, 0);
        }
        return Ok(out);
    }
    // Every value is written below before its length is set: no zero fill first (on a large
    // map, zeroing the output cost about as much memory traffic as the convolution itself).
    let mut out: Vec<f32> = Vec::with_capacity(len);
    // The input is read in place; padding is virtual. Tap p = (ci, ky, kx) of the tile whose
    // first output pixel is (y, x0) reads input row y + ky − pad from column x0 + kx − pad:
    // at `base + offsets[p]` with base = (y − pad)·w + (x0 − pad), for tiles whose whole window
    // lies inside the image. Tiles touching the padding read a packed copy of their window.
    // Narrow rows: most tiles touch the padding and would each pack their window (a copy of
    // every tap's strip, nine per input value for 3×3), so the input is zero-padded once and
    // every tile reads it in place. Wide rows have only two border tiles each; copying the
    // whole input would cost more than packing those.
    let padded: Vec<f32>;
    let tiles = wo.div_ceil(nr);
    let (src, gs) = if g.padding > 0 && 2 * g.kh * g.kw > tiles {
        let (hp, wp) = (g.h + 2 * g.padding, g.w + 2 * g.padding);
        // nr values of slack: the last tile's reads past its columns stay inside.
        padded = pad_planes(x, g, wp, nr);
        (&padded[..], g.padded_to(hp, wp))
    } else {
        (x, *g)
    };
    let (h, w, pad) = (gs.h, gs.w, gs.padding);
    let plane = h * w;
    let offsets: Vec<usize> = (0..k)
        .map(|p| {
            let (ci, ky, kx) = (p / (g.kh * g.kw), (p / g.kw) % g.kh, p % g.kw);
            ci * plane + ky * w + kx
        })
        .collect();
    let strip_offsets: Vec<usize> = (0..k).map(|p| p * nr).collect();
    // Weight panels: panel q, tap p holds weight[q·mr + i, p] for i < mr (zero past c_out).
    let panels = g.c_out.div_ceil(mr);
    let mut wpk = vec![0f32; panels * k * mr];
    for (q, panel) in wpk.chunks_exact_mut(k * mr).enumerate() {
        for i in 0..mr.min(g.c_out - q * mr) {
            let src = &weight[(q * mr + i) * k..][..k];
            for (p, v) in src.iter().enumerate() {
                panel[p * mr + i] = *v;
            }
        }
    }
    let taps = g.kh * g.kw;
    // Slabs of whole input channels, as even as possible (32 channels of 3×3: 2 × 16, not
    // 28 + 4).
    let slabs = g.c_in.div_ceil((KC_TAPS / taps).max(1)).max(1);
    let kc = g.c_in.div_ceil(slabs) * taps;
    let out_plane = ho * wo;
    let img_in = g.c_in * plane;
    // One task per (image, output row): writes out[img, :, y, :] only.
    let out_ptr = SharedOut::spare(&mut out);
    let (wpk, offsets, strip_offsets) = (&wpk, &offsets, &strip_offsets);
    (0..g.b * ho).into_par_iter().for_each_init(Vec::new, |strip: &mut Vec<f32>, task| {
        let (img, y) = (task / ho, task % ho);
        let mut tmp = [0f32; 14 * 32];
        // Output rows whose window rows all lie inside the image.
        let rows_inside = y >= pad && y + g.kh <= h + pad;
        for p0 in (0..k).step_by(kc) {
            let kcur = kc.min(k - p0);
            let (acc, last) = (p0 > 0, p0 + kcur == k);
            let reach = offsets[p0 + kcur - 1] + nr; // values read past a tile's base
            for x0 in (0..wo).step_by(nr) {
                let cols = nr.min(wo - x0);
                // Columns x0 − pad .. x0 + cols − 1 + kw − 1 − pad must be inside the row (reads
                // past `cols` only feed discarded columns, but must stay inside the input).
                let inside = rows_inside && x0 >= pad && x0 + cols + g.kw <= w + pad + 1;
                let base = if inside {
                    Some(img * img_in + (y - pad) * w + x0 - pad)
                        .filter(|base| base + reach <= src.len())
                } else {
                    None
                };
                let (b, offs) = if let Some(base) = base {
                    (&src[base..], &offsets[p0..])
                } else {
                    pack_window(src, &gs, img, y, x0, p0, kcur, nr, strip);
                    (&strip[..], &strip_offsets[..])
                };
                for q in 0..panels {
                    let co0 = q * mr;
                    let live = mr.min(g.c_out - co0);
                    let a = &wpk[(q * k + p0) * mr..][..kcur * mr];
                    let c_off = (img * g.c_out + co0) * out_plane + y * wo + x0;
                    if live == mr && cols == nr {
                        // SAFETY: rows co0..co0+mr of out[img], pixels (y, x0..x0+nr) are
                        // inside `out` and written by this task only; every b read is at most
                        // offs[kcur − 1] + nr − 1 past `b`, inside `b` (checked above, or the
                        // packed strip of kcur·nr values); `a` holds kcur·mr values.
                        unsafe {
                            micro(
                                kcur,
                                a.as_ptr(),
                                b.as_ptr(),
                                offs.as_ptr(),
                                out_ptr.at(c_off),
                                out_plane,
                                acc,
                            )
                        };
                    } else {
                        // SAFETY: `tmp` holds mr·nr values with row stride nr; reads as above.
                        unsafe {
                            micro(
                                kcur,
                                a.as_ptr(),
                                b.as_ptr(),
                                offs.as_ptr(),
                                tmp.as_mut_ptr(),
                                nr,
                                false,
                            )
                        };
                        // SAFETY: as above, the valid part of the tile only.
                        unsafe { out_ptr.write_tile(c_off, out_plane, &tmp, nr, live, cols, acc) };
                    }
                    if last {
                        // SAFETY: the same tile; the row bias has c_out values (checked).
                        unsafe { out_ptr.finish(c_off, out_plane, co0, live, x0, cols, epi) };
                    }
                }
            }
        }
    });
    // SAFETY: the tasks covered every (image, output row); each wrote every output channel
    // (all panels, partial ones through `write_tile`) and every column (all tiles) of its
    // row, the first inner slab without accumulating; `len` ≤ the capacity.
    unsafe { out.set_len(len) };
    Ok(out)
}

/// Packs the input window of one tile for taps `p0..p0 + kc`: `dst[p·nr + j]` is input
/// `(img, ci, y + ky − pad, x0 + j + kx − pad)` for tap `p0 + p = (ci, ky, kx)`, zero where that
/// falls in the padding (or past the image).
#[allow(clippy::too_many_arguments)]
fn pack_window(
    x: &[f32],
    g: &ConvGeometry,
    img: usize,
    y: usize,
    x0: usize,
    p0: usize,
    kc: usize,
    nr: usize,
    dst: &mut Vec<f32>,
) {
    let (h, w, pad) = (g.h as isize, g.w as isize, g.padding as isize);
    dst.clear();
    dst.resize(kc * nr, 0.0);
    for (p, out) in dst.chunks_exact_mut(nr).enumerate() {
        let tap = p0 + p;
        let (ci, ky, kx) = (tap / (g.kh * g.kw), (tap / g.kw) % g.kh, tap % g.kw);
        let iy = y as isize + ky as isize - pad;
        if iy < 0 || iy >= h {
            continue;
        }
        // Columns j with 0 ≤ x0 + j + kx − pad < w.
        let ix0 = x0 as isize + kx as isize - pad;
        let j_lo = (-ix0).clamp(0, nr as isize) as usize;
        let j_hi = (w - ix0).clamp(0, nr as isize) as usize;
        if j_lo < j_hi {
            let row = ((img * g.c_in + ci) as isize * h + iy) * w;
            let from = (row + ix0 + j_lo as isize) as usize;
            out[j_lo..j_hi].copy_from_slice(&x[from..from + (j_hi - j_lo)]);
        }
    }
}

/// The portable 4 × 8 tile.
///
/// # Safety
/// `a` holds `k·4` values; `b[offsets[p] + j]` is readable for every `p < k`, `j < 8`; `c` is a
/// 4 × 8 tile with row stride `ldc` owned by the caller.
unsafe fn portable_4x8(
    k: usize,
    a: *const f32,
    b: *const f32,
    offsets: *const usize,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
) {
    const MR: usize = 4;
    const NR: usize = 8;
    let mut acc = [[0f32; NR]; MR];
    // SAFETY (whole body): forwarded from the caller.
    unsafe {
        for p in 0..k {
            let bp = std::slice::from_raw_parts(b.add(*offsets.add(p)), NR);
            let ap = std::slice::from_raw_parts(a.add(p * MR), MR);
            for i in 0..MR {
                for j in 0..NR {
                    acc[i][j] += ap[i] * bp[j];
                }
            }
        }
        for (i, row) in acc.iter().enumerate() {
            let out = std::slice::from_raw_parts_mut(c.add(i * ldc), NR);
            for (o, v) in out.iter_mut().zip(row) {
                *o = if accumulate { *o + v } else { *v };
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86 {
    use super::Micro;
    use crate::gemm::kernels::x86::{store_tile_avx2, store_tile_avx512};
    use std::arch::x86_64::*;

    /// The AVX-512 kernel for panels of `mr` (1 to 14) output channels.
    pub(crate) fn for_rows(mr: usize) -> Micro {
        match mr {
            1 => conv_x32::<1>,
            2 => conv_x32::<2>,
            3 => conv_x32::<3>,
            4 => conv_x32::<4>,
            5 => conv_x32::<5>,
            6 => conv_x32::<6>,
            7 => conv_x32::<7>,
            8 => conv_x32::<8>,
            9 => conv_x32::<9>,
            10 => conv_x32::<10>,
            11 => conv_x32::<11>,
            12 => conv_x32::<12>,
            13 => conv_x32::<13>,
            _ => conv_x32::<14>,
        }
    }

    /// The AVX2 kernel for panels of `mr` (1 to 6) output channels.
    pub(crate) fn for_rows_avx2(mr: usize) -> Micro {
        match mr {
            1 => conv_avx2_x16::<1>,
            2 => conv_avx2_x16::<2>,
            3 => conv_avx2_x16::<3>,
            4 => conv_avx2_x16::<4>,
            5 => conv_avx2_x16::<5>,
            _ => conv_avx2_x16::<6>,
        }
    }

    /// An `MR × 16` tile with AVX2: two B vectors of 8 per tap, one broadcast per channel
    /// (12 accumulators, 2 B vectors and a broadcast: 15 of the 16 registers).
    ///
    /// # Safety
    /// As `portable_4x8` for an `MR × 16` tile (`a` holds `k·MR` values); the CPU must have
    /// AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn conv_avx2_x16<const MR: usize>(
        k: usize,
        a: *const f32,
        b: *const f32,
        offsets: *const usize,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        let mut lo = [_mm256_setzero_ps(); MR];
        let mut hi = [_mm256_setzero_ps(); MR];
        // SAFETY (whole body): the caller guarantees the reads and the tile.
        unsafe {
            let mut ap = a;
            for p in 0..k {
                let bp = b.add(*offsets.add(p));
                let b0 = _mm256_loadu_ps(bp);
                let b1 = _mm256_loadu_ps(bp.add(8));
                for i in 0..MR {
                    let ai = _mm256_broadcast_ss(&*ap.add(i));
                    lo[i] = _mm256_fmadd_ps(ai, b0, lo[i]);
                    hi[i] = _mm256_fmadd_ps(ai, b1, hi[i]);
                }
                ap = ap.add(MR);
            }
            store_tile_avx2(c, ldc, &lo, &hi, accumulate);
        }
    }

    /// Taps ahead whose input strip `conv_x32` prefetches (three input channels of a 3 × 3
    /// kernel): on the large DPT maps (64→32 at 259×343, 32→32 at 518×686, Zen 4) the
    /// input is not in L1 when its tap comes, and the prefetch made the tiles ~10 % faster.
    const PF: usize = 27;

    /// An `MR × 32` tile: two B vectors per tap, one broadcast per channel.
    ///
    /// # Safety
    /// As `portable_4x8` for an `MR × 32` tile (`a` holds `k·MR` values); the CPU must have
    /// AVX-512F.
    #[target_feature(enable = "avx512f")]
    unsafe fn conv_x32<const MR: usize>(
        k: usize,
        a: *const f32,
        b: *const f32,
        offsets: *const usize,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        let mut lo = [_mm512_setzero_ps(); MR];
        let mut hi = [_mm512_setzero_ps(); MR];
        // SAFETY (whole body): the caller guarantees the reads and the tile.
        unsafe {
            let mut ap = a;
            for p in 0..k {
                let bp = b.add(*offsets.add(p));
                if p + PF < k {
                    // The three cache lines of the strip PF taps ahead (a prefetch never
                    // faults; the address is only formed, with wrapping arithmetic).
                    let nx = b.wrapping_add(*offsets.add(p + PF)) as *const i8;
                    _mm_prefetch::<_MM_HINT_T0>(nx);
                    _mm_prefetch::<_MM_HINT_T0>(nx.wrapping_add(64));
                    _mm_prefetch::<_MM_HINT_T0>(nx.wrapping_add(127));
                }
                let b0 = _mm512_loadu_ps(bp);
                let b1 = _mm512_loadu_ps(bp.add(16));
                for i in 0..MR {
                    let ai = _mm512_set1_ps(*ap.add(i));
                    lo[i] = _mm512_fmadd_ps(ai, b0, lo[i]);
                    hi[i] = _mm512_fmadd_ps(ai, b1, hi[i]);
                }
                ap = ap.add(MR);
            }
            store_tile_avx512(c, ldc, &lo, &hi, accumulate);
        }
    }
}
