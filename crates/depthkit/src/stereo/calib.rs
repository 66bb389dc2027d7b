//! Stereo calibration: the focal length, baseline and disparity offset that turn disparities
//! into depth, read from a Middlebury `calib.txt` or given directly.
//!
//! The Middlebury 2014 format (<https://vision.middlebury.edu/stereo/data/scenes2014/>) is
//! one `key=value` per line:
//!
//! ```text
//! cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]
//! cam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]
//! doffs=131.111
//! baseline=193.001
//! width=2964
//! height=1988
//! ndisp=280
//! ```
//!
//! `cam0` and `cam1` are the intrinsic matrices (pixels), `baseline` is in millimetres,
//! `doffs = cx1 − cx0` is the x offset of the principal points, and the depth of a pixel
//! of disparity `d` is `Z = f · B / (d + doffs)`. `ndisp` bounds the disparities.

use std::path::{Path, PathBuf};

use crate::{fsutil, Error, Result};

/// What turns a disparity (pixels) into depth (metres): `Z = f · B / (d + doffs)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// Focal length of the left camera in pixels (`cam0[0][0]`).
    pub focal_px: f64,
    /// Distance between the camera centres in metres.
    pub baseline_m: f64,
    /// Difference of the principal points' x coordinates, `cx1 − cx0`, in pixels.
    pub doffs: f64,
    /// The left camera's principal point `(cx0, cy0)` in pixels (`cam0[0][2]`, `cam0[1][2]`),
    /// when a file gives it; point clouds use the image centre otherwise.
    pub principal: Option<(f64, f64)>,
    /// The image size the calibration is for, when the file gives it.
    pub size: Option<(usize, usize)>,
    /// The number of disparities that covers the scene (`ndisp`), when the file gives it.
    pub ndisp: Option<usize>,
    /// The file it was read from (`None` when given directly).
    pub source: Option<PathBuf>,
}

impl Calibration {
    /// A calibration from its three numbers.
    ///
    /// # Errors
    /// [`Error::BadInput`] when the focal length or the baseline is not positive and finite,
    /// or `doffs` is not finite.
    pub fn new(focal_px: f64, baseline_m: f64, doffs: f64) -> Result<Self> {
        let calib = Calibration {
            focal_px,
            baseline_m,
            doffs,
            principal: None,
            size: None,
            ndisp: None,
            source: None,
        };
        calib.validate().map_err(Error::bad_input)?;
        Ok(calib)
    }

    fn validate(&self) -> std::result::Result<(), String> {
        if !(self.focal_px.is_finite() && self.focal_px > 0.0) {
            return Err(format!("focal length {} px: must be positive", self.focal_px));
        }
        if !(self.baseline_m.is_finite() && self.baseline_m > 0.0) {
            return Err(format!("baseline {} m: must be positive", self.baseline_m));
        }
        if !self.doffs.is_finite() {
            return Err(format!("doffs {}: must be finite", self.doffs));
        }
        Ok(())
    }

    /// Reads a Middlebury `calib.txt`.
    ///
    /// # Errors
    /// [`Error::Io`] when it cannot be read, [`Error::Config`] naming the file (and line) when
    /// a line is malformed, `cam0` or `baseline` is missing, or a value is out of range.
    pub fn read_middlebury(path: &Path) -> Result<Self> {
        let bytes = fsutil::read_bounded(path, 1 << 20)?;
        let text = String::from_utf8(bytes)
            .map_err(|_| Error::config(path, "not a text file (not UTF-8)"))?;
        Self::parse_middlebury(&text, path)
    }

