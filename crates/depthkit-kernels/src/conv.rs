//! Direct stride-1 convolution: the GEMM micro-kernel with B read straight from the input.
//!
//! For stride 1, row `(ci, ky, kx)` of the im2col matrix restricted to `NR` consecutive output
//! pixels of one output row is just `NR` consecutive values of the zero-padded input plane
//! `ci`, starting at `(y + ky, x + kx)`. So no packing of B is needed: the micro-kernel walks a
//! table of per-tap offsets into the padded input. The weights are packed once per call into
//! panels of `MR` output channels. Work is split over output rows of all images.
//!
//! The same kernel computes the input gradient of a stride-1 convolution (a convolution of the
//! output gradient with the flipped, transposed weights and padding `k − 1 − p`).

use rayon::prelude::*;

use crate::cpu::{self, Isa};
use crate::gemm::GemmError;
use crate::tile::SharedOut;

/// Geometry of a stride-1 convolution over a batch: input `[b, c_in, h, w]`, weight
/// `[c_out, c_in, kh, kw]`, zero padding `pad` on every side, output `[b, c_out, ho, wo]`
/// with `ho = h + 2·pad − kh + 1`, `wo = w + 2·pad − kw + 1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Conv2dS1 {
    /// Batch size.
    pub b: usize,
    /// Input channels.
    pub c_in: usize,
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Output channels.
    pub c_out: usize,
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// Zero padding on each side.
    pub pad: usize,
}

impl Conv2dS1 {
    /// Output height and width.
    pub fn out_hw(&self) -> (usize, usize) {
        (
            (self.h + 2 * self.pad + 1).saturating_sub(self.kh),
            (self.w + 2 * self.pad + 1).saturating_sub(self.kw),
        )
    }
}

/// Pixels per micro-tile along an output row, and channels per weight panel.
struct Tile {
    mr: usize,
    nr: usize,
}

fn tile(isa: Isa) -> Tile {
    match isa {
        Isa::Avx512 => Tile { mr: 14, nr: 32 },
        _ => Tile { mr: 4, nr: 8 },
    }
}

/// `y = conv(x, weight)` (no bias), stride 1, NCHW, into a fresh buffer.
///
/// # Errors
/// If the slices do not have the sizes the geometry gives, or the kernel is larger than the
/// padded input.
pub fn conv2d_s1(g: &Conv2dS1, x: &[f32], weight: &[f32]) -> Result<Vec<f32>, GemmError> {
    conv2d_s1_with(cpu::isa(), g, x, weight)
}

