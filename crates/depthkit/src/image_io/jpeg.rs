//! JPEG decoding bit-identical to Pillow's.
//!
//! Pillow decodes JPEG with libjpeg-turbo at its defaults (accurate integer "islow" IDCT,
//! fancy chroma upsampling, libjpeg's own guess of the colour space from the JFIF / Adobe
//! markers and component ids). The `mozjpeg` crate builds mozjpeg, a libjpeg-turbo fork whose
//! decoder is libjpeg-turbo's, from its C sources (no SIMD, so no nasm and no cmake); with the
//! same defaults it produces the same pixels, which `tests/jpeg.rs` checks against Pillow.
//!
//! What Pillow then does with the decoder's output, reproduced here:
//! - 1 component (mode `L`): grey replicated into R, G and B by `convert("RGB")`.
//! - 3 components: libjpeg's RGB output (YCbCr converted, or RGB as stored).
//! - 4 components (mode `CMYK`): libjpeg's CMYK output (YCCK converted), **inverted** (Pillow
//!   always assumes Adobe's inverted CMYK, raw mode `CMYK;I`), then Pillow's `cmyk2rgb`.
//! - Any other component count or a precision other than 8 bits is an error, as in Pillow.
//! - Orientation: the EXIF orientation of the first `Exif` APP1 segment (later ones appended,
//!   as Pillow does), else `tiff:Orientation` from the XMP packet, as `Image.getexif` does.
//!
//! libjpeg reports fatal errors through an error handler that unwinds (mozjpeg-sys's
//! `unwinding` feature); they are caught here and returned as errors, so a corrupt file never
//! aborts the process. Warnings (corrupt but decodable data) are ignored, as Pillow ignores them.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

use image::metadata::Orientation;
use image::{DynamicImage, RgbImage};
use mozjpeg::{ColorSpace, Decompress, Marker};

use super::{check_limits, ImageLimits};
use crate::{Error, Result};

/// Decodes a complete JPEG stream as upright RGB8, as Pillow's `open` + `exif_transpose` +
/// `convert("RGB")` does.
pub(super) fn load_rgb(bytes: &[u8], name: &Path, limits: &ImageLimits) -> Result<RgbImage> {
    let decoded = catch_unwind(AssertUnwindSafe(|| decode(bytes, name, limits)));
    let (rgb, orientation) = match decoded {
        Ok(r) => r?,
        Err(payload) => {
            let msg = payload
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| payload.downcast_ref::<&str>().copied())
                .unwrap_or("libjpeg error");
            return Err(Error::image(name, format!("cannot decode JPEG image: {msg}")));
        }
    };
    let mut img = DynamicImage::ImageRgb8(rgb);
    img.apply_orientation(orientation);
    Ok(img.into_rgb8())
}

/// The decode proper; libjpeg's fatal errors unwind out of it.
fn decode(bytes: &[u8], name: &Path, limits: &ImageLimits) -> Result<(RgbImage, Orientation)> {
    let fail = |e: std::io::Error| Error::image(name, format!("cannot decode JPEG image: {e}"));
    // APP1 holds both EXIF and XMP.
    let dec = Decompress::with_markers(&[Marker::APP(1)]).from_mem(bytes).map_err(fail)?;
    let (width, height) = dec.size();
    let (Ok(w), Ok(h)) = (u32::try_from(width), u32::try_from(height)) else {
        return Err(Error::image(name, format!("image claims {width}x{height} pixels")));
    };
    let components = dec.components().len();
    if !matches!(components, 1 | 3 | 4) {
        return Err(Error::image(name, format!("cannot handle {components}-layer JPEG images")));
    }
    // The output rows plus, for a progressive file, libjpeg's whole-image coefficient buffer
    // (2 bytes a sample at most): checked before libjpeg allocates either.
    let samples = u64::from(w) * u64::from(h) * components as u64;
    check_limits(name, w, h, samples.saturating_mul(3), limits)?;
    let orientation = orientation(dec.markers().map(|m| m.data));

    let cmyk = components == 4;
    let out_space = if cmyk { ColorSpace::JCS_CMYK } else { ColorSpace::JCS_RGB };
    let mut started = dec.to_colorspace(out_space).map_err(fail)?;
    let pixels: Vec<u8> = started.read_scanlines().map_err(fail)?;
    started.finish().map_err(fail)?;
    let rgb = if cmyk { cmyk_to_rgb(&pixels) } else { pixels };
    let img = RgbImage::from_raw(w, h, rgb)
        .ok_or_else(|| Error::image(name, "JPEG decoder returned too few pixels"))?;
    Ok((img, orientation))
}

