//! Preprocessing and post-processing of the transformers `depth-estimation` pipeline, bit-exact.
//!
//! Reproduces `DPTImageProcessor` (transformers 5.27.1, torchvision backend, CPU) and the
//! pipeline's post-processing (`docs/reference/depth-anything-v2.md` §3 and §5):
//!
//! 1. [`target_size`]: the keep-aspect, multiple-of-14 size rule (§3.2).
//! 2. [`resize_antialias_u8`]: torch's uint8 antialiased bicubic resize (§3.3).
//! 3. [`preprocess`]: size rule, resize, fused rescale + normalise (§3.4), optional padding, into
//!    CHW float32 [`PixelValues`] that are bit-identical to the pipeline's `pixel_values`.
//! 4. [`resize_bicubic`]: `F.interpolate(mode="bicubic", align_corners=False)` in f32, for
//!    resizing `predicted_depth` back to the image size and for the position-embedding table.
//! 5. [`depth_to_u8`]: the pipeline's `depth` image (min-max, ×255, truncation).
//!
//! [`official`]: the original repositories' other rule (OpenCV cubic, lower bound), for
//! Depth Anything V2's training crops and Video Depth Anything.

pub(crate) mod bicubic;
pub mod official;
mod resize;

use std::path::Path;

use image::RgbImage;
use serde::{Deserialize, Deserializer, Serialize};

pub use bicubic::resize_bicubic;
pub use resize::{resize_antialias_u8, Filter};

use crate::{Error, Result};

/// ImageNet channel means, the Depth Anything V2 `image_mean`.
pub const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations, the Depth Anything V2 `image_std`.
pub const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];

/// `size` of a `preprocessor_config.json`: the target of the size rule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ImageSize {
    /// Target height in pixels.
    pub height: usize,
    /// Target width in pixels.
    pub width: usize,
}

/// The keys of a `DPTImageProcessor` `preprocessor_config.json`
/// (`docs/reference/depth-anything-v2.md` §2.3).
///
/// Missing keys take the Depth Anything V2 values ([`ProcessorConfig::default`]); unknown keys
/// (`image_processor_type`, `_valid_processor_keys`, ...) are ignored. Upstream:
/// `transformers/models/dpt/image_processing_dpt.py`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ProcessorConfig {
    /// Resize at all; when false the image keeps its size.
    pub do_resize: bool,
    /// Target of the size rule (518 × 518 for Depth Anything V2).
    pub size: ImageSize,
    /// Scale both sides by the factor closest to 1 instead of stretching to `size`.
    pub keep_aspect_ratio: bool,
    /// Each output side is rounded (ties to even) to a multiple of this (14, the patch size).
    pub ensure_multiple_of: usize,
    /// PIL resample code: 3 = bicubic, 2 = bilinear (both antialiased; no other is supported).
    pub resample: u32,
    /// Multiply by `rescale_factor`.
    pub do_rescale: bool,
    /// Usually 1/255.
    pub rescale_factor: f64,
    /// Subtract `image_mean` and divide by `image_std`.
    pub do_normalize: bool,
    /// Per-channel mean (one value is used for all three channels).
    #[serde(deserialize_with = "one_or_many")]
    pub image_mean: Vec<f64>,
    /// Per-channel standard deviation (one value is used for all three channels).
    #[serde(deserialize_with = "one_or_many")]
    pub image_std: Vec<f64>,
    /// Centre-pad with zeros to a multiple of `size_divisor` after normalisation.
    pub do_pad: bool,
    /// The padding multiple; required when `do_pad` is true.
    pub size_divisor: Option<usize>,
}

