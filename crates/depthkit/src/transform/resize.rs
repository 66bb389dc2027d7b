//! torch's uint8 antialiased resize (`interpolate(uint8, antialias=True)` on CPU), bit-exact.
//!
//! This is the kernel torchvision's `resize(uint8 tensor, BICUBIC | BILINEAR, antialias=True)`
//! runs on CPU, and therefore what `DPTImageProcessor` (torchvision backend) uses. See
//! `docs/reference/depth-anything-v2.md` §3.3.
//!
//! Two separable passes, **horizontal first**, with a **uint8 intermediate** (rounded and
//! clamped). Each axis has its own filter weights, computed in f64, normalised, then converted to
//! int16 fixed point with a precision found by searching the largest weight of the axis. A pass
//! whose size is unchanged is skipped.

use image::RgbImage;
use rayon::prelude::*;

/// The resampling filter of an antialiased resize (PIL's `resample` codes 2 and 3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Filter {
    /// Triangle filter, support 1 (PIL `BILINEAR`, code 2).
    Bilinear,
    /// Keys cubic with A = −0.5, support 2 (PIL `BICUBIC`, code 3).
    Bicubic,
}

impl Filter {
    /// The filter for a PIL resample code (2 → bilinear, 3 → bicubic); `None` for the others.
    pub fn from_pil(code: u32) -> Option<Filter> {
        match code {
            2 => Some(Filter::Bilinear),
            3 => Some(Filter::Bicubic),
            _ => None,
        }
    }

    /// Half-width of the kernel at scale 1 (torch's `interp_size / 2`).
    fn half_size(self) -> f64 {
        match self {
            Filter::Bilinear => 1.0,
            Filter::Bicubic => 2.0,
        }
    }

    fn eval(self, x: f64) -> f64 {
        let x = x.abs();
        match self {
            Filter::Bilinear => {
                if x < 1.0 {
                    1.0 - x
                } else {
                    0.0
                }
            }
            Filter::Bicubic => {
                // Keys cubic, A = -0.5 (PIL's and torch's antialias bicubic).
                const A: f64 = -0.5;
                if x < 1.0 {
                    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A
                } else {
                    0.0
                }
            }
        }
    }
}

/// The int16 fixed-point weights of one axis.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct AxisWeights {
    /// Fractional bits of the weights.
    pub precision: u32,
    /// Weights per output (the row length of `weights`).
    pub stride: usize,
    /// First input index of each output.
    pub xmin: Vec<usize>,
    /// Number of taps of each output.
    pub xsize: Vec<usize>,
    /// `stride` int16 weights per output (the first `xsize` are used).
    pub weights: Vec<i16>,
}

impl AxisWeights {
    /// The taps of output `i`: first input index and its weights.
    pub fn taps(&self, i: usize) -> (usize, &[i16]) {
        let start = i * self.stride;
        let n = self.xsize.get(i).copied().unwrap_or(0);
        (self.xmin.get(i).copied().unwrap_or(0), self.weights.get(start..start + n).unwrap_or(&[]))
    }
}

