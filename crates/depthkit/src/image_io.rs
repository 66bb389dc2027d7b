//! Image loading: decode, EXIF orientation, RGB8, with decompression-bomb limits.
//!
//! This reproduces what the transformers pipeline's `load_image` does before preprocessing:
//! open the file, apply the EXIF orientation (`ImageOps.exif_transpose`), then
//! `convert("RGB")`. The conversion follows PIL: alpha is **dropped, not composited**, grey
//! levels are replicated into the three channels and palette images are expanded through their
//! palette.
//!
//! The format is guessed from the file's content (its magic bytes), and only when that fails
//! from its extension, so a PNG named `photo.jpg` loads. Every failure (missing file, not an
//! image, truncated data, an unsupported format, a header that claims enormous dimensions)
//! is an [`Error`] naming the file; nothing here panics on bad input.
//!
//! JPEG is decoded by libjpeg-turbo's decoder (the `mozjpeg` crate, built from C) with Pillow's
//! settings and its handling of grayscale, CMYK/YCCK and Adobe files, so the RGB bytes are
//! Pillow's to the bit (see `image_io/jpeg.rs`, checked by `tests/jpeg.rs`); the other formats
//! go through the `image` crate.
//!
//! 16-bit sources are converted by the `image` crate's rounding (`v * 255 / 65535`); PIL's
//! semantics for them were not checked, so parity tests use 8-bit sources only.

use std::io::Cursor;
use std::path::Path;

use image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader, RgbImage};

use crate::{Error, Result};

pub mod exif;
mod jpeg;

/// Upper bounds checked against an image's header *before* its pixels are allocated.
///
/// A small file can claim to be 100000 × 100000 pixels (a "decompression bomb"); such a file is
/// rejected with a clear error instead of exhausting memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageLimits {
    /// Largest accepted `width × height`. The default, 178 956 970, is Pillow's
    /// `MAX_IMAGE_PIXELS × 2` (the size at which Pillow raises `DecompressionBombError`).
    pub max_pixels: u64,
    /// Largest number of bytes the decoder and the RGB conversion may allocate together.
    /// The default is 4 GiB.
    pub max_alloc_bytes: u64,
}

impl Default for ImageLimits {
    fn default() -> Self {
        ImageLimits { max_pixels: 178_956_970, max_alloc_bytes: 4 << 30 }
    }
}

/// File extensions (lower case) that [`is_image_path`] accepts.
pub const IMAGE_EXTENSIONS: &[&str] = &["png", "jpg", "jpeg", "bmp", "tif", "tiff", "webp", "gif"];

/// True when `path` has an image extension (png, jpg, jpeg, bmp, tif, tiff, webp, gif; any case).
///
/// Used to pick inputs when searching a directory; it does not look at the content.
pub fn is_image_path(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .map(|e| IMAGE_EXTENSIONS.iter().any(|x| x.eq_ignore_ascii_case(e)))
        .unwrap_or(false)
}

/// Loads an image file as upright RGB8, as the pipeline's `load_image` does.
///
/// See the [module docs](self) for the exact semantics.
///
/// # Errors
/// [`Error::Io`] when the file cannot be read, [`Error::Image`] when it is not a decodable
/// image or exceeds `limits`.
pub fn load_rgb(path: &Path, limits: &ImageLimits) -> Result<RgbImage> {
    let bytes = read_image_file(path, limits)?;
    load_rgb_from_memory(&bytes, path, limits)
}

/// How many bytes of a file are read to tell its format and dimensions before the rest.
const HEAD_BYTES: usize = 64 << 10;

