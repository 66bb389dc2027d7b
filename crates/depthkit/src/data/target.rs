//! Preprocessing: the tutorial's `load_and_preprocess_data`, with the mask handled correctly.
//!
//! The exact definition (image resize, `m = min(300, P99)`, the log-depth target, the mask-aware
//! resize and the resized mask) is written out in the [module docs of `data`](super). In short:
//! the image and the target are resized with OpenCV `INTER_LINEAR` weights; the target's weights
//! are renormalised over valid source pixels, so invalid pixels never reach a valid target; the
//! mask is the resized validity thresholded at 0.5 and travels with the sample.
//!
//! Only the source pixels that the resize reads are turned into targets (`ln` is evaluated on
//! at most four taps per output pixel), which keeps the full-resolution work to the percentile.

use crate::{Error, Result};

use super::diode::{load_raw, RawSample, Sample};

/// The tutorial's depth cap in metres: `m = min(MAX_DEPTH_CAP, P99(depth))`.
pub const MAX_DEPTH_CAP: f32 = 300.0;
/// The tutorial's lower clip, used both in metres and (sic) in log space.
pub const MIN_DEPTH: f32 = 0.1;
/// The percentile of the depth map that defines the per-image maximum depth.
pub const DEPTH_PERCENTILE: f64 = 99.0;
/// A resized pixel is valid when at least this share of its bilinear weight is valid.
pub const MASK_THRESHOLD: f32 = 0.5;

/// Training size and preprocessing options.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PreprocessConfig {
    /// Output height (default 256, the tutorial's).
    pub height: usize,
    /// Output width (default 256).
    pub width: usize,
}

impl Default for PreprocessConfig {
    fn default() -> Self {
        Self { height: 256, width: 256 }
    }
}

impl PreprocessConfig {
    /// Checks that the size is usable.
    pub fn validate(&self) -> Result<()> {
        if self.height == 0 || self.width == 0 || self.height > 16384 || self.width > 16384 {
            return Err(Error::bad_input(format!(
                "training size must be between 1 and 16384 pixels per side, got {}x{} (WxH)",
                self.width, self.height
            )));
        }
        Ok(())
    }
}

/// One preprocessed training sample.
///
/// # Shapes
/// `image` is channel-first `[3, height, width]` in `[0, 1]`; `target` and `mask` are
/// `[height, width]` (the loader adds the channel axis). `target` is 0 wherever `mask` is 0.
#[derive(Debug, Clone, PartialEq)]
pub struct Example {
    /// The sample's stem.
    pub stem: String,
    /// Output height.
    pub height: usize,
    /// Output width.
    pub width: usize,
    /// RGB in `[0, 1]`, `[3, H, W]`.
    pub image: Vec<f32>,
    /// Log-depth target, `[H, W]`.
    pub target: Vec<f32>,
    /// Validity as 0/1, `[H, W]`.
    pub mask: Vec<f32>,
    /// This image's `m = min(300, P99(depth))` in metres; the target lies in `[0.1, ln m]`.
    pub max_depth: f32,
    /// The right view of a rectified stereo pair, `[3, H, W]` like `image`; empty otherwise.
    pub right: Vec<f32>,
}

impl Example {
    /// Mirrors the image, the target and the mask left to right, in place.
    pub fn flip_horizontal(&mut self) {
        let w = self.width;
        if w == 0 {
            return;
        }
        for plane in [&mut self.image, &mut self.target, &mut self.mask] {
            for row in plane.chunks_exact_mut(w) {
                row.reverse();
            }
        }
    }

    /// Monodepth's flip of a stereo pair: both views mirrored and swapped, so that the new left
    /// view (the mirrored right one) still sees its points at `x − d` in the new right view.
    /// The target and mask described the old left view: they are cleared (0, invalid).
    pub fn flip_stereo(&mut self) {
        let w = self.width;
        if w == 0 || self.right.len() != self.image.len() {
            return;
        }
        for plane in [&mut self.image, &mut self.right] {
            for row in plane.chunks_exact_mut(w) {
                row.reverse();
            }
        }
        std::mem::swap(&mut self.image, &mut self.right);
        self.target.iter_mut().for_each(|v| *v = 0.0);
        self.mask.iter_mut().for_each(|v| *v = 0.0);
    }