/// Computes torch's antialias weights for `n_in → n_out` (`_compute_index_ranges_int16_weights`).
pub(crate) fn axis_weights(n_in: usize, n_out: usize, filter: Filter) -> AxisWeights {
    let scale = n_in as f64 / n_out as f64;
    let (support, invscale) = if scale >= 1.0 {
        (filter.half_size() * scale, 1.0 / scale)
    } else {
        (filter.half_size(), 1.0)
    };
    let stride = (support.ceil() as usize) * 2 + 1;
    let mut xmin = Vec::with_capacity(n_out);
    let mut xsize = Vec::with_capacity(n_out);
    let mut wf = vec![0f64; n_out * stride];
    let mut wmax = 0f64;
    for i in 0..n_out {
        let center = scale * (i as f64 + 0.5);
        // `as i64` truncates toward zero, as the C++ `static_cast<int64_t>` does.
        let lo = ((center - support + 0.5) as i64).max(0);
        let hi = ((center + support + 0.5) as i64).min(n_in as i64);
        let size = (hi - lo).clamp(0, stride as i64) as usize;
        let lo = lo as usize;
        let w = &mut wf[i * stride..i * stride + size];
        let mut total = 0f64;
        for (j, wj) in w.iter_mut().enumerate() {
            *wj = filter.eval((j as f64 + lo as f64 - center + 0.5) * invscale);
            total += *wj;
        }
        if total != 0.0 {
            for wj in w.iter_mut() {
                *wj /= total;
                wmax = wmax.max(*wj);
            }
        }
        xmin.push(lo);
        xsize.push(size);
    }
    let mut precision = 0u32;
    while precision < 22 && ((0.5 + wmax * f64::from(1u32 << (precision + 1))) as i64) < (1 << 15) {
        precision += 1;
    }
    let factor = f64::from(1u32 << precision);
    let weights = wf
        .iter()
        .map(|&w| {
            let v = w * factor;
            (if v < 0.0 { (v - 0.5) as i32 } else { (v + 0.5) as i32 }) as i16
        })
        .collect();
    AxisWeights { precision, stride, xmin, xsize, weights }
}

#[inline]
fn finish(acc: i32, precision: u32) -> u8 {
    (acc >> precision).clamp(0, 255) as u8
}

/// Swaps the two axes of an interleaved 3-channel image: `h` rows of `w` pixels become `w` rows
/// of `h` pixels.
fn transpose3(src: &[u8], h: usize, w: usize) -> Vec<u8> {
    let mut out = vec![0u8; h * w * 3];
    const BLOCK: usize = 32;
    out.par_chunks_mut(BLOCK * h * 3).enumerate().for_each(|(bx, dst)| {
        let x_start = bx * BLOCK;
        let x_end = (x_start + BLOCK).min(w);
        for y in 0..h {
            let row = &src[y * w * 3..(y + 1) * w * 3];
            for x in x_start..x_end {
                let d = ((x - x_start) * h + y) * 3;
                dst[d..d + 3].copy_from_slice(&row[x * 3..x * 3 + 3]);
            }
        }
    });
    out
}

/// Resizes interleaved 3-channel rows horizontally: `h` rows of `w_in` pixels to `w_out`.
///
/// Integer sums are exact, so this is done as a vertical pass on the transposed image, whose
/// inner loop vectorises; the result is identical to a direct horizontal convolution.
fn horizontal(src: &[u8], h: usize, w_in: usize, w_out: usize, aw: &AxisWeights) -> Vec<u8> {
    let t = transpose3(src, h, w_in);
    let t = vertical(&t, h * 3, w_out, aw);
    transpose3(&t, w_out, h)
}

/// Resizes rows of `row_len` bytes vertically: `h_in` rows to `h_out`.
fn vertical(src: &[u8], row_len: usize, h_out: usize, aw: &AxisWeights) -> Vec<u8> {
    let mut out = vec![0u8; h_out * row_len];
    if row_len == 0 {
        return out;
    }
    let half = 1i32 << aw.precision.saturating_sub(1);
    out.par_chunks_mut(row_len).enumerate().for_each_init(
        || vec![0i32; row_len],
        |acc, (oy, dst)| {
            acc.fill(half);
            let (y0, ws) = aw.taps(oy);
            for (j, w) in ws.iter().enumerate() {
                let start = (y0 + j) * row_len;
                let Some(row) = src.get(start..start + row_len) else { continue };
                let w = i32::from(*w);
                for (a, &p) in acc.iter_mut().zip(row) {
                    *a += w * i32::from(p);
                }
            }
            for (d, &a) in dst.iter_mut().zip(acc.iter()) {
                *d = finish(a, aw.precision);
            }
        },
    );
    out
}

