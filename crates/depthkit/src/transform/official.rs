//! The original Depth Anything repositories' preprocessing (Depth-Anything-V2's
//! `metric_depth` training, Video Depth Anything's inference): `Resize(keep_aspect_ratio=True,
//! ensure_multiple_of=14, resize_method="lower_bound")` on float images in `[0, 1]` with
//! OpenCV's `INTER_CUBIC` (Keys, a = −0.75, half-pixel centres, replicated borders, the
//! horizontal pass first; values may overshoot `[0, 1]` as upstream's do), then the ImageNet
//! normalisation in f64 rounded to f32 (numpy subtracts a list of Python floats).
//!
//! transformers' `DPTImageProcessor` ([`super::preprocess`]) is a different rule: see
//! `docs/reference/depth-anything-v2.md` §3.6.

use image::RgbImage;

use super::{IMAGENET_MEAN, IMAGENET_STD};

/// OpenCV's cubic coefficient.
const CUBIC_A: f64 = -0.75;

/// numpy's `round`: half to even.
fn round_half_even(x: f64) -> f64 {
    x.round_ties_even()
}

/// Upstream's `constrain_to_multiple_of(x, min_val)`.
fn constrain(x: f64, multiple: usize, min: usize) -> usize {
    let m = multiple as f64;
    let y = (round_half_even(x / m) * m) as usize;
    if y < min {
        ((x / m).ceil() * m) as usize
    } else {
        y
    }
}

/// The size (height, width) an image of `height × width` is resized to by upstream's
/// `Resize(size, size, keep_aspect_ratio=True, ensure_multiple_of=multiple,
/// resize_method="lower_bound")`: the larger of the two scales, each side then a multiple of
/// `multiple` and at least `size`.
pub fn resized_size(height: usize, width: usize, size: usize, multiple: usize) -> (usize, usize) {
    let (sh, sw) = (size as f64 / height as f64, size as f64 / width as f64);
    let scale = sh.max(sw);
    let nh = constrain(scale * height as f64, multiple, size);
    let nw = constrain(scale * width as f64, multiple, size);
    (nh, nw)
}

/// Source indices and weights of OpenCV's `INTER_CUBIC` along one axis.
pub(crate) fn cubic_taps(src: usize, dst: usize) -> Vec<([usize; 4], [f32; 4])> {
    // As OpenCV: the scale is 1 / (dst / src) in f64, the position and its fraction in f32,
    // the coefficients in f32.
    let scale = 1.0 / (dst as f64 / src as f64);
    let last = src as i64 - 1;
    let a = CUBIC_A as f32;
    (0..dst)
        .map(|d| {
            let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let s = f.floor();
            let x = f - s;
            let s = s as i64;
            let w0 = ((a * (x + 1.0) - 5.0 * a) * (x + 1.0) + 8.0 * a) * (x + 1.0) - 4.0 * a;
            let w1 = ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0;
            let w2 = ((a + 2.0) * (1.0 - x) - (a + 3.0)) * (1.0 - x) * (1.0 - x) + 1.0;
            let w3 = 1.0 - w0 - w1 - w2;
            let idx = |k: i64| (s + k).clamp(0, last) as usize;
            ([idx(-1), idx(0), idx(1), idx(2)], [w0, w1, w2, w3])
        })
        .collect()
}

