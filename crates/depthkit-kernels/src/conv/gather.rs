//! Panels of the im2col matrix and of its transpose gathered straight from the input, for the
//! implicit GEMM at strides other than 1 and 2 (DINOv2's 14×14/14 patch embedding), where a
//! zero-padded copy ([`super::im2col`]) does not pay: each panel value is read from its input
//! position, with a per-pixel mask of the taps that land inside the image.

use super::geometry::{Chunk, ConvGeometry};
use super::im2col::copy_short;
use crate::mat::PackB;

/// The im2col matrix of one chunk (`[k, nb·mc]`, as [`super::layout::im2col`] would write it), packed panel
/// by panel straight from the input.
pub(crate) struct ImplicitCol<'a> {
    pub(crate) x: &'a [f32],
    pub(crate) g: ConvGeometry,
    pub(crate) c: Chunk,
    /// Which taps land inside the image, for panels that span several output rows (at most
    /// 64 taps).
    pub(crate) ok: Option<TapMasks>,
}

impl PackB for ImplicitCol<'_> {
    fn rows(&self) -> usize {
        self.g.k()
    }

    fn cols(&self) -> usize {
        self.c.nb * self.c.m(&self.g)
    }

    fn pack_panel(&self, p0: usize, kc: usize, j0: usize, live: usize, nr: usize, dst: &mut [f32]) {
        let (g, c) = (&self.g, self.c);
        let (mc, plane) = (c.m(g), g.h * g.w);
        // The panel's columns as runs along output rows: (image, oy, ox0, len, offset).
        let mut runs = [(0usize, 0usize, 0usize, 0usize, 0usize); 64];
        let mut count = 0;
        let mut j = 0;
        while j < live {
            let col = j0 + j;
            let (img, rem) = (col / mc, col % mc);
            let (oy, ox) = (c.oy0 + rem / g.wo, rem % g.wo);
            let len = (g.wo - ox).min(live - j);
            runs[count] = (c.n0 + img, oy, ox, len, j);
            count += 1;
            j += len;
        }
        let taps = g.kh * g.kw;
        if let Some(ok) = self.ok.as_ref().filter(|_| count > 1 && nr <= 32) {
            // Short runs (output rows narrower than a panel): a copy and two fills per run
            // and step cost more than the values they move. Gather instead: column `j`
            // reads `x[base[j] + ci·plane + ky·w + kx − pad·(w + 1)]` when tap `ky·kw + kx`
            // lands inside the image (bit of `valid[j]`).
            let (mut base, mut valid) = ([0usize; 32], [0u64; 32]);
            for &(img, oy, ox0, len, off) in &runs[..count] {
                for t in 0..len {
                    let ox = ox0 + t;
                    base[off + t] = img * g.c_in * plane + oy * g.stride * g.w + ox * g.stride;
                    valid[off + t] = ok.at(oy, ox);
                }
            }
            let shift = g.padding * (g.w + 1);
            for p in 0..kc {
                let r = p0 + p;
                let (ci, t) = (r / taps, r % taps);
                let delta = ci * plane + (t / g.kw) * g.w + t % g.kw;
                let out = &mut dst[p * nr..(p + 1) * nr];
                for ((o, &b), &v) in out[..live].iter_mut().zip(&base).zip(&valid) {
                    // A valid tap has iy, ix ≥ 0: the index is at least 0.
                    *o = if v >> t & 1 != 0 { self.x[b + delta - shift] } else { 0.0 };
                }
                out[live..].fill(0.0);
            }
            return;
        }
        for p in 0..kc {
            let r = p0 + p;
            let (ci, ky, kx) = (r / (g.kh * g.kw), (r / g.kw) % g.kh, r % g.kw);
            let out = &mut dst[p * nr..(p + 1) * nr];
            out[live..].fill(0.0);
            let (xlo, xhi) = g.valid(kx, g.w, g.wo);
            for &(img, oy, ox0, len, off) in &runs[..count] {
                let seg = &mut out[off..off + len];
                let iy = (oy * g.stride + ky).checked_sub(g.padding).filter(|&iy| iy < g.h);
                let Some(iy) = iy else {
                    seg.fill(0.0);
                    continue;
                };
                let srow = &self.x[(img * g.c_in + ci) * plane + iy * g.w..][..g.w];
                // Output columns ox0..ox0+len; inputs exist for xlo..xhi.
                let (lo, hi) = (xlo.clamp(ox0, ox0 + len), xhi.clamp(ox0, ox0 + len));
                seg[..lo - ox0].fill(0.0);
                seg[hi.max(lo) - ox0..].fill(0.0);
                if hi > lo {
                    if g.stride == 1 {
                        let ix0 = lo + kx - g.padding;
                        copy_short(&mut seg[lo - ox0..hi - ox0], &srow[ix0..]);
                    } else {
                        for (t, d) in seg[lo - ox0..hi - ox0].iter_mut().enumerate() {
                            *d = srow[(lo + t) * g.stride + kx - g.padding];
                        }
                    }
                }
            }
        }
    }
}

