//! `F.interpolate(mode="bicubic", align_corners=False)` without antialias, as torch computes it on
//! CPU in float32 (`docs/reference/depth-anything-v2.md` §6.2 and §6.3).
//!
//! Per axis: `scale = in/out` (f32), `src = scale·(dst + 0.5) − 0.5` with one fused multiply-add,
//! `x0 = min(floor(src), in − 1)`, `t = clamp(src − x0, 0, 1)`, Keys cubic weights with
//! A = −0.75 on the taps `x0 − 1 … x0 + 2`, each index clamped into `[0, in − 1]`. The 2-D result
//! is `Σ_i wy_i · (Σ_j wx_j · x[y_i, x_j])`, summed tap by tap in that order, as torch's generic
//! upsample kernel does, with fused multiply-adds.
//!
//! Agreement with torch 2.15 (AVX512 CPU) is about 2e-7 relative to the output's largest value,
//! not bit-exact: torch's f32 weights differ from this evaluation of the Keys polynomials by a
//! few ulps (up to ~20 ulps on the small outer weights, where the polynomial cancels). No
//! FMA / non-FMA combination of the polynomial or accumulation reproduced them exactly.

use rayon::prelude::*;

use crate::{Error, Result};

const A: f32 = -0.75;

/// `a·b + c` with a single rounding to f32, as a fused multiply-add: the product of two f32 is
/// exact in f64, so only the final sum is rounded (twice, f64 then f32, which differs from one
/// rounding only in double-rounding ties, about once in 10⁹ operations). Unlike `f32::mul_add`
/// without the `fma` target feature, this compiles to plain vector arithmetic.
#[inline(always)]
fn fma(a: f32, b: f32, c: f32) -> f32 {
    (f64::from(a) * f64::from(b) + f64::from(c)) as f32
}

/// `((A + 2)·x − (A + 3))·x·x + 1`, for |x| ≤ 1.
#[inline]
fn cubic1(x: f32) -> f32 {
    fma(fma(A + 2.0, x, -(A + 3.0)) * x, x, 1.0)
}

/// `((A·x − 5A)·x + 8A)·x − 4A`, for 1 < |x| < 2.
#[inline]
fn cubic2(x: f32) -> f32 {
    fma(fma(fma(A, x, -5.0 * A), x, 8.0 * A), x, -4.0 * A)
}

/// Taps and weights of one output coordinate.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Tap {
    /// Source indices (clamped into the input).
    pub(crate) idx: [usize; 4],
    /// Their weights.
    pub(crate) w: [f32; 4],
}

/// The taps of every output coordinate of one axis, `n_in → n_out`.
pub(crate) fn axis_taps(n_in: usize, n_out: usize) -> Vec<Tap> {
    axis_taps_scaled(n_in, n_out, n_in as f32 / n_out as f32)
}

/// [`axis_taps`] with the source step `scale` given, as torch uses `1 / scale_factor` when
/// `F.interpolate` gets a `scale_factor` (and no `recompute_scale_factor`) instead of a size.
pub(crate) fn axis_taps_scaled(n_in: usize, n_out: usize, scale: f32) -> Vec<Tap> {
    let last = n_in as i64 - 1;
    (0..n_out)
        .map(|i| {
            let src = fma(scale, i as f32 + 0.5, -0.5);
            let x0 = (src.floor() as i64).min(last);
            let t = (src - x0 as f32).clamp(0.0, 1.0);
            // torch adds the double constant 1.0 and rounds back to f32.
            let t1 = (f64::from(t) + 1.0) as f32;
            let u = (1.0 - f64::from(t)) as f32;
            let u1 = (f64::from(u) + 1.0) as f32;
            let w = [cubic2(t1), cubic1(t), cubic1(u), cubic2(u1)];
            let idx = [-1i64, 0, 1, 2].map(|k| (x0 + k).clamp(0, last) as usize);
            Tap { idx, w }
        })
        .collect()
}

#[inline]
fn apply(tap: &Tap, v: impl Fn(usize) -> f32) -> f32 {
    let mut acc = v(tap.idx[0]) * tap.w[0];
    for k in 1..4 {
        acc = fma(v(tap.idx[k]), tap.w[k], acc);
    }
    acc
}

