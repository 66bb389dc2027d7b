//! Moving values between NCHW maps and the matrices of the im2col formulation, for any element
//! type (f32 for the kernels' paths, f64 for the library's reference path): the im2col matrix
//! written out and its adjoint col2im, a chunk's maps as rows of a matrix and back, and the
//! flipped, transposed weights of the input gradient.
//!
//! `col` of a chunk is `[c_in·kh·kw, nb·mc]`: rows `(ci, ky, kx)`, columns `(image, oy − oy0,
//! ox)`, the input value under tap `(ky, kx)` of output pixel `(oy, ox)` (zero in the padding).

use std::ops::AddAssign;

use rayon::prelude::*;

use super::geometry::{Chunk, ConvGeometry};

/// What the layout functions need of an element: a zero, copies, sums, threads.
pub trait Value: Copy + Default + AddAssign + Send + Sync {}

impl<T: Copy + Default + AddAssign + Send + Sync> Value for T {}

/// The im2col matrix of one chunk, written out: `[k, nb·mc]` (see the module docs).
///
/// # Panics
/// If `x` is not an input of `g` or `c` not one of its chunks.
pub fn im2col<T: Value>(x: &[T], g: &ConvGeometry, c: Chunk) -> Vec<T> {
    let (mc, plane) = (c.m(g), g.h * g.w);
    let row_len = c.nb * mc;
    let mut col = vec![T::default(); g.k() * row_len];
    col.par_chunks_mut(row_len.max(1)).enumerate().for_each(|(r, row)| {
        let (ci, ky, kx) = (r / (g.kh * g.kw), (r / g.kw) % g.kh, r % g.kw);
        let (ylo, yhi) = g.valid(ky, g.h, g.ho);
        let (xlo, xhi) = g.valid(kx, g.w, g.wo);
        for (j, dst) in row.chunks_mut(mc.max(1)).enumerate() {
            let src = &x[((c.n0 + j) * g.c_in + ci) * plane..][..plane];
            for oy in ylo.max(c.oy0)..yhi.min(c.oy1) {
                let iy = oy * g.stride + ky - g.padding;
                let srow = &src[iy * g.w..][..g.w];
                let drow = &mut dst[(oy - c.oy0) * g.wo..][..g.wo];
                if g.stride == 1 {
                    let ix0 = xlo + kx - g.padding;
                    drow[xlo..xhi].copy_from_slice(&srow[ix0..ix0 + (xhi - xlo)]);
                } else {
                    for (ox, d) in drow.iter_mut().enumerate().take(xhi).skip(xlo) {
                        *d = srow[ox * g.stride + kx - g.padding];
                    }
                }
            }
        }
    });
    col
}

/// Adds one chunk's `gcol` (`[k, nb·mc]`) back onto the input grid (the adjoint of
/// [`im2col`]); `gx` holds the chunk's images, `[nb, c_in, h, w]`.
///
/// # Panics
/// If the slices do not have the sizes `g` and `c` give.
pub fn col2im<T: Value>(gcol: &[T], g: &ConvGeometry, c: Chunk, gx: &mut [T]) {
    let (mc, plane) = (c.m(g), g.h * g.w);
    let row_len = c.nb * mc;
    gx.par_chunks_mut(plane.max(1)).enumerate().for_each(|(idx, dst)| {
        let (j, ci) = (idx / g.c_in, idx % g.c_in);
        for ky in 0..g.kh {
            let (ylo, yhi) = g.valid(ky, g.h, g.ho);
            for kx in 0..g.kw {
                let (xlo, xhi) = g.valid(kx, g.w, g.wo);
                let r = (ci * g.kh + ky) * g.kw + kx;
                let src = &gcol[r * row_len + j * mc..][..mc];
                for oy in ylo.max(c.oy0)..yhi.min(c.oy1) {
                    let iy = oy * g.stride + ky - g.padding;
                    let drow = &mut dst[iy * g.w..][..g.w];
                    let srow = &src[(oy - c.oy0) * g.wo..][..g.wo];
                    if g.stride == 1 {
                        let ix0 = xlo + kx - g.padding;
                        let n = xhi - xlo;
                        for (d, s) in drow[ix0..ix0 + n].iter_mut().zip(&srow[xlo..xhi]) {
                            *d += *s;
                        }
                    } else {
                        for (ox, s) in srow.iter().enumerate().take(xhi).skip(xlo) {
                            drow[ox * g.stride + kx - g.padding] += *s;
                        }
                    }
                }
            }
        }
    });
}

