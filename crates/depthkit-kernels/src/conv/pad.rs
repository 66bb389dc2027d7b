//! Zero-padded copies of input planes: the direct kernel's input for narrow rows, the
//! weight gradient's on AVX2, and the source of the implicit GEMM's packed panels at strides 1
//! and 2.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::geometry::ConvGeometry;
use crate::cpu::{self, Isa};

/// The input planes of `g` zero-padded by `g.padding` on every side into rows of `wp ≥ w + 2·pad`
/// values (`[b, c_in, h + 2·pad, wp]`, the input at `(pad, pad)`), plus `slack` zeros at the end.
pub(crate) fn pad_planes(x: &[f32], g: &ConvGeometry, wp: usize, slack: usize) -> Vec<f32> {
    zero_pad(x, g.b * g.c_in, g.h, g.w, g.padding, wp, slack)
}

/// `planes` planes of `h × w` values (`x`) zero-padded by `pad` on every side into planes of
/// `h + 2·pad` rows of `wp ≥ w + 2·pad` values (the input at `(pad, pad)`), plus `slack` zeros
/// at the end. The buffer is never zero-filled first: zeros go only in the borders.
///
/// # Panics
/// If `x` does not hold `planes · h · w` values or `wp < w + 2·pad`.
pub fn zero_pad(
    x: &[f32],
    planes: usize,
    h: usize,
    w: usize,
    pad: usize,
    wp: usize,
    slack: usize,
) -> Vec<f32> {
    assert!(
        x.len() == planes * h * w && wp >= w + 2 * pad,
        "zero_pad: {} values for {planes} planes of {h}×{w}, rows of {wp} for padding {pad}",
        x.len()
    );
    let hp = h + 2 * pad;
    let n = planes * hp * wp;
    let mut xp: Vec<f32> = Vec::with_capacity(n + slack);
    let spare = &mut xp.spare_capacity_mut()[..n + slack];
    let (dst, tail) = spare.split_at_mut(n);
    tail.iter_mut().for_each(|v| _ = v.write(0.0));
    if h * w == 0 {
        dst.iter_mut().for_each(|v| _ = v.write(0.0));
    } else if n > 0 {
        #[cfg(target_arch = "x86_64")]
        let avx2 = cpu::isa() != Isa::Portable && cpu::supported(Isa::Avx2Fma);
        #[cfg(not(target_arch = "x86_64"))]
        let avx2 = false;
        dst.par_chunks_mut(hp * wp).zip(x.par_chunks(h * w)).for_each(|(dst, plane)| {
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: AVX2 is present (checked above); `dst` holds hp·wp values and
                // `plane` h·w, the sizes `pad_plane_avx2` asks for (wp ≥ w + 2·pad).
                unsafe { x86::pad_plane_avx2(dst, plane, h, w, pad, wp) };
                return;
            }
            let _ = avx2;
            pad_plane(dst, plane, w, pad, wp);
        });
    }
    // SAFETY: every one of the n + slack values was written above: the tail zeroed, and each
    // of the `planes` padded planes (one per input plane, asserted) written in full by
    // `pad_plane` or `pad_plane_avx2` (or zeroed whole for empty inputs); n + slack is the
    // capacity asked for.
    unsafe { xp.set_len(n + slack) };
    xp
}