/// Bicubic resize of `planes` independent float32 planes, as torch's CPU
/// `F.interpolate(x, size=(out_h, out_w), mode="bicubic", align_corners=False)` computes it
/// (A = −0.75, no antialias, size-based scale, f32 coordinates with FMA), to about 2e-7 relative.
///
/// Used for the depth post-processing (upsample or downsample to the input size) and for the
/// position-embedding table. `in == out` is an exact copy for finite values.
///
/// # Shapes
/// `src` is `[planes, in_h, in_w]` row-major; the result is `[planes, out_h, out_w]`.
///
/// # Errors
/// [`Error::BadInput`] when `src.len() != planes · in_h · in_w` or a size is zero.
pub fn resize_bicubic(
    src: &[f32],
    planes: usize,
    in_h: usize,
    in_w: usize,
    out_h: usize,
    out_w: usize,
) -> Result<Vec<f32>> {
    if in_h == 0 || in_w == 0 || out_h == 0 || out_w == 0 {
        return Err(Error::bad_input(format!(
            "resize_bicubic: sizes must be positive, got {in_h}x{in_w} -> {out_h}x{out_w}"
        )));
    }
    let in_plane =
        in_h.checked_mul(in_w).ok_or_else(|| Error::bad_input("resize_bicubic: size overflows"))?;
    let expected = planes.checked_mul(in_plane);
    if expected != Some(src.len()) {
        return Err(Error::shape(
            "resize_bicubic",
            format!(
                "{planes} planes of {in_h}x{in_w} = {} values",
                expected.map(|e| e.to_string()).unwrap_or_else(|| "too many".into())
            ),
            format!("{} values", src.len()),
        ));
    }
    let out_plane = out_h
        .checked_mul(out_w)
        .and_then(|p| p.checked_mul(planes).map(|_| p))
        .ok_or_else(|| Error::bad_input("resize_bicubic: output size overflows"))?;
    let mut out = vec![0f32; planes * out_plane];
    if planes == 0 {
        return Ok(out);
    }
    let xt = axis_taps(in_w, out_w);
    let yt = axis_taps(in_h, out_h);

    out.par_chunks_mut(out_plane).zip(src.par_chunks(in_plane)).for_each(|(dst, plane)| {
        // Horizontal pass for every input row; torch's nested evaluation computes exactly
        // these inner sums.
        // Rows run in parallel too: a single plane (the depth map) is the common case.
        let mut tmp = vec![0f32; in_h * out_w];
        let rows_in = tmp.par_chunks_exact_mut(out_w).zip(plane.par_chunks_exact(in_w));
        rows_in.for_each(|(row_out, row_in)| {
            for (o, tap) in row_out.iter_mut().zip(&xt) {
                *o = apply(tap, |i| row_in.get(i).copied().unwrap_or(0.0));
            }
        });
        dst.par_chunks_exact_mut(out_w).zip(yt.par_iter()).for_each(|(row_out, tap)| {
            let rows = tap.idx.map(|i| tmp.get(i * out_w..(i + 1) * out_w).unwrap_or(&[]));
            for (x, o) in row_out.iter_mut().enumerate() {
                let v = |k: usize| rows[k].get(x).copied().unwrap_or(0.0);
                let mut acc = v(0) * tap.w[0];
                for k in 1..4 {
                    acc = fma(v(k), tap.w[k], acc);
                }
                *o = acc;
            }
        });
    });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_at_zero_are_exact() {
        let t = axis_taps(37, 37);
        for tap in t {
            assert_eq!(tap.w, [0.0, 1.0, 0.0, 0.0]);
        }
    }

    #[test]
    fn identity_copy_and_constant() {
        let x: Vec<f32> = (0..2 * 5 * 7).map(|i| (i as f32 * 0.37).sin()).collect();
        assert_eq!(resize_bicubic(&x, 2, 5, 7, 5, 7).unwrap(), x);
        let c = vec![2.5f32; 3 * 4];
        let y = resize_bicubic(&c, 1, 3, 4, 10, 9).unwrap();
        assert!(y.iter().all(|v| (v - 2.5).abs() < 1e-6), "{y:?}");
    }

    #[test]
    fn bad_shapes_are_errors() {
        assert!(resize_bicubic(&[0.0; 5], 1, 2, 3, 4, 4).is_err());
        assert!(resize_bicubic(&[0.0; 6], 1, 2, 3, 0, 4).is_err());
        assert!(resize_bicubic(&[], 0, 2, 3, 4, 4).unwrap().is_empty());
    }
}
