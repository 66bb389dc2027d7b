//! Writing depth maps: float32 `.npy`, the pipeline's 8-bit PNG, and a 16-bit PNG whose
//! mapping back to the float values is recorded in the file itself.
//!
//! The 16-bit PNG stores `q = round((d − min) / (max − min) · 65535)` and carries three `tEXt`
//! chunks, `depthkit:min`, `depthkit:max` (the float values of q = 0 and q = 65535, written with
//! enough digits to round-trip an f32) and `depthkit:kind` (`relative` or `metric`), so that
//! `d ≈ min + q / 65535 · (max − min)` with an error below (max − min) / 131070.

use std::path::Path;

use image::GrayImage;

use crate::models::DepthKind;
use crate::pipeline::DepthMap;
use crate::{fsutil, npy, Error, Result};

/// Writes `map` as a float32 `.npy` of shape [height, width].
pub fn write_npy(map: &DepthMap, path: &Path) -> Result<()> {
    npy::write_npy_f32(path, &[map.height, map.width], &map.data)
}

/// The bytes [`write_npy`] writes: `map` as a float32 `.npy` of shape [height, width].
pub fn npy_bytes(map: &DepthMap) -> Result<Vec<u8>> {
    npy::encode_npy_f32(&[map.height, map.width], &map.data)
}

/// The `Software` text chunk of every PNG depthkit writes (also the `Software` comment of its
/// PLY files and the `"software"` field of its JSON reports); [`is_own_output`] looks for it.
pub const SOFTWARE: &str = "depthkit";

/// What in-memory encoders name in their errors (there is no file).
pub(crate) const IN_MEMORY: &str = "(in memory)";

/// Encodes an image to PNG bytes in memory, marked as depthkit's (a `Software` text chunk).
pub(crate) fn encode_png(
    width: u32,
    height: u32,
    color: png::ColorType,
    depth: png::BitDepth,
    text: &[(&str, String)],
    data: &[u8],
) -> std::result::Result<Vec<u8>, String> {
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, width, height);
        enc.set_color(color);
        enc.set_depth(depth);
        enc.add_text_chunk("Software".to_string(), SOFTWARE.to_string())
            .map_err(|e| e.to_string())?;
        for (k, v) in text {
            enc.add_text_chunk(k.to_string(), v.clone()).map_err(|e| e.to_string())?;
        }
        let mut w = enc.write_header().map_err(|e| e.to_string())?;
        w.write_image_data(data).map_err(|e| e.to_string())?;
        w.finish().map_err(|e| e.to_string())?;
    }
    Ok(bytes)
}

/// Writes an 8-bit grayscale PNG atomically.
pub fn write_gray_png(img: &GrayImage, path: &Path) -> Result<()> {
    let bytes = encode_gray(img).map_err(|e| Error::image(path, e))?;
    fsutil::write_bytes_atomic(path, &bytes)
}

/// The bytes [`write_gray_png`] writes.
pub fn gray_png_bytes(img: &GrayImage) -> Result<Vec<u8>> {
    encode_gray(img).map_err(|e| Error::image(IN_MEMORY, e))
}

fn encode_gray(img: &GrayImage) -> std::result::Result<Vec<u8>, String> {
    encode_png(
        img.width(),
        img.height(),
        png::ColorType::Grayscale,
        png::BitDepth::Eight,
        &[],
        img.as_raw(),
    )
}

/// Writes `map` as a 16-bit grayscale PNG with its value range in `tEXt` chunks.
pub fn write_png16(map: &DepthMap, path: &Path) -> Result<()> {
    let bytes = encode_png16(map).map_err(|e| Error::image(path, e))?;
    fsutil::write_atomic(path, |w| w.write_all(&bytes).map_err(|e| Error::io(path, e)))
}

/// The bytes [`write_png16`] writes.
pub fn png16_bytes(map: &DepthMap) -> Result<Vec<u8>> {
    encode_png16(map).map_err(|e| Error::image(IN_MEMORY, e))
}