/// Resizes an RGB8 image to `out_h × out_w` exactly as torch's uint8 antialiased
/// `interpolate(..., mode="bicubic"|"bilinear", antialias=True, align_corners=False)` does on
/// CPU (`docs/reference/depth-anything-v2.md` §3.3): horizontal pass first, uint8 intermediate,
/// int16 weights. Bit-exact.
///
/// Returns a copy when the size is unchanged. A zero-sized input or output gives an all-black
/// (or empty) image of the requested size; sizes beyond `u32::MAX` saturate.
///
/// # Shapes
/// `img` is `h × w` (HWC, RGB); the result is `out_h × out_w`.
pub fn resize_antialias_u8(img: &RgbImage, out_h: usize, out_w: usize, filter: Filter) -> RgbImage {
    let (in_w, in_h) = (img.width() as usize, img.height() as usize);
    let ow = u32::try_from(out_w).unwrap_or(u32::MAX);
    let oh = u32::try_from(out_h).unwrap_or(u32::MAX);
    if in_w == 0 || in_h == 0 || out_w == 0 || out_h == 0 {
        return RgbImage::new(ow, oh);
    }
    if (in_h, in_w) == (out_h, out_w) {
        return img.clone();
    }
    let src: &[u8] = img.as_raw();
    let horiz;
    let stage: &[u8] = if in_w != out_w {
        horiz = horizontal(src, in_h, in_w, out_w, &axis_weights(in_w, out_w, filter));
        &horiz
    } else {
        src
    };
    let data = if in_h != out_h {
        vertical(stage, out_w * 3, out_h, &axis_weights(in_h, out_h, filter))
    } else {
        stage.to_vec()
    };
    RgbImage::from_raw(ow, oh, data).unwrap_or_else(|| RgbImage::new(ow, oh))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `(output index, xmin, int16 weights)`.
    type Taps = &'static [(usize, usize, &'static [i16])];

    /// The test vectors of `docs/reference/depth-anything-v2.md` §3.3 (xmin and int16 weights
    /// measured on torch 2.15).
    #[test]
    fn int16_weight_vectors() {
        let cases: &[(usize, usize, u32, Taps)] = &[
            (
                640,
                686,
                14,
                &[
                    (0, 0, &[16645, -261]),
                    (1, 0, &[1125, 15922, -664]),
                    (343, 318, &[-9, 311, 16339, -257]),
                ],
            ),
            (480, 518, 14, &[(0, 0, &[16669, -285])]),
            (
                1024,
                686,
                15,
                &[
                    (0, 0, &[21588, 12783, -1369, -234]),
                    (1, 0, &[-1254, 12410, 20312, 2622, -1322]),
                    (343, 510, &[-1358, 2859, 20600, 12197, -1306, -223]),
                ],
            ),
            (768, 518, 15, &[(0, 0, &[21749, 12638, -1426, -193])]),
        ];
        for &(n_in, n_out, precision, outputs) in cases {
            let aw = axis_weights(n_in, n_out, Filter::Bicubic);
            assert_eq!(aw.precision, precision, "{n_in}->{n_out}");
            for &(i, xmin, w) in outputs {
                assert_eq!(aw.taps(i), (xmin, w), "{n_in}->{n_out} output {i}");
            }
        }
    }

    #[test]
    fn identity_and_empty() {
        let img = RgbImage::from_fn(5, 4, |x, y| image::Rgb([x as u8, y as u8, 7]));
        assert_eq!(resize_antialias_u8(&img, 4, 5, Filter::Bicubic), img);
        let e = resize_antialias_u8(&img, 0, 3, Filter::Bicubic);
        assert_eq!((e.width(), e.height()), (3, 0));
        let z = resize_antialias_u8(&RgbImage::new(0, 0), 2, 2, Filter::Bilinear);
        assert_eq!(z.as_raw(), &vec![0u8; 12]);
    }

    #[test]
    fn constant_stays_constant() {
        let img = RgbImage::from_pixel(37, 23, image::Rgb([0, 128, 255]));
        for (h, w) in [(5, 9), (50, 80), (1, 1), (23, 100)] {
            for f in [Filter::Bicubic, Filter::Bilinear] {
                let r = resize_antialias_u8(&img, h, w, f);
                assert!(r.pixels().all(|p| p.0 == [0, 128, 255]), "{h}x{w} {f:?}");
            }
        }
    }
}
