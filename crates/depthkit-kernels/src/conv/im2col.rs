//! The im2col matrix of a stride-1 or stride-2 convolution and its transpose, packed for the
//! GEMM straight from a zero-padded input: the right-hand operands of the implicit-GEMM
//! forward and of the weight gradient `g · colᵀ` where the direct kernels do not serve
//! (narrow layers with rows of a few pixels and hundreds of channels, the strided layers,
//! weights too large for the direct kernel).
//!
//! Row `p` of `colᵀ` is one output pixel `(image, oy, ox)`, column `j` one tap `(ci, ky, kx)`;
//! the value is the padded input at `(image, ci, oy·s + ky, ox·s + kx)` ([`PaddedCol`] is the
//! matrix itself, for the forward). A panel holds 16 (AVX2)
//! or 32 (AVX-512) taps of a run of pixels: for eight pixels of one output row and one tap
//! the eight values are consecutive in the input, so each group of eight pixels is one
//! vector load per tap and one 8 × 8 transpose in registers per eight taps, instead of one bounds-checked,
//! masked gather per value (which made packing cost as much as the product on 8 × 8 maps).

#[cfg(target_arch = "x86_64")]
use crate::cpu::{self, Isa};
use crate::mat::{KernelError, PackB};

/// `colᵀ` of output rows `oy0..oy1` of `images` zero-padded images `[images, c_in, hp, wp]`,
/// for a `kh × kw` kernel at stride 1 with `wo` output columns.
#[derive(Debug, Clone, Copy)]
pub struct PaddedColT<'a> {
    xp: &'a [f32],
    images: usize,
    c_in: usize,
    hp: usize,
    wp: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    oy0: usize,
    oy1: usize,
    wo: usize,
}

impl<'a> PaddedColT<'a> {
    /// The operand over `xp`, the padded images (input at any offset inside each plane), for
    /// a convolution of stride 1 or 2: output `(oy, ox)`, tap `(ky, kx)` reads padded
    /// `(oy·stride + ky, ox·stride + kx)`.
    ///
    /// # Errors
    /// If `xp` holds fewer than `images · c_in · hp · wp` values, the stride is not 1 or 2,
    /// or the windows of output rows `oy0..oy1` and columns `0..wo` do not fit in an
    /// `hp × wp` plane.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        xp: &'a [f32],
        images: usize,
        c_in: usize,
        (hp, wp): (usize, usize),
        (kh, kw): (usize, usize),
        stride: usize,
        (oy0, oy1): (usize, usize),
        wo: usize,
    ) -> Result<Self, KernelError> {
        let fits = oy0 <= oy1
            && kh > 0
            && kw > 0
            && (stride == 1 || stride == 2)
            && (oy1 == oy0 || (oy1 - 1) * stride + kh <= hp)
            && (wo == 0 || (wo - 1) * stride + kw <= wp)
            && images.checked_mul(c_in * hp * wp).is_some_and(|n| n <= xp.len());
        if !fits {
            return Err(KernelError::shape(
                "PaddedColT",
                format!(
                    "{images} images of {c_in}×{hp}×{wp} that a {kh}×{kw} kernel at stride \
                     {stride} covers for output rows {oy0}..{oy1} of {wo} columns"
                ),
                format!("{} values", xp.len()),
            ));
        }
        Ok(PaddedColT { xp, images, c_in, hp, wp, kh, kw, stride, oy0, oy1, wo })
    }

    /// The im2col matrix itself over the same padded images ([`PaddedCol`]).
    pub fn im2col(self) -> PaddedCol<'a> {
        PaddedCol(self)
    }

    /// Offset of output pixel `p` (row of `colᵀ`) for tap 0.
    fn base(&self, p: usize) -> usize {
        let m = (self.oy1 - self.oy0) * self.wo;
        let (img, rem) = (p / m, p % m);
        let (oy, ox) = (self.oy0 + rem / self.wo, rem % self.wo);
        ((img * self.c_in) * self.hp + oy * self.stride) * self.wp + ox * self.stride
    }
}