/// One chunk of NCHW output maps with `ch` channels (`src` is the whole tensor) → `[ch,
/// nb·mc]` (channels first, the chunk's images side by side), rows `ld ≥ nb·mc` apart (the
/// values past `nb·mc` in each row are zero).
///
/// # Panics
/// If `src` is shorter than the chunk's maps or `ld < nb·mc`.
pub fn images_to_rows<T: Value>(
    src: &[T],
    ch: usize,
    g: &ConvGeometry,
    c: Chunk,
    ld: usize,
) -> Vec<T> {
    let (m, mc, off) = (g.m(), c.m(g), c.oy0 * g.wo);
    let mut dst = vec![T::default(); ch * ld];
    dst.par_chunks_mut(ld.max(1)).enumerate().for_each(|(k, row)| {
        for (j, d) in row[..c.nb * mc].chunks_mut(mc.max(1)).enumerate() {
            d.copy_from_slice(&src[((c.n0 + j) * ch + k) * m + off..][..mc]);
        }
    });
    dst
}

/// `[ch, nb·mc]` → the chunk's part of the whole NCHW output tensor `dst`.
///
/// # Panics
/// If the slices do not have the sizes `g` and `c` give.
pub fn rows_to_images<T: Value>(src: &[T], ch: usize, g: &ConvGeometry, c: Chunk, dst: &mut [T]) {
    let (m, mc, off) = (g.m(), c.m(g), c.oy0 * g.wo);
    let images = &mut dst[c.n0 * ch * m..(c.n0 + c.nb) * ch * m];
    images.par_chunks_mut(m.max(1)).enumerate().for_each(|(idx, d)| {
        let (j, k) = (idx / ch, idx % ch);
        d[off..off + mc].copy_from_slice(&src[k * c.nb * mc + j * mc..][..mc]);
    });
}

/// The row stride for `n` values a row that the GEMM reads in place as its A operand: `n`,
/// or 16 more when `n` is a multiple of 1024 (rows 4 KiB apart alias in L1, so the GEMM
/// copies such an A into packed panels instead: for the weight gradient of a wide layer that
/// copy was made once per 2048 output columns and thread, 3 % of a ResNet50 /1 step).
pub fn a_row_stride(n: usize) -> usize {
    if n.is_multiple_of(1024) {
        n + 16
    } else {
        n
    }
}

/// `W'[ci, co, ky, kx] = W[co, ci, kh − 1 − ky, kw − 1 − kx]` (both spatial axes flipped: each
/// filter's taps reversed), the weights of the input gradient read as a convolution.
///
/// In blocks of 32 × 32 channels, the input-channel blocks in parallel: element by element,
/// the writes of the decoder's 1024-channel weights (28 M values) landed 36 KB apart, and the
/// copy took ~1.4 % of a ResNet50 /1 step.
///
/// # Panics
/// If `w` is not a weight of `g`.
pub fn flip_transpose<T: Value>(w: &[T], g: &ConvGeometry) -> Vec<T> {
    const BLOCK: usize = 32;
    let (taps, c_out, c_in) = (g.kh * g.kw, g.c_out, g.c_in);
    let mut out = vec![T::default(); w.len()];
    if out.is_empty() {
        return out;
    }
    out.par_chunks_mut(BLOCK * c_out * taps).enumerate().for_each(|(blk, dst)| {
        let ci0 = blk * BLOCK;
        for co0 in (0..c_out).step_by(BLOCK) {
            for (i, row) in dst.chunks_exact_mut(c_out * taps).enumerate() {
                let ci = ci0 + i;
                for co in co0..(co0 + BLOCK).min(c_out) {
                    let src = &w[(co * c_in + ci) * taps..][..taps];
                    let d = &mut row[co * taps..][..taps];
                    d.iter_mut().zip(src.iter().rev()).for_each(|(d, s)| *d = *s);
                }
            }
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The blocked copy against the definition, with channel counts across and inside the
    /// 32-channel blocks and non-square kernels.
    #[test]
    fn flip_transpose_matches_the_definition() {
        for (co, ci, kh, kw) in [(37, 70, 3, 3), (5, 3, 1, 1), (64, 32, 3, 2), (1, 33, 7, 7)] {
            let g = ConvGeometry::new((1, ci, 9, 9), (co, ci, kh, kw), 1, 0).unwrap();
            let w: Vec<f32> = (0..co * ci * kh * kw).map(|i| i as f32).collect();
            let got = flip_transpose(&w, &g);
            for (o, i, y, x) in indices4(co, ci, kh, kw) {
                let want = w[((o * ci + i) * kh + (kh - 1 - y)) * kw + (kw - 1 - x)];
                assert_eq!(got[((i * co + o) * kh + y) * kw + x], want, "{co} {ci} {kh}×{kw}");
            }
        }
    }

    fn indices4(
        a: usize,
        b: usize,
        c: usize,
        d: usize,
    ) -> impl Iterator<Item = (usize, usize, usize, usize)> {
        (0..a).flat_map(move |i| {
            (0..b).flat_map(move |j| (0..c).flat_map(move |k| (0..d).map(move |l| (i, j, k, l))))
        })
    }
}