impl Default for ProcessorConfig {
    /// The Depth Anything V2 `preprocessor_config.json` (every V2 `-hf` repository).
    fn default() -> Self {
        ProcessorConfig {
            do_resize: true,
            size: ImageSize { height: 518, width: 518 },
            keep_aspect_ratio: true,
            ensure_multiple_of: 14,
            resample: 3,
            do_rescale: true,
            rescale_factor: 1.0 / 255.0,
            do_normalize: true,
            image_mean: IMAGENET_MEAN.to_vec(),
            image_std: IMAGENET_STD.to_vec(),
            do_pad: false,
            size_divisor: None,
        }
    }
}

fn one_or_many<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<Vec<f64>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum OneOrMany {
        One(f64),
        Many(Vec<f64>),
    }
    Ok(match OneOrMany::deserialize(d)? {
        OneOrMany::One(v) => vec![v],
        OneOrMany::Many(v) => v,
    })
}

impl ProcessorConfig {
    /// Reads and validates a `preprocessor_config.json`.
    ///
    /// # Errors
    /// [`Error::Io`] when the file cannot be read, [`Error::Config`] (naming the file) when it
    /// is not valid JSON, has a key of the wrong type, or fails [`ProcessorConfig::validate`].
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = crate::fsutil::read_json_text(path)?;
        Self::from_json(&text).map_err(|m| Error::config(path, m))
    }

    /// Parses and validates the text of a `preprocessor_config.json`; the error is a message.
    pub fn from_json(text: &str) -> std::result::Result<Self, String> {
        let cfg: ProcessorConfig =
            serde_json::from_str(text).map_err(|e| format!("invalid preprocessor config: {e}"))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks the values this implementation can honour exactly; the error is a message.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.do_resize {
            if Filter::from_pil(self.resample).is_none() {
                return Err(format!(
                    "unsupported resample {} (only 2 = bilinear and 3 = bicubic are implemented)",
                    self.resample
                ));
            }
            if self.ensure_multiple_of == 0 {
                return Err("ensure_multiple_of must be at least 1".into());
            }
            if self.size.height == 0 || self.size.width == 0 {
                return Err(format!(
                    "size must be positive, got {}x{}",
                    self.size.height, self.size.width
                ));
            }
        }
        if self.do_rescale && !(self.rescale_factor.is_finite() && self.rescale_factor != 0.0) {
            return Err(format!(
                "rescale_factor must be finite and non-zero, got {}",
                self.rescale_factor
            ));
        }
        if self.do_normalize {
            for (name, v) in [("image_mean", &self.image_mean), ("image_std", &self.image_std)] {
                if v.len() != 1 && v.len() != 3 {
                    return Err(format!("{name} must have 1 or 3 values, got {}", v.len()));
                }
                if v.iter().any(|x| !x.is_finite()) {
                    return Err(format!("{name} has a non-finite value: {v:?}"));
                }
            }
            if self.image_std.contains(&0.0) {
                return Err(format!("image_std must not contain zero: {:?}", self.image_std));
            }
        }
        if self.do_pad && !matches!(self.size_divisor, Some(d) if d > 0) {
            return Err("do_pad is true but size_divisor is missing or zero".into());
        }
        Ok(())
    }

    /// The resampling filter named by `resample`.
    pub fn filter(&self) -> Result<Filter> {
        Filter::from_pil(self.resample).ok_or_else(|| {
            Error::unsupported(format!(
                "resample {} (2, bilinear, and 3, bicubic, are implemented)",
                self.resample
            ))
        })
    }
}