/// Reads an image file, refusing before the body is read what cannot be one: a folder, a FIFO
/// or device (which would block or never end), content with no image signature, or a file far
/// larger than its header's pixel count could need.
fn read_image_file(path: &Path, limits: &ImageLimits) -> Result<Vec<u8>> {
    use std::io::Read;
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if meta.is_dir() {
        return Err(Error::image(path, "is a directory, not an image file"));
    }
    if !meta.is_file() {
        return Err(Error::image(path, "not a regular file (a FIFO, socket or device)"));
    }
    let mut file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut head = Vec::with_capacity(HEAD_BYTES.min(meta.len() as usize));
    (&mut file).take(HEAD_BYTES as u64).read_to_end(&mut head).map_err(|e| Error::io(path, e))?;
    if head.is_empty() {
        return Err(Error::image(path, "empty file, not an image"));
    }
    // Every format we accept starts with a signature, so the rest of a file without one is
    // never read (a 3 GB file of zeros is refused after 64 KiB).
    let Ok(format) = image::guess_format(&head) else {
        return Err(Error::image(
            path,
            "not an image: no known image signature at the start of the file",
        ));
    };
    let cap = match header_reader(&head, Some(format)).into_dimensions() {
        Ok((w, h)) => {
            check_limits(path, w, h, 0, limits)?;
            body_cap(u64::from(w) * u64::from(h))
        }
        // A header that does not fit in the first bytes (large EXIF blocks): the decoder
        // checks the limits once the whole file is in memory.
        Err(_) => limits.max_alloc_bytes,
    }
    .min(limits.max_alloc_bytes);
    if meta.len() > cap {
        return Err(Error::image(
            path,
            format!(
                "file is {} bytes, far more than an image of its header's size can hold \
                 (at most {cap} bytes are read)",
                meta.len()
            ),
        ));
    }
    let mut bytes = head;
    file.take(cap.saturating_sub(bytes.len() as u64).saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(|e| Error::io(path, e))?;
    if bytes.len() as u64 > cap {
        return Err(Error::image(path, format!("file grew past {cap} bytes while being read")));
    }
    Ok(bytes)
}

/// The most bytes an image of `pixels` pixels is read for: four times 16-bit RGBA, raw, plus
/// 64 MiB for metadata and data after the image (an appended video in a motion photo).
fn body_cap(pixels: u64) -> u64 {
    pixels.saturating_mul(32).saturating_add(64 << 20)
}

/// Decodes an image held in memory as upright RGB8; `name` is used for error messages and, when
/// the content does not reveal the format, for its extension.
///
/// # Errors
/// [`Error::Image`] when the bytes are not a decodable image or exceed `limits`.
pub fn load_rgb_from_memory(bytes: &[u8], name: &Path, limits: &ImageLimits) -> Result<RgbImage> {
    if bytes.is_empty() {
        return Err(Error::image(name, "empty file, not an image"));
    }
    let mut reader = ImageReader::new(Cursor::new(bytes));
    if let Some(format) = name.extension().and_then(ImageFormat::from_extension) {
        reader.set_format(format);
    }
    let mut reader = reader
        .with_guessed_format()
        .map_err(|e| Error::image(name, format!("cannot read image data: {e}")))?;
    if reader.format().is_none() {
        return Err(Error::image(name, "not an image: unknown file format"));
    }
    if reader.format() == Some(ImageFormat::Jpeg) {
        check_jpeg_complete(bytes).map_err(|m| Error::image(name, m))?;
    }
    // Read the header alone first, so that a bomb is refused with a clear message before the
    // decoder sizes any buffer.
    if let Ok((width, height)) = header_reader(bytes, reader.format()).into_dimensions() {
        check_limits(name, width, height, 0, limits)?;
    }
    if reader.format() == Some(ImageFormat::Jpeg) {
        // libjpeg-turbo's decoder, so that the pixels are Pillow's to the bit.
        return jpeg::load_rgb(bytes, name, limits);
    }
    let mut decoder_limits = image::Limits::default();
    decoder_limits.max_alloc = Some(limits.max_alloc_bytes);
    reader.limits(decoder_limits);
    let fmt = reader.format().map(|f| format!("{f:?}")).unwrap_or_default();
    let mut decoder = reader
        .into_decoder()
        .map_err(|e| Error::image(name, format!("cannot decode {fmt} image: {e}")))?;

    let (width, height) = decoder.dimensions();
    check_limits(name, width, height, decoder.total_bytes(), limits)?;
    // A broken EXIF block must not make an otherwise good image unreadable: PIL ignores it too.
    let orientation = decoder.orientation().unwrap_or(image::metadata::Orientation::NoTransforms);
    let img = DynamicImage::from_decoder(decoder)
        .map_err(|e| Error::image(name, format!("cannot decode {fmt} image: {e}")))?;
    let mut rgb = DynamicImage::ImageRgb8(to_rgb8(img));
    rgb.apply_orientation(orientation);
    Ok(rgb.into_rgb8())
}

fn header_reader(bytes: &[u8], format: Option<ImageFormat>) -> ImageReader<Cursor<&[u8]>> {
    let mut r = ImageReader::new(Cursor::new(bytes));
    if let Some(f) = format {
        r.set_format(f);
    }
    r.no_limits();
    r
}

/// Checks that a JPEG stream is complete: it walks the marker segments and the entropy-coded
/// data after each SOS and requires an EOI marker. libjpeg only warns about a truncated file
/// and fills the rest with grey; PIL raises "image file is truncated".
/// Data after the EOI (e.g. an appended video) is ignored.
fn check_jpeg_complete(b: &[u8]) -> std::result::Result<(), String> {
    const TRUNCATED: &str = "truncated JPEG file (no end-of-image marker)";
    if b.len() < 4 || b[0] != 0xFF || b[1] != 0xD8 {
        return Err("not a JPEG file (no start-of-image marker)".into());
    }
    let mut i = 2;
    loop {
        // Skip fill bytes before a marker.
        while b.get(i) == Some(&0xFF) && b.get(i + 1) == Some(&0xFF) {
            i += 1;
        }
        let (Some(&0xFF), Some(&marker)) = (b.get(i), b.get(i + 1)) else {
            return Err(TRUNCATED.into());
        };
        i += 2;
        match marker {
            0xD9 => return Ok(()),
            // Markers without a length.
            0x01 | 0xD0..=0xD7 => continue,
            _ => {}
        }
        let (Some(&hi), Some(&lo)) = (b.get(i), b.get(i + 1)) else {
            return Err(TRUNCATED.into());
        };
        let len = usize::from(u16::from_be_bytes([hi, lo]));
        if len < 2 {
            return Err(format!("corrupt JPEG file (marker 0xFF{marker:02X} has length {len})"));
        }
        i += len;
        if i > b.len() {
            return Err(TRUNCATED.into());
        }
        if marker == 0xDA {
            // Entropy-coded data runs until a marker other than a stuffed 0xFF00 or a restart.
            loop {
                let Some(off) = b.get(i..).and_then(|r| r.iter().position(|&x| x == 0xFF)) else {
                    return Err(TRUNCATED.into());
                };
                i += off;
                match b.get(i + 1) {
                    None => return Err(TRUNCATED.into()),
                    Some(0x00) | Some(0xD0..=0xD7) | Some(0xFF) => i += 1,
                    Some(_) => break,
                }
            }
        }
    }
}

/// Rejects dimensions beyond `limits` before anything is allocated.
fn check_limits(
    name: &Path,
    width: u32,
    height: u32,
    decoded: u64,
    limits: &ImageLimits,
) -> Result<()> {
    if width == 0 || height == 0 {
        return Err(Error::image(name, format!("image has no pixels ({width}x{height})")));
    }
    let pixels = u64::from(width) * u64::from(height);
    if pixels > limits.max_pixels {
        return Err(Error::image(
            name,
            format!(
                "image claims {width}x{height} = {pixels} pixels, more than the limit of {} \
                 (possible decompression bomb)",
                limits.max_pixels
            ),
        ));
    }
    // The decoder's buffer, the RGB8 copy and the copy made by a rotation.
    let need = decoded.saturating_add(pixels.saturating_mul(6));
    if need > limits.max_alloc_bytes {
        return Err(Error::image(
            name,
            format!(
                "decoding {width}x{height} needs about {need} bytes, more than the {} byte \
                 allocation limit",
                limits.max_alloc_bytes
            ),
        ));
    }
    Ok(())
}

/// PIL's `convert("RGB")`: drop alpha (no compositing), replicate grey, keep RGB.
fn to_rgb8(img: DynamicImage) -> RgbImage {
    match img {
        DynamicImage::ImageRgb8(rgb) => rgb,
        // `image` converts every other layout by dropping alpha and replicating luma, which is
        // exactly PIL's behaviour for 8-bit data; palette images arrive already expanded.
        other => other.to_rgb8(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_extensions() {
        for p in ["a.png", "b.JPG", "c.jpeg", "d.Tiff", "e.webp", "f.gif", "g.bmp", "dir/h.tif"] {
            assert!(is_image_path(Path::new(p)), "{p}");
        }
        for p in ["a.npy", "b", "c.png.txt", ".png", "d.jpe"] {
            assert!(!is_image_path(Path::new(p)), "{p}");
        }
    }

    #[test]
    fn default_limits_are_pillows() {
        let l = ImageLimits::default();
        assert_eq!(l.max_pixels, 2 * 89_478_485);
        assert!(l.max_alloc_bytes >= 1 << 30);
    }
}
