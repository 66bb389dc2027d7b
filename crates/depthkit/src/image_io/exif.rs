//! EXIF: the TIFF structure of a photo's metadata, and the camera tags depthkit reads from it.
//!
//! Only what the point clouds need (`geometry::intrinsics`) and the orientation (JPEG decoding)
//! is read: IFD0's `Orientation` (0x0112) and, in the Exif IFD (pointer 0x8769),
//! `FocalLength` (0x920A), `FocalLengthIn35mmFilm` (0xA405), `FocalPlaneXResolution` /
//! `FocalPlaneYResolution` / `FocalPlaneResolutionUnit` (0xA20E / 0xA20F / 0xA210) and
//! `PixelXDimension` / `PixelYDimension` (0xA002 / 0xA003), as CIPA DC-008 (Exif 2.32)
//! defines them. The block is found in JPEG (`APP1 "Exif\0\0"`, the first one), PNG (`eXIf`),
//! WebP (`EXIF` chunk) and TIFF files (the file itself). A malformed block reads as absent
//! tags, never as an error: the image itself is still fine.

use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use crate::{Error, Result};

/// A TIFF structure (the body of an EXIF block) in memory, either byte order.
#[derive(Debug, Clone, Copy)]
pub struct Tiff<'a> {
    data: &'a [u8],
    big_endian: bool,
}

/// Entry types of the TIFF 6.0 specification that the tags here use.
const SHORT: u16 = 3;
const LONG: u16 = 4;
const RATIONAL: u16 = 5;

impl<'a> Tiff<'a> {
    /// The structure in `data`, if it starts with a TIFF header (`II*\0` or `MM\0*`).
    pub fn parse(data: &'a [u8]) -> Option<Self> {
        let big_endian = match data.get(..4)? {
            [b'I', b'I', 42, 0] => false,
            [b'M', b'M', 0, 42] => true,
            _ => return None,
        };
        Some(Tiff { data, big_endian })
    }

    fn u16_at(&self, i: usize) -> Option<u16> {
        let b: [u8; 2] = self.data.get(i..i.checked_add(2)?)?.try_into().ok()?;
        Some(if self.big_endian { u16::from_be_bytes(b) } else { u16::from_le_bytes(b) })
    }

    fn u32_at(&self, i: usize) -> Option<u32> {
        let b: [u8; 4] = self.data.get(i..i.checked_add(4)?)?.try_into().ok()?;
        Some(if self.big_endian { u32::from_be_bytes(b) } else { u32::from_le_bytes(b) })
    }

    /// The offset of the first image file directory.
    pub fn ifd0(&self) -> Option<usize> {
        usize::try_from(self.u32_at(4)?).ok()
    }

    /// The entry of `tag` in the directory at `ifd`: its type, count and the offset of its
    /// 4-byte value field.
    fn entry(&self, ifd: usize, tag: u16) -> Option<(u16, u32, usize)> {
        let entries = usize::from(self.u16_at(ifd)?);
        for k in 0..entries {
            let e = ifd.checked_add(2 + 12 * k)?;
            if self.u16_at(e)? == tag {
                return Some((self.u16_at(e + 2)?, self.u32_at(e + 4)?, e + 8));
            }
        }
        None
    }

    /// A single SHORT or LONG value (stored in the entry itself).
    pub fn integer(&self, ifd: usize, tag: u16) -> Option<u32> {
        match self.entry(ifd, tag)? {
            (SHORT, 1, at) => self.u16_at(at).map(u32::from),
            (LONG, 1, at) => self.u32_at(at),
            _ => None,
        }
    }

    /// A single RATIONAL value (numerator and denominator at the offset the entry holds); `None`
    /// for a zero denominator.
    pub fn rational(&self, ifd: usize, tag: u16) -> Option<f64> {
        let (kind, count, at) = self.entry(ifd, tag)?;
        if kind != RATIONAL || count != 1 {
            return None;
        }
        let off = usize::try_from(self.u32_at(at)?).ok()?;
        let (num, den) = (self.u32_at(off)?, self.u32_at(off.checked_add(4)?)?);
        (den != 0).then(|| f64::from(num) / f64::from(den))
    }

    /// The Exif sub-directory's offset, from IFD0's pointer tag 0x8769.
    pub fn exif_ifd(&self) -> Option<usize> {
        let ifd0 = self.ifd0()?;
        // The pointer is a LONG (Exif 2.32 §4.6.3); some writers use the IFD type (13).
        let (kind, count, at) = self.entry(ifd0, 0x8769)?;
        if count != 1 || !matches!(kind, LONG | 13) {
            return None;
        }
        usize::try_from(self.u32_at(at)?).ok()
    }
}