/// [`conv2d_s1`] with a chosen kernel family (AVX-512 or portable; others use portable).
///
/// # Errors
/// As [`conv2d_s1`].
pub fn conv2d_s1_with(
    isa: Isa,
    g: &Conv2dS1,
    x: &[f32],
    weight: &[f32],
) -> Result<Vec<f32>, GemmError> {
    let (ho, wo) = g.out_hw();
    let k = g.c_in * g.kh * g.kw;
    if x.len() != g.b * g.c_in * g.h * g.w || weight.len() != g.c_out * k {
        return Err(GemmError::new(format!(
            "conv2d_s1: input of {} values and weight of {} for {g:?}",
            x.len(),
            weight.len()
        )));
    }
    if g.h + 2 * g.pad < g.kh || g.w + 2 * g.pad < g.kw || g.kh == 0 || g.kw == 0 {
        return Err(GemmError::new(format!(
            "conv2d_s1: kernel larger than the padded input in {g:?}"
        )));
    }
    let isa =
        if isa == Isa::Avx512 && cpu::supported(Isa::Avx512) { Isa::Avx512 } else { Isa::Portable };
    let Tile { mr, nr } = tile(isa);
    let mut out = vec![0f32; g.b * g.c_out * ho * wo];
    if out.is_empty() || k == 0 {
        return Ok(out);
    }
    // Zero-padded input, with nr values of slack so that tail tiles may read past a row.
    let (hp, wp) = (g.h + 2 * g.pad, g.w + 2 * g.pad);
    let plane = hp * wp;
    let mut xp = vec![0f32; g.b * g.c_in * plane + nr];
    xp[..g.b * g.c_in * plane].par_chunks_mut(plane).zip(x.par_chunks(g.h * g.w)).for_each(
        |(dst, src)| {
            for (r, row) in src.chunks_exact(g.w).enumerate() {
                dst[(r + g.pad) * wp + g.pad..][..g.w].copy_from_slice(row);
            }
        },
    );
    // Tap offsets in the padded image and weight panels: panel q, tap p holds
    // weight[q·mr + i, p] for i < mr (zero past c_out).
    let offsets: Vec<usize> = (0..k)
        .map(|p| {
            let (ci, ky, kx) = (p / (g.kh * g.kw), (p / g.kw) % g.kh, p % g.kw);
            ci * plane + ky * wp + kx
        })
        .collect();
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
    let out_plane = ho * wo;
    let img_in = g.c_in * plane;
    // One task per (image, output row): writes out[img, :, y, :] only.
    let out_ptr = SharedOut::new(&mut out);
    let (xp, wpk, offsets) = (&xp, &wpk, &offsets);
    (0..g.b * ho).into_par_iter().for_each(|task| {
        let (img, y) = (task / ho, task % ho);
        let mut tmp = [0f32; 14 * 32];
        let base_img = img * img_in + y * wp;
        for x0 in (0..wo).step_by(nr) {
            let cols = nr.min(wo - x0);
            let b = &xp[base_img + x0..];
            for q in 0..panels {
                let co0 = q * mr;
                let live = mr.min(g.c_out - co0);
                let a = &wpk[q * k * mr..(q + 1) * k * mr];
                let c_off = (img * g.c_out + co0) * out_plane + y * wo + x0;
                if live == mr && cols == nr {
                    // SAFETY: rows co0..co0+mr of out[img], pixels (y, x0..x0+nr) are inside
                    // `out` and written by this task only; every b read is at most
                    // offsets[p] + nr − 1 past `b`, inside `xp` thanks to the slack.
                    unsafe { micro(isa, k, a, b, offsets, out_ptr.at(c_off), out_plane) };
                } else {
                    // SAFETY: `tmp` holds mr·nr values with row stride nr; reads as above.
                    unsafe { micro(isa, k, a, b, offsets, tmp.as_mut_ptr(), nr) };
                    // SAFETY: as above, the valid part of the tile only.
                    unsafe { out_ptr.write_tile(c_off, out_plane, &tmp, nr, live, cols, false) };
                }
            }
        }
    });
    Ok(out)
}

/// # Safety
/// `a` holds `k·mr` values; `b[offsets[p] + j]` is readable for every `p < k`, `j < nr`; `c` is
/// an `mr × nr` tile with row stride `ldc` owned by the caller; the ISA is supported.
unsafe fn micro(
    isa: Isa,
    k: usize,
    a: &[f32],
    b: &[f32],
    offsets: &[usize],
    c: *mut f32,
    ldc: usize,
) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: forwarded from the caller.
        Isa::Avx512 => unsafe {
            x86::conv_14x32(k, a.as_ptr(), b.as_ptr(), offsets.as_ptr(), c, ldc)
        },
        _ => {
            const MR: usize = 4;
            const NR: usize = 8;
            let mut acc = [[0f32; NR]; MR];
            for p in 0..k {
                let bp = &b[offsets[p]..offsets[p] + NR];
                for i in 0..MR {
                    let av = a[p * MR + i];
                    for j in 0..NR {
                        acc[i][j] += av * bp[j];
                    }
                }
            }
            for (i, row) in acc.iter().enumerate() {
                // SAFETY: forwarded from the caller.
                unsafe { std::slice::from_raw_parts_mut(c.add(i * ldc), NR) }.copy_from_slice(row);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// # Safety
    /// See `micro`; the CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn conv_14x32(
        k: usize,
        a: *const f32,
        b: *const f32,
        offsets: *const usize,
        c: *mut f32,
        ldc: usize,
    ) {
        const MR: usize = 14;
        let mut lo = [_mm512_setzero_ps(); MR];
        let mut hi = [_mm512_setzero_ps(); MR];
        // SAFETY (whole body): the caller guarantees the reads and the tile.
        unsafe {
            let mut ap = a;
            for p in 0..k {
                let bp = b.add(*offsets.add(p));
                let b0 = _mm512_loadu_ps(bp);
                let b1 = _mm512_loadu_ps(bp.add(16));
                for i in 0..MR {
                    let ai = _mm512_set1_ps(*ap.add(i));
                    lo[i] = _mm512_fmadd_ps(ai, b0, lo[i]);
                    hi[i] = _mm512_fmadd_ps(ai, b1, hi[i]);
                }
                ap = ap.add(MR);
            }
            for i in 0..MR {
                let row = c.add(i * ldc);
                _mm512_storeu_ps(row, lo[i]);
                _mm512_storeu_ps(row.add(16), hi[i]);
            }
        }
    }
}