    /// Number of valid pixels in the resized mask.
    pub fn valid_count(&self) -> usize {
        self.mask.iter().filter(|&&m| m > 0.0).count()
    }
}

/// Loads `sample` and preprocesses it to the training size (see the module docs).
///
/// Errors name the offending file (see [`load_raw`]); a depth map whose 99th percentile is not
/// positive (no usable depth at all) is reported against the depth file.
pub fn load_sample(sample: &Sample, cfg: &PreprocessConfig) -> Result<Example> {
    cfg.validate()?;
    let raw = load_raw(sample)?;
    preprocess_raw(&raw, cfg).map_err(|m| Error::dataset(&sample.depth, m))
}

/// Preprocesses a raw sample already in memory (see the module docs).
pub fn preprocess(raw: &RawSample, cfg: &PreprocessConfig) -> Result<Example> {
    cfg.validate()?;
    preprocess_raw(raw, cfg).map_err(|m| Error::bad_input(format!("{}: {m}", raw.stem)))
}

fn preprocess_raw(raw: &RawSample, cfg: &PreprocessConfig) -> std::result::Result<Example, String> {
    let (h, w) = (raw.height, raw.width);
    let n = h * w;
    if raw.image.as_raw().len() != n * 3 || raw.depth.len() != n || raw.mask.len() != n {
        return Err(format!("inconsistent raw sample sizes for {w}×{h}"));
    }
    let p99 = percentile_linear(&raw.depth, DEPTH_PERCENTILE)
        .ok_or_else(|| "empty or non-finite depth map".to_string())?;
    let max_depth = p99.min(MAX_DEPTH_CAP);
    if max_depth.is_nan() || max_depth <= 0.0 {
        return Err(format!(
            "the 99th percentile of depth is {p99} m; at least 1% of pixels need a positive depth"
        ));
    }
    let (oh, ow) = (cfg.height, cfg.width);
    let xt = linear_taps(w, ow);
    let yt = linear_taps(h, oh);
    let image = resize_rgb8_chw(raw.image.as_raw(), w, &xt, &yt);
    let (target, mask) = resize_target(&raw.depth, &raw.mask, w, max_depth, &xt, &yt);
    Ok(Example {
        stem: raw.stem.clone(),
        height: oh,
        width: ow,
        image,
        target,
        mask,
        max_depth,
        right: Vec::new(),
    })
}

/// The image at `path` resized to the training size as [`load_sample`] resizes a sample's
/// image (`[3, H, W]` in `[0, 1]`), with its own size `(width, height)`. No depth is read: the
/// images of a self-supervised stereo training.
pub fn load_image(
    path: &std::path::Path,
    cfg: &PreprocessConfig,
) -> Result<(Vec<f32>, usize, usize)> {
    cfg.validate()?;
    let img = super::diode::decode_rgb(path)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let xt = linear_taps(w, cfg.width);
    let yt = linear_taps(h, cfg.height);
    Ok((resize_rgb8_chw(img.as_raw(), w, &xt, &yt), w, h))
}

/// The full-resolution target of one pixel: `clip(ln(clip(d, 0.1, m)), 0.1, ln m)`, with numpy's
/// `clip(x, lo, hi) = min(max(x, lo), hi)`.
#[inline]
pub fn log_target(d: f32, max_depth: f32, ln_max: f32) -> f32 {
    d.max(MIN_DEPTH).min(max_depth).ln().max(MIN_DEPTH).min(ln_max)
}

