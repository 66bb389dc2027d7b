//! The DIODE writer: one view as `<stem>.png`, `<stem>_depth.npy` and `<stem>_depth_mask.npy`.

use std::path::Path;

use super::render::Render;
use crate::data::diode::{DEPTH_SUFFIX, IMAGE_SUFFIX, MASK_SUFFIX};
use crate::{Error, Result};

/// Writes `<stem>.png`, `<stem>_depth.npy` ([h, w, 1]) and `<stem>_depth_mask.npy` ([h, w]).
pub fn write_render(dir: &Path, stem: &str, r: &Render) -> Result<()> {
    use image::ImageEncoder;
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let png_path = dir.join(format!("{stem}{IMAGE_SUFFIX}"));
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut png,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Adaptive,
    )
    .write_image(&r.rgb, r.width as u32, r.height as u32, image::ExtendedColorType::Rgb8)
    .map_err(|e| Error::image(&png_path, format!("cannot encode PNG: {e}")))?;
    crate::fsutil::write_bytes_atomic(&png_path, &png)?;
    let depth_path = dir.join(format!("{stem}{DEPTH_SUFFIX}"));
    crate::npy::write_npy_f32(&depth_path, &[r.height, r.width, 1], &r.depth)?;
    let mask_path = dir.join(format!("{stem}{MASK_SUFFIX}"));
    crate::npy::write_npy_f32(&mask_path, &[r.height, r.width], &r.mask)
}
