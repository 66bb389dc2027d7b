//! [`DisparityMap`], the matcher's result, in a file of its own so that the matcher (`sgm`)
//! and the scene I/O (`mod.rs`) both depend on it and not on each other.

use super::calib::Calibration;
use crate::{Error, Result};

/// A disparity map (pixels, row-major `height × width`); `+∞` marks pixels without a value
/// (Middlebury's convention).
#[derive(Debug, Clone, PartialEq)]
pub struct DisparityMap {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `height × width` disparities.
    pub data: Vec<f32>,
}

impl DisparityMap {
    pub(crate) fn check(&self) -> Result<()> {
        if self.width == 0 || self.height == 0 || self.data.len() != self.width * self.height {
            return Err(Error::shape(
                "disparity map",
                format!("{} values for {}×{}", self.width * self.height, self.width, self.height),
                format!("{}", self.data.len()),
            ));
        }
        Ok(())
    }

    /// Depth in metres of every pixel, `f · B / (d + doffs)`; NaN where the disparity is
    /// invalid or `d + doffs ≤ 0`.
    pub fn depth(&self, calib: &Calibration) -> Vec<f32> {
        self.data.iter().map(|&d| calib.depth(d).unwrap_or(f32::NAN)).collect()
    }

    /// Whether each pixel has a disparity.
    pub fn valid(&self) -> Vec<bool> {
        self.data.iter().map(|d| d.is_finite()).collect()
    }

    /// The share of pixels with a disparity, in [0, 1].
    pub fn density(&self) -> f64 {
        let n = self.data.iter().filter(|d| d.is_finite()).count();
        n as f64 / self.data.len().max(1) as f64
    }
}
