//! Depth maps to coloured point clouds through a pinhole camera.

use image::RgbImage;

use super::intrinsics::Intrinsics;
use crate::{Error, Result};

/// Points in the camera frame (metres; x right, y down, z forward) with their colours.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    pub points: Vec<[f32; 3]>,
    pub colors: Vec<[u8; 3]>,
}

impl PointCloud {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// True when there is no point.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// Which pixels become points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CloudOptions {
    /// Every `stride`-th pixel along each axis, starting at the top-left one (1 = all).
    pub stride: usize,
    /// Points farther than this (z, metres) are left out.
    pub max_depth: Option<f32>,
}

impl Default for CloudOptions {
    fn default() -> Self {
        CloudOptions { stride: 1, max_depth: None }
    }
}

/// The point of every kept pixel: `(x, y, z) = (X·z, Y·z, z)` where `(X, Y)` is the pixel's
/// ray ([`Intrinsics::ray`]) and `z` its depth along the optical axis, coloured by `image`.
///
/// A pixel is left out when its depth is not finite, not positive, or beyond
/// `opts.max_depth`, and where the lens distortion cannot be inverted.
///
/// # Shapes
/// `depth`: `height × width`, row-major, with `image` and `intrinsics` of the same size.
///
/// # Errors
/// [`Error::Shape`] when the sizes disagree or the stride is 0.
pub fn unproject(
    depth: &[f32],
    image: &RgbImage,
    intrinsics: &Intrinsics,
    opts: &CloudOptions,
) -> Result<PointCloud> {
    let (w, h) = (image.width() as usize, image.height() as usize);
    if depth.len() != w * h || (intrinsics.width as usize, intrinsics.height as usize) != (w, h) {
        return Err(Error::shape(
            "point cloud",
            format!("a depth map and a camera for the {w}×{h} image"),
            format!(
                "{} depth values and a camera for {}×{}",
                depth.len(),
                intrinsics.width,
                intrinsics.height
            ),
        ));
    }
    if opts.stride == 0 {
        return Err(Error::shape("point cloud", "a stride of at least 1", "0"));
    }
    let far = opts.max_depth.unwrap_or(f32::INFINITY);
    let mut cloud = PointCloud::default();
    for v in (0..h).step_by(opts.stride) {
        for u in (0..w).step_by(opts.stride) {
            let z = depth[v * w + u];
            if !(z.is_finite() && z > 0.0 && z <= far) {
                continue;
            }
            let Some((rx, ry)) = intrinsics.ray(u as f64, v as f64) else { continue };
            let z64 = f64::from(z);
            cloud.points.push([(rx * z64) as f32, (ry * z64) as f32, z]);
            cloud.colors.push(image.get_pixel(u as u32, v as u32).0);
        }
    }
    Ok(cloud)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pinhole_points_and_what_is_left_out() {
        let (w, h) = (4u32, 3u32);
        let image = RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let mut depth: Vec<f32> = (0..12).map(|i| 1.0 + i as f32).collect();
        depth[1] = f32::NAN;
        depth[2] = 0.0;
        depth[3] = -1.0;
        let cam = Intrinsics::centred(2.0, 4.0, w, h);
        let opts = CloudOptions { stride: 1, max_depth: Some(11.0) };
        let cloud = unproject(&depth, &image, &cam, &opts).unwrap();
        // 12 pixels less NaN, 0, negative and the one at 12 m.
        assert_eq!(cloud.len(), 8);
        // Pixel (2, 1): z = 7, x = (2 − 1.5)/2·7, y = (1 − 1)/4·7.
        let k = cloud.colors.iter().position(|c| c == &[2, 1, 7]).unwrap();
        assert_eq!(cloud.points[k], [1.75, 0.0, 7.0]);
        let strided = unproject(&depth, &image, &cam, &CloudOptions { stride: 2, max_depth: None });
        // Pixels (0,0), (2,0), (0,2), (2,2); (2,0) has depth 0.
        assert_eq!(strided.unwrap().len(), 3);
        assert!(unproject(&depth[1..], &image, &cam, &opts).is_err());
    }
}