/// The camera tags of a photo's EXIF block, each `None` when absent, zero or unreadable.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ExifCamera {
    /// `Orientation` (1–8): how the stored pixels are turned to show the photo upright.
    pub orientation: Option<u16>,
    /// `FocalLength`, the lens's actual focal length in millimetres.
    pub focal_length_mm: Option<f64>,
    /// `FocalLengthIn35mmFilm`, the 35 mm-equivalent focal length in millimetres.
    pub focal_length_35mm: Option<f64>,
    /// `FocalPlaneXResolution` and `FocalPlaneYResolution` converted to pixels per millimetre
    /// on the sensor, along the stored image's x (width) and y (height).
    pub focal_plane_px_per_mm: Option<(f64, f64)>,
    /// `PixelXDimension` × `PixelYDimension`: the stored image's size when the camera wrote it.
    pub pixel_dimensions: Option<(u32, u32)>,
}

impl ExifCamera {
    /// The camera tags of a TIFF structure.
    pub fn from_tiff(tiff: &Tiff) -> Self {
        let positive = |v: Option<f64>| v.filter(|v| v.is_finite() && *v > 0.0);
        let orientation = tiff
            .ifd0()
            .and_then(|ifd| tiff.integer(ifd, 0x0112))
            .and_then(|v| u16::try_from(v).ok())
            .filter(|v| (1..=8).contains(v));
        let Some(exif) = tiff.exif_ifd() else {
            return ExifCamera { orientation, ..ExifCamera::default() };
        };
        // FocalPlaneResolutionUnit: 2 = inch (the default), 3 = centimetre (Exif 2.32);
        // 4 = millimetre and 5 = micrometre come from TIFF/EP and appear in some cameras.
        let mm_per_unit = match tiff.integer(exif, 0xA210).unwrap_or(2) {
            2 => Some(25.4),
            3 => Some(10.0),
            4 => Some(1.0),
            5 => Some(0.001),
            _ => None,
        };
        let res = |tag| positive(tiff.rational(exif, tag));
        let focal_plane_px_per_mm = match (res(0xA20E), res(0xA20F), mm_per_unit) {
            (Some(x), Some(y), Some(mm)) => Some((x / mm, y / mm)),
            // A missing Y resolution means square pixels.
            (Some(x), None, Some(mm)) => Some((x / mm, x / mm)),
            _ => None,
        };
        let dims = match (tiff.integer(exif, 0xA002), tiff.integer(exif, 0xA003)) {
            (Some(w), Some(h)) if w > 0 && h > 0 => Some((w, h)),
            _ => None,
        };
        ExifCamera {
            orientation,
            focal_length_mm: positive(tiff.rational(exif, 0x920A)),
            focal_length_35mm: positive(tiff.integer(exif, 0xA405).map(f64::from)),
            focal_plane_px_per_mm,
            pixel_dimensions: dims,
        }
    }

    /// True when the upright photo is the stored one turned by a quarter (orientations 5–8),
    /// so that its width is the stored height.
    pub fn swaps_axes(&self) -> bool {
        matches!(self.orientation, Some(5..=8))
    }
}

/// The largest EXIF block read (JPEG limits one to 64 KiB; PNG and WebP do not).
const MAX_EXIF_BYTES: u64 = 4 << 20;
/// The largest TIFF file whose directories are read (they may lie anywhere in it).
const MAX_TIFF_BYTES: u64 = 1 << 30;

/// The camera tags of an image file's EXIF block; `Ok(None)` when it has none.
///
/// # Errors
/// [`Error::Io`] when the file cannot be read. A malformed block is not an error.
pub fn read_exif_camera(path: &Path) -> Result<Option<ExifCamera>> {
    let block = read_exif_block(path)?;
    Ok(block.as_deref().and_then(Tiff::parse).map(|t| ExifCamera::from_tiff(&t)))
}

/// The TIFF bytes of an image file's EXIF block, if it has one.
pub fn read_exif_block(path: &Path) -> Result<Option<Vec<u8>>> {
    let io = |e| Error::io(path, e);
    let meta = std::fs::metadata(path).map_err(io)?;
    if !meta.is_file() {
        return Ok(None);
    }
    let mut f = std::io::BufReader::new(std::fs::File::open(path).map_err(io)?);
    let mut head = [0u8; 12];
    if f.read_exact(&mut head).is_err() {
        return Ok(None);
    }
    f.seek(SeekFrom::Start(0)).map_err(io)?;
    let block = match head {
        [0xFF, 0xD8, ..] => jpeg_exif(&mut f),
        [0x89, b'P', b'N', b'G', ..] => png_exif(&mut f),
        [b'R', b'I', b'F', b'F', _, _, _, _, b'W', b'E', b'B', b'P'] => webp_exif(&mut f),
        [b'I', b'I', 42, 0, ..] | [b'M', b'M', 0, 42, ..] => {
            Ok(Some(crate::fsutil::read_bounded(path, MAX_TIFF_BYTES)?))
        }
        _ => Ok(None),
    };
    // A stream that ends early or lies about its lengths has no usable block.
    Ok(block.unwrap_or(None))
}