/// numpy's default (`method="linear"`) percentile of `data` for `q` in `[0, 100]`, reproduced
/// operation for operation on float32 input (index `(n-1)·q/100` in f64, interpolation in f32 as
/// numpy's `_lerp` does). Returns `None` for an empty slice or when a value is NaN.
pub fn percentile_linear(data: &[f32], q: f64) -> Option<f32> {
    let n = data.len();
    if n == 0 || data.iter().any(|v| v.is_nan()) || !(0.0..=100.0).contains(&q) {
        return None;
    }
    let vi = (n - 1) as f64 * (q / 100.0);
    let prev = vi.floor();
    let gamma = vi - prev;
    let lo = (prev as usize).min(n - 1);
    let hi = (lo + 1).min(n - 1);
    let (a, b) = select_pair(data, lo, hi);
    let diff = b - a;
    Some(if gamma >= 0.5 { b - diff * ((1.0 - gamma) as f32) } else { a + diff * (gamma as f32) })
}

/// The `lo`-th and `hi`-th smallest values (`lo <= hi < data.len()`, 0-based), exactly.
///
/// For high ranks (the 99th percentile) a threshold is first estimated from every 16th value;
/// only the values at or above it are copied and selected, after checking that both ranks lie
/// among them. When the estimate is wrong the whole slice is selected. Either way the result is
/// exact; the shortcut only saves copying and partitioning the full frame.
fn select_pair(data: &[f32], lo: usize, hi: usize) -> (f32, f32) {
    let n = data.len();
    if lo > hi || hi >= n {
        return (f32::NAN, f32::NAN);
    }
    if n >= 4096 {
        let mut sample: Vec<f32> = data.iter().step_by(16).copied().collect();
        // Aim below the rank by a margin of a few standard deviations of the sample estimate.
        let frac = lo as f64 / n as f64;
        let margin = 4.0 * (frac * (1.0 - frac) / sample.len() as f64).sqrt() + 0.002;
        let k = ((frac - margin).max(0.0) * sample.len() as f64) as usize;
        if frac - margin > 0.5 && k < sample.len() {
            let (_, t, _) = sample.select_nth_unstable_by(k, f32::total_cmp);
            let t = *t;
            let mut top: Vec<f32> = Vec::with_capacity(n - lo + n / 64);
            let mut below = 0usize;
            for &v in data {
                if v.total_cmp(&t).is_lt() {
                    below += 1;
                } else {
                    top.push(v);
                }
            }
            if below <= lo {
                return pair_of(&mut top, lo - below, hi - below);
            }
        }
    }
    pair_of(&mut data.to_vec(), lo, hi)
}

fn pair_of(buf: &mut [f32], lo: usize, hi: usize) -> (f32, f32) {
    if hi >= buf.len() {
        return (f32::NAN, f32::NAN);
    }
    let (_, a, rest) = buf.select_nth_unstable_by(lo, f32::total_cmp);
    let a = *a;
    let b = if hi == lo { a } else { rest.iter().copied().fold(f32::INFINITY, f32::min) };
    (a, b)
}

/// Bilinear taps of OpenCV's `INTER_LINEAR` along one axis: for each output index, two source
/// indices and their weights.
#[derive(Debug, Clone)]
struct Taps {
    i0: Vec<usize>,
    i1: Vec<usize>,
    w0: Vec<f32>,
    w1: Vec<f32>,
}

/// OpenCV's coefficients: `f = (d + 0.5)·scale − 0.5`, `s = floor(f)`, weights
/// `(float(1 − (f − s)), float(f − s))`, all in f64 before the final cast, with
/// `scale = 1 / (dst / src)`; clamped to the first and last source pixel with weights (1, 0).
/// (Checked against cv2 5.1's impulse responses; computing the fraction in f32 is off by up to
/// 1e-7 per weight.)
fn linear_taps(src: usize, dst: usize) -> Taps {
    let scale = 1.0 / (dst as f64 / src as f64);
    let mut t = Taps {
        i0: Vec::with_capacity(dst),
        i1: Vec::with_capacity(dst),
        w0: Vec::with_capacity(dst),
        w1: Vec::with_capacity(dst),
    };
    let last = src as i64 - 1;
    for d in 0..dst {
        let mut f = (d as f64 + 0.5) * scale - 0.5;
        let mut s = f.floor() as i64;
        f -= s as f64;
        if s < 0 {
            f = 0.0;
            s = 0;
        }
        if s >= last {
            f = 0.0;
            s = last;
        }
        let s = s as usize;
        t.i0.push(s);
        t.i1.push((s + 1).min(src - 1));
        t.w0.push((1.0 - f) as f32);
        t.w1.push(f as f32);
    }
    t
}