impl PackB for PaddedColT<'_> {
    fn rows(&self) -> usize {
        self.images * (self.oy1 - self.oy0) * self.wo
    }

    fn cols(&self) -> usize {
        self.c_in * self.kh * self.kw
    }

    fn pack_panel(&self, p0: usize, kc: usize, j0: usize, live: usize, nr: usize, dst: &mut [f32]) {
        // Tap offsets, relative to a pixel's base: (ci·hp + ky)·wp + kx.
        let taps = self.kh * self.kw;
        let mut offs = [0usize; 64];
        for (j, o) in offs[..live].iter_mut().enumerate() {
            let (ci, t) = ((j0 + j) / taps, (j0 + j) % taps);
            *o = (ci * self.hp + t / self.kw) * self.wp + t % self.kw;
        }
        let mut p = 0;
        #[cfg(target_arch = "x86_64")]
        {
            let wide = (nr == 16 || nr == 32) && live == nr;
            if wide && cpu::isa() != Isa::Portable && cpu::supported(Isa::Avx2Fma) {
                while p + 8 <= kc {
                    let base = self.base(p0 + p);
                    // Eight pixels of one output row: their values for a tap are consecutive.
                    if (p0 + p) % self.wo + 8 > self.wo {
                        self.pack_pixel(base, &offs[..live], &mut dst[p * nr..(p + 1) * nr]);
                        p += 1;
                        continue;
                    }
                    let rows = &mut dst[p * nr..(p + 8) * nr];
                    if self.stride == 1 {
                        // SAFETY: AVX2 is present (checked above); pixels p0 + p .. + 8 are in one
                        // output row, so base + offs[j] + 0..8 are the padded values of eight
                        // consecutive output columns < wo for a tap inside the kernel: inside
                        // `xp` (checked by `new`); `rows` holds 8 rows of `nr` values, `live ==
                        // nr` taps in `offs`.
                        unsafe { x86::pack8::<1>(self.xp, base, &offs[..nr], rows) };
                    } else if base + offs[nr - 1] + 16 <= self.xp.len() {
                        // SAFETY: as above at stride 2: the eight values are base + offs[j] + 2i,
                        // read as the even lanes of the 16 values from base + offs[j], all inside
                        // `xp` (the last tap's offset is the largest; checked just above).
                        unsafe { x86::pack8::<2>(self.xp, base, &offs[..nr], rows) };
                    } else {
                        for (i, row) in rows.chunks_exact_mut(nr).enumerate() {
                            self.pack_pixel(base + 2 * i, &offs[..nr], row);
                        }
                    }
                    p += 8;
                }
            }
        }
        while p < kc {
            let base = self.base(p0 + p);
            self.pack_pixel(base, &offs[..live], &mut dst[p * nr..(p + 1) * nr]);
            p += 1;
        }
    }
}

impl PaddedColT<'_> {
    /// One row of a panel: the pixel at `base`, the taps at `offs`, zeros after them.
    fn pack_pixel(&self, base: usize, offs: &[usize], out: &mut [f32]) {
        let (live, rest) = out.split_at_mut(offs.len());
        for (o, &d) in live.iter_mut().zip(offs) {
            *o = self.xp[base + d];
        }
        rest.fill(0.0);
    }
}

/// The im2col matrix itself (row `p` a tap `(ci, ky, kx)`, column `j` an output pixel) of
/// the same padded images: the right-hand operand of a convolution's forward (and of its
/// input gradient, a convolution too) as an implicit GEMM. A panel row is one tap for a
/// run of pixels; the pixels of one output row read consecutive values, so each row is a few
/// short copies, with the tap offsets advanced step by step (no division per tap). Made by
/// [`PaddedColT::im2col`].
#[derive(Debug, Clone, Copy)]
pub struct PaddedCol<'a>(PaddedColT<'a>);

