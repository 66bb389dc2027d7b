//! Max-pooling with a 3 × 3 window, stride 2 and padding 1 (ResNet's stem), one output row at
//! a time, with the winner of every window.
//!
//! The rule is PyTorch's CPU kernel's: the window is scanned in row-major order and a value
//! replaces the running maximum when it is greater or NaN (`val > max || isnan(val)`); so on
//! ties the first maximum wins, and the last NaN of a window wins over everything. Padding
//! never wins (a window only holds real inputs). The winner's index is what the backward pass
//! sends the gradient to.
//!
//! On AVX2 the interior outputs of a row go eight at a time: output `ox` reads input columns
//! `2ox − 1, 2ox, 2ox + 1` of each window row, so each of the nine window positions is the even
//! or the odd lanes of two consecutive vectors, and the running maximum and its index are
//! updated lane by lane with blends, in the same row-major order. The first and last outputs
//! of a row (whose windows touch the padding), rows of fewer than eight interior outputs, and
//! everything on other CPUs go through the scalar scan.

#[cfg(target_arch = "x86_64")]
use crate::cpu::{self, Isa};

/// Input rows (or columns) `lo..hi` that output row (or column) `o` of an `n`-long dimension
/// sees.
fn window(o: usize, n: usize) -> (usize, usize) {
    let start = 2 * o as isize - 1;
    (start.max(0) as usize, ((start + 3) as usize).min(n))
}

/// Output size of one dimension (`n ≥ 1`).
pub fn out_len(n: usize) -> usize {
    (n + 2 - 3) / 2 + 1
}

/// Output row `oy` of the pool over one `h × w` plane: the maximum of each window into `val`
/// and the index (within the plane) of its winner into `win` (`wo = (w − 1) / 2 + 1` values
/// each).
///
/// # Panics
/// If `plane` does not hold `h · w` values (`h, w ≥ 1`), `oy` is not an output row, or `val`
/// and `win` do not hold `wo` values.
pub fn max_pool_3x3_s2_row(
    plane: &[f32],
    h: usize,
    w: usize,
    oy: usize,
    val: &mut [f32],
    win: &mut [u32],
) {
    let wo = out_len(w);
    assert!(
        h >= 1 && w >= 1 && plane.len() == h * w && oy < out_len(h),
        "max_pool_3x3_s2_row: {} values for a {h}×{w} plane, output row {oy}",
        plane.len()
    );
    assert!(val.len() == wo && win.len() == wo, "max_pool_3x3_s2_row: {wo} outputs a row");
    let rows = window(oy, h);
    // The outputs written by the vector path: 1..=last, which see three real columns
    // (2ox + 1 < w).
    #[cfg(target_arch = "x86_64")]
    let done = {
        let last = (w.max(2) - 2) / 2;
        if last >= 8 && cpu::isa() != Isa::Portable && cpu::supported(Isa::Avx2Fma) {
            // SAFETY: AVX2 is present (checked above); 1 ≤ first output, last ≤ (w − 2) / 2
            // and `val`/`win` hold wo > last values (see `x86::interior`).
            unsafe { x86::interior(plane, w, rows, last, val, win) };
            1..last + 1
        } else {
            0..0
        }
    };
    #[cfg(not(target_arch = "x86_64"))]
    let done = 0..0;
    for ox in (0..wo).filter(|ox| !done.contains(ox)) {
        let (v, i) = scan(plane, w, rows, window(ox, w));
        val[ox] = v;
        win[ox] = i as u32;
    }
}