/// The output size `(height, width)` of the processor for an image of `height × width`
/// (`docs/reference/depth-anything-v2.md` §3.2), computed in f64 in the processor's order with
/// ties-to-even rounding.
///
/// With `keep_aspect_ratio`, the side whose scale to `size` is closest to 1 is fitted (a tie
/// fits the height) and the other keeps the same scale; each side is then rounded to a multiple
/// of `ensure_multiple_of`. W×H 1036×1078 gives 532×518. Without `do_resize` the size is
/// unchanged.
///
/// # Errors
/// [`Error::BadInput`] for an empty image, an invalid config, or a side that rounds to 0 (the
/// processor raises there too, e.g. W×H 10000×100).
pub fn target_size(height: usize, width: usize, cfg: &ProcessorConfig) -> Result<(usize, usize)> {
    if height == 0 || width == 0 {
        return Err(Error::bad_input(format!("image has no pixels ({height}x{width})")));
    }
    if !cfg.do_resize {
        return Ok((height, width));
    }
    cfg.validate().map_err(|m| Error::bad_input(format!("invalid processor config: {m}")))?;
    let (h_in, w_in) = (height as f64, width as f64);
    let mut sh = cfg.size.height as f64 / h_in;
    let mut sw = cfg.size.width as f64 / w_in;
    if cfg.keep_aspect_ratio {
        if (1.0 - sw).abs() < (1.0 - sh).abs() {
            sh = sw;
        } else {
            sw = sh;
        }
    }
    let m = cfg.ensure_multiple_of as f64;
    let constrain = |v: f64| (v / m).round_ties_even() * m;
    let (h, w) = (constrain(sh * h_in), constrain(sw * w_in));
    if !(h >= 1.0 && w >= 1.0) {
        return Err(Error::bad_input(format!(
            "image of {height}x{width} (HxW) would be resized to {h}x{w}: too elongated for a \
             target of {}x{} in multiples of {}",
            cfg.size.height, cfg.size.width, cfg.ensure_multiple_of
        )));
    }
    if !(h <= u32::MAX as f64 && w <= u32::MAX as f64) {
        return Err(Error::bad_input(format!("resized size {h}x{w} is too large")));
    }
    Ok((h as usize, w as usize))
}

/// The `(H, W)` of [`preprocess`]'s output for an image of `height × width`: [`target_size`],
/// then the padding to multiples of `size_divisor` when `do_pad`. Images with the same input
/// size can run through the network as one batch.
///
/// # Errors
/// Those of [`target_size`] (an empty image, an invalid config, a side that rounds to 0).
pub fn input_size(height: usize, width: usize, cfg: &ProcessorConfig) -> Result<(usize, usize)> {
    let (h, w) = target_size(height, width, cfg)?;
    Ok(match (cfg.do_pad, cfg.size_divisor) {
        (true, Some(d)) if d > 0 => (padded(h, d), padded(w, d)),
        _ => (h, w),
    })
}

/// `n` rounded up to a multiple of `divisor` (the processor's `pad_image`).
fn padded(n: usize, divisor: usize) -> usize {
    n.div_ceil(divisor) * divisor
}

/// The model input: one image as CHW float32, RGB.
#[derive(Debug, Clone, PartialEq)]
pub struct PixelValues {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// `3 × height × width` values, channel-major (R plane, then G, then B).
    pub data: Vec<f32>,
}

/// The per-channel `(mean, std)` in f32, fused with the rescale factor as the processor fuses
/// them (`mean · (1/rescale_factor)` rounded to f32), or `None` when there is no normalisation.
fn channel_norm(cfg: &ProcessorConfig) -> Option<[(f32, f32); 3]> {
    if !cfg.do_normalize {
        return None;
    }
    let pick = |v: &[f64], c: usize| v.get(c).or_else(|| v.first()).copied().unwrap_or(0.0) as f32;
    let factor = if cfg.do_rescale { (1.0 / cfg.rescale_factor) as f32 } else { 1.0 };
    Some(std::array::from_fn(|c| {
        let (m, s) = (pick(&cfg.image_mean, c), pick(&cfg.image_std, c));
        if cfg.do_rescale {
            (m * factor, s * factor)
        } else {
            (m, s)
        }
    }))
}