fn encode_png16(map: &DepthMap) -> std::result::Result<Vec<u8>, String> {
    let (lo, hi) = map.range().unwrap_or((0.0, 0.0));
    let span = hi - lo;
    let mut data = Vec::with_capacity(map.data.len() * 2);
    for &v in &map.data {
        let q = if span > 0.0 && v.is_finite() {
            (((v - lo) / span) as f64 * 65535.0).round().clamp(0.0, 65535.0) as u16
        } else {
            0
        };
        data.extend_from_slice(&q.to_be_bytes());
    }
    let kind = match map.kind {
        DepthKind::Relative => "relative",
        DepthKind::Metric => "metric",
    };
    let text = [
        ("depthkit:min", format!("{lo:e}")),
        ("depthkit:max", format!("{hi:e}")),
        ("depthkit:kind", kind.to_string()),
        ("depthkit:decode", "value = min + q / 65535 * (max - min)".to_string()),
    ];
    encode_png(
        map.width as u32,
        map.height as u32,
        png::ColorType::Grayscale,
        png::BitDepth::Sixteen,
        &text,
        &data,
    )
}

/// True when `path` is a file depthkit writes as an output: a PNG carrying depthkit's
/// `Software` chunk, a 2-D float32 `.npy`, a PLY with depthkit's `Software` comment, or a JSON
/// object whose `"software"` is depthkit. `--overwrite` replaces only such files, so that a
/// user's own image that happens to sit where an output goes is never lost.
pub fn is_own_output(path: &Path) -> bool {
    let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("npy") => {
            npy::read_header(path).is_ok_and(|(dtype, shape)| dtype == "<f4" && shape.len() == 2)
        }
        Some("ply") => ply_is_own(path),
        Some("mp4") => mp4_is_own(path),
        Some("json") => json_software(path).is_some_and(|s| s == SOFTWARE),
        _ => png_software(path).is_some_and(|s| s == SOFTWARE),
    }
}

/// The payload of the top-level `free` box that marks an MP4 file as depthkit's
/// (`video::VideoWriter` appends it; readers skip `free` boxes).
pub const MP4_MARK: &[u8] = b"Software: depthkit";

/// True for an MP4 file with depthkit's [`MP4_MARK`] in a top-level `free` box (only box headers
/// are read, seeking over the rest).
fn mp4_is_own(path: &Path) -> bool {
    use std::io::{Read, Seek, SeekFrom};
    if !std::fs::metadata(path).is_ok_and(|m| m.is_file()) {
        return false;
    }
    let Ok(mut f) = std::fs::File::open(path) else { return false };
    let Ok(len) = f.seek(SeekFrom::End(0)) else { return false };
    let mut pos = 0u64;
    // A depthkit MP4 has four top-level boxes; a bound keeps a hostile file from looping long.
    for _ in 0..64 {
        let mut head = [0u8; 8];
        if pos + 8 > len
            || f.seek(SeekFrom::Start(pos)).is_err()
            || f.read_exact(&mut head).is_err()
        {
            return false;
        }
        let size = u64::from(u32::from_be_bytes([head[0], head[1], head[2], head[3]]));
        let (size, header) = match size {
            1 => {
                let mut big = [0u8; 8];
                if f.read_exact(&mut big).is_err() {
                    return false;
                }
                (u64::from_be_bytes(big), 16)
            }
            0 => (len - pos, 8),
            n => (n, 8),
        };
        if size < header {
            return false;
        }
        if &head[4..8] == b"free" && size == header + MP4_MARK.len() as u64 {
            let mut body = vec![0u8; MP4_MARK.len()];
            return f.read_exact(&mut body).is_ok() && body == MP4_MARK;
        }
        pos = pos.saturating_add(size);
    }
    false
}

/// True for a PLY file whose header carries depthkit's `comment Software: depthkit` line
/// (`geometry::ply` writes it).
fn ply_is_own(path: &Path) -> bool {
    use std::io::Read;
    // Opening a FIFO would block.
    if !std::fs::metadata(path).is_ok_and(|m| m.is_file()) {
        return false;
    }
    let Ok(f) = std::fs::File::open(path) else { return false };
    let mut head = Vec::new();
    if f.take(64 << 10).read_to_end(&mut head).is_err() {
        return false;
    }
    let text = String::from_utf8_lossy(&head);
    let Some(end) = text.find("end_header") else { return false };
    text.starts_with("ply\n")
        && text[..end].lines().any(|l| l.trim_end() == format!("comment Software: {SOFTWARE}"))
}