/// Which kernel taps of each output pixel land inside the image (for at most 64 taps): bit
/// `ky·kw + kx` of `rows[oy] & cols[ox]`.
pub(crate) struct TapMasks {
    /// Per output row: the taps whose input row exists.
    rows: Vec<u64>,
    /// Per output column: the taps whose input column exists.
    cols: Vec<u64>,
}

impl TapMasks {
    /// `None` for kernels of more than 64 taps.
    pub(crate) fn new(g: &ConvGeometry) -> Option<Self> {
        if g.kh * g.kw > 64 {
            return None;
        }
        let mask = |out: usize, len: usize, along_y: bool| -> u64 {
            let mut bits = 0u64;
            for ky in 0..g.kh {
                for kx in 0..g.kw {
                    let tap = if along_y { ky } else { kx };
                    let i = (out * g.stride + tap).checked_sub(g.padding);
                    if i.is_some_and(|i| i < len) {
                        bits |= 1 << (ky * g.kw + kx);
                    }
                }
            }
            bits
        };
        let rows = (0..g.ho).map(|oy| mask(oy, g.h, true)).collect();
        let cols = (0..g.wo).map(|ox| mask(ox, g.w, false)).collect();
        Some(TapMasks { rows, cols })
    }

    /// The taps of output pixel `(oy, ox)` that land inside the image.
    fn at(&self, oy: usize, ox: usize) -> u64 {
        self.rows[oy] & self.cols[ox]
    }
}

/// The transpose of one chunk's im2col matrix (`[nb·mc, k]`: a row per output pixel, a column
/// per `(ci, ky, kx)`), packed panel by panel straight from the input for the weight gradient
/// `g · colᵀ`. Column `j` of pixel `p` is `x[base[p] + delta[j] − pad·(w + 1)]` when tap
/// `ky·kw + kx` of `j` lands inside the image, else 0.
pub(crate) struct ImplicitColT<'a> {
    pub(crate) x: &'a [f32],
    pub(crate) g: ConvGeometry,
    pub(crate) c: Chunk,
    pub(crate) ok: TapMasks,
}

impl PackB for ImplicitColT<'_> {
    fn rows(&self) -> usize {
        self.c.nb * self.c.m(&self.g)
    }

    fn cols(&self) -> usize {
        self.g.k()
    }

    fn pack_panel(&self, p0: usize, kc: usize, j0: usize, live: usize, nr: usize, dst: &mut [f32]) {
        let (g, c) = (&self.g, self.c);
        let (mc, plane, taps) = (c.m(g), g.h * g.w, g.kh * g.kw);
        let (mut delta, mut tap) = ([0usize; 32], [0u32; 32]);
        for j in 0..live {
            let r = j0 + j;
            let (ci, t) = (r / taps, r % taps);
            delta[j] = ci * plane + (t / g.kw) * g.w + t % g.kw;
            tap[j] = t as u32;
        }
        let shift = g.padding * (g.w + 1);
        for (p, out) in dst.chunks_exact_mut(nr).take(kc).enumerate() {
            let pixel = p0 + p;
            let (img, rem) = (pixel / mc, pixel % mc);
            let (oy, ox) = (c.oy0 + rem / g.wo, rem % g.wo);
            let ok = self.ok.at(oy, ox);
            let base = (c.n0 + img) * g.c_in * plane + oy * g.stride * g.w + ox * g.stride;
            for ((o, &d), &t) in out[..live].iter_mut().zip(&delta).zip(&tap) {
                // A valid tap has iy, ix ≥ 0: the index is at least 0.
                *o = if ok >> t & 1 != 0 { self.x[base + d - shift] } else { 0.0 };
            }
            out[live..].fill(0.0);
        }
    }
}
