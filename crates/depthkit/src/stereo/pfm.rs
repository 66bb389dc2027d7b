//! PFM (portable float map), the format of Middlebury's disparity maps.
//!
//! A text header, `Pf` (one channel; `PF` is three), the width and the height, and a scale
//! whose sign gives the byte order (negative: little-endian), each followed by one
//! whitespace character; then `width · height` 32-bit floats, rows from the **bottom** of
//! the image to the top. Middlebury marks unknown disparities with `+∞`.

use std::path::Path;

use super::disparity::DisparityMap;
use crate::{fsutil, Error, Result};

/// The largest PFM [`read_pfm`] reads (a Middlebury full-size map is 24 MB).
pub const MAX_PFM_BYTES: u64 = 1 << 30;

/// Reads a one-channel PFM into a map (rows top to bottom).
///
/// # Errors
/// [`Error::Io`] when it cannot be read, [`Error::Image`] naming the file when the header is
/// malformed, the file has three channels, or its size does not match the header.
pub fn read_pfm(path: &Path) -> Result<DisparityMap> {
    let bytes = fsutil::read_bounded(path, MAX_PFM_BYTES)?;
    parse_pfm(&bytes).map_err(|m| Error::image(path, m))
}

/// Parses PFM bytes (see [`read_pfm`]).
pub fn parse_pfm(bytes: &[u8]) -> std::result::Result<DisparityMap, String> {
    let mut at = 0;
    let mut token = |what: &str| -> std::result::Result<String, String> {
        while bytes.get(at).is_some_and(|b| b.is_ascii_whitespace()) {
            at += 1;
        }
        let start = at;
        while bytes.get(at).is_some_and(|b| !b.is_ascii_whitespace()) && at - start < 64 {
            at += 1;
        }
        // Exactly one whitespace character ends each header field.
        if start == at || !bytes.get(at).is_some_and(|b| b.is_ascii_whitespace()) {
            return Err(format!("not a PFM file: no {what} in the header"));
        }
        at += 1;
        Ok(String::from_utf8_lossy(&bytes[start..at - 1]).into_owned())
    };
    match token("Pf/PF tag")?.as_str() {
        "Pf" => {}
        "PF" => return Err("a three-channel PFM (PF); a disparity map has one (Pf)".into()),
        other => return Err(format!("not a PFM file (starts with {:?})", fsutil::escape(other))),
    }
    let dim = |t: String, what: &str| {
        t.parse::<usize>()
            .ok()
            .filter(|&v| v > 0)
            .ok_or_else(|| format!("bad PFM {what} {:?}", fsutil::escape(&t)))
    };
    let width = dim(token("width")?, "width")?;
    let height = dim(token("height")?, "height")?;
    let scale_text = token("scale")?;
    let scale: f32 = scale_text
        .parse()
        .ok()
        .filter(|s: &f32| s.is_finite() && *s != 0.0)
        .ok_or_else(|| format!("bad PFM scale {:?}", fsutil::escape(&scale_text)))?;
    let n = width.checked_mul(height).filter(|&n| n <= (MAX_PFM_BYTES / 4) as usize);
    let Some(n) = n else { return Err(format!("{width}×{height} is too large")) };
    let body = &bytes[at..];
    if body.len() != 4 * n {
        return Err(format!(
            "{width}×{height} needs {} bytes of data, the file has {}",
            4 * n,
            body.len()
        ));
    }
    let little = scale < 0.0;
    let mut data = vec![0f32; n];
    for (y, row) in data.chunks_exact_mut(width).enumerate() {
        let src = &body[(height - 1 - y) * width * 4..][..width * 4];
        for (v, b) in row.iter_mut().zip(src.chunks_exact(4)) {
            let b = [b[0], b[1], b[2], b[3]];
            *v = if little { f32::from_le_bytes(b) } else { f32::from_be_bytes(b) };
        }
    }
    Ok(DisparityMap { width, height, data })
}

/// The PFM bytes of a map: `Pf`, little-endian (scale −1), rows bottom to top.
pub fn encode_pfm(map: &DisparityMap) -> Result<Vec<u8>> {
    map.check()?;
    let mut out = format!("Pf\n{} {}\n-1\n", map.width, map.height).into_bytes();
    out.reserve(map.data.len() * 4);
    for row in map.data.chunks_exact(map.width).rev() {
        for v in row {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    Ok(out)
}

/// Writes a map as PFM, atomically.
pub fn write_pfm(map: &DisparityMap, path: &Path) -> Result<()> {
    let bytes = encode_pfm(map)?;
    fsutil::write_atomic(path, |w| w.write_all(&bytes).map_err(|e| Error::io(path, e)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_bottom_up_with_infinities() {
        let data = vec![1.0, 2.5, f32::INFINITY, -0.0, 7.25, 1e-30];
        let map = DisparityMap { width: 3, height: 2, data };
        let bytes = encode_pfm(&map).unwrap();
        assert!(bytes.starts_with(b"Pf\n3 2\n-1\n"));
        // The first row stored is the image's last.
        assert_eq!(&bytes[10..14], &(-0.0f32).to_le_bytes());
        let back = parse_pfm(&bytes).unwrap();
        assert_eq!((back.width, back.height), (3, 2));
        assert_eq!(
            back.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            map.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn big_endian_and_spacing_variants_are_read() {
        let mut bytes = b"Pf 2\n1\r\n1.0\n".to_vec();
        bytes.extend_from_slice(&3.5f32.to_be_bytes());
        bytes.extend_from_slice(&(-1.0f32).to_be_bytes());
        let map = parse_pfm(&bytes).unwrap();
        assert_eq!(map.data, vec![3.5, -1.0]);
    }

    #[test]
    fn malformed_files_are_refused() {
        let ok = encode_pfm(&DisparityMap { width: 2, height: 2, data: vec![0.0; 4] }).unwrap();
        let cases: [(&[u8], &str); 6] = [
            (b"P5\n2 2\n255\n", "not a PFM"),
            (b"PF\n2 2\n-1\n", "three-channel"),
            (b"Pf\n0 2\n-1\n", "width"),
            (b"Pf\n2 2\n0\n", "scale"),
            (&ok[..ok.len() - 1], "needs 16 bytes"),
            (b"Pf", "no Pf/PF tag"),
        ];
        for (bytes, want) in cases {
            let e = parse_pfm(bytes).unwrap_err();
            assert!(e.contains(want), "{want}: {e}");
        }
    }
}
