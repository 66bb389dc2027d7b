//! The frames of a folder, in order.

use std::cmp::Ordering;
use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// Compares file names as people number frames: runs of digits by value (`f2` < `f10`), the
/// rest by character; equal values with more leading zeros come first, so the order is total.
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    let (mut x, mut y) = (a.as_bytes(), b.as_bytes());
    while let (Some(&ca), Some(&cb)) = (x.first(), y.first()) {
        if ca.is_ascii_digit() && cb.is_ascii_digit() {
            let da = x.iter().take_while(|c| c.is_ascii_digit()).count();
            let db = y.iter().take_while(|c| c.is_ascii_digit()).count();
            let (na, nb) = (&x[..da], &y[..db]);
            let trim = |n: &[u8]| {
                let z = n.iter().take_while(|&&c| c == b'0').count();
                n.len() - z
            };
            let (ta, tb) = (trim(na), trim(nb));
            let ord = ta
                .cmp(&tb)
                .then_with(|| na[da - ta..].cmp(&nb[db - tb..]))
                .then_with(|| db.cmp(&da));
            if ord != Ordering::Equal {
                return ord;
            }
            (x, y) = (&x[da..], &y[db..]);
        } else {
            if ca != cb {
                return ca.cmp(&cb);
            }
            (x, y) = (&x[1..], &y[1..]);
        }
    }
    x.len().cmp(&y.len())
}

/// The image files directly in `dir` (not in sub-folders; hidden files and files depthkit
/// wrote left out), in natural order of their names.
///
/// # Errors
/// `dir` cannot be read, or holds no image.
pub fn list_frames(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut frames = Vec::new();
    for entry in rd {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        if name.starts_with('.') || !path.is_file() || !crate::image_io::is_image_path(&path) {
            continue;
        }
        if crate::output::is_own_output(&path) {
            continue;
        }
        frames.push((name, path));
    }
    if frames.is_empty() {
        return Err(Error::dataset(dir, "no image frames in this folder"));
    }
    frames.sort_by(|a, b| natural_cmp(&a.0, &b.0));
    Ok(frames.into_iter().map(|(_, p)| p).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_sort_by_value() {
        let mut names = vec!["f10.png", "f2.png", "f1.png", "f02.png", "g.png", "f1a.png"];
        names.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(names, ["f1.png", "f1a.png", "f02.png", "f2.png", "f10.png", "g.png"]);
        assert_eq!(natural_cmp("0009", "0010"), Ordering::Less);
    }
}
