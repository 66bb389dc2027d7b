//! Reading and writing NumPy `.npy` files (format versions 1.0, 2.0 and 3.0).
//!
//! Only C-ordered arrays are supported. Reading converts any supported numeric dtype to `f32`
//! (DIODE's depth and mask arrays are float32); writing produces little-endian float32.
//! Every error names the file and what is wrong with it.

use std::path::Path;

use crate::{Error, Result};

const MAGIC: &[u8] = b"\x93NUMPY";

/// A C-ordered array read from a `.npy` file, converted to `f32`.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    /// The array's shape, as written in the header.
    pub shape: Vec<usize>,
    /// The elements in C (row-major) order.
    pub data: Vec<f32>,
    /// The dtype string of the file, e.g. `<f4`.
    pub dtype: String,
}

impl NpyArray {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// True when the array has no element.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }
}

/// Reads a `.npy` file. A FIFO or device is refused before anything is read, and so is a
/// file whose header does not match its length, so that no read blocks or grows without end.
pub fn read_npy(path: &Path) -> Result<NpyArray> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if !meta.is_file() {
        return Err(Error::npy(path, "not a regular file"));
    }
    let (dtype, shape) = read_header(path)?;
    let size = dtype_size(&dtype).map_err(|m| Error::npy(path, m))?;
    let need = shape.iter().try_fold(size, |a, &d| a.checked_mul(d));
    // The header takes at most a few KiB; a body much longer than the shape needs is refused.
    if need.is_none_or(|n| meta.len() > (n as u64).saturating_add(1 << 20)) {
        return Err(Error::npy(
            path,
            format!("file is {} bytes, far more than its shape {shape:?} needs", meta.len()),
        ));
    }
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_npy(&bytes).map_err(|m| Error::npy(path, m))
}

/// The dtype string and shape of a `.npy` file, reading only its header.
pub fn read_header(path: &Path) -> Result<(String, Vec<usize>)> {
    use std::io::Read;
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut head = Vec::new();
    file.take(64 << 10).read_to_end(&mut head).map_err(|e| Error::io(path, e))?;
    let (dtype, shape, _) = parse_header(&head).map_err(|m| Error::npy(path, m))?;
    Ok((dtype, shape))
}

fn dtype_size(dtype: &str) -> std::result::Result<usize, String> {
    match dtype {
        "<f8" | "<i8" => Ok(8),
        "<f4" | ">f4" | "<i4" => Ok(4),
        "<f2" => Ok(2),
        "|u1" | "<u1" | "|b1" => Ok(1),
        other => Err(format!("unsupported dtype {other:?}")),
    }
}

/// Parses a `.npy` header: the dtype string, the shape and where the data starts.
fn parse_header(bytes: &[u8]) -> std::result::Result<(String, Vec<usize>, usize), String> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err("not a .npy file (bad magic bytes)".into());
    }
    let major = bytes[6];
    let (header_len, start): (usize, usize) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err("truncated .npy header".into());
            }
            (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12)
        }
        v => return Err(format!("unsupported .npy format version {v}")),
    };
    let end = start.checked_add(header_len).ok_or("bad .npy header length")?;
    if bytes.len() < end {
        return Err("truncated .npy header".into());
    }
    let header = std::str::from_utf8(&bytes[start..end]).map_err(|_| "header is not text")?;
    let dtype = dict_value(header, "descr").ok_or("header has no 'descr'")?;
    let dtype = dtype.trim_matches(|c| c == '\'' || c == '"').to_string();
    let fortran = dict_value(header, "fortran_order").ok_or("header has no 'fortran_order'")?;
    if fortran.trim() != "False" {
        return Err("Fortran-ordered arrays are not supported".into());
    }
    let shape_text = dict_value(header, "shape").ok_or("header has no 'shape'")?;
    let shape = parse_shape(&shape_text)?;
    Ok((dtype, shape, end))
}