/// The window `rows × cols`, scanned one value at a time: (maximum, index of the winner).
fn scan(
    plane: &[f32],
    w: usize,
    (y0, y1): (usize, usize),
    (x0, x1): (usize, usize),
) -> (f32, usize) {
    let mut best = y0 * w + x0;
    let mut max = plane[best];
    for y in y0..y1 {
        for x in x0..x1 {
            let v = plane[y * w + x];
            if v > max || v.is_nan() {
                best = y * w + x;
                max = v;
            }
        }
    }
    (max, best)
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86 {
    use std::arch::x86_64::*;

    /// Even lanes of `a` then of `b`: `a0 a2 a4 a6 b0 b2 b4 b6` (also the stride-2 packing's,
    /// in `im2col`).
    #[target_feature(enable = "avx2")]
    pub(crate) fn evens(a: __m256, b: __m256) -> __m256 {
        let s = _mm256_shuffle_ps::<0b10_00_10_00>(a, b); // a0 a2 b0 b2 | a4 a6 b4 b6
        _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(s)))
    }

    /// Odd lanes of `a` then of `b`.
    #[target_feature(enable = "avx2")]
    fn odds(a: __m256, b: __m256) -> __m256 {
        let s = _mm256_shuffle_ps::<0b11_01_11_01>(a, b);
        _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(s)))
    }

    /// Outputs `1..=last` of one output row whose window rows are `y0..y1`, eight at a time
    /// (the last eight overlapping the group before when `last` is not `8k`: outputs computed
    /// twice get the same values).
    ///
    /// # Safety
    /// AVX2; `8 ≤ last ≤ (w − 2) / 2`; `plane` holds rows `y0..y1` of `w` values; `val` and
    /// `win` hold more than `last` values. The group from output `ox0` reads columns
    /// `2·ox0 − 1 ..= 2·ox0 + 15` of each row, and `ox0 + 7 ≤ last` keeps those below `w`.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn interior(
        plane: &[f32],
        w: usize,
        (y0, y1): (usize, usize),
        last: usize,
        val: &mut [f32],
        win: &mut [u32],
    ) {
        let p = plane.as_ptr();
        // Lane l of a group is output ox0 + l: column offsets 2l.
        let lanes = _mm256_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14);
        let starts = (1..=last - 7).step_by(8).chain((!last.is_multiple_of(8)).then_some(last - 7));
        for ox0 in starts {
            let base = 2 * ox0 - 1; // the first column of output ox0's window
            let mut max = _mm256_setzero_ps();
            let mut at = _mm256_setzero_si256();
            for y in y0..y1 {
                let row = y * w + base;
                // SAFETY: columns base ..= base + 16 = 2·ox0 + 15 < w of row y (see the
                // contract).
                let (a, b, c, d) = unsafe {
                    (
                        _mm256_loadu_ps(p.add(row)),
                        _mm256_loadu_ps(p.add(row + 8)),
                        _mm256_loadu_ps(p.add(row + 1)),
                        _mm256_loadu_ps(p.add(row + 9)),
                    )
                };
                // Window column kx of lane l is column base + kx + 2l: the even lanes of the
                // loads from base (kx = 0), their odd lanes (1), the odd lanes of the loads
                // from base + 1 (2).
                let values = [evens(a, b), odds(a, b), odds(c, d)];
                for (kx, v) in values.into_iter().enumerate() {
                    let idx = _mm256_add_epi32(lanes, _mm256_set1_epi32((row + kx) as i32));
                    if y == y0 && kx == 0 {
                        (max, at) = (v, idx);
                        continue;
                    }
                    let take = _mm256_or_ps(
                        _mm256_cmp_ps::<_CMP_GT_OQ>(v, max),
                        _mm256_cmp_ps::<_CMP_UNORD_Q>(v, v),
                    );
                    max = _mm256_blendv_ps(max, v, take);
                    at = _mm256_castps_si256(_mm256_blendv_ps(
                        _mm256_castsi256_ps(at),
                        _mm256_castsi256_ps(idx),
                        take,
                    ));
                }
            }
            // SAFETY: outputs ox0 ..= ox0 + 7 ≤ last are inside `val` and `win`.
            unsafe {
                _mm256_storeu_ps(val.as_mut_ptr().add(ox0), max);
                _mm256_storeu_si256(win.as_mut_ptr().add(ox0).cast(), at);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every output of every row against the scalar scan, on values full of ties and NaNs.
    #[test]
    fn rows_match_the_scan() {
        let mut seed = 12345u64;
        let mut next = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (seed >> 33) as u32
        };
        for (h, w) in [
            (1, 1),
            (2, 3),
            (3, 17),
            (5, 18),
            (3, 19),
            (4, 33),
            (9, 35),
            (7, 64),
            (3, 65),
            (6, 130),
        ] {
            let plane: Vec<f32> = (0..h * w)
                .map(|_| match next() % 10 {
                    0 => f32::NAN,
                    1..=4 => 0.0,
                    k => k as f32,
                })
                .collect();
            let wo = out_len(w);
            let (mut val, mut win) = (vec![0f32; wo], vec![0u32; wo]);
            for oy in 0..out_len(h) {
                max_pool_3x3_s2_row(&plane, h, w, oy, &mut val, &mut win);
                for ox in 0..wo {
                    let (v, i) = scan(&plane, w, window(oy, h), window(ox, w));
                    assert_eq!(win[ox] as usize, i, "{h}×{w} ({oy}, {ox})");
                    assert!(
                        val[ox] == v || (val[ox].is_nan() && v.is_nan()),
                        "{h}×{w} ({oy}, {ox})"
                    );
                }
            }
        }
    }
}
