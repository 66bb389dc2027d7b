//! Depth Anything V2's training preprocessing (the official `metric_depth` recipe): depth in
//! metres as the target, the image resized with its aspect ratio kept so that both sides are at
//! least the training size (a multiple of 14), then a square crop of the training size.
//!
//! Upstream (`metric_depth/dataset/transform.py` and `hypersim.py`, Depth-Anything-V2 a561b84):
//! - `Resize(keep_aspect_ratio=True, ensure_multiple_of=14, resize_method="lower_bound")`: the
//!   larger of the two scales, each side then rounded to a multiple of 14 with numpy's
//!   half-to-even `round` (up instead when that falls below the size) — [`resized_size`];
//! - the image as float in `[0, 1]` resized with OpenCV `INTER_CUBIC` (Keys, a = −0.75,
//!   half-pixel centres, replicated borders; values may overshoot `[0, 1]` as upstream's do);
//!   depth and mask with `INTER_NEAREST` (`floor(x · src / dst)`);
//! - `Crop(size)`: `h_start = randint(0, h − size + 1)` and likewise for `w`, drawn here from the
//!   loader's seed ([`CropOffset`]); validation takes the centre crop (upstream validates whole
//!   images one at a time; batching needs one size).
//!
//! The ImageNet normalisation is the model's first step, not the loader's, so that flips and
//! colour augmentation act on `[0, 1]` images as for the U-Net.

use super::diode::RawSample;
use super::target::Example;
use crate::transform::official::{cubic_rgb_chw, cubic_taps};

pub use crate::transform::official::resized_size;

/// Where a crop starts, as fractions in `[0, 1)` of the free room along each axis: the start
/// is `floor(u · (room + 1))`, i.e. uniform over `0..=room` for a uniform `u`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CropOffset {
    /// Vertical fraction.
    pub y: f64,
    /// Horizontal fraction.
    pub x: f64,
}

impl CropOffset {
    /// The centre crop (validation).
    pub const CENTRE: CropOffset = CropOffset { y: 0.5, x: 0.5 };

    fn start(u: f64, room: usize) -> usize {
        ((u.clamp(0.0, 1.0) * (room + 1) as f64).floor() as usize).min(room)
    }
}

/// OpenCV's `INTER_NEAREST` source index along one axis.
fn nearest_taps(src: usize, dst: usize) -> Vec<usize> {
    let scale = 1.0 / (dst as f64 / src as f64);
    (0..dst).map(|d| ((d as f64 * scale).floor() as usize).min(src - 1)).collect()
}

/// The training example of `raw` for a crop of `size × size` at `offset`: the image resized
/// and cropped (see the [module docs](self)), depth in metres as the target (0 where invalid)
/// and the validity mask (the sample's mask and a positive, finite depth).
///
/// # Errors
/// An image smaller than the crop on either side (upscaling it would train on blur), or a
/// `size` that is no multiple of `multiple`.
pub fn crop_sample(
    raw: &RawSample,
    size: usize,
    multiple: usize,
    offset: CropOffset,
) -> std::result::Result<Example, String> {
    let (h, w) = (raw.height, raw.width);
    if size == 0 || multiple == 0 || !size.is_multiple_of(multiple) {
        return Err(format!("the training size {size} is not a positive multiple of {multiple}"));
    }
    if h < size || w < size {
        return Err(format!(
            "the image is {w}×{h}, smaller than the {size}×{size} training crop; use a \
             smaller --img-size (a multiple of {multiple}) or larger images"
        ));
    }
    let n = h * w;
    if raw.image.as_raw().len() != n * 3 || raw.depth.len() != n || raw.mask.len() != n {
        return Err(format!("inconsistent raw sample sizes for {w}×{h}"));
    }
    let (rh, rw) = resized_size(h, w, size, multiple);
    let (y0, x0) = (CropOffset::start(offset.y, rh - size), CropOffset::start(offset.x, rw - size));
    let rows = &cubic_taps(h, rh)[y0..y0 + size];
    let cols = &cubic_taps(w, rw)[x0..x0 + size];
    let image = cubic_rgb_chw(raw.image.as_raw(), w, rows, cols);
    let ny = &nearest_taps(h, rh)[y0..y0 + size];
    let nx = &nearest_taps(w, rw)[x0..x0 + size];
    let mut target = vec![0f32; size * size];
    let mut mask = vec![0f32; size * size];
    let mut deepest = 0f32;
    for (oy, &sy) in ny.iter().enumerate() {
        for (ox, &sx) in nx.iter().enumerate() {
            let i = sy * w + sx;
            let d = raw.depth[i];
            if raw.mask[i] && d.is_finite() && d > 0.0 {
                target[oy * size + ox] = d;
                mask[oy * size + ox] = 1.0;
                deepest = deepest.max(d);
            }
        }
    }
    Ok(Example {
        stem: raw.stem.clone(),
        height: size,
        width: size,
        image,
        target,
        mask,
        max_depth: deepest,
        right: Vec::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_taps_floor() {
        assert_eq!(nearest_taps(4, 8), vec![0, 0, 1, 1, 2, 2, 3, 3]);
        assert_eq!(nearest_taps(8, 3), vec![0, 2, 5]);
    }

    #[test]
    fn crops_land_where_asked_and_refuse_small_images() {
        let (h, w) = (28, 42);
        let mut image = image::RgbImage::new(w as u32, h as u32);
        for (x, y, p) in image.enumerate_pixels_mut() {
            *p = image::Rgb([(x * 6) as u8, (y * 9) as u8, 7]);
        }
        let depth: Vec<f32> = (0..h * w).map(|i| 1.0 + (i % w) as f32).collect();
        let mut mask = vec![true; h * w];
        mask[0] = false;
        let raw = RawSample { stem: "s".into(), height: h, width: w, image, depth, mask };
        // Same scale (28 → 28): the crop is a window of the source.
        let left = crop_sample(&raw, 28, 14, CropOffset { y: 0.0, x: 0.0 }).unwrap();
        let right = crop_sample(&raw, 28, 14, CropOffset { y: 0.0, x: 0.999 }).unwrap();
        assert_eq!((left.target[1], right.target[0]), (2.0, 15.0));
        assert_eq!((left.mask[0], left.target[0]), (0.0, 0.0));
        assert!((right.image[0] - (14.0 * 6.0) / 255.0).abs() < 1e-6);
        assert_eq!(right.max_depth, 42.0);
        let e = crop_sample(&raw, 42, 14, CropOffset::CENTRE).unwrap_err();
        assert!(e.contains("42×28") && e.contains("smaller than the 42×42"), "{e}");
        assert!(crop_sample(&raw, 20, 14, CropOffset::CENTRE).is_err());
    }
}