/// Pillow's CMYK path: libjpeg's CMYK samples are read inverted (`CMYK;I`), then
/// `cmyk2rgb` gives `nk − nk·c'/255` per channel with `nk = 255 − k'`, rounded by its
/// `MULDIV255`. With `c' = 255 − c` and `k' = 255 − k` that is `k − (255 − c)·k/255`.
fn cmyk_to_rgb(cmyk: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(cmyk.len() / 4 * 3);
    for px in cmyk.chunks_exact(4) {
        let nk = i32::from(px[3]);
        for &c in &px[..3] {
            let t = (255 - i32::from(c)) * nk + 128;
            let v = nk - (((t >> 8) + t) >> 8);
            out.push(v.clamp(0, 255) as u8);
        }
    }
    out
}

/// The orientation Pillow's `exif_transpose` applies, from the APP1 segments in file order.
fn orientation<'a>(app1: impl Iterator<Item = &'a [u8]>) -> Orientation {
    let mut exif: Option<Vec<u8>> = None;
    let mut xmp: Option<&[u8]> = None;
    for seg in app1 {
        if let Some(tiff) = seg.strip_prefix(b"Exif\0\0") {
            // Pillow keeps the first segment and appends the TIFF data of later ones.
            exif.get_or_insert_with(Vec::new).extend_from_slice(tiff);
        } else if let Some(packet) = seg.strip_prefix(b"http://ns.adobe.com/xap/1.0/\0") {
            // The last XMP packet wins, as in Pillow's `info["xmp"]`.
            xmp = Some(packet);
        }
    }
    let value = match exif.as_deref().and_then(exif_orientation) {
        Some(v) => Some(v),
        None => xmp.and_then(xmp_orientation),
    };
    // Values outside 1..=8 leave the image as it is, as in `exif_transpose`.
    value
        .and_then(|v| u8::try_from(v).ok())
        .and_then(Orientation::from_exif)
        .unwrap_or(Orientation::NoTransforms)
}

/// The Orientation tag (0x0112) of a TIFF structure's first IFD, if present and readable.
fn exif_orientation(tiff: &[u8]) -> Option<u32> {
    let tiff = super::exif::Tiff::parse(tiff)?;
    tiff.integer(tiff.ifd0()?, 0x0112)
}

/// Pillow's XMP fallback: the first `tiff:Orientation="D"` or `tiff:Orientation>D`.
fn xmp_orientation(xmp: &[u8]) -> Option<u32> {
    const KEY: &[u8] = b"tiff:Orientation";
    let mut rest = xmp;
    while let Some(i) = rest.windows(KEY.len()).position(|w| w == KEY) {
        let after = &rest[i + KEY.len()..];
        let digit = match after {
            [b'=', b'"', d, ..] => Some(*d),
            [b'>', d, ..] => Some(*d),
            _ => None,
        };
        if let Some(d) = digit.filter(u8::is_ascii_digit) {
            return Some(u32::from(d - b'0'));
        }
        rest = after;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cmyk_matches_pillows_formula() {
        // White paper, full black, and Pillow's rounding on a middle value:
        // k = 200, c = 100: 200 − MULDIV255(155, 200) = 200 − 122 = 78.
        assert_eq!(cmyk_to_rgb(&[255, 255, 255, 255]), [255, 255, 255]);
        assert_eq!(cmyk_to_rgb(&[0, 0, 0, 0]), [0, 0, 0]);
        assert_eq!(cmyk_to_rgb(&[100, 255, 0, 200]), [78, 200, 0]);
    }

    #[test]
    fn xmp_orientation_forms() {
        assert_eq!(xmp_orientation(b"<x tiff:Orientation=\"6\"/>"), Some(6));
        assert_eq!(xmp_orientation(b"<tiff:Orientation>3</tiff:Orientation>"), Some(3));
        assert_eq!(xmp_orientation(b"tiff:Orientation='6' tiff:Orientation=\"8\""), Some(8));
        assert_eq!(xmp_orientation(b"no orientation"), None);
    }

    #[test]
    fn exif_orientation_both_byte_orders() {
        let le = [b'I', b'I', 42, 0, 8, 0, 0, 0, 1, 0, 0x12, 0x01, 3, 0, 1, 0, 0, 0, 6, 0, 0, 0];
        assert_eq!(exif_orientation(&le), Some(6));
        let be = [b'M', b'M', 0, 42, 0, 0, 0, 8, 0, 1, 0x01, 0x12, 0, 3, 0, 0, 0, 1, 0, 8, 0, 0];
        assert_eq!(exif_orientation(&be), Some(8));
        assert_eq!(exif_orientation(&le[..12]), None);
    }
}
