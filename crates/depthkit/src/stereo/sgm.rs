//! The semi-global matching driver: checks, the kernels' stages, and the post-processing
//! (left-right check, speckle filter).

use image::GrayImage;

use super::disparity::DisparityMap;
use crate::{Error, Result};
use depthkit_kernels::sgm as k;

/// The largest P2 the aggregation accepts (larger ones could overflow its 16-bit sums).
pub const MAX_P2: u16 = k::MAX_P2;

/// The vector code the matching runs on this CPU (`avx512bw`, `avx2` or `portable`).
pub fn kernel_name() -> &'static str {
    k::path_name(depthkit_kernels::cpu::isa())
}

/// Aggregation directions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SgmPaths {
    /// The four axis directions and the four diagonals (Hirschmüller's recommendation), in
    /// two passes over a stored volume.
    Eight,
    /// →, ↓, ↘, ↙ and ← in one top-down pass without a stored volume (OpenCV's default
    /// scheme): less memory and time, a little less accurate.
    Five,
}

/// The parameters of [`match_stereo`].
#[derive(Debug, Clone, PartialEq)]
pub struct SgmParams {
    /// Disparities searched: `0..num_disp`, rounded up to a multiple of 16.
    pub num_disp: usize,
    /// Penalty of a disparity change of one pixel between neighbours (census bits).
    pub p1: u16,
    /// Penalty of a larger change (census bits), at most 2048.
    pub p2: u16,
    /// Aggregation directions.
    pub paths: SgmPaths,
    /// OpenCV's `uniquenessRatio` in percent: a pixel whose second-best disparity (more than
    /// one away) costs less than `best · 100 / (100 − u)` is invalid. 0 turns it off.
    pub uniqueness: u8,
    /// Largest difference between the left disparity and the right view's at the matched
    /// pixel (pixels); `None` turns the left-right check off.
    pub lr_max_diff: Option<f32>,
    /// Connected regions (4-neighbours whose disparities differ by at most
    /// `speckle_range`) of at most this many pixels are invalidated; 0 turns it off.
    pub speckle_size: usize,
    /// See `speckle_size` (pixels of disparity).
    pub speckle_range: f32,
}

impl Default for SgmParams {
    /// Measured on the Middlebury 2014 Motorcycle pair at quarter size (docs/stereo.md).
    fn default() -> Self {
        SgmParams {
            num_disp: 128,
            p1: 12,
            p2: 120,
            paths: SgmPaths::Eight,
            uniqueness: 0,
            lr_max_diff: Some(2.0),
            speckle_size: 100,
            speckle_range: 2.0,
        }
    }
}

impl SgmParams {
    /// The number of disparities the kernels search: `num_disp` rounded up to 16.
    pub fn disparities(&self) -> usize {
        self.num_disp.max(1).div_ceil(16) * 16
    }

    /// Bytes of memory matching a `width × height` pair takes (with eight paths, the two aggregated
    /// volumes; with five, a few rows).
    pub fn memory(&self, width: usize, height: usize) -> u64 {
        let per_pixel = match self.paths {
            SgmPaths::Eight => 4 * self.disparities() as u64,
            SgmPaths::Five => 32,
        };
        (width as u64) * (height as u64) * per_pixel
    }

    fn check(&self, width: usize) -> Result<()> {
        let nd = self.disparities();
        if self.num_disp == 0 {
            return Err(Error::bad_input("the disparity range must hold at least one disparity"));
        }
        if nd > width {
            return Err(Error::bad_input(format!(
                "a disparity range of {nd} (0..{nd}{}) is wider than the {width}-pixel-wide images",
                if nd != self.num_disp { ", rounded up to a multiple of 16" } else { "" }
            )));
        }
        if self.p1 > self.p2 || self.p2 > k::MAX_P2 {
            return Err(Error::bad_input(format!(
                "penalties P1 = {}, P2 = {}: need P1 ≤ P2 ≤ {}",
                self.p1,
                self.p2,
                k::MAX_P2
            )));
        }
        if self.uniqueness >= 100 {
            return Err(Error::bad_input(format!(
                "uniqueness {}%: must be below 100",
                self.uniqueness
            )));
        }
        let negative = |v: f32| v.is_nan() || v < 0.0;
        if self.lr_max_diff.is_some_and(negative) || negative(self.speckle_range) {
            return Err(Error::bad_input("the left-right and speckle tolerances must be ≥ 0"));
        }
        Ok(())
    }
}