/// `dst = src[..dst.len()]`, the usual short lengths as fixed-size moves (a `memcpy` call
/// costs more than copying 4, 8 or 16 values).
///
/// # Panics
/// If `src` is shorter than `dst`.
#[inline(always)]
pub fn copy_short(dst: &mut [f32], src: &[f32]) {
    match dst.len() {
        16 => {
            let d: &mut [f32; 16] = dst.try_into().expect("16 values");
            *d = src[..16].try_into().expect("16 values");
        }
        8 => {
            let d: &mut [f32; 8] = dst.try_into().expect("8 values");
            *d = src[..8].try_into().expect("8 values");
        }
        4 => {
            let d: &mut [f32; 4] = dst.try_into().expect("4 values");
            *d = src[..4].try_into().expect("4 values");
        }
        n => dst.copy_from_slice(&src[..n]),
    }
}

impl PackB for PaddedCol<'_> {
    fn rows(&self) -> usize {
        self.0.cols()
    }

    fn cols(&self) -> usize {
        self.0.rows()
    }

    fn pack_panel(&self, p0: usize, kc: usize, j0: usize, live: usize, nr: usize, dst: &mut [f32]) {
        let c = &self.0;
        // The panel's pixels as runs along output rows: (base, length, first column).
        let mut runs = [(0usize, 0usize, 0usize); 64];
        let (mut count, mut j) = (0, 0);
        while j < live {
            let len = (c.wo - (j0 + j) % c.wo).min(live - j);
            runs[count] = (c.base(j0 + j), len, j);
            count += 1;
            j += len;
        }
        let runs = &runs[..count];
        let taps = c.kh * c.kw;
        let (mut ci, mut ky, mut kx) = (p0 / taps, p0 % taps / c.kw, p0 % c.kw);
        #[cfg(target_arch = "x86_64")]
        let avx2 = cpu::isa() != Isa::Portable && cpu::supported(Isa::Avx2Fma);
        for row in dst.chunks_exact_mut(nr).take(kc) {
            let off = (ci * c.hp + ky) * c.wp + kx;
            if c.stride == 1 {
                for &(base, len, at) in runs {
                    copy_short(&mut row[at..at + len], &c.xp[base + off..]);
                }
            } else {
                for &(base, len, at) in runs {
                    let from = base + off;
                    #[cfg(target_arch = "x86_64")]
                    if avx2 && len.is_multiple_of(8) && from + 2 * len <= c.xp.len() {
                        // SAFETY: AVX2 is present (checked once above); the 2·len values from
                        // `from` are inside `xp` (checked just above) and `row[at..at + len]`
                        // is the run's place in the panel row.
                        unsafe {
                            x86::copy_s2(&c.xp[from..from + 2 * len], &mut row[at..at + len])
                        };
                        continue;
                    }
                    let src = &c.xp[from..from + 2 * (len - 1) + 1];
                    for (d, s) in row[at..at + len].iter_mut().zip(src.iter().step_by(2)) {
                        *d = *s;
                    }
                }
            }
            row[live..].fill(0.0);
            kx += 1;
            if kx == c.kw {
                kx = 0;
                ky += 1;
                if ky == c.kh {
                    ky = 0;
                    ci += 1;
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use crate::pool::x86::evens;
    use std::arch::x86_64::*;

    /// `r[i]` lane `l` to `o[l]` lane `i` (an 8 × 8 transpose).
    #[target_feature(enable = "avx2")]
    fn transpose8(r: [__m256; 8]) -> [__m256; 8] {
        let t0 = _mm256_unpacklo_ps(r[0], r[1]);
        let t1 = _mm256_unpackhi_ps(r[0], r[1]);
        let t2 = _mm256_unpacklo_ps(r[2], r[3]);
        let t3 = _mm256_unpackhi_ps(r[2], r[3]);
        let t4 = _mm256_unpacklo_ps(r[4], r[5]);
        let t5 = _mm256_unpackhi_ps(r[4], r[5]);
        let t6 = _mm256_unpacklo_ps(r[6], r[7]);
        let t7 = _mm256_unpackhi_ps(r[6], r[7]);
        let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
        let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
        let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
        let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
        let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
        let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
        let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
        let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
        [
            _mm256_permute2f128_ps::<0x20>(u0, u4),
            _mm256_permute2f128_ps::<0x20>(u1, u5),
            _mm256_permute2f128_ps::<0x20>(u2, u6),
            _mm256_permute2f128_ps::<0x20>(u3, u7),
            _mm256_permute2f128_ps::<0x31>(u0, u4),
            _mm256_permute2f128_ps::<0x31>(u1, u5),
            _mm256_permute2f128_ps::<0x31>(u2, u6),
            _mm256_permute2f128_ps::<0x31>(u3, u7),
        ]
    }

    /// `dst[i] = src[2i]` for `dst.len()` a multiple of 8 (`src` twice as long).
    ///
    /// # Safety
    /// AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn copy_s2(src: &[f32], dst: &mut [f32]) {
        debug_assert!(dst.len().is_multiple_of(8) && src.len() >= 2 * dst.len());
        for (i, d) in dst.chunks_exact_mut(8).enumerate() {
            // SAFETY: src[16i..16i + 16] and d[..8] are inside the slices (see the assertion).
            unsafe {
                let at = src.as_ptr().add(16 * i);
                let v = evens(_mm256_loadu_ps(at), _mm256_loadu_ps(at.add(8)));
                _mm256_storeu_ps(d.as_mut_ptr(), v);
            }
        }
    }

    /// Eight panel rows of `n = offs.len()` taps (16 or 32): `dst[i·n + j] = xp[base +
    /// offs[j] + S·i]` (stride `S` of 1 or 2: at 2, the even lanes of the 16 values from
    /// `base + offs[j]`).
    ///
    /// # Safety
    /// AVX2; `xp[base + offs[j] .. base + offs[j] + 8·S]` inside `xp` for `j < n`; `dst`
    /// holds `8·n` values.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn pack8<const S: usize>(
        xp: &[f32],
        base: usize,
        offs: &[usize],
        dst: &mut [f32],
    ) {
        let n = offs.len();
        debug_assert!(n.is_multiple_of(8) && dst.len() == 8 * n && (S == 1 || S == 2));
        let (s, d) = (xp.as_ptr(), dst.as_mut_ptr());
        for group in 0..n / 8 {
            // SAFETY: as the contract says, for taps 8·group .. 8·group + 8.
            unsafe {
                let r: [__m256; 8] = std::array::from_fn(|j| {
                    let at = s.add(base + offs[8 * group + j]);
                    if S == 1 {
                        _mm256_loadu_ps(at)
                    } else {
                        evens(_mm256_loadu_ps(at), _mm256_loadu_ps(at.add(8)))
                    }
                });
                for (i, v) in transpose8(r).into_iter().enumerate() {
                    _mm256_storeu_ps(d.add(i * n + 8 * group), v);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    type Case = (usize, usize, usize, usize, usize, usize, usize, usize);

    /// (images, c_in, h, w, kernel, stride, first and last output rows + 1): stride 1 and 2,
    /// rows of 4, 8, 12 pixels and more, a band of rows, 1×1 and 7×7.
    #[rustfmt::skip]
    const CASES: [Case; 8] = [
        (2, 3, 8, 8, 3, 1, 0, 8), (3, 5, 4, 4, 3, 1, 0, 4), (2, 4, 6, 12, 3, 1, 2, 5),
        (1, 2, 9, 11, 1, 1, 0, 9), (2, 3, 16, 16, 3, 2, 0, 8), (1, 2, 32, 34, 7, 2, 3, 16),
        (2, 4, 8, 8, 1, 2, 0, 4), (1, 3, 9, 19, 3, 2, 1, 5),
    ];

    /// The written-out `colᵀ` entry `(pixel, tap)` of a case's padded images.
    type Entry = Box<dyn Fn(&[f32], usize, usize) -> f32>;

    /// A case's padded images, written-out entries and padded sizes (`hp, wp, wo, k`).
    fn case(c: Case) -> (Vec<f32>, Entry, [usize; 4]) {
        let (images, c_in, h, w, k, s, oy0, oy1) = c;
        let pad = k / 2;
        let (hp, wp) = (h + 2 * pad, w + 2 * pad);
        let wo = (wp - k) / s + 1;
        let xp: Vec<f32> = (0..images * c_in * hp * wp).map(|i| i as f32 * 0.5 + 1.0).collect();
        let m = (oy1 - oy0) * wo;
        let at = move |xp: &[f32], p: usize, j: usize| {
            let (img, rem) = (p / m, p % m);
            let (oy, ox) = (oy0 + rem / wo, rem % wo);
            let (ci, t) = (j / (k * k), j % (k * k));
            xp[((img * c_in + ci) * hp + oy * s + t / k) * wp + ox * s + t % k]
        };
        (xp, Box::new(at), [hp, wp, wo, k])
    }

    fn operand(xp: &[f32], c: Case, [hp, wp, wo, k]: [usize; 4]) -> PaddedColT<'_> {
        let (images, c_in, _, _, _, s, oy0, oy1) = c;
        PaddedColT::new(xp, images, c_in, (hp, wp), (k, k), s, (oy0, oy1), wo).unwrap()
    }

    /// Packs panels of `op` (16 and 32 wide; each start `(p0, kc)`; columns from 0 in steps of
    /// the width, then from `extra`) and compares every value with `want(row, column)`, zeros
    /// past the live columns.
    fn check(op: &impl PackB, extra: usize, want: impl Fn(usize, usize) -> f32, what: Case) {
        let (k, n) = (op.rows(), op.cols());
        let q = 4.min(k - 1);
        for nr in [16, 32] {
            for (p0, kc) in [(0, k), (q, k - q), (1, 9.min(k - 1))] {
                for j0 in (0..n).step_by(nr).chain([extra.min(n - 1)]) {
                    let live = nr.min(n - j0);
                    let mut dst = vec![f32::NAN; kc * nr];
                    op.pack_panel(p0, kc, j0, live, nr, &mut dst);
                    for p in 0..kc {
                        for j in 0..nr {
                            let w = if j < live { want(p0 + p, j0 + j) } else { 0.0 };
                            assert_eq!(dst[p * nr + j], w, "{what:?} p {p} j {j}");
                        }
                    }
                }
            }
        }
    }

    /// Every panel (AVX2 groups of eight, single pixels, partial panels) against the matrix
    /// written out value by value.
    #[test]
    fn panels_match_the_written_out_matrix() {
        for c in CASES {
            let (xp, at, dims) = case(c);
            check(&operand(&xp, c, dims), 0, |p, j| at(&xp, p, j), c);
        }
        assert!(PaddedColT::new(&[0.0; 10], 1, 1, (3, 3), (3, 3), 1, (0, 2), 1).is_err());
        assert!(PaddedColT::new(&[0.0; 90], 1, 1, (9, 9), (3, 3), 3, (0, 2), 2).is_err());
    }

    /// [`PaddedCol`]'s panels against the written-out im2col matrix (the transpose of the one
    /// above), with panels that start inside a row of pixels and inside a channel's taps.
    #[test]
    fn im2col_panels_match_the_written_out_matrix() {
        for c in CASES {
            let (xp, at, dims) = case(c);
            check(&operand(&xp, c, dims).im2col(), 3, |t, p| at(&xp, p, t), c);
        }
    }
}