    /// Parses the text of a Middlebury `calib.txt`; `path` names it in errors.
    ///
    /// `doffs` defaults to `cx1 − cx0` when the file has both matrices but no `doffs`.
    /// Unknown keys (`isint`, `vmin`, `dyavg`, ...) are ignored.
    ///
    /// # Errors
    /// As [`Calibration::read_middlebury`].
    pub fn parse_middlebury(text: &str, path: &Path) -> Result<Self> {
        let bad = |line: usize, msg: String| Error::config(path, format!("line {line}: {msg}"));
        let (mut cam0, mut cam1) = (None, None);
        let (mut baseline_mm, mut doffs, mut width, mut height, mut ndisp) =
            (None, None, None, None, None);
        for (i, raw) in text.lines().enumerate() {
            let line = raw.trim();
            let n = i + 1;
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let Some((key, value)) = line.split_once('=') else {
                return Err(bad(n, format!("expected key=value, got {:?}", fsutil::escape(line))));
            };
            let (key, value) = (key.trim(), value.trim());
            let number = || -> Result<f64> {
                value.parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| {
                    bad(n, format!("{key}: {:?} is not a number", fsutil::escape(value)))
                })
            };
            let count = || -> Result<usize> {
                value.parse::<usize>().ok().filter(|&v| v > 0).ok_or_else(|| {
                    bad(n, format!("{key}: {:?} is not a positive integer", fsutil::escape(value)))
                })
            };
            match key {
                "cam0" => cam0 = Some(matrix(value).map_err(|m| bad(n, format!("cam0: {m}")))?),
                "cam1" => cam1 = Some(matrix(value).map_err(|m| bad(n, format!("cam1: {m}")))?),
                "baseline" => baseline_mm = Some(number()?),
                "doffs" => doffs = Some(number()?),
                "width" => width = Some(count()?),
                "height" => height = Some(count()?),
                "ndisp" => ndisp = Some(count()?),
                _ => {}
            }
        }
        let missing = |key: &str| {
            Error::config(
                path,
                format!("no {key}= line (a Middlebury calib.txt has cam0, baseline and doffs)"),
            )
        };
        let cam0 = cam0.ok_or_else(|| missing("cam0"))?;
        let baseline_mm = baseline_mm.ok_or_else(|| missing("baseline"))?;
        let doffs = match (doffs, cam1) {
            (Some(d), _) => d,
            (None, Some(c1)) => c1[2] - cam0[2],
            (None, None) => return Err(missing("doffs")),
        };
        let size = match (width, height) {
            (Some(w), Some(h)) => Some((w, h)),
            (None, None) => None,
            _ => return Err(Error::config(path, "width= and height= must be given together")),
        };
        let calib = Calibration {
            focal_px: cam0[0],
            baseline_m: baseline_mm / 1000.0,
            doffs,
            principal: Some((cam0[2], cam0[3])),
            size,
            ndisp,
            source: Some(path.to_path_buf()),
        };
        calib.validate().map_err(|m| Error::config(path, m))?;
        Ok(calib)
    }

    /// Depth in metres of a disparity, `f · B / (d + doffs)`; `None` for an invalid
    /// disparity (not finite) or one at or beyond infinity (`d + doffs ≤ 0`).
    pub fn depth(&self, disparity: f32) -> Option<f32> {
        let sum = f64::from(disparity) + self.doffs;
        (disparity.is_finite() && sum > 0.0).then(|| (self.focal_px * self.baseline_m / sum) as f32)
    }

    /// Checks that an image of `width × height` is the one the calibration describes (when
    /// the file gives a size).
    ///
    /// # Errors
    /// [`Error::Config`] naming the calibration file when the sizes differ.
    pub fn check_size(&self, width: usize, height: usize) -> Result<()> {
        match (self.size, &self.source) {
            (Some((w, h)), Some(src)) if (w, h) != (width, height) => Err(Error::config(
                src,
                format!("is for {w}×{h} images, but the images are {width}×{height}"),
            )),
            _ => Ok(()),
        }
    }
}

