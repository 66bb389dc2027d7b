//! Classical stereo: disparity from a rectified image pair by semi-global matching, depth
//! from the calibration, and the Middlebury formats and metrics.
//!
//! ```
//! use depthkit::stereo::{match_stereo, SgmParams};
//! // A random texture seen 8 pixels further left by the right camera.
//! let (w, h) = (96u32, 40u32);
//! let tex = |x: u32, y: u32| ((x.wrapping_mul(2654435761) ^ y.wrapping_mul(40503)) >> 7) as u8;
//! let left = image::GrayImage::from_fn(w, h, |x, y| image::Luma([tex(x, y)]));
//! let right = image::GrayImage::from_fn(w, h, |x, y| image::Luma([tex(x + 8, y)]));
//! let params = SgmParams { num_disp: 32, ..SgmParams::default() };
//! let disp = match_stereo(&left, &right, &params)?;
//! assert!((disp.data[20 * 96 + 60] - 8.0).abs() < 0.5);
//! # Ok::<(), depthkit::Error>(())
//! ```
//!
//! - [`sgm`]: [`match_stereo`] (Hirschmüller's semi-global matching on census costs; the
//!   loops run in `depthkit_kernels::sgm`, vectorised and parallel) and its [`SgmParams`].
//! - `calib`: [`Calibration`], Middlebury's `calib.txt`, `Z = f · B / (d + doffs)`.
//! - `pfm`: PFM reading and writing (Middlebury's disparity files).
//! - `metrics`: [`StereoMetrics`], bad-1/2/4, average and RMS error as Middlebury reports
//!   them.
//! - [`selfsup`]: the self-supervised losses of a network that predicts disparity from one
//!   image and learns from stereo pairs (Monodepth's appearance, smoothness and left-right
//!   terms, [`stereo_loss`]) and the disparity warp they use.
//!
//! The algorithm, its parameters and measurements: `docs/stereo.md`.

pub(crate) mod calib;
mod disparity;
pub(crate) mod metrics;
pub(crate) mod pfm;
pub mod selfsup;
pub mod sgm;

use std::path::{Path, PathBuf};

use image::GrayImage;

pub use calib::Calibration;
pub use disparity::DisparityMap;
pub use metrics::{read_mask, stereo_metrics, StereoMetrics};
pub use pfm::{read_pfm, write_pfm};
pub use selfsup::{stereo_loss, warp_horizontal, warp_horizontal_with, SelfSupWeights, StereoLoss};
pub use sgm::{match_stereo, match_stereo_with, to_gray, SgmParams, SgmPaths, Stage};

use crate::image_io::{self, ImageLimits};
use crate::{fsutil, Error, Result};

/// A Middlebury scene folder: `im0.png` (left), `im1.png` (right), `calib.txt`, and when
/// present the ground truth `disp0.pfm` and the mask `mask0nocc.png`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MiddleburyScene {
    /// The left image.
    pub left: PathBuf,
    /// The right image.
    pub right: PathBuf,
    /// The calibration.
    pub calib: PathBuf,
    /// The left view's ground-truth disparities, when the folder has them.
    pub gt: Option<PathBuf>,
    /// The non-occlusion mask, when the folder has one.
    pub mask: Option<PathBuf>,
}

impl MiddleburyScene {
    /// The files of the scene in `dir`.
    ///
    /// # Errors
    /// [`Error::Dataset`] naming the folder when `im0.png`, `im1.png` or `calib.txt` is
    /// missing.
    pub fn open(dir: &Path) -> Result<Self> {
        let need = |name: &str| -> Result<PathBuf> {
            let p = dir.join(name);
            if p.is_file() {
                Ok(p)
            } else {
                Err(Error::dataset(dir, format!("not a Middlebury scene folder: no {name}")))
            }
        };
        let maybe = |name: &str| Some(dir.join(name)).filter(|p| p.is_file());
        Ok(MiddleburyScene {
            left: need("im0.png")?,
            right: need("im1.png")?,
            calib: need("calib.txt")?,
            gt: maybe("disp0.pfm"),
            mask: maybe("mask0nocc.png"),
        })
    }
}

/// Loads a rectified pair as grey images (Pillow's `convert("L")` of colour ones).
///
/// # Errors
/// [`Error::Image`] or [`Error::Io`] naming the file that cannot be read, and
/// [`Error::Image`] naming the right image when it is not the left image's size.
pub fn load_pair(
    left: &Path,
    right: &Path,
    limits: &ImageLimits,
) -> Result<(GrayImage, GrayImage)> {
    let l = image_io::load_rgb(left, limits)?;
    let r = image_io::load_rgb(right, limits)?;
    if l.dimensions() != r.dimensions() {
        return Err(Error::image(
            right,
            format!(
                "is {}×{}, but the left image {} is {}×{}: a rectified pair has one size",
                r.width(),
                r.height(),
                fsutil::shown(left),
                l.width(),
                l.height()
            ),
        ));
    }
    Ok((to_gray(&l), to_gray(&r)))
}
