//! The weight gradient of a stride-1 convolution, read straight from the input and the output
//! gradient: no im2col matrix, no packing.
//!
//! `gw[co, ci, ky, kx] = Σ_{img, y, x} gy[img, co, y, x] · input[img, ci, y + ky − pad, x + kx − pad]`
//! (zero outside the image). For one output row `(img, y)` and one tap `(ci, ky, kx)`, the
//! input values that meet the row's output pixels are consecutive values of one input row,
//! shifted by `kx − pad`; those outside the image are masked off. So the micro-kernel
//! vectorises along the output row: it holds an `MR × NR` block of the gradient (`MR` output
//! channels, `NR` taps) as vectors of partial sums, adds `gy · input` for every 16 pixels of
//! every row of a slab, and reduces each vector to its sum once per slab.
//!
//! This is what the im2col formulation (`g · colᵀ`) cannot do well for the narrow,
//! high-resolution layers of a U-Net decoder: there `col` is nine times the input and each of
//! its values meets only `c_out` (16–64) multiply-adds, so packing it costs as much as the
//! product.
//!
//! Work is split into a fixed number of row ranges (whatever the thread count), each summed
//! into its own partial gradient; the partials are added in order, so the result is the same
//! on any machine with the same kernel family.

use rayon::prelude::*;

use super::geometry::ConvGeometry;
use crate::cpu::{self, Isa};
use crate::mat::KernelError;

/// At most this many partial gradients (row ranges).
const MAX_PARTS: usize = 8;
/// Partial gradients are limited to about this many bytes in all.
const PARTS_BUDGET: usize = 64 << 20;
/// Bytes of one slab's output gradient and input rows, about one core's L2 (on the U-Net's
/// shapes 1 MiB was up to 10 % faster than 384 KiB on Zen 4, whose L2 is 1 MiB: fewer
/// reductions per block). The AVX2 kernel uses half (Zen 2 has 512 KiB per core).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
const SLAB_BYTES: usize = 1 << 20;

/// `gw = ∂L/∂weight` of `y = conv(x, weight)` (stride 1, [`ConvGeometry`] geometry), from the input
/// `x [b, c_in, h, w]` and the output gradient `gy [b, c_out, ho, wo]`; returns
/// `[c_out, c_in, kh, kw]`.
///
/// # Errors
/// If the slices do not have the sizes the geometry gives, or the kernel is larger than the
/// padded input.
pub fn conv2d_s1_weight_grad(
    g: &ConvGeometry,
    x: &[f32],
    gy: &[f32],
) -> Result<Vec<f32>, KernelError> {
    conv2d_s1_weight_grad_with(cpu::isa(), g, x, gy)
}

/// [`conv2d_s1_weight_grad`] with a chosen kernel family (AVX-512, AVX2 or portable; one the
/// CPU lacks falls back to the next).
///
/// # Errors
/// As [`conv2d_s1_weight_grad`].
pub fn conv2d_s1_weight_grad_with(
    isa: Isa,
    g: &ConvGeometry,
    x: &[f32],
    gy: &[f32],
) -> Result<Vec<f32>, KernelError> {
    let (ho, wo) = (g.ho, g.wo);
    let k = g.c_in * g.kh * g.kw;
    if g.stride != 1 {
        return Err(KernelError::shape("conv2d_s1_weight_grad", "stride 1", format!("{g:?}")));
    }
    if x.len() != g.b * g.c_in * g.h * g.w || gy.len() != g.b * g.c_out * ho * wo {
        return Err(KernelError::shape(
            "conv2d_s1_weight_grad",
            format!(
                "an input of {} and an output gradient of {} values",
                g.b * g.c_in * g.h * g.w,
                g.b * g.c_out * ho * wo
            ),
            format!("{} and {} for {g:?}", x.len(), gy.len()),
        ));
    }
    let rows = g.b * ho;
    let size = g.c_out * k;
    if rows == 0 || size == 0 || wo == 0 {
        return Ok(vec![0f32; size]);
    }
    let parts = rows.min(MAX_PARTS).min((PARTS_BUDGET / (4 * size)).max(1));
    let per = rows.div_ceil(parts);
    let family = cpu::available(isa);
    // AVX2 reads zero-padded copies, so that every load is a whole vector.
    #[cfg(target_arch = "x86_64")]
    let padded =
        if family == Isa::Avx2Fma { avx2::Padded::new(g, x, gy) } else { avx2::Padded::default() };
    let partials: Vec<Vec<f32>> = (0..parts)
        .into_par_iter()
        .map(|p| {
            let (r0, r1) = (p * per, ((p + 1) * per).min(rows));
            let mut gw = vec![0f32; size];
            if r0 < r1 {
                match family {
                    #[cfg(target_arch = "x86_64")]
                    Isa::Avx512 => x86::rows(g, x, gy, r0, r1, &mut gw),
                    #[cfg(target_arch = "x86_64")]
                    Isa::Avx2Fma => padded.rows(g, gy, r0, r1, &mut gw),
                    _ => portable_rows(g, x, gy, r0, r1, &mut gw),
                }
            }
            gw
        })
        .collect();
    let mut it = partials.into_iter();
    let mut gw = it.next().unwrap_or_else(|| vec![0f32; size]);
    for part in it {
        for (a, b) in gw.iter_mut().zip(&part) {
            *a += b;
        }
    }
    Ok(gw)
}