/// `[fx 0 cx; 0 fy cy; 0 0 1]` → `[fx, fy, cx, cy]`.
fn matrix(value: &str) -> std::result::Result<[f64; 4], String> {
    let inner = value.strip_prefix('[').and_then(|v| v.strip_suffix(']')).ok_or_else(|| {
        format!("{:?} is not a [a b c; d e f; g h i] matrix", fsutil::escape(value))
    })?;
    let rows: Vec<Vec<f64>> = inner
        .split(';')
        .map(|r| {
            r.split_whitespace().map(|v| v.parse::<f64>().map_err(|_| v.to_string())).collect()
        })
        .collect::<std::result::Result<_, _>>()
        .map_err(|v| format!("{:?} is not a number", fsutil::escape(&v)))?;
    if rows.len() != 3
        || rows.iter().any(|r| r.len() != 3)
        || rows.iter().flatten().any(|v| !v.is_finite())
    {
        return Err(format!("{:?} is not a 3×3 matrix", fsutil::escape(value)));
    }
    if rows[0][0] <= 0.0 {
        return Err(format!("focal length {} is not positive", rows[0][0]));
    }
    Ok([rows[0][0], rows[1][1], rows[0][2], rows[1][2]])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A calibration in the Middlebury 2014 format (made-up values).
    const SAMPLE: &str = "cam0=[3979.911 0 1244.772; 0 3979.911 1019.507; 0 0 1]
cam1=[3979.911 0 1369.115; 0 3979.911 1019.507; 0 0 1]
doffs=124.343
baseline=193.001
width=2964
height=1988
ndisp=270
isint=0
vmin=23
vmax=245
dyavg=0
dymax=0
";

    #[test]
    fn middlebury_file_parses() {
        let c = Calibration::parse_middlebury(SAMPLE, Path::new("calib.txt")).unwrap();
        assert_eq!(c.focal_px, 3979.911);
        assert!((c.baseline_m - 0.193001).abs() < 1e-12);
        assert_eq!((c.doffs, c.size, c.ndisp), (124.343, Some((2964, 1988)), Some(270)));
        assert_eq!(c.principal, Some((1244.772, 1019.507)));
        // Z = f·B / (d + doffs): 3979.911 · 0.193001 / (100 + 124.343).
        let z = c.depth(100.0).unwrap();
        assert!((f64::from(z) - 3979.911 * 0.193001 / 224.343).abs() < 1e-5, "{z}");
        assert_eq!(c.depth(f32::INFINITY), None);
        assert_eq!(c.depth(-200.0), None);
        assert!(c.check_size(2964, 1988).is_ok());
        let e = c.check_size(741, 500).unwrap_err().to_string();
        assert!(e.contains("calib.txt") && e.contains("2964×1988") && e.contains("741×500"), "{e}");
    }

    #[test]
    fn doffs_comes_from_the_matrices_when_missing() {
        let text = SAMPLE.replace("doffs=124.343\n", "");
        let c = Calibration::parse_middlebury(&text, Path::new("c.txt")).unwrap();
        assert!((c.doffs - (1369.115 - 1244.772)).abs() < 1e-9);
    }

    #[test]
    fn malformed_files_name_the_file_and_line() {
        let cases = [
            (SAMPLE.replace("baseline=193.001", "baseline=abc"), "line 4: baseline"),
            (SAMPLE.replace("baseline=193.001", "baseline=-1"), "baseline -0.001 m"),
            (SAMPLE.replace("baseline=193.001\n", ""), "no baseline="),
            (SAMPLE.replace("cam0=[3979.911 0 1244.772;", "cam0=[3979.911 0;"), "line 1: cam0"),
            (SAMPLE.replace("cam0=", "cam0 "), "line 1: expected key=value"),
            (SAMPLE.replace("width=2964\n", ""), "together"),
            (SAMPLE.replace("ndisp=270", "ndisp=0"), "line 7: ndisp"),
            ("".to_string(), "no cam0="),
        ];
        for (text, want) in cases {
            let e = Calibration::parse_middlebury(&text, Path::new("scene/calib.txt")).unwrap_err();
            let e = e.to_string();
            assert!(e.starts_with("scene/calib.txt: ") && e.contains(want), "{want}: {e}");
        }
    }

    #[test]
    fn direct_values_are_checked() {
        assert!(Calibration::new(1000.0, 0.1, 0.0).is_ok());
        assert!(Calibration::new(0.0, 0.1, 0.0).is_err());
        assert!(Calibration::new(1000.0, f64::NAN, 0.0).is_err());
    }
}
