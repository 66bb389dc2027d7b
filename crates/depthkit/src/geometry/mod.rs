//! Depth in 3-D: cameras, point clouds, PLY files, and metric depth from relative models.
//!
//! ```
//! use depthkit::geometry::{unproject, CloudOptions, Intrinsics};
//! // A 4 × 2 image 2 m away, seen by a camera with a 90° horizontal field of view.
//! let image = image::RgbImage::from_pixel(4, 2, image::Rgb([200, 100, 50]));
//! let camera = Intrinsics::from_fov(Some(90.0), None, 4, 2)?;
//! let cloud = unproject(&[2.0; 8], &image, &camera, &CloudOptions::default())?;
//! // The top-left pixel's centre is 1.5 pixels left of the principal point, at f = 2 px.
//! assert_eq!(cloud.points[0], [-1.5, -0.5, 2.0]);
//! # Ok::<(), depthkit::Error>(())
//! ```
//!
//! Conventions, everywhere in this module (and `docs/point-clouds.md`):
//! - **Camera frame**: x right, y down, z forward (along the optical axis), in metres: OpenCV's
//!   and COLMAP's frame. (OpenGL and Blender look down −z with y up: negate y and z.)
//! - **Depth** is z, the distance along the optical axis, not the distance to the camera
//!   centre; Depth Anything's metric models are trained on such depth (their Hypersim loader
//!   converts distance to depth, `metric_depth/dataset/hypersim.py`).
//! - **Pixels**: the centre of pixel (column `i`, row `j`) is at `(u, v) = (i, j)`, and a point
//!   is `(x, y, z) = ((u − cx) / fx · z, (v − cy) / fy · z, z)` for an undistorted camera.
//!
//! - [`intrinsics`]: [`Intrinsics`] (a pinhole camera, with Brown–Conrady distortion), and
//!   where it comes from ([`CameraSpec`]): pixels, fields of view, a JSON or COLMAP
//!   `cameras.txt` file ([`read_camera_file`]), or the photo's EXIF.
//! - [`cloud`]: [`unproject`], a depth map and its image to a [`PointCloud`].
//! - [`ply`]: [`write_ply`], binary little-endian PLY ([`ply_bytes`] in memory).
//! - [`align`]: [`fit_disparity`], the robust scale-and-shift fit in disparity that turns a
//!   relative prediction into metres against a (sparse) metric depth map.

pub mod align;
pub mod cloud;
pub mod intrinsics;
pub mod ply;

pub use align::{fit_disparity, read_metric_map, DisparityFit, MetricMap};
pub use cloud::{unproject, CloudOptions, PointCloud};
pub use intrinsics::{read_camera_file, Camera, CameraSpec, Distortion, Intrinsics, PixelCamera};
pub use ply::{ply_bytes, write_ply};