/// Output rows `r0..r1` (row `r` is `(img, y) = (r / ho, r % ho)`) added into `gw`, plainly.
fn portable_rows(g: &ConvGeometry, x: &[f32], gy: &[f32], r0: usize, r1: usize, gw: &mut [f32]) {
    let (ho, wo) = (g.ho, g.wo);
    let (h, w, pad) = (g.h as isize, g.w as isize, g.padding as isize);
    let taps = g.kh * g.kw;
    for r in r0..r1 {
        let (img, y) = (r / ho, r % ho);
        for co in 0..g.c_out {
            let grow = &gy[((img * g.c_out + co) * ho + y) * wo..][..wo];
            for ci in 0..g.c_in {
                for ky in 0..g.kh {
                    let iy = y as isize + ky as isize - pad;
                    if iy < 0 || iy >= h {
                        continue;
                    }
                    let xrow = &x[((img * g.c_in + ci) * g.h + iy as usize) * g.w..][..g.w];
                    for kx in 0..g.kw {
                        let shift = kx as isize - pad;
                        // Output columns whose input column ox + shift lies in 0..w.
                        let lo = (-shift).clamp(0, wo as isize) as usize;
                        let hi = (w - shift).clamp(0, wo as isize) as usize;
                        let mut s = 0f32;
                        for ox in lo..hi {
                            s += grow[ox] * xrow[(ox as isize + shift) as usize];
                        }
                        gw[(co * g.c_in + ci) * taps + ky * g.kw + kx] += s;
                    }
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{ConvGeometry, SLAB_BYTES};
    use std::arch::x86_64::*;

    const MR: usize = 4;
    const NR: usize = 6;

    /// What the micro-kernel reads for one slab and one block of `NR` taps.
    struct Slab<'a> {
        /// Per slab row: the offset of `gy[img, 0, y, 0]`.
        gy_rows: &'a [usize],
        /// Per slab row and tap of the block (`[row · NR + j]`): the offset of the input value
        /// that meets output pixel 0 (may be negative or past a row: those lanes are masked).
        x_offs: &'a [isize],
        /// Per slab row and tap: the index of its lane-mask row in `masks` (0: all off).
        mask_rows: &'a [usize],
    }

    type Micro = unsafe fn(&Slab<'_>, &Ctx<'_>, usize, usize, *mut f32);

    /// What is the same for every block.
    struct Ctx<'a> {
        gy: &'a [f32],
        x: &'a [f32],
        /// Lane masks, `nv` per row: row 0 all off, row 1 + kx for tap column kx, then (last)
        /// the output-gradient mask (pixels < wo).
        masks: &'a [u16],
        /// 16-pixel vectors per output row.
        nv: usize,
        /// Output-channel stride of `gy` (`ho · wo`).
        plane: usize,
        /// Row stride of `gw` (`c_in · kh · kw`).
        ldg: usize,
    }

    /// Output rows `r0..r1` added into `gw` (see the module docs).
    pub(super) fn rows(
        g: &ConvGeometry,
        x: &[f32],
        gy: &[f32],
        r0: usize,
        r1: usize,
        gw: &mut [f32],
    ) {
        let (ho, wo) = (g.ho, g.wo);
        let (h, pad) = (g.h as isize, g.padding as isize);
        let k = g.c_in * g.kh * g.kw;
        let nv = wo.div_ceil(16);
        // Lane masks: row 1 + kx has lane l of vector v on where pixel v·16 + l < wo and its
        // input column v·16 + l + kx − pad lies in 0..w; the last row is the pixel mask.
        let mut masks = vec![0u16; (g.kw + 2) * nv];
        for kx in 0..=g.kw {
            for v in 0..nv {
                let mut m = 0u16;
                for l in 0..16 {
                    let ox = v * 16 + l;
                    let ix = ox as isize + kx as isize - pad;
                    let ok = ox < wo && (kx == g.kw || (ix >= 0 && ix < g.w as isize));
                    m |= (ok as u16) << l;
                }
                masks[(1 + kx) * nv + v] = m;
            }
        }
        let row_bytes = 4 * (g.c_out * wo + g.c_in * g.w);
        let slab_rows = (SLAB_BYTES / row_bytes.max(1)).clamp(1, 64);
        let ctx = Ctx { gy, x, masks: &masks, nv, plane: ho * wo, ldg: k };
        let (mut gy_rows, mut x_offs, mut mask_rows) = (Vec::new(), Vec::new(), Vec::new());
        for s0 in (r0..r1).step_by(slab_rows) {
            let s1 = (s0 + slab_rows).min(r1);
            gy_rows.clear();
            gy_rows.extend((s0..s1).map(|r| ((r / ho) * g.c_out * ho + r % ho) * wo));
            for j0 in (0..k).step_by(NR) {
                let nr = NR.min(k - j0);
                x_offs.clear();
                mask_rows.clear();
                for r in s0..s1 {
                    let (img, y) = (r / ho, r % ho);
                    for j in 0..NR {
                        let tap = j0 + j.min(nr - 1);
                        let (ci, ky, kx) = (tap / (g.kh * g.kw), (tap / g.kw) % g.kh, tap % g.kw);
                        let iy = y as isize + ky as isize - pad;
                        if j >= nr || iy < 0 || iy >= h {
                            x_offs.push(0);
                            mask_rows.push(0);
                        } else {
                            let row = ((img * g.c_in + ci) * g.h) as isize + iy;
                            x_offs.push(row * g.w as isize + kx as isize - pad);
                            mask_rows.push(1 + kx);
                        }
                    }
                }
                let slab = Slab { gy_rows: &gy_rows, x_offs: &x_offs, mask_rows: &mask_rows };
                for co0 in (0..g.c_out).step_by(MR) {
                    let mr = MR.min(g.c_out - co0);
                    let out = &mut gw[co0 * k + j0..];
                    // The last row of the block starts (mr − 1)·k + nr − 1 values on.
                    debug_assert!(out.len() > (mr - 1) * k + nr - 1);
                    // SAFETY: AVX-512F is present (the caller checked); the kernel reads gy
                    // rows co0..co0 + mr of each slab row (inside gy by the geometry), input
                    // values only in unmasked lanes (inside x: the masks keep each read inside
                    // its input row), and adds into gw[co0 + i, j0 + j] for i < mr, j < nr,
                    // inside `out`.
                    unsafe { micro(mr, nr)(&slab, &ctx, s1 - s0, co0, out.as_mut_ptr()) };
                }
            }
        }
    }

    fn micro(mr: usize, nr: usize) -> Micro {
        macro_rules! pick {
            ($($m:literal),*) => {
                match (mr, nr) {
                    $(($m, 1) => block::<$m, 1>, ($m, 2) => block::<$m, 2>,
                      ($m, 3) => block::<$m, 3>, ($m, 4) => block::<$m, 4>,
                      ($m, 5) => block::<$m, 5>,)*
                    (1, _) => block::<1, 6>,
                    (2, _) => block::<2, 6>,
                    (3, _) => block::<3, 6>,
                    _ => block::<4, 6>,
                }
            };
        }
        pick!(1, 2, 3, 4)
    }

    /// One `M × N` block of the gradient over the slab's rows, added into `out` (row stride
    /// `ctx.ldg`).
    ///
    /// # Safety
    /// AVX-512F; the slab tables hold `rows · NR` entries; `out[i · ldg + j]` is writable for
    /// `i < M`, `j < N`; gy rows `co0..co0 + M` exist for every slab row.
    #[target_feature(enable = "avx512f")]
    unsafe fn block<const M: usize, const N: usize>(
        slab: &Slab<'_>,
        ctx: &Ctx<'_>,
        rows: usize,
        co0: usize,
        out: *mut f32,
    ) {
        let nv = ctx.nv;
        let mut acc = [[_mm512_setzero_ps(); N]; M];
        let gmask = &ctx.masks[ctx.masks.len() - nv..];
        let (gy, x) = (ctx.gy.as_ptr(), ctx.x.as_ptr());
        for r in 0..rows {
            let g0 = slab.gy_rows[r] + co0 * ctx.plane;
            let mut xp = [x; N];
            let mut mk = [gmask.as_ptr(); N];
            for j in 0..N {
                xp[j] = x.wrapping_offset(slab.x_offs[r * NR_STRIDE + j]);
                mk[j] = ctx.masks[slab.mask_rows[r * NR_STRIDE + j] * nv..].as_ptr();
            }
            for v in 0..nv {
                // SAFETY: the masks only enable lanes inside gy's row and inside x's rows
                // (see `rows`); masked-off lanes are not read.
                unsafe {
                    let gm = *gmask.get_unchecked(v);
                    let mut gv = [_mm512_setzero_ps(); M];
                    for (i, gvi) in gv.iter_mut().enumerate() {
                        *gvi = _mm512_maskz_loadu_ps(gm, gy.add(g0 + i * ctx.plane + v * 16));
                    }
                    for j in 0..N {
                        let xv = _mm512_maskz_loadu_ps(*mk[j].add(v), xp[j].wrapping_add(v * 16));
                        for i in 0..M {
                            acc[i][j] = _mm512_fmadd_ps(gv[i], xv, acc[i][j]);
                        }
                    }
                }
            }
        }
        for (i, row) in acc.iter().enumerate() {
            for (j, &a) in row.iter().enumerate() {
                // SAFETY: inside the block the caller owns.
                unsafe {
                    let o = out.add(i * ctx.ldg + j);
                    *o += _mm512_reduce_add_ps(a);
                }
            }
        }
    }

    /// Entries per slab row in the tables (always `NR`, whatever the block's width).
    const NR_STRIDE: usize = NR;
}

/// The AVX2 weight gradient. AVX2 has no cheap masked loads, so it reads zero-padded copies
/// instead: the input with its padding made real and rows wide enough for whole 8-pixel
/// vectors, and (when `wo` is not a multiple of 8) the output gradient with zeros past `wo`.
/// Then every load is a plain vector load, and lanes past an output row meet zero gradient.
/// Rows of up to 64 pixels are copied with one stride in both operands, so that the rows of a
/// slab form one run (the last vector of a run reads the gradient through a lane mask).
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{ConvGeometry, SLAB_BYTES};
    use rayon::prelude::*;
    use std::arch::x86_64::*;

    const MR: usize = 3;
    const NR: usize = 4;

    /// The padded operands of one call.
    #[derive(Default)]
    pub(super) struct Padded {
        /// `[b, c_in, hp, wp]`: the input at `(pad, pad)`, zeros around.
        x: Vec<f32>,
        hp: usize,
        wp: usize,
        /// `[b, c_out, ho, ldo]` with zeros past `wo`, or empty when `ldo == wo` (then the
        /// original output gradient is read).
        gy: Vec<f32>,
        ldo: usize,
        /// Vectors per output row.
        nv: usize,
        /// Rows run into one another (see [`Padded::new`]).
        flat: bool,
    }

    impl Padded {
        pub(super) fn new(g: &ConvGeometry, x: &[f32], gy: &[f32]) -> Self {
            let (ho, wo) = (g.ho, g.wo);
            let hp = g.h + 2 * g.padding;
            // Narrow rows (at most 8 vectors): the output gradient is copied with the padded
            // input's row stride, zeros past wo (wo + kw − 1 = w + 2·pad = wp); then the rows
            // of one image follow one another with the same stride in both operands, and a
            // slab of rows is one run of vectors (see `block_flat`) instead of a few vectors a
            // row, each row with its own loop set-up (Zen 2, two threads, with the reductions
            // of `add_sums`: 192 → 64 channels at 32² 120 → 139 GFLOP/s, 384 → 128 at 16²
            // 97 → 112).
            let flat = wo <= 64;
            let (nv, ldo, wp) = if flat {
                let wp = g.w + 2 * g.padding;
                (wo.div_ceil(8), wp, wp)
            } else {
                let nv = wo.div_ceil(8);
                // Vector v of tap column kx reads columns v·8 + kx .. v·8 + kx + 8.
                (nv, nv * 8, (g.w + 2 * g.padding).max(nv * 8 + g.kw - 1))
            };
            // A run's last vector may read up to 7 values past its end (those lanes meet a
            // zero gradient): slack after the last plane.
            let xp = crate::conv::pad::pad_planes(x, g, wp, if flat { 8 } else { 0 });
            let gyp = if ldo == wo {
                Vec::new()
            } else {
                let mut p = vec![0f32; g.b * g.c_out * ho * ldo];
                p.par_chunks_mut(ldo).zip(gy.par_chunks(wo)).for_each(|(d, s)| {
                    d[..wo].copy_from_slice(s);
                });
                p
            };
            Padded { x: xp, hp, wp, gy: gyp, ldo, nv, flat }
        }

        /// Output rows `r0..r1` added into `gw`, in slabs of rows and blocks of `MR` output
        /// channels × `NR` taps (`gy` is the original gradient, read when no copy was needed).
        pub(super) fn rows(
            &self,
            g: &ConvGeometry,
            gy: &[f32],
            r0: usize,
            r1: usize,
            gw: &mut [f32],
        ) {
            let (ho, _) = (g.ho, g.wo);
            let k = g.c_in * g.kh * g.kw;
            let gy = if self.gy.is_empty() { gy } else { &self.gy };
            let row_bytes = 4 * (g.c_out * self.ldo + g.c_in * self.wp);
            let slab_rows = (SLAB_BYTES / 2 / row_bytes.max(1)).clamp(1, 64);
            let plane = ho * self.ldo;
            // The padded input value that meets pixel 0 of output row r for tap p lies at
            // x_rows[r] + taps[p].
            let taps: Vec<usize> = (0..k)
                .map(|p| {
                    let (ci, ky, kx) = (p / (g.kh * g.kw), (p / g.kw) % g.kh, p % g.kw);
                    (ci * self.hp + ky) * self.wp + kx
                })
                .collect();
            let (mut gy_rows, mut x_rows) = (Vec::new(), Vec::new());
            let mut s0 = r0;
            while s0 < r1 {
                let mut s1 = (s0 + slab_rows).min(r1);
                if self.flat {
                    // A run stays inside one image, and the image's rows (those of this
                    // range) are cut into runs of equal length rather than full ones and a
                    // short rest (32 rows in slabs of 30: 30 + 2, then 16 + 16).
                    let end = r1.min((s0 / ho + 1) * ho);
                    let runs = (end - s0).div_ceil(slab_rows);
                    s1 = s0 + (end - s0).div_ceil(runs);
                }
                gy_rows.clear();
                gy_rows.extend((s0..s1).map(|r| ((r / ho) * g.c_out * ho + r % ho) * self.ldo));
                x_rows.clear();
                x_rows.extend((s0..s1).map(|r| ((r / ho) * g.c_in * self.hp + r % ho) * self.wp));
                for j0 in (0..k).step_by(NR) {
                    let nb = NR.min(k - j0);
                    for co0 in (0..g.c_out).step_by(MR) {
                        let m = MR.min(g.c_out - co0);
                        let out = &mut gw[co0 * k + j0..];
                        debug_assert!(out.len() > (m - 1) * k + nb - 1);
                        let blk = Block {
                            gy_rows: &gy_rows,
                            x_rows: &x_rows,
                            taps: &taps[j0..j0 + nb],
                            gy: gy[co0 * plane..].as_ptr(),
                            x: self.x.as_ptr(),
                            plane,
                            nv: self.nv,
                            ldg: k,
                        };
                        // Rows of the slab, or (flat mode) values of its one run.
                        let count = if self.flat { (s1 - s0) * self.ldo } else { s1 - s0 };
                        // SAFETY: AVX2 and FMA are present (the caller checked). Slab row r
                        // reads gy[co0 + i] row values gy_rows[r] + i·plane + 0..nv·8 for
                        // i < m: whole rows of the (padded) gradient, rows of width nv·8;
                        // and x_rows[r] + taps[j0 + j] + 0..nv·8 of the padded input, inside
                        // one of its rows (wp ≥ nv·8 + kw − 1 and y + ky < hp); it adds into
                        // gw[co0 + i, j0 + j] for i < m, j < nb, inside `out`.
                        // In flat mode the slab's rows are one image's, consecutive: run
                        // r of the block starts wp = ldo values after run r − 1 in both
                        // operands, and the run of (s1 − s0)·ldo values ends inside the
                        // (padded) gradient and, with the slack, the padded input.
                        unsafe { micro(m, nb, self.flat)(&blk, count, out.as_mut_ptr()) };
                    }
                }
                s0 = s1;
            }
        }
    }

    /// One block's operands.
    struct Block<'a> {
        gy_rows: &'a [usize],
        /// Per slab row: the offset of its input row for tap 0.
        x_rows: &'a [usize],
        /// The block's taps: offsets from `x_rows[r]`.
        taps: &'a [usize],
        /// `gy` from output channel `co0` on.
        gy: *const f32,
        x: *const f32,
        plane: usize,
        nv: usize,
        ldg: usize,
    }

    /// A block kernel: the block's operands, its slab rows ([`block`]) or run length
    /// ([`block_flat`]), and where its sums go.
    type Micro = unsafe fn(&Block<'_>, usize, *mut f32);

    /// The kernel for a block of `m ≤ 3` channels and `n ≤ 4` taps: [`block_flat`] over one
    /// run (flat mode) or [`block`] row by row.
    fn micro(m: usize, n: usize, flat: bool) -> Micro {
        fn pick<const M: usize, const N: usize>(flat: bool) -> Micro {
            if flat {
                block_flat::<M, N>
            } else {
                block::<M, N>
            }
        }
        macro_rules! table {
            ($($m:literal),*) => {
                match (m, n) {
                    $(($m, 1) => pick::<$m, 1>(flat), ($m, 2) => pick::<$m, 2>(flat),
                      ($m, 3) => pick::<$m, 3>(flat),)*
                    (1, _) => pick::<1, 4>(flat),
                    (2, _) => pick::<2, 4>(flat),
                    _ => pick::<3, 4>(flat),
                }
            };
        }
        table!(1, 2, 3)
    }

    /// Adds the lane sum of each accumulator to `out[i · ldg + j]`: a row of four at once
    /// (three horizontal adds and one 4-value add to the gradient, instead of four separate
    /// reductions and scalar updates: a block call over a short slab spent as long reducing
    /// as multiplying).
    ///
    /// # Safety
    /// AVX2; `out[i · ldg + j]` writable for `i < M`, `j < N`.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn add_sums<const M: usize, const N: usize>(
        acc: &[[__m256; N]; M],
        out: *mut f32,
        ldg: usize,
    ) {
        for (i, row) in acc.iter().enumerate() {
            // SAFETY (both branches): row i, columns 0..N of the caller's block.
            unsafe {
                let o = out.add(i * ldg);
                if N == 4 {
                    let h = _mm256_hadd_ps(
                        _mm256_hadd_ps(row[0], row[1]),
                        _mm256_hadd_ps(row[2], row[3]),
                    );
                    let s = _mm_add_ps(_mm256_castps256_ps128(h), _mm256_extractf128_ps::<1>(h));
                    _mm_storeu_ps(o, _mm_add_ps(_mm_loadu_ps(o), s));
                } else {
                    for (j, &a) in row.iter().enumerate() {
                        let s =
                            _mm_add_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps::<1>(a));
                        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
                        let s = _mm_add_ss(s, _mm_shuffle_ps::<1>(s, s));
                        *o.add(j) += _mm_cvtss_f32(s);
                    }
                }
            }
        }
    }

    /// [`block`] over one run of `len` values: the slab's first row and every row after it,
    /// contiguous in both operands (flat mode). The last, partial vector reads the gradient
    /// through a lane mask (what lies past the run belongs to other rows) and the input
    /// unmasked (the lanes meet zeros).
    ///
    /// # Safety
    /// AVX2 and FMA; `gy_rows[0] + i·plane + 0..len` (for `i < M`) inside the gradient and
    /// `x_rows[0] + taps[j] + 0..round_up(len, 8)` inside the padded input.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn block_flat<const M: usize, const N: usize>(b: &Block<'_>, len: usize, out: *mut f32) {
        let mut acc = [[_mm256_setzero_ps(); N]; M];
        // SAFETY (whole body): forwarded from the caller.
        unsafe {
            let g0 = b.gy.add(b.gy_rows[0]);
            let x0 = b.x.add(b.x_rows[0]);
            let xr: [*const f32; N] = std::array::from_fn(|j| x0.add(b.taps[j]));
            let full = len / 8 * 8;
            let mut step = |v: usize, gv: [__m256; M]| {
                for j in 0..N {
                    let xv = _mm256_loadu_ps(xr[j].add(v));
                    for i in 0..M {
                        acc[i][j] = _mm256_fmadd_ps(gv[i], xv, acc[i][j]);
                    }
                }
            };
            let mut v = 0;
            while v < full {
                step(v, std::array::from_fn(|i| _mm256_loadu_ps(g0.add(i * b.plane + v))));
                v += 8;
            }
            if full < len {
                let live = _mm256_cmpgt_epi32(
                    _mm256_set1_epi32((len - full) as i32),
                    _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
                );
                step(
                    full,
                    std::array::from_fn(|i| _mm256_maskload_ps(g0.add(i * b.plane + full), live)),
                );
            }
            add_sums(&acc, out, b.ldg);
        }
    }

    /// An `M × N` block of the gradient (`M ≤ 3` channels, `N ≤ 4` taps: 12 accumulators, 3
    /// gradient vectors and an input vector fill the 16 registers) over `rows` slab rows,
    /// added into `out` (row stride `ldg`).
    ///
    /// # Safety
    /// AVX2 and FMA; the reads described in `Padded::rows` are in bounds.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn block<const M: usize, const N: usize>(b: &Block<'_>, rows: usize, out: *mut f32) {
        let mut acc = [[_mm256_setzero_ps(); N]; M];
        // SAFETY (whole body): forwarded from the caller.
        unsafe {
            for r in 0..rows {
                let g0 = b.gy.add(b.gy_rows[r]);
                let x0 = b.x.add(b.x_rows[r]);
                let xr: [*const f32; N] = std::array::from_fn(|j| x0.add(b.taps[j]));
                for v in 0..b.nv {
                    let gv: [__m256; M] =
                        std::array::from_fn(|i| _mm256_loadu_ps(g0.add(i * b.plane + v * 8)));
                    for j in 0..N {
                        let xv = _mm256_loadu_ps(xr[j].add(v * 8));
                        for i in 0..M {
                            acc[i][j] = _mm256_fmadd_ps(gv[i], xv, acc[i][j]);
                        }
                    }
                }
            }
            add_sums(&acc, out, b.ldg);
        }
    }
}
