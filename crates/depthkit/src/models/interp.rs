//! Interpolation weights that reproduce PyTorch's CPU kernels, as dense matrices.
//!
//! A separable resize along one axis is a matrix product with an `[out, in]` weight matrix; the
//! model uses that form so that the resize runs on whatever device holds the tensor.

/// Dense `[n_out, n_in]` matrix (row-major) of a bicubic resize along one axis, with the same
/// weights as [`crate::transform::resize_bicubic`].
pub fn bicubic_matrix(n_in: usize, n_out: usize) -> Vec<f32> {
    let mut m = vec![0f32; n_out * n_in];
    for (dst, tap) in crate::transform::bicubic::axis_taps(n_in, n_out).iter().enumerate() {
        for (i, wi) in tap.idx.iter().zip(tap.w) {
            m[dst * n_in + i] += wi;
        }
    }
    m
}

/// One output coordinate of a bilinear `align_corners = True` resize: the two taps and the
/// weight of the second, with PyTorch's f32 arithmetic.
fn bilinear_ac_tap(n_in: usize, n_out: usize, dst: usize) -> (usize, usize, f32) {
    let scale = if n_out > 1 { (n_in as f32 - 1.0) / (n_out as f32 - 1.0) } else { 0.0 };
    let src = scale * dst as f32;
    let x0 = (src.floor() as usize).min(n_in - 1);
    let x1 = if x0 + 1 < n_in { x0 + 1 } else { x0 };
    let l1 = (src - x0 as f32).clamp(0.0, 1.0);
    (x0, x1, l1)
}

/// `F.interpolate(x, size, mode="bilinear", align_corners=True)` for a [B, C, H, W] tensor.
///
/// On the CPU in f32 it reproduces PyTorch's f32 coordinates exactly (candle's own kernel
/// computes them in f64, which differs from PyTorch by up to ~1e-4); elsewhere it falls back to
/// candle's `upsample_bilinear2d`. Inference only: there is no gradient on the CPU path.
pub fn upsample_bilinear_ac(
    x: &candle::Tensor,
    out_h: usize,
    out_w: usize,
) -> candle::Result<candle::Tensor> {
    use rayon::prelude::*;

    let (b, c, h, w) = x.dims4()?;
    if !x.device().is_cpu() || x.dtype() != candle::DType::F32 || h == 0 || w == 0 {
        return x.upsample_bilinear2d(out_h, out_w, true);
    }
    if (h, w) == (out_h, out_w) {
        return Ok(x.clone());
    }
    let src = x.flatten_all()?.to_vec1::<f32>()?;
    let cols: Vec<(usize, usize, f32)> = (0..out_w).map(|j| bilinear_ac_tap(w, out_w, j)).collect();
    let rows: Vec<(usize, usize, f32)> = (0..out_h).map(|i| bilinear_ac_tap(h, out_h, i)).collect();
    let mut out = vec![0f32; b * c * out_h * out_w];
    // Separable: each input row is interpolated along x once (into a cache of the last two
    // rows used), then each output row is a blend of two cached rows. The arithmetic per
    // value is the gather form's, `ly0·(lx0·a + lx1·b) + ly1·(lx0·c + lx1·d)`, term by term.
    let horizontal = |row: &[f32], dst: &mut Vec<f32>| {
        dst.clear();
        dst.extend(cols.iter().map(|&(x0, x1, lx1)| (1.0 - lx1) * row[x0] + lx1 * row[x1]));
    };
    out.par_chunks_mut(out_h * out_w).zip(src.par_chunks(h * w)).for_each(|(o, plane)| {
        // cache[k] holds input row `held[k]` interpolated along x.
        let mut cache = [Vec::with_capacity(out_w), Vec::with_capacity(out_w)];
        let mut held = [usize::MAX; 2];
        for (orow, &(y0, y1, ly1)) in o.chunks_exact_mut(out_w).zip(&rows) {
            for y in [y0, y1] {
                if !held.contains(&y) {
                    // Replace the row that is not the other one needed now.
                    let k = if held[0] == y0 || held[0] == y1 { 1 } else { 0 };
                    horizontal(&plane[y * w..(y + 1) * w], &mut cache[k]);
                    held[k] = y;
                }
            }
            let h0 = &cache[if held[0] == y0 { 0 } else { 1 }];
            let h1 = &cache[if held[0] == y1 { 0 } else { 1 }];
            let ly0 = 1.0 - ly1;
            for ((v, a), b) in orow.iter_mut().zip(h0).zip(h1) {
                *v = ly0 * a + ly1 * b;
            }
        }
    });
    candle::Tensor::from_vec(out, (b, c, out_h, out_w), x.device())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The gather form the separable code replaced: each output value from its four inputs.
    fn gather_reference(x: &[f32], h: usize, w: usize, oh: usize, ow: usize) -> Vec<f32> {
        let mut out = Vec::new();
        for plane in x.chunks(h * w) {
            for i in 0..oh {
                let (y0, y1, ly1) = bilinear_ac_tap(h, oh, i);
                for j in 0..ow {
                    let (x0, x1, lx1) = bilinear_ac_tap(w, ow, j);
                    let (ly0, lx0) = (1.0 - ly1, 1.0 - lx1);
                    let (r0, r1) = (&plane[y0 * w..], &plane[y1 * w..]);
                    out.push(
                        ly0 * (lx0 * r0[x0] + lx1 * r0[x1]) + ly1 * (lx0 * r1[x0] + lx1 * r1[x1]),
                    );
                }
            }
        }
        out
    }

    #[test]
    fn separable_bilinear_equals_the_gather_form_and_candle() {
        let dev = candle::Device::Cpu;
        for (h, w, oh, ow) in [(7, 9, 14, 18), (37, 49, 74, 98), (5, 4, 3, 11), (1, 6, 4, 12)] {
            let n = 2 * 3 * h * w;
            let data: Vec<f32> = (0..n).map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0).collect();
            let x = candle::Tensor::from_vec(data.clone(), (2, 3, h, w), &dev).unwrap();
            let ours = upsample_bilinear_ac(&x, oh, ow).unwrap().flatten_all().unwrap();
            // Bit for bit the arithmetic of the gather form.
            let want = gather_reference(&data, h, w, oh, ow);
            assert_eq!(ours.to_vec1::<f32>().unwrap(), want, "{h}x{w} -> {oh}x{ow}");
            // And candle's own (which computes its weights differently) to f32 rounding.
            let theirs = x.upsample_bilinear2d(oh, ow, true).unwrap().flatten_all().unwrap();
            let worst = (ours - theirs).unwrap().abs().unwrap().max(0).unwrap();
            let worst = worst.to_scalar::<f32>().unwrap();
            assert!(worst < 1e-5, "{h}x{w} -> {oh}x{ow}: {worst} from candle");
        }
    }

    #[test]
    fn identity_when_sizes_match() {
        let m = bicubic_matrix(5, 5);
        for r in 0..5 {
            for c in 0..5 {
                let expect = if r == c { 1.0 } else { 0.0 };
                assert!((m[r * 5 + c] - expect).abs() < 1e-7, "{r},{c}: {}", m[r * 5 + c]);
            }
        }
    }

    #[test]
    fn rows_sum_to_one() {
        for (a, b) in [(37, 49), (37, 19), (37, 1), (3, 10)] {
            let m = bicubic_matrix(a, b);
            for r in 0..b {
                let s: f32 = m[r * a..(r + 1) * a].iter().sum();
                assert!((s - 1.0).abs() < 1e-6, "{a}->{b} row {r}: {s}");
            }
        }
    }
}
