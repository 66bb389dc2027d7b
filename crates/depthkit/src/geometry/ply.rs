//! Writing point clouds as binary little-endian PLY (Greg Turk's format, version 1.0).
//!
//! The header names one `vertex` element with `float x, y, z` and `uchar red, green, blue`,
//! the property names Open3D, MeshLab, CloudCompare and `plyfile` read as positions and
//! colours. Its comments say that depthkit wrote the file (`comment Software: depthkit`, how
//! `--overwrite` recognises its own outputs), the frame and units, and the camera used.

use std::io::Write;
use std::path::Path;

use super::cloud::PointCloud;
use crate::{fsutil, Error, Result};

/// The comment line that marks a PLY file as depthkit's (`output::is_own_output` reads it).
pub const SOFTWARE_COMMENT: &str = "comment Software: depthkit";

/// The header of a cloud of `count` vertices with the given comment lines, made ASCII as the
/// format requires ([`ascii_comment`]).
pub fn header(count: usize, comments: &[String]) -> String {
    let mut h = String::from("ply\nformat binary_little_endian 1.0\n");
    h.push_str(SOFTWARE_COMMENT);
    h.push('\n');
    for c in comments {
        h.push_str("comment ");
        h.push_str(ascii_comment(c).trim());
        h.push('\n');
    }
    h.push_str(&format!("element vertex {count}\n"));
    for p in ["float x", "float y", "float z", "uchar red", "uchar green", "uchar blue"] {
        h.push_str("property ");
        h.push_str(p);
        h.push('\n');
    }
    h.push_str("end_header\n");
    h
}

/// A comment line in ASCII (PLY headers are ASCII; readers such as `plyfile` refuse anything
/// else): the symbols depthkit's messages use spelled out, control characters as spaces (so a
/// comment stays one line), anything else as `\u{…}`.
pub fn ascii_comment(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for ch in text.chars() {
        match ch {
            ' '..='~' => out.push(ch),
            c if c.is_control() => out.push(' '),
            '→' => out.push_str("->"),
            '·' => out.push('*'),
            '×' => out.push('x'),
            '²' => out.push_str("^2"),
            '√' => out.push_str("sqrt"),
            '°' => out.push_str(" deg"),
            '−' => out.push('-'),
            '≤' => out.push_str("<="),
            'σ' => out.push_str("sigma"),
            c => out.push_str(&format!("\\u{{{:x}}}", u32::from(c))),
        }
    }
    out
}

/// Writes `cloud` to `path` atomically (a temporary file renamed into place).
///
/// # Errors
/// [`Error::Shape`] when points and colours differ in number, [`Error::Io`] naming `path`.
pub fn write_ply(path: &Path, cloud: &PointCloud, comments: &[String]) -> Result<()> {
    check(cloud)?;
    fsutil::write_atomic(path, |w| write_to(w, cloud, comments).map_err(|e| Error::io(path, e)))
}

/// The bytes [`write_ply`] writes, in memory (for `depthkit serve`).
///
/// # Errors
/// [`Error::Shape`] when points and colours differ in number.
pub fn ply_bytes(cloud: &PointCloud, comments: &[String]) -> Result<Vec<u8>> {
    check(cloud)?;
    let mut out = Vec::with_capacity(512 + 15 * cloud.len());
    // Writing into a Vec cannot fail.
    write_to(&mut out, cloud, comments).map_err(|e| Error::io(Path::new("memory"), e))?;
    Ok(out)
}

fn check(cloud: &PointCloud) -> Result<()> {
    if cloud.points.len() != cloud.colors.len() {
        return Err(Error::shape(
            "ply",
            "one colour per point",
            format!("{} points, {} colours", cloud.points.len(), cloud.colors.len()),
        ));
    }
    Ok(())
}

/// The header, then one 15-byte record per point: x, y, z as little-endian f32, then r, g, b.
fn write_to<W: Write + ?Sized>(
    w: &mut W,
    cloud: &PointCloud,
    comments: &[String],
) -> std::io::Result<()> {
    w.write_all(header(cloud.len(), comments).as_bytes())?;
    let mut rec = [0u8; 15];
    for (p, c) in cloud.points.iter().zip(&cloud.colors) {
        for (k, v) in p.iter().enumerate() {
            rec[4 * k..4 * k + 4].copy_from_slice(&v.to_le_bytes());
        }
        rec[12..].copy_from_slice(c);
        w.write_all(&rec)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_and_records() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.ply");
        let cloud = PointCloud { points: vec![[1.0, -2.0, 3.5]], colors: vec![[9, 8, 7]] };
        write_ply(&path, &cloud, &["camera: a\nb → √2 · 3° é".to_string()]).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let text = String::from_utf8_lossy(&bytes);
        let end = text.find("end_header\n").unwrap() + "end_header\n".len();
        assert!(
            text.starts_with("ply\nformat binary_little_endian 1.0\ncomment Software: depthkit\n")
        );
        assert!(text.contains("comment camera: a b -> sqrt2 * 3 deg \\u{e9}\nelement vertex 1\n"));
        assert!(bytes[..end].is_ascii());
        let body = &bytes[end..];
        assert_eq!(body.len(), 15);
        assert_eq!(f32::from_le_bytes(body[4..8].try_into().unwrap()), -2.0);
        assert_eq!(&body[12..], &[9, 8, 7]);
        assert!(crate::output::is_own_output(&path));
        assert_eq!(ply_bytes(&cloud, &["camera: a\nb → √2 · 3° é".to_string()]).unwrap(), bytes);
        let bad = PointCloud { points: vec![[0.0; 3]], colors: vec![] };
        assert!(write_ply(&dir.path().join("d.ply"), &bad, &[]).is_err());
        assert!(!dir.path().join("d.ply").exists());
        assert!(ply_bytes(&bad, &[]).is_err());
    }
}