/// Resizes an interleaved RGB8 image to channel-first float32 in `[0, 1]`:
/// `resize_linear(float(I)) / 255`.
fn resize_rgb8_chw(src: &[u8], sw: usize, xt: &Taps, yt: &Taps) -> Vec<f32> {
    let (ow, oh) = (xt.i0.len(), yt.i0.len());
    let plane = ow * oh;
    let mut out = vec![0f32; 3 * plane];
    let px =
        |y: usize, x: usize, c: usize| src.get((y * sw + x) * 3 + c).copied().unwrap_or(0) as f32;
    for oy in 0..oh {
        let (y0, y1, b0, b1) = (yt.i0[oy], yt.i1[oy], yt.w0[oy], yt.w1[oy]);
        for ox in 0..ow {
            let (x0, x1, a0, a1) = (xt.i0[ox], xt.i1[ox], xt.w0[ox], xt.w1[ox]);
            for c in 0..3 {
                let h0 = px(y0, x0, c) * a0 + px(y0, x1, c) * a1;
                let h1 = px(y1, x0, c) * a0 + px(y1, x1, c) * a1;
                out[c * plane + oy * ow + ox] = (h0 * b0 + h1 * b1) / 255.0;
            }
        }
    }
    out
}

/// The mask-aware target resize: `num = resize(t·v)`, `den = resize(v)`, mask `den ≥ 0.5`,
/// target `num / den` on the mask and 0 elsewhere. `t` is evaluated only at the taps.
fn resize_target(
    depth: &[f32],
    valid: &[bool],
    sw: usize,
    max_depth: f32,
    xt: &Taps,
    yt: &Taps,
) -> (Vec<f32>, Vec<f32>) {
    let (ow, oh) = (xt.i0.len(), yt.i0.len());
    let ln_max = max_depth.ln();
    let mut target = vec![0f32; ow * oh];
    let mut mask = vec![0f32; ow * oh];
    // (t·v, v) at one source pixel; a tap of weight 0 is skipped, which is exact since its
    // contribution t·0 = 0 adds nothing (and it halves the `ln` calls for DIODE's 768 -> 256).
    let tv = |y: usize, x: usize, weight: f32| -> (f32, f32) {
        if weight == 0.0 {
            return (0.0, 0.0);
        }
        let i = y * sw + x;
        match (valid.get(i), depth.get(i)) {
            (Some(true), Some(&d)) => (log_target(d, max_depth, ln_max), 1.0),
            _ => (0.0, 0.0),
        }
    };
    for oy in 0..oh {
        let (y0, y1, b0, b1) = (yt.i0[oy], yt.i1[oy], yt.w0[oy], yt.w1[oy]);
        for ox in 0..ow {
            let (x0, x1, a0, a1) = (xt.i0[ox], xt.i1[ox], xt.w0[ox], xt.w1[ox]);
            let (t00, v00) = tv(y0, x0, a0 * b0);
            let (t01, v01) = tv(y0, x1, a1 * b0);
            let (t10, v10) = tv(y1, x0, a0 * b1);
            let (t11, v11) = tv(y1, x1, a1 * b1);
            let den = (v00 * a0 + v01 * a1) * b0 + (v10 * a0 + v11 * a1) * b1;
            if den >= MASK_THRESHOLD {
                let num = (t00 * a0 + t01 * a1) * b0 + (t10 * a0 + t11 * a1) * b1;
                let i = oy * ow + ox;
                target[i] = num / den;
                mask[i] = 1.0;
            }
        }
    }
    (target, mask)
}