/// One padded plane in row order: `pad` rows and `pad` values of zeros, then each input row
/// followed by the `wp − w` zeros between it and the next (the right margin of its row and
/// the left margin of the next), then the bottom margin.
fn pad_plane(dst: &mut [MaybeUninit<f32>], plane: &[f32], w: usize, pad: usize, wp: usize) {
    let zero = |d: &mut [MaybeUninit<f32>]| d.iter_mut().for_each(|v| _ = v.write(0.0));
    let mut at = pad * wp + pad;
    zero(&mut dst[..at]);
    for row in plane.chunks_exact(w) {
        dst[at..at + w].iter_mut().zip(row).for_each(|(d, v)| _ = d.write(*v));
        at += w;
        let gap = (wp - w).min(dst.len() - at);
        zero(&mut dst[at..at + gap]);
        at += gap;
    }
    zero(&mut dst[at..]);
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;
    use std::mem::MaybeUninit;

    /// [`super::pad_plane`] with 8-value stores and no library calls (a `memset` and a
    /// `memcpy` per row cost more than the row itself for the 16–64-pixel rows of a U-Net):
    /// each row is copied by whole vectors, its last vector overlapping the one before (no
    /// read past the row), and the gap after it zeroed by whole vectors that may run into the
    /// next row, which is written afterwards; the last gap and the bottom margin are written
    /// exactly, so nothing outside `dst` is touched.
    ///
    /// # Safety
    /// AVX2; `dst` holds `(h + 2·pad) · wp` values, `plane` `h · w` (`h, w ≥ 1`), and
    /// `wp ≥ w + 2·pad`.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn pad_plane_avx2(
        dst: &mut [MaybeUninit<f32>],
        plane: &[f32],
        h: usize,
        w: usize,
        pad: usize,
        wp: usize,
    ) {
        debug_assert!(dst.len() == (h + 2 * pad) * wp && plane.len() == h * w && wp >= w + 2 * pad);
        let d = dst.as_mut_ptr().cast::<f32>();
        let zeros = _mm256_setzero_ps();
        // Zeros over [from, to), by vectors that may pass `to` by up to 7 values when
        // `overrun` (the caller writes what lies there afterwards), exactly otherwise.
        let fill = |from: usize, to: usize, overrun: bool| {
            let mut i = from;
            while i + 8 <= to || (overrun && i < to) {
                // SAFETY: i + 8 ≤ to ≤ dst.len(), or (overrun) i < to and the vector ends
                // inside the next row, which lies inside `dst` (checked by the callers).
                unsafe { _mm256_storeu_ps(d.add(i), zeros) };
                i += 8;
            }
            while i < to {
                // SAFETY: i < to ≤ dst.len().
                unsafe { d.add(i).write(0.0) };
                i += 1;
            }
        };
        let mut at = pad * wp + pad;
        // The next row starts at `at` and holds w ≥ 1 values: an overrun of ≤ 7 values past
        // `at` stays inside dst only if w ≥ 8 (then the row's copy overwrites it).
        fill(0, at, w >= 8);
        for (y, row) in plane.chunks_exact(w).enumerate() {
            let s = row.as_ptr();
            // SAFETY: row y of the input (w values) to dst[at..at + w], inside dst; the loads
            // read row[j..j + 8] with j + 8 ≤ w.
            unsafe {
                if w >= 8 {
                    let mut j = 0;
                    while j + 8 <= w {
                        _mm256_storeu_ps(d.add(at + j), _mm256_loadu_ps(s.add(j)));
                        j += 8;
                    }
                    if j < w {
                        _mm256_storeu_ps(d.add(at + w - 8), _mm256_loadu_ps(s.add(w - 8)));
                    }
                } else {
                    for j in 0..w {
                        d.add(at + j).write(*s.add(j));
                    }
                }
            }
            at += w;
            let last = y + 1 == h;
            let gap_end = if last { dst.len() } else { at + wp - w };
            fill(at, gap_end, !last && w >= 8);
            at = gap_end;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The padded copy (vector path where the CPU has AVX2, and the plain one) against a
    /// straightforward build, on rows shorter than, equal to and longer than a vector, with
    /// wide and narrow margins.
    #[test]
    fn zero_pad_matches_a_plain_copy() {
        for (planes, h, w, pad, extra, slack) in [
            (3, 1, 1, 1, 0, 0),
            (2, 4, 5, 1, 0, 3),
            (2, 3, 8, 1, 0, 0),
            (3, 5, 9, 2, 3, 16),
            (1, 6, 17, 3, 0, 1),
            (2, 2, 33, 1, 7, 0),
            (1, 3, 16, 0, 2, 0),
            (2, 2, 12, 0, 0, 0),
        ] {
            let x: Vec<f32> = (0..planes * h * w).map(|i| i as f32 + 1.0).collect();
            let wp = w + 2 * pad + extra;
            let hp = h + 2 * pad;
            let mut want = vec![0f32; planes * hp * wp + slack];
            for p in 0..planes {
                for y in 0..h {
                    for c in 0..w {
                        want[(p * hp + y + pad) * wp + c + pad] = x[(p * h + y) * w + c];
                    }
                }
            }
            assert_eq!(
                zero_pad(&x, planes, h, w, pad, wp, slack),
                want,
                "{planes} {h}×{w} {pad} {wp}"
            );
            let mut plain = vec![MaybeUninit::new(f32::NAN); hp * wp];
            pad_plane(&mut plain, &x[..h * w], w, pad, wp);
            // SAFETY: every value was initialised (NaN, then overwritten).
            let plain: Vec<f32> = plain.iter().map(|v| unsafe { v.assume_init() }).collect();
            assert_eq!(plain[..], want[..hp * wp], "plain {planes} {h}×{w} {pad} {wp}");
        }
    }
}