/// A stage of [`match_stereo_with`], reported as it starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Census transforms of both images.
    Census,
    /// Matching costs and their path-wise aggregation (with five paths, the winners too).
    Aggregation,
    /// Winner-take-all and sub-pixel refinement (eight paths).
    Selection,
    /// Left-right check and speckle filter.
    Filtering,
}

impl Stage {
    /// A short name for progress messages.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Census => "census transform",
            Stage::Aggregation => "costs and aggregation",
            Stage::Selection => "winner-take-all",
            Stage::Filtering => "left-right check and speckle filter",
        }
    }
}

/// The left image's disparity map of a rectified pair (see [`match_stereo_with`]).
///
/// # Errors
/// As [`match_stereo_with`].
pub fn match_stereo(
    left: &GrayImage,
    right: &GrayImage,
    params: &SgmParams,
) -> Result<DisparityMap> {
    match_stereo_with(left, right, params, &mut |_| {})
}

/// The left image's disparity map of a rectified pair by semi-global matching: 9 × 7 census
/// costs, aggregation along 8 (or 4) paths, winner-take-all with parabola refinement, a
/// left-right check and a speckle filter. Invalid pixels are `+∞`. `progress` hears of each
/// stage as it starts.
///
/// # Errors
/// [`Error::Shape`] when the images differ in size, [`Error::BadInput`] when the
/// disparity range is wider than the images or a parameter is out of range.
pub fn match_stereo_with(
    left: &GrayImage,
    right: &GrayImage,
    params: &SgmParams,
    progress: &mut dyn FnMut(Stage),
) -> Result<DisparityMap> {
    let (w, h) = (left.width() as usize, left.height() as usize);
    if left.dimensions() != right.dimensions() {
        return Err(Error::shape(
            "stereo matching",
            format!("a right image of the left image's size, {w}×{h}"),
            format!("{}×{}", right.width(), right.height()),
        ));
    }
    if w == 0 || h == 0 {
        return Err(Error::bad_input("stereo matching: empty images"));
    }
    params.check(w)?;
    let nd = params.disparities();
    progress(Stage::Census);
    let (mut cl, mut cr) = (k::volume::<u64>(w * h), k::volume::<u64>(w * h));
    rayon::join(
        || k::census(left.as_raw(), w, h, &mut cl),
        || k::census(right.as_raw(), w, h, &mut cr),
    );
    let mut disp = vec![0f32; w * h];
    let mut right_disp = vec![0u16; w * h];
    let penalties = (params.p1, params.p2);
    match params.paths {
        SgmPaths::Eight => {
            progress(Stage::Aggregation);
            let n = w * h * nd;
            let (mut down, mut up) = (k::volume::<u16>(n), k::volume::<u16>(n));
            k::aggregate(&cl, &cr, w, h, nd, penalties, &mut down, &mut up);
            progress(Stage::Selection);
            k::winners(&down, &up, w, h, nd, params.uniqueness, &mut disp, &mut right_disp);
        }
        SgmPaths::Five => {
            progress(Stage::Aggregation);
            let uniqueness = params.uniqueness;
            k::single_pass(&cl, &cr, w, h, nd, penalties, uniqueness, &mut disp, &mut right_disp);
        }
    }
    drop((cl, cr));
    progress(Stage::Filtering);
    if let Some(tol) = params.lr_max_diff {
        left_right_check(&mut disp, &right_disp, w, tol);
    }
    if params.speckle_size > 0 {
        filter_speckles(&mut disp, w, h, params.speckle_size, params.speckle_range);
    }
    Ok(DisparityMap { width: w, height: h, data: disp })
}