/// Preprocesses an RGB image exactly as `DPTImageProcessor` (torchvision backend) does:
/// [`target_size`], [`resize_antialias_u8`] (skipped when the size is unchanged), then
/// `(x − mean′) / std′` in f32 with `mean′ = f32(mean)·f32(1/rescale_factor)` (a true division),
/// then centre zero-padding when `do_pad`. Bit-identical to the pipeline's `pixel_values`.
///
/// # Shapes
/// `img` is `h × w` RGB; the result is `[3, H, W]` with `(H, W)` from [`target_size`] (plus
/// padding).
///
/// # Errors
/// [`Error::BadInput`] for an invalid config, an empty image, or a side that rounds to 0.
pub fn preprocess(img: &RgbImage, cfg: &ProcessorConfig) -> Result<PixelValues> {
    cfg.validate().map_err(|m| Error::bad_input(format!("invalid processor config: {m}")))?;
    let (h, w) = (img.height() as usize, img.width() as usize);
    let (th, tw) = target_size(h, w, cfg)?;
    let resized;
    let img = if (th, tw) != (h, w) {
        resized = resize_antialias_u8(img, th, tw, cfg.filter()?);
        &resized
    } else {
        img
    };
    let plane = th * tw;
    let mut data = vec![0f32; 3 * plane];
    let norm = channel_norm(cfg);
    let rescale = cfg.rescale_factor as f32;
    let (r, gb) = data.split_at_mut(plane);
    let (g, b) = gb.split_at_mut(plane);
    let pixels = img.as_raw().chunks_exact(3);
    let planes = r.iter_mut().zip(g.iter_mut()).zip(b.iter_mut());
    for (((r, g), b), px) in planes.zip(pixels) {
        let v = [f32::from(px[0]), f32::from(px[1]), f32::from(px[2])];
        let out = match norm {
            // A true division, as torch's `normalize` does (not a multiply by 1/std).
            Some(n) => std::array::from_fn(|c| (v[c] - n[c].0) / n[c].1),
            None if cfg.do_rescale => v.map(|x| x * rescale),
            None => v,
        };
        (*r, *g, *b) = (out[0], out[1], out[2]);
    }
    let pv = PixelValues { height: th, width: tw, data };
    match (cfg.do_pad, cfg.size_divisor) {
        (true, Some(d)) if d > 0 => Ok(pad_center(pv, d)),
        _ => Ok(pv),
    }
}

/// Centre zero-padding to multiples of `divisor` (`DPTImageProcessor.pad_image`): the smaller
/// half of the padding goes on the top / left.
fn pad_center(pv: PixelValues, divisor: usize) -> PixelValues {
    let (nh, nw) = (padded(pv.height, divisor), padded(pv.width, divisor));
    if (nh, nw) == (pv.height, pv.width) {
        return pv;
    }
    let (top, left) = ((nh - pv.height) / 2, (nw - pv.width) / 2);
    let mut data = vec![0f32; 3 * nh * nw];
    let plane = pv.height * pv.width;
    for c in 0..3 {
        for y in 0..pv.height {
            let src = c * plane + y * pv.width;
            let dst = c * nh * nw + (y + top) * nw + left;
            if let (Some(s), Some(d)) =
                (pv.data.get(src..src + pv.width), data.get_mut(dst..dst + pv.width))
            {
                d.copy_from_slice(s);
            }
        }
    }
    PixelValues { height: nh, width: nw, data }
}