fn read_vec(r: &mut impl Read, len: u64) -> std::io::Result<Vec<u8>> {
    let mut v = Vec::with_capacity(len.min(MAX_EXIF_BYTES) as usize);
    r.take(len).read_to_end(&mut v)?;
    if (v.len() as u64) < len {
        return Err(std::io::ErrorKind::UnexpectedEof.into());
    }
    Ok(v)
}

/// The first `APP1 "Exif\0\0"` segment before the image data.
fn jpeg_exif(f: &mut (impl Read + Seek)) -> std::io::Result<Option<Vec<u8>>> {
    f.seek(SeekFrom::Start(2))?;
    loop {
        let mut m = [0u8; 2];
        f.read_exact(&mut m)?;
        if m[0] != 0xFF {
            return Ok(None);
        }
        match m[1] {
            0xFF => {
                // Fill byte: the marker code follows.
                f.seek(SeekFrom::Current(-1))?;
                continue;
            }
            0x01 | 0xD0..=0xD7 => continue,
            // Start of scan or end of image: metadata comes before both.
            0xDA | 0xD9 => return Ok(None),
            _ => {}
        }
        let mut len = [0u8; 2];
        f.read_exact(&mut len)?;
        let len = u64::from(u16::from_be_bytes(len)).saturating_sub(2);
        if m[1] == 0xE1 && len >= 6 {
            let seg = read_vec(f, len)?;
            if let Some(tiff) = seg.strip_prefix(b"Exif\0\0") {
                return Ok(Some(tiff.to_vec()));
            }
        } else {
            f.seek(SeekFrom::Current(len as i64))?;
        }
    }
}

/// The `eXIf` chunk (PNG 1.2 extension, third edition of the PNG specification).
fn png_exif(f: &mut (impl Read + Seek)) -> std::io::Result<Option<Vec<u8>>> {
    f.seek(SeekFrom::Start(8))?;
    loop {
        let mut head = [0u8; 8];
        f.read_exact(&mut head)?;
        let len = u64::from(u32::from_be_bytes([head[0], head[1], head[2], head[3]]));
        match &head[4..8] {
            b"eXIf" if len <= MAX_EXIF_BYTES => return read_vec(f, len).map(Some),
            b"IEND" => return Ok(None),
            _ => {
                f.seek(SeekFrom::Current(len as i64 + 4))?; // data and CRC
            }
        }
    }
}

