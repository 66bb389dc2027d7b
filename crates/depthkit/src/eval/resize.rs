//! Bilinear resizing of a prediction to the ground-truth size.

use crate::{Error, Result};

/// The two source taps and the weight of the second, per output index along one axis.
fn taps(n_in: usize, n_out: usize) -> Vec<(usize, usize, f64)> {
    let scale = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|i| {
            let src = ((i as f64 + 0.5) * scale - 0.5).max(0.0);
            // `src` is finite and ≥ 0, so the cast floors it.
            let i0 = (src.floor() as usize).min(n_in - 1);
            let i1 = (i0 + 1).min(n_in - 1);
            (i0, i1, src - i0 as f64)
        })
        .collect()
}

/// Resizes a single-channel image with bilinear interpolation, half-pixel centres
/// (`align_corners = False`), no antialiasing, weights in `f64`; the behaviour of PyTorch's
/// `F.interpolate(x, size, mode="bilinear", align_corners=False)`. NaN and infinite values
/// spread to the output pixels that use them. Equal sizes return a copy.
///
/// # Shapes
/// `src`: `(h, w)` row-major, `h·w` values; output: `(out_h, out_w)` row-major. An error when
/// `src` has the wrong length or any size is zero.
pub fn resize_bilinear(
    src: &[f32],
    h: usize,
    w: usize,
    out_h: usize,
    out_w: usize,
) -> Result<Vec<f32>> {
    if h == 0 || w == 0 || out_h == 0 || out_w == 0 {
        return Err(Error::bad_input(format!("resize: empty image ({h}×{w} to {out_h}×{out_w})")));
    }
    if h.checked_mul(w) != Some(src.len()) {
        return Err(Error::bad_input(format!(
            "resize: {} values do not form a {h}×{w} image",
            src.len()
        )));
    }
    if (h, w) == (out_h, out_w) {
        return Ok(src.to_vec());
    }
    let rows = taps(h, out_h);
    let cols = taps(w, out_w);
    let at = |y: usize, x: usize| src.get(y * w + x).map_or(f64::NAN, |&v| f64::from(v));
    let mut out = Vec::with_capacity(out_h * out_w);
    for &(y0, y1, ly) in &rows {
        for &(x0, x1, lx) in &cols {
            let top = at(y0, x0) * (1.0 - lx) + at(y0, x1) * lx;
            let bottom = at(y1, x0) * (1.0 - lx) + at(y1, x1) * lx;
            out.push((top * (1.0 - ly) + bottom * ly) as f32);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn upsampling_a_ramp() {
        // 1×2 → 1×4: positions -0.25, 0.25, 0.75, 1.25 → clamp, then lerp.
        let out = resize_bilinear(&[0.0, 1.0], 1, 2, 1, 4).unwrap();
        assert_eq!(out, vec![0.0, 0.25, 0.75, 1.0]);
    }

    #[test]
    fn bad_shapes() {
        assert!(resize_bilinear(&[1.0; 5], 2, 3, 4, 4).is_err());
        assert!(resize_bilinear(&[], 0, 3, 4, 4).is_err());
        assert!(resize_bilinear(&[1.0; 6], 2, 3, 0, 4).is_err());
        assert_eq!(resize_bilinear(&[1.0, 2.0], 1, 2, 1, 2).unwrap(), vec![1.0, 2.0]);
    }
}