/// The image (float in `[0, 1]`) resized with `INTER_CUBIC`, channel-first, only the rows and
/// columns of the crop computed.
///
/// # Shapes
/// `src`: interleaved RGB8 `[sh, sw, 3]`; out: `[3, rows.len(), cols.len()]`.
pub(crate) fn cubic_rgb_chw(
    src: &[u8],
    sw: usize,
    rows: &[([usize; 4], [f32; 4])],
    cols: &[([usize; 4], [f32; 4])],
) -> Vec<f32> {
    let (oh, ow) = (rows.len(), cols.len());
    let plane = oh * ow;
    let mut out = vec![0f32; 3 * plane];
    // Horizontal pass per needed source row, then the vertical pass, as OpenCV does.
    let mut needed: Vec<usize> = rows.iter().flat_map(|(i, _)| i.iter().copied()).collect();
    needed.sort_unstable();
    needed.dedup();
    let mut hrow = std::collections::HashMap::with_capacity(needed.len());
    for &y in &needed {
        let mut line = vec![0f32; 3 * ow];
        for (ox, (xi, xw)) in cols.iter().enumerate() {
            for c in 0..3 {
                let mut acc = 0f32;
                for k in 0..4 {
                    let v = src.get((y * sw + xi[k]) * 3 + c).copied().unwrap_or(0) as f32 / 255.0;
                    acc += v * xw[k];
                }
                line[c * ow + ox] = acc;
            }
        }
        hrow.insert(y, line);
    }
    for (oy, (yi, yw)) in rows.iter().enumerate() {
        for c in 0..3 {
            for ox in 0..ow {
                let mut acc = 0f32;
                for k in 0..4 {
                    acc += hrow[&yi[k]][c * ow + ox] * yw[k];
                }
                out[c * plane + oy * ow + ox] = acc;
            }
        }
    }
    out
}

/// `frame` resized to `height × width` with `INTER_CUBIC` and normalised: what upstream's
/// `Compose([Resize(..), NormalizeImage(IMAGENET), PrepareForNet()])` gives for
/// `frame.astype(np.float32) / 255`.
///
/// # Shapes
/// → `[3, height, width]` row-major.
pub fn resize_normalize(frame: &RgbImage, height: usize, width: usize) -> Vec<f32> {
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let rows = cubic_taps(h, height);
    let cols = cubic_taps(w, width);
    let mut out = cubic_rgb_chw(frame.as_raw(), w, &rows, &cols);
    let plane = height * width;
    for (c, chunk) in out.chunks_mut(plane.max(1)).enumerate().take(3) {
        for v in chunk {
            *v = ((f64::from(*v) - IMAGENET_MEAN[c]) / IMAGENET_STD[c]) as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_follow_upstreams_rounding() {
        // DIODE 1024×768 at 518: scale 518/768, width 690.67 → 49.33·14 → 686.
        assert_eq!(resized_size(768, 1024, 518, 14), (518, 686));
        // Square and already the size.
        assert_eq!(resized_size(518, 518, 518, 14), (518, 518));
        // Half-to-even: 2.5 · 14 = 35 rounds to 28 (< 35 = min), so up to 42.
        assert_eq!(constrain(35.0, 14, 35), 42);
        assert_eq!(round_half_even(2.5), 2.0);
        assert_eq!(round_half_even(3.5), 4.0);
        assert_eq!(round_half_even(-0.5), -0.0);
    }

    #[test]
    fn cubic_weights_sum_to_one_and_identity_is_exact() {
        for (s, d) in [(10, 7), (7, 10), (64, 518), (5, 5)] {
            for (_, w) in cubic_taps(s, d) {
                let sum: f32 = w.iter().sum();
                assert!((sum - 1.0).abs() < 1e-6, "{s}->{d}: {sum}");
            }
        }
        // Same size: x = 0, weights (0, 1, 0, 0).
        for (i, (idx, w)) in cubic_taps(5, 5).into_iter().enumerate() {
            assert_eq!((idx[1], w), (i, [0.0, 1.0, 0.0, 0.0]));
        }
    }

    #[test]
    fn same_size_is_the_normalised_image() {
        let mut frame = RgbImage::new(3, 2);
        frame.put_pixel(1, 0, image::Rgb([255, 0, 51]));
        let x = resize_normalize(&frame, 2, 3);
        assert_eq!(x.len(), 18);
        let want = |c: usize, u: f64| ((u - IMAGENET_MEAN[c]) / IMAGENET_STD[c]) as f32;
        let blue = f64::from(51f32 / 255.0);
        assert_eq!((x[1], x[6 + 1], x[12 + 1]), (want(0, 1.0), want(1, 0.0), want(2, blue)));
        assert_eq!(x[0], want(0, 0.0));
    }
}
