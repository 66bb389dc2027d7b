//! The Middlebury stereo metrics: bad-δ, average and RMS disparity error.
//!
//! As the Middlebury 2014 SDK's `evaldisp` computes them (MiddEval3, and the tables on
//! <https://vision.middlebury.edu/stereo/eval3/>):
//!
//! - A pixel is *evaluated* when its ground truth is finite (`+∞` marks unknown) and, with a
//!   mask, the mask is 255 there (`mask0nocc.png`: 255 non-occluded, 128 occluded, 0 unknown).
//! - A prediction is *invalid* when it is not finite (a hole of a sparse result); a valid one
//!   is clipped to `[0, max_disp]` when a range is given.
//! - `bad-δ = 100 · (#valid with |d − gt| > δ + #invalid) / #evaluated`: a hole counts as an
//!   error (`evaldisp`'s "total bad").
//! - `avgerr = Σ |d − gt| / #valid`, `rms = √(Σ (d − gt)² / #valid)`, over the valid
//!   evaluated pixels.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::disparity::DisparityMap;
use crate::{Error, Result};

/// The Middlebury metrics of one disparity map.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StereoMetrics {
    /// Pixels evaluated (finite ground truth, inside the mask).
    pub evaluated: usize,
    /// Evaluated pixels without a valid prediction, in percent.
    pub invalid_pct: f64,
    /// Percent of evaluated pixels with an error above 1 pixel (holes included).
    pub bad_1: f64,
    /// Percent above 2 pixels (holes included).
    pub bad_2: f64,
    /// Percent above 4 pixels (holes included).
    pub bad_4: f64,
    /// Mean absolute error over the valid evaluated pixels, in pixels.
    pub avg_err: f64,
    /// Root mean square error over the valid evaluated pixels, in pixels.
    pub rms: f64,
}

/// The metrics of `pred` against `gt`, on the pixels where `mask` (when given, one byte per
/// pixel) is 255; valid predictions are clipped to `[0, max_disp]` when it is given.
///
/// # Errors
/// [`Error::Shape`] when the sizes differ, [`Error::BadInput`] when no pixel is evaluated.
pub fn stereo_metrics(
    pred: &DisparityMap,
    gt: &DisparityMap,
    mask: Option<&[u8]>,
    max_disp: Option<f32>,
) -> Result<StereoMetrics> {
    pred.check()?;
    gt.check()?;
    if (pred.width, pred.height) != (gt.width, gt.height) {
        return Err(Error::shape(
            "stereo metrics",
            format!("a {}×{} prediction like the ground truth", gt.width, gt.height),
            format!("{}×{}", pred.width, pred.height),
        ));
    }
    if let Some(m) = mask {
        if m.len() != gt.data.len() {
            return Err(Error::shape(
                "stereo metrics",
                format!("a {}×{} mask", gt.width, gt.height),
                format!("{} values", m.len()),
            ));
        }
    }
    let (mut n, mut invalid, mut valid) = (0usize, 0usize, 0usize);
    let mut bad = [0usize; 3];
    let (mut sum_abs, mut sum_sq) = (0f64, 0f64);
    for (i, (&d, &g)) in pred.data.iter().zip(&gt.data).enumerate() {
        if !g.is_finite() || mask.is_some_and(|m| m[i] != 255) {
            continue;
        }
        n += 1;
        if !d.is_finite() {
            invalid += 1;
            continue;
        }
        let d = match max_disp {
            Some(hi) => d.clamp(0.0, hi),
            None => d,
        };
        let err = (f64::from(d) - f64::from(g)).abs();
        valid += 1;
        sum_abs += err;
        sum_sq += err * err;
        for (b, t) in bad.iter_mut().zip([1.0, 2.0, 4.0]) {
            *b += usize::from(err > t);
        }
    }
    if n == 0 {
        return Err(Error::bad_input(
            "stereo metrics: no pixel has ground truth (inside the mask)",
        ));
    }
    let pct = |k: usize| 100.0 * k as f64 / n as f64;
    let per_valid = |s: f64| if valid > 0 { s / valid as f64 } else { f64::NAN };
    Ok(StereoMetrics {
        evaluated: n,
        invalid_pct: pct(invalid),
        bad_1: pct(bad[0] + invalid),
        bad_2: pct(bad[1] + invalid),
        bad_4: pct(bad[2] + invalid),
        avg_err: per_valid(sum_abs),
        rms: per_valid(sum_sq).sqrt(),
    })
}

/// Reads a Middlebury occlusion mask (`mask0nocc.png`: 8-bit grey, 255 where evaluated).
///
/// # Errors
/// [`Error::Image`] naming the file when it cannot be decoded or is not `width × height`.
pub fn read_mask(path: &Path, width: usize, height: usize) -> Result<Vec<u8>> {
    let limits = crate::ImageLimits::default();
    let img = crate::image_io::load_rgb(path, &limits)?;
    if (img.width() as usize, img.height() as usize) != (width, height) {
        return Err(Error::image(
            path,
            format!(
                "mask is {}×{}, the disparity maps are {width}×{height}",
                img.width(),
                img.height()
            ),
        ));
    }
    Ok(img.pixels().map(|p| p.0[0]).collect())
}

impl StereoMetrics {
    /// One table row: `bad-1.0 bad-2.0 bad-4.0 avgerr rms invalid` with their names.
    pub fn summary(&self) -> String {
        format!(
            "bad-1.0 {:.2}%  bad-2.0 {:.2}%  bad-4.0 {:.2}%  avgerr {:.3} px  rms {:.3} px  invalid {:.2}%  ({} px evaluated)",
            self.bad_1, self.bad_2, self.bad_4, self.avg_err, self.rms, self.invalid_pct, self.evaluated
        )
    }
}