/// The pipeline's `depth` image (`docs/reference/depth-anything-v2.md` §5.2):
/// `(d − min) / (max − min)`, then `× 255`, in f32, then truncated toward zero to u8.
///
/// NaN values are ignored for the min and max and give 0. When every value is equal, or the
/// range is not finite (±∞, overflow, no finite value), the result is all zeros (numpy yields
/// NaN there, which casts to 0).
///
/// # Shapes
/// Any shape; the result has one byte per input value, in the same order.
pub fn depth_to_u8(depth: &[f32]) -> Vec<u8> {
    let (min, max) = depth
        .iter()
        .filter(|v| !v.is_nan())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    let range = max - min;
    if !(range.is_finite() && range > 0.0) {
        return vec![0; depth.len()];
    }
    // `as u8` truncates toward zero and maps NaN to 0; the values lie in [0, 255].
    depth.iter().map(|&d| ((d - min) / range * 255.0) as u8).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fused_constants_match_the_spec() {
        let n = channel_norm(&ProcessorConfig::default()).unwrap();
        let got: Vec<f64> = n.iter().flat_map(|&(m, s)| [f64::from(m), f64::from(s)]).collect();
        let want = [
            123.675_003_051_757_81,
            58.395_000_457_763_67,
            116.279_998_779_296_88,
            57.120_002_746_582_03,
            103.529_998_779_296_88,
            57.375,
        ];
        assert_eq!(got, want);
    }

    #[test]
    fn size_rule_examples() {
        let cfg = ProcessorConfig::default();
        // (W, H) -> (H, W), `docs/reference/depth-anything-v2.md` §3.5.
        let cases = [
            ((1024, 768), (518, 686)),
            ((640, 480), (518, 686)),
            ((1920, 1080), (518, 924)),
            ((320, 240), (392, 518)),
            ((4032, 3024), (518, 686)),
            ((3024, 4032), (686, 518)),
            ((700, 518), (518, 700)),
            ((1022, 1036), (532, 518)),
            ((1036, 1078), (532, 518)),
            ((14, 14), (518, 518)),
            ((100, 7000), (518, 14)),
            ((2000, 100), (28, 518)),
        ];
        for ((w, h), want) in cases {
            assert_eq!(target_size(h, w, &cfg).unwrap(), want, "W x H = {w} x {h}");
        }
        assert!(target_size(100, 10000, &cfg).is_err());
        assert!(target_size(0, 5, &cfg).is_err());
    }

    #[test]
    fn input_size_is_what_preprocess_makes() {
        let plain = ProcessorConfig::default();
        let padded = ProcessorConfig {
            do_pad: true,
            size_divisor: Some(32),
            ensure_multiple_of: 1,
            ..ProcessorConfig::default()
        };
        for cfg in [&plain, &padded] {
            for (w, h) in [(64, 48), (37, 91), (14, 14)] {
                let pv = preprocess(&RgbImage::new(w, h), cfg).unwrap();
                let got = input_size(h as usize, w as usize, cfg).unwrap();
                assert_eq!(got, (pv.height, pv.width), "{w}x{h}, pad {}", cfg.do_pad);
            }
        }
        assert!(input_size(100, 10000, &plain).is_err());
    }

    #[test]
    fn config_defaults_and_validation() {
        let cfg = ProcessorConfig::from_json("{}").unwrap();
        assert_eq!(cfg, ProcessorConfig::default());
        let cfg = ProcessorConfig::from_json(r#"{"image_mean": 0.5, "image_std": [0.5], "x": 1}"#)
            .unwrap();
        assert_eq!(cfg.image_mean, vec![0.5]);
        for bad in [
            r#"{"resample": 1}"#,
            r#"{"image_mean": [0.1, 0.2]}"#,
            r#"{"image_std": [0.1, 0.0, 0.2]}"#,
            r#"{"do_pad": true}"#,
            r#"{"ensure_multiple_of": 0}"#,
            r#"{"size": {"shortest_edge": 518}}"#,
            r#"{"do_resize": "yes"}"#,
            "not json",
        ] {
            assert!(ProcessorConfig::from_json(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn depth_u8_edges() {
        assert_eq!(depth_to_u8(&[1.0, 2.0, 3.0]), vec![0, 127, 255]);
        assert_eq!(depth_to_u8(&[4.0; 5]), vec![0; 5]);
        assert_eq!(depth_to_u8(&[f32::NAN, 0.0, 1.0]), vec![0, 0, 255]);
        assert_eq!(depth_to_u8(&[f32::NAN; 3]), vec![0; 3]);
        assert_eq!(depth_to_u8(&[f32::INFINITY, 0.0]), vec![0, 0]);
        assert!(depth_to_u8(&[]).is_empty());
    }
}