/// Invalidates each left disparity `d` at `x` whose right-view disparity at `x − d` differs
/// from it by more than `tol`.
pub fn left_right_check(disp: &mut [f32], right: &[u16], w: usize, tol: f32) {
    for (row, rrow) in disp.chunks_exact_mut(w).zip(right.chunks_exact(w)) {
        for (x, d) in row.iter_mut().enumerate() {
            if !d.is_finite() {
                continue;
            }
            let xr = (x as f32 - *d).round();
            let ok = xr >= 0.0 && (f32::from(rrow[xr as usize]) - *d).abs() <= tol;
            if !ok {
                *d = f32::INFINITY;
            }
        }
    }
}

/// Invalidates the connected regions of at most `max_size` pixels, where pixels connect to
/// their 4-neighbours whose disparity differs by at most `range` (OpenCV's
/// `filterSpeckles`).
pub fn filter_speckles(disp: &mut [f32], w: usize, h: usize, max_size: usize, range: f32) {
    let mut label = vec![0u32; w * h];
    let mut stack = Vec::new();
    let mut region = Vec::new();
    let mut next = 0u32;
    for start in 0..w * h {
        if label[start] != 0 || !disp[start].is_finite() {
            continue;
        }
        next += 1;
        label[start] = next;
        stack.push(start);
        region.clear();
        while let Some(p) = stack.pop() {
            region.push(p);
            let (x, y) = (p % w, p / w);
            let d = disp[p];
            let mut visit = |q: usize| {
                if label[q] == 0 && disp[q].is_finite() && (disp[q] - d).abs() <= range {
                    label[q] = next;
                    stack.push(q);
                }
            };
            if x > 0 {
                visit(p - 1);
            }
            if x + 1 < w {
                visit(p + 1);
            }
            if y > 0 {
                visit(p - w);
            }
            if y + 1 < h {
                visit(p + w);
            }
        }
        if region.len() <= max_size {
            for &p in &region {
                disp[p] = f32::INFINITY;
            }
        }
    }
}

/// Pillow's `convert("L")` of an RGB image: `(19595 R + 38470 G + 7471 B + 2¹⁵) >> 16`.
pub fn to_gray(rgb: &image::RgbImage) -> GrayImage {
    let data = rgb
        .pixels()
        .map(|p| {
            let [r, g, b] = p.0.map(u32::from);
            ((19595 * r + 38470 * g + 7471 * b + 0x8000) >> 16) as u8
        })
        .collect();
    GrayImage::from_raw(rgb.width(), rgb.height(), data).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_speckles_go_large_regions_stay() {
        // A 6×4 plane at 10 with a 2-pixel island at 30 and one invalid pixel.
        let (w, h) = (6, 4);
        let mut d = vec![10.0f32; w * h];
        d[7] = 30.0;
        d[8] = 30.5;
        d[20] = f32::INFINITY;
        filter_speckles(&mut d, w, h, 2, 1.0);
        assert!(d[7].is_infinite() && d[8].is_infinite());
        assert_eq!(d.iter().filter(|v| v.is_finite()).count(), w * h - 3);
    }

    #[test]
    fn left_right_check_keeps_consistent_pixels() {
        let mut d = vec![1.0, 1.0, 2.0, 1.2];
        let right = vec![1, 1, 1, 3];
        left_right_check(&mut d, &right, 4, 1.0);
        // x = 3, d = 1.2 → right[2] = 1: kept; x = 2, d = 2 → right[0] = 1: kept (|1 − 2| ≤ 1).
        assert_eq!(d, vec![f32::INFINITY, 1.0, 2.0, 1.2]);
    }

    #[test]
    fn gray_is_pillows() {
        let rgb = image::RgbImage::from_raw(2, 1, vec![255, 0, 0, 10, 200, 30]).unwrap();
        // Pillow: Image.new("RGB", ...).convert("L") gives 76 and 124 for these pixels.
        assert_eq!(to_gray(&rgb).into_raw(), vec![76, 124]);
    }
}