/// The `EXIF` chunk of an extended WebP file (some writers keep the JPEG `Exif\0\0` prefix).
fn webp_exif(f: &mut (impl Read + Seek)) -> std::io::Result<Option<Vec<u8>>> {
    f.seek(SeekFrom::Start(12))?;
    loop {
        let mut head = [0u8; 8];
        f.read_exact(&mut head)?;
        let len = u64::from(u32::from_le_bytes([head[4], head[5], head[6], head[7]]));
        if &head[..4] == b"EXIF" && len <= MAX_EXIF_BYTES {
            let v = read_vec(f, len)?;
            return Ok(Some(v.strip_prefix(b"Exif\0\0").map(<[u8]>::to_vec).unwrap_or(v)));
        }
        f.seek(SeekFrom::Current((len + (len & 1)) as i64))?; // chunks are padded to even
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A little-endian TIFF block: IFD0 with the orientation and the Exif pointer, an Exif IFD
    /// with the given (tag, type, value) entries; RATIONAL values are (num, den) pairs.
    pub(crate) fn tiff_block(orientation: u16, exif: &[(u16, u16, (u32, u32))]) -> Vec<u8> {
        let mut b = vec![b'I', b'I', 42, 0, 8, 0, 0, 0];
        let entry = |b: &mut Vec<u8>, tag: u16, kind: u16, value: u32| {
            b.extend_from_slice(&tag.to_le_bytes());
            b.extend_from_slice(&kind.to_le_bytes());
            b.extend_from_slice(&1u32.to_le_bytes());
            b.extend_from_slice(&value.to_le_bytes());
        };
        let exif_at = 8 + 2 + 2 * 12 + 4;
        b.extend_from_slice(&2u16.to_le_bytes());
        entry(&mut b, 0x0112, SHORT, u32::from(orientation));
        entry(&mut b, 0x8769, LONG, exif_at as u32);
        b.extend_from_slice(&0u32.to_le_bytes());
        let values_at = exif_at + 2 + 12 * exif.len() + 4;
        let mut values = Vec::new();
        b.extend_from_slice(&(exif.len() as u16).to_le_bytes());
        for &(tag, kind, (num, den)) in exif {
            if kind == RATIONAL {
                entry(&mut b, tag, kind, (values_at + values.len()) as u32);
                values.extend_from_slice(&num.to_le_bytes());
                values.extend_from_slice(&den.to_le_bytes());
            } else {
                entry(&mut b, tag, kind, num);
            }
        }
        b.extend_from_slice(&0u32.to_le_bytes());
        b.extend_from_slice(&values);
        b
    }

    #[test]
    fn reads_the_camera_tags() {
        let block = tiff_block(
            6,
            &[
                (0x920A, RATIONAL, (47, 10)),
                (0xA405, SHORT, (26, 0)),
                (0xA20E, RATIONAL, (254_000, 100)),
                (0xA210, SHORT, (2, 0)),
                (0xA002, LONG, (4032, 0)),
                (0xA003, LONG, (3024, 0)),
            ],
        );
        let cam = ExifCamera::from_tiff(&Tiff::parse(&block).unwrap());
        assert_eq!(cam.orientation, Some(6));
        assert!(cam.swaps_axes());
        assert_eq!(cam.focal_length_mm, Some(4.7));
        assert_eq!(cam.focal_length_35mm, Some(26.0));
        // 2540 pixels per inch = 100 per millimetre, square without a Y resolution.
        let (x, y) = cam.focal_plane_px_per_mm.unwrap();
        assert!((x - 100.0).abs() < 1e-9 && (y - 100.0).abs() < 1e-9);
        assert_eq!(cam.pixel_dimensions, Some((4032, 3024)));
    }

    #[test]
    fn malformed_blocks_read_as_absent_tags() {
        let block = tiff_block(1, &[(0x920A, RATIONAL, (47, 0))]);
        let cam = ExifCamera::from_tiff(&Tiff::parse(&block).unwrap());
        assert_eq!(cam.focal_length_mm, None, "zero denominator");
        let mut cut = tiff_block(1, &[(0x920A, RATIONAL, (47, 10))]);
        cut.truncate(cut.len() - 6);
        let cam = ExifCamera::from_tiff(&Tiff::parse(&cut).unwrap());
        assert_eq!(cam.focal_length_mm, None, "value past the end");
        assert!(Tiff::parse(b"XX*\0").is_none());
    }

    #[test]
    fn finds_the_block_in_jpeg_png_and_webp() {
        let dir = tempfile::tempdir().unwrap();
        let block = tiff_block(1, &[(0xA405, SHORT, (28, 0))]);
        let mut app1 = b"Exif\0\0".to_vec();
        app1.extend_from_slice(&block);
        let mut jpeg = vec![0xFF, 0xD8, 0xFF, 0xE0, 0, 4, 0, 0, 0xFF, 0xE1];
        jpeg.extend_from_slice(&((app1.len() + 2) as u16).to_be_bytes());
        jpeg.extend_from_slice(&app1);
        jpeg.extend_from_slice(&[0xFF, 0xDA, 0, 2, 0xFF, 0xD9]);
        let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
        for (kind, data) in [(&b"IHDR"[..], &[0u8; 13][..]), (b"eXIf", &block), (b"IEND", &[])] {
            png.extend_from_slice(&(data.len() as u32).to_be_bytes());
            png.extend_from_slice(kind);
            png.extend_from_slice(data);
            png.extend_from_slice(&[0; 4]);
        }
        let mut webp = b"RIFF\0\0\0\0WEBPVP8X".to_vec();
        webp.extend_from_slice(&[10, 0, 0, 0]);
        webp.extend_from_slice(&[0; 10]);
        webp.extend_from_slice(b"EXIF");
        webp.extend_from_slice(&(block.len() as u32).to_le_bytes());
        webp.extend_from_slice(&block);
        for (name, bytes) in [("a.jpg", jpeg), ("a.png", png), ("a.webp", webp)] {
            let p = dir.path().join(name);
            std::fs::write(&p, bytes).unwrap();
            let cam = read_exif_camera(&p).unwrap().unwrap_or_else(|| panic!("{name}"));
            assert_eq!(cam.focal_length_35mm, Some(28.0), "{name}");
        }
        let none = dir.path().join("b.png");
        std::fs::write(&none, b"\x89PNG\r\n\x1a\n\0\0\0\0IEND\0\0\0\0").unwrap();
        assert_eq!(read_exif_camera(&none).unwrap(), None);
    }
}