/// The `"software"` field of a small JSON object (the reports depthkit writes beside outputs).
fn json_software(path: &Path) -> Option<String> {
    let bytes = fsutil::read_bounded(path, 1 << 20).ok()?;
    let value: serde_json::Value = serde_json::from_slice(&bytes).ok()?;
    value.get("software")?.as_str().map(str::to_string)
}

/// The `Software` text of a PNG, read from the chunks before its image data.
fn png_software(path: &Path) -> Option<String> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).ok()?;
    let mut sig = [0u8; 8];
    f.read_exact(&mut sig).ok()?;
    if sig != *b"\x89PNG\r\n\x1a\n" {
        return None;
    }
    loop {
        let mut head = [0u8; 8];
        f.read_exact(&mut head).ok()?;
        let len = u32::from_be_bytes([head[0], head[1], head[2], head[3]]) as usize;
        let kind = &head[4..8];
        if kind == b"IDAT" || kind == b"IEND" || len > 1 << 20 {
            return None;
        }
        let mut body = vec![0u8; len + 4];
        f.read_exact(&mut body).ok()?;
        if kind == b"tEXt" {
            if let Some(text) = body[..len].strip_prefix(b"Software\0") {
                return Some(String::from_utf8_lossy(text).into_owned());
            }
        }
    }
}

/// Reads a 16-bit depth PNG written by [`write_png16`] back to float values.
pub fn read_png16(path: &Path) -> Result<DepthMap> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let decoder = png::Decoder::new(std::io::BufReader::new(file));
    let mut reader = decoder.read_info().map_err(|e| Error::image(path, e.to_string()))?;
    let mut buf = vec![0u8; reader.output_buffer_size().unwrap_or(0)];
    let info = reader.next_frame(&mut buf).map_err(|e| Error::image(path, e.to_string()))?;
    if info.bit_depth != png::BitDepth::Sixteen || info.color_type != png::ColorType::Grayscale {
        return Err(Error::image(path, "not a 16-bit grayscale depth PNG"));
    }
    let text = &reader.info().uncompressed_latin1_text;
    let get = |key: &str| -> Result<String> {
        text.iter()
            .find(|c| c.keyword == key)
            .map(|c| c.text.clone())
            .ok_or_else(|| Error::image(path, format!("missing {key} text chunk")))
    };
    let parse = |key: &str| -> Result<f32> {
        get(key)?.parse::<f32>().map_err(|_| Error::image(path, format!("bad {key} value")))
    };
    let (lo, hi) = (parse("depthkit:min")?, parse("depthkit:max")?);
    let kind =
        if get("depthkit:kind")? == "metric" { DepthKind::Metric } else { DepthKind::Relative };
    let (w, h) = (info.width as usize, info.height as usize);
    let data = buf[..w * h * 2]
        .chunks_exact(2)
        .map(|b| lo + u16::from_be_bytes([b[0], b[1]]) as f32 / 65535.0 * (hi - lo))
        .collect();
    Ok(DepthMap { width: w, height: h, data, kind })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png16_round_trips_within_its_step() {
        let dir = tempfile::tempdir().unwrap();
        let data: Vec<f32> = (0..35).map(|i| 0.37 + (i as f32 * 0.7).sin() * 3.0).collect();
        let map = DepthMap { width: 7, height: 5, data, kind: DepthKind::Metric };
        let path = dir.path().join("d.png");
        write_png16(&map, &path).unwrap();
        let back = read_png16(&path).unwrap();
        let (lo, hi) = map.range().unwrap();
        let step = (hi - lo) / 65535.0;
        assert_eq!((back.width, back.height, back.kind), (7, 5, DepthKind::Metric));
        for (a, b) in map.data.iter().zip(&back.data) {
            assert!((a - b).abs() <= step * 0.5 + 1e-6, "{a} vs {b}");
        }
    }
}