/// Parses the bytes of a `.npy` file. The error is a message without the path.
pub fn parse_npy(bytes: &[u8]) -> std::result::Result<NpyArray, String> {
    let (dtype, shape, end) = parse_header(bytes)?;
    let count = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).ok_or("shape overflows")?;
    let body = &bytes[end..];
    let (size, convert): (usize, fn(&[u8]) -> f32) = match dtype.as_str() {
        "<f4" => (4, |b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        ">f4" => (4, |b| f32::from_be_bytes([b[0], b[1], b[2], b[3]])),
        "<f8" => (8, |b| f64::from_le_bytes(b[..8].try_into().unwrap_or([0; 8])) as f32),
        "<f2" => (2, |b| half::f16::from_le_bytes([b[0], b[1]]).to_f32()),
        "|u1" | "<u1" => (1, |b| b[0] as f32),
        "|b1" => (1, |b| if b[0] != 0 { 1.0 } else { 0.0 }),
        "<i4" => (4, |b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32),
        "<i8" => (8, |b| i64::from_le_bytes(b[..8].try_into().unwrap_or([0; 8])) as f32),
        other => return Err(format!("unsupported dtype {other:?}")),
    };
    let need = count.checked_mul(size).ok_or("shape overflows")?;
    if body.len() < need {
        return Err(format!(
            "truncated data: shape {shape:?} of {dtype} needs {need} bytes, file has {}",
            body.len()
        ));
    }
    let data = if dtype == "<f4" {
        // The common case (all of DIODE): a direct loop the compiler vectorises.
        body[..need].chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
    } else {
        body[..need].chunks_exact(size).map(convert).collect()
    };
    Ok(NpyArray { shape, data, dtype })
}

/// Finds the text of `key`'s value in a Python dict literal header.
fn dict_value(header: &str, key: &str) -> Option<String> {
    let pat_a = format!("'{key}'");
    let pat_b = format!("\"{key}\"");
    let pos = header
        .find(&pat_a)
        .map(|p| p + pat_a.len())
        .or_else(|| header.find(&pat_b).map(|p| p + pat_b.len()))?;
    let rest = header[pos..].trim_start().strip_prefix(':')?.trim_start();
    if rest.starts_with('(') {
        let close = rest.find(')')?;
        return Some(rest[..=close].to_string());
    }
    let end = rest.find([',', '}']).unwrap_or(rest.len());
    Some(rest[..end].trim().to_string())
}

fn parse_shape(text: &str) -> std::result::Result<Vec<usize>, String> {
    let inner = text.trim().trim_start_matches('(').trim_end_matches(')');
    inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| format!("bad shape {text}")))
        .collect()
}

/// Encodes a C-ordered float32 array as `.npy` bytes (format 1.0, little-endian).
pub fn encode_npy_f32(shape: &[usize], data: &[f32]) -> Result<Vec<u8>> {
    let count: usize = shape.iter().product();
    if count != data.len() {
        return Err(Error::shape(
            "npy",
            format!("{count} values for shape {shape:?}"),
            format!("{}", data.len()),
        ));
    }
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_text = match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_text}, }}");
    // Pad so that the data starts on a 64-byte boundary; the header ends with a newline.
    let unpadded = MAGIC.len() + 4 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * 4);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    Ok(out)
}

/// Writes a float32 array to `path` atomically.
pub fn write_npy_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<()> {
    let bytes = encode_npy_f32(shape, data)?;
    crate::fsutil::write_atomic(path, |w| w.write_all(&bytes).map_err(|e| Error::io(path, e)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let data: Vec<f32> = (0..24).map(|i| i as f32 * 0.5 - 3.0).collect();
        let bytes = encode_npy_f32(&[2, 3, 4], &data).unwrap();
        assert_eq!((bytes.len() - data.len() * 4) % 64, 0);
        let arr = parse_npy(&bytes).unwrap();
        assert_eq!(arr.shape, vec![2, 3, 4]);
        assert_eq!(arr.data, data);
        let one = parse_npy(&encode_npy_f32(&[3], &[1.0, 2.0, 3.0]).unwrap()).unwrap();
        assert_eq!(one.shape, vec![3]);
    }

    #[test]
    fn rejects_garbage_and_truncation() {
        assert!(parse_npy(b"hello world").unwrap_err().contains("magic"));
        let bytes = encode_npy_f32(&[4, 4], &[0.0; 16]).unwrap();
        let err = parse_npy(&bytes[..bytes.len() - 3]).unwrap_err();
        assert!(err.contains("truncated"), "{err}");
    }
}