/// Resizes one float32 plane `[h, w]` to `[out_h, out_w]` with OpenCV `INTER_LINEAR` weights
/// (half-pixel centres, clamped borders), e.g. to bring a prediction to a target's size.
///
/// # Shapes
/// `plane` is row-major `[h, w]`; the result is `[out_h, out_w]`.
pub fn resize_linear(
    plane: &[f32],
    h: usize,
    w: usize,
    out_h: usize,
    out_w: usize,
) -> Result<Vec<f32>> {
    if h == 0 || w == 0 || out_h == 0 || out_w == 0 || plane.len() != h * w {
        return Err(Error::bad_input(format!(
            "resize_linear: plane of {} values is not a non-empty {h}×{w} array, or the output \
             {out_h}×{out_w} is empty",
            plane.len()
        )));
    }
    let xt = linear_taps(w, out_w);
    let yt = linear_taps(h, out_h);
    let mut out = vec![0f32; out_h * out_w];
    let px = |y: usize, x: usize| plane.get(y * w + x).copied().unwrap_or(0.0);
    for oy in 0..out_h {
        let (y0, y1, b0, b1) = (yt.i0[oy], yt.i1[oy], yt.w0[oy], yt.w1[oy]);
        for ox in 0..out_w {
            let (x0, x1, a0, a1) = (xt.i0[ox], xt.i1[ox], xt.w0[ox], xt.w1[ox]);
            let h0 = px(y0, x0) * a0 + px(y0, x1) * a1;
            let h1 = px(y1, x0) * a0 + px(y1, x1) * a1;
            out[oy * out_w + ox] = h0 * b0 + h1 * b1;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn taps_match_opencv_conventions() {
        // 1024 -> 256: source x = 4·dx + 1.5, halfway between two pixels.
        let t = linear_taps(1024, 256);
        assert_eq!((t.i0[0], t.i1[0], t.w0[0], t.w1[0]), (1, 2, 0.5, 0.5));
        assert_eq!((t.i0[255], t.i1[255]), (1021, 1022));
        // 768 -> 256: source y = 3·dy + 1, exactly on a pixel.
        let t = linear_taps(768, 256);
        assert_eq!((t.i0[10], t.w0[10], t.w1[10]), (31, 1.0, 0.0));
        // Upscaling clamps at both borders.
        let t = linear_taps(2, 8);
        assert_eq!((t.i0[0], t.w1[0]), (0, 0.0));
        assert_eq!((t.i0[7], t.i1[7], t.w1[7]), (1, 1, 0.0));
        // Identity.
        let t = linear_taps(5, 5);
        assert!(t.w1.iter().all(|&w| w == 0.0));
        assert_eq!(t.i0, vec![0, 1, 2, 3, 4]);
    }

    #[test]
    fn percentile_matches_numpy_examples() {
        // np.percentile(np.arange(11, dtype=np.float32), 99) == 9.9 (float32)
        let a: Vec<f32> = (0..11).map(|i| i as f32).collect();
        assert_eq!(percentile_linear(&a, 99.0), Some(9.9f32));
        // np.percentile(np.float32([3, 1, 2]), 50) == 2.0
        assert_eq!(percentile_linear(&[3.0, 1.0, 2.0], 50.0), Some(2.0));
        assert_eq!(percentile_linear(&[7.0], 99.0), Some(7.0));
        assert_eq!(percentile_linear(&[], 99.0), None);
        assert_eq!(percentile_linear(&[1.0, f32::NAN], 99.0), None);
    }

    #[test]
    fn selection_matches_sorting() {
        let mut x = 12345u32;
        let mut data: Vec<f32> = (0..50_000)
            .map(|i| {
                x = x.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                let v = (x >> 8) as f32 / (1 << 24) as f32;
                if i % 7 == 0 {
                    -v * 3.0
                } else if i % 11 == 0 {
                    0.0
                } else {
                    v * 400.0
                }
            })
            .collect();
        data.extend([f32::INFINITY, f32::NEG_INFINITY, 5.0, 5.0, 5.0]);
        let mut sorted = data.clone();
        sorted.sort_by(f32::total_cmp);
        let n = data.len();
        for (lo, hi) in [(0, 1), (10, 11), (49_499, 49_500), (n - 2, n - 1), (n - 1, n - 1)] {
            assert_eq!(select_pair(&data, lo, hi), (sorted[lo], sorted[hi]), "{lo}");
        }
        // Adversarial for the sampled threshold: the top values sit exactly on the sampled grid.
        let spiky: Vec<f32> = (0..8192).map(|i| if i % 16 == 0 { 100.0 } else { 1.0 }).collect();
        let mut s2 = spiky.clone();
        s2.sort_by(f32::total_cmp);
        assert_eq!(select_pair(&spiky, 8100, 8101), (s2[8100], s2[8101]));
        let same = vec![2.5f32; 10_000];
        assert_eq!(select_pair(&same, 9898, 9899), (2.5, 2.5));
    }

    #[test]
    fn log_target_is_the_clipped_definition() {
        let m = 20.0f32;
        assert_eq!(log_target(0.0, m, m.ln()), 0.1); // clip(ln 0.1) -> lower log bound 0.1
        assert_eq!(log_target(1.0, m, m.ln()), 0.1); // ln 1 = 0 < 0.1
        assert_eq!(log_target(5.0, m, m.ln()), 5f32.ln());
        assert_eq!(log_target(500.0, m, m.ln()), m.ln());
    }

    #[test]
    fn invalid_pixels_never_leak() {
        // A 4×4 depth map whose right half is invalid and holds garbage.
        let mut depth = vec![1e6f32; 16];
        let mut valid = vec![false; 16];
        for y in 0..4 {
            for x in 0..2 {
                depth[y * 4 + x] = 10.0;
                valid[y * 4 + x] = true;
            }
        }
        let xt = linear_taps(4, 3);
        let yt = linear_taps(4, 3);
        let (t, m) = resize_target(&depth, &valid, 4, 300.0, &xt, &yt);
        for (tv, mv) in t.iter().zip(&m) {
            if *mv > 0.0 {
                assert!((tv - 10f32.ln()).abs() < 1e-6, "{tv}");
            } else {
                assert_eq!(*tv, 0.0);
            }
        }
        assert!(m.contains(&0.0) && m.contains(&1.0));
    }

    #[test]
    fn flip_mirrors_every_plane() {
        let mut ex = Example {
            stem: "s".into(),
            height: 1,
            width: 3,
            image: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0],
            target: vec![1.0, 2.0, 3.0],
            mask: vec![1.0, 0.0, 0.0],
            max_depth: 1.0,
            right: Vec::new(),
        };
        ex.flip_horizontal();
        assert_eq!(ex.image, vec![3.0, 2.0, 1.0, 6.0, 5.0, 4.0, 9.0, 8.0, 7.0]);
        assert_eq!(ex.target, vec![3.0, 2.0, 1.0]);
        assert_eq!(ex.mask, vec![0.0, 0.0, 1.0]);
    }

    #[test]
    fn stereo_flip_mirrors_and_swaps_the_views() {
        let mut ex = Example {
            stem: "s".into(),
            height: 1,
            width: 2,
            image: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            target: vec![1.0, 2.0],
            mask: vec![1.0, 1.0],
            max_depth: 1.0,
            right: vec![7.0, 8.0, 9.0, 10.0, 11.0, 12.0],
        };
        ex.flip_stereo();
        assert_eq!(ex.image, vec![8.0, 7.0, 10.0, 9.0, 12.0, 11.0]);
        assert_eq!(ex.right, vec![2.0, 1.0, 4.0, 3.0, 6.0, 5.0]);
        assert_eq!(ex.mask, vec![0.0, 0.0]);
    }
}
