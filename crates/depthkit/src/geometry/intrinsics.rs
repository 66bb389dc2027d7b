//! Pinhole cameras: where their intrinsics come from and how a pixel becomes a ray.
//!
//! Conventions (the [module docs](super) and `docs/point-clouds.md` say why):
//! - Pixel coordinates: the centre of the pixel in column `i`, row `j` is at `(u, v) = (i, j)`
//!   (OpenCV's convention), so a centred principal point is `((W − 1) / 2, (H − 1) / 2)`.
//!   COLMAP puts that centre at `(i + 0.5, j + 0.5)`; its `cx`, `cy` are converted by −0.5.
//! - A field of view spans the whole image, edge to edge: `fx = (W / 2) / tan(fov_x / 2)`.
//! - The 35 mm-equivalent focal length is by the diagonal (CIPA DCG-001):
//!   `fx = fy = f35 · √(W² + H²) / 43.267 mm`, `43.267 = √(36² + 24²)`.

use std::path::Path;

use serde::Deserialize;

use crate::image_io::exif::ExifCamera;
use crate::{fsutil, Error, Result};

/// The diagonal of the 36 × 24 mm frame of 35 mm film, in millimetres.
pub const FILM_35MM_DIAGONAL_MM: f64 = 43.266_615_305_567_87;

/// Brown–Conrady lens distortion as OpenCV and COLMAP write it: radial `k1`, `k2`, tangential
/// `p1`, `p2`, on normalised image coordinates. All zero means none.
///
/// A normalised point `(x, y)` is seen at `(x·R + 2·p1·x·y + p2·(r² + 2x²),
/// y·R + p1·(r² + 2y²) + 2·p2·x·y)` with `r² = x² + y²` and `R = 1 + k1·r² + k2·r⁴`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
}

impl Distortion {
    /// True when every coefficient is zero.
    pub fn is_none(&self) -> bool {
        *self == Distortion::default()
    }

    /// Where the normalised point `(x, y)` is seen, and the Jacobian of that map.
    fn distort(&self, x: f64, y: f64) -> ((f64, f64), [f64; 4]) {
        let Distortion { k1, k2, p1, p2 } = *self;
        let r2 = x * x + y * y;
        let radial = 1.0 + k1 * r2 + k2 * r2 * r2;
        // d(radial)/dx = 2x·(k1 + 2·k2·r²), likewise for y.
        let g = 2.0 * (k1 + 2.0 * k2 * r2);
        let dx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let dy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        let j = [
            radial + x * x * g + 2.0 * p1 * y + 6.0 * p2 * x,
            x * y * g + 2.0 * p1 * x + 2.0 * p2 * y,
            x * y * g + 2.0 * p1 * x + 2.0 * p2 * y,
            radial + y * y * g + 6.0 * p1 * y + 2.0 * p2 * x,
        ];
        ((dx, dy), j)
    }

    /// The normalised point seen at `(xd, yd)`: the distortion inverted by Newton's method
    /// from `(xd, yd)`; `None` where it does not converge (far outside the calibrated field).
    pub fn undistort(&self, xd: f64, yd: f64) -> Option<(f64, f64)> {
        if self.is_none() {
            return Some((xd, yd));
        }
        let (mut x, mut y) = (xd, yd);
        for _ in 0..50 {
            let ((fx, fy), [a, b, c, d]) = self.distort(x, y);
            let (ex, ey) = (fx - xd, fy - yd);
            let det = a * d - b * c;
            if !det.is_finite() || det.abs() < 1e-12 {
                return None;
            }
            let sx = (d * ex - b * ey) / det;
            let sy = (a * ey - c * ex) / det;
            x -= sx;
            y -= sy;
            if sx.abs() < 1e-14 && sy.abs() < 1e-14 {
                break;
            }
        }
        let ((fx, fy), _) = self.distort(x, y);
        ((fx - xd).abs() < 1e-9 && (fy - yd).abs() < 1e-9).then_some((x, y))
    }
}

/// A camera for one image size: focal lengths and principal point in pixels of that size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Focal length along x (image columns), pixels.
    pub fx: f64,
    /// Focal length along y (image rows), pixels.
    pub fy: f64,
    /// Principal point, pixels; the centre of the top-left pixel is `(0, 0)`.
    pub cx: f64,
    pub cy: f64,
    /// The image size these values are for.
    pub width: u32,
    pub height: u32,
    pub distortion: Distortion,
}

impl Intrinsics {
    /// A camera whose principal point is the image centre.
    pub fn centred(fx: f64, fy: f64, width: u32, height: u32) -> Self {
        let (cx, cy) = centre(width, height);
        Intrinsics { fx, fy, cx, cy, width, height, distortion: Distortion::default() }
    }

    /// A camera from horizontal and/or vertical fields of view in degrees (edge to edge of the
    /// image), principal point at the centre; one angle alone means square pixels.
    ///
    /// # Errors
    /// [`Error::BadInput`] for no angle or one outside (0°, 180°).
    pub fn from_fov(
        fov_x: Option<f64>,
        fov_y: Option<f64>,
        width: u32,
        height: u32,
    ) -> Result<Self> {
        let focal = |deg: f64, size: u32| -> Result<f64> {
            if !(deg > 0.0 && deg < 180.0) {
                return Err(Error::bad_input(format!(
                    "field of view {deg}° is outside (0°, 180°)"
                )));
            }
            Ok(f64::from(size) / 2.0 / (deg.to_radians() / 2.0).tan())
        };
        let (fx, fy) = match (fov_x, fov_y) {
            (Some(x), Some(y)) => (focal(x, width)?, focal(y, height)?),
            (Some(x), None) => {
                let f = focal(x, width)?;
                (f, f)
            }
            (None, Some(y)) => {
                let f = focal(y, height)?;
                (f, f)
            }
            (None, None) => return Err(Error::bad_input("no field of view given")),
        };
        Ok(Intrinsics::centred(fx, fy, width, height))
    }

    /// The camera of a photo from its EXIF tags, and a line saying what was used.
    ///
    /// `width × height` is the upright image (EXIF orientation applied). In order:
    /// 1. `FocalLengthIn35mmFilm` f35: `fx = fy = f35 · √(W² + H²) / 43.267` (the diagonal
    ///    rule, which is also independent of the orientation).
    /// 2. `FocalLength` f with `FocalPlaneXResolution`/`YResolution` (pixels per unit of
    ///    `FocalPlaneResolutionUnit` on the sensor): `fx = f · px_per_mm_x`, `fy = f ·
    ///    px_per_mm_y` for the stored image, scaled by `W / PixelXDimension` when the image was
    ///    resized since (same aspect ratio), and swapped for orientations 5–8.
    ///
    /// The principal point is the image centre.
    ///
    /// # Errors
    /// [`Error::Camera`] naming `path` and the tags that are missing.
    pub fn from_exif(
        exif: Option<&ExifCamera>,
        width: u32,
        height: u32,
        path: &Path,
    ) -> Result<(Self, String)> {
        let Some(exif) = exif else {
            return Err(Error::camera(path, "no camera intrinsics: the image has no EXIF data"));
        };
        let (w, h) = (f64::from(width), f64::from(height));
        if let Some(f35) = exif.focal_length_35mm {
            let f = f35 * w.hypot(h) / FILM_35MM_DIAGONAL_MM;
            let line = format!(
                "EXIF FocalLengthIn35mmFilm {f35} mm → fx = fy = {f35} · √({width}² + {height}²) / \
                 43.267 = {f:.1} px (diagonal rule), principal point at the centre"
            );
            return Ok((Intrinsics::centred(f, f, width, height), line));
        }
        match (exif.focal_length_mm, exif.focal_plane_px_per_mm) {
            (Some(f), Some((px_x, px_y))) => {
                // The stored image's size; the upright one is turned for orientations 5–8.
                let (sw, sh) = if exif.swaps_axes() { (h, w) } else { (w, h) };
                let scale = match exif.pixel_dimensions {
                    Some((pw, ph)) if pw > 0 && ph > 0 => {
                        let (sx, sy) = (sw / f64::from(pw), sh / f64::from(ph));
                        // A crop keeps the sensor's pixel pitch; only a resize changes it.
                        if (sx / sy - 1.0).abs() <= 0.01 {
                            sx
                        } else {
                            1.0
                        }
                    }
                    _ => 1.0,
                };
                let (fsx, fsy) = (f * px_x * scale, f * px_y * scale);
                let (fx, fy) = if exif.swaps_axes() { (fsy, fsx) } else { (fsx, fsy) };
                let resized = if scale != 1.0 {
                    format!(", scaled by {scale:.4} for the image's resize since")
                } else {
                    String::new()
                };
                let line = format!(
                    "EXIF FocalLength {f} mm × FocalPlaneResolution {px_x:.2} × {px_y:.2} \
                     px/mm{resized} → fx = {fx:.1} px, fy = {fy:.1} px, principal point at the \
                     centre"
                );
                Ok((Intrinsics::centred(fx, fy, width, height), line))
            }
            (Some(f), None) => Err(Error::camera(
                path,
                format!(
                    "no camera intrinsics: its EXIF has FocalLength {f} mm but no sensor size \
                     (neither FocalLengthIn35mmFilm nor FocalPlaneXResolution)"
                ),
            )),
            (None, _) => Err(Error::camera(
                path,
                "no camera intrinsics: its EXIF has no focal length (FocalLengthIn35mmFilm or \
                 FocalLength)",
            )),
        }
    }

    /// These intrinsics for an image of `width × height`: as they are for their own size,
    /// scaled for a resized image of the same aspect ratio (within 1 %).
    ///
    /// # Errors
    /// [`Error::BadInput`] when the aspect ratios differ (a crop, or another camera).
    pub fn for_size(&self, width: u32, height: u32) -> Result<Self> {
        if (width, height) == (self.width, self.height) {
            return Ok(*self);
        }
        let sx = f64::from(width) / f64::from(self.width);
        let sy = f64::from(height) / f64::from(self.height);
        if (sx / sy - 1.0).abs() > 0.01 {
            return Err(Error::bad_input(format!(
                "the camera is for {}×{} images, the image is {width}×{height} (another aspect \
                 ratio: a crop or another camera)",
                self.width, self.height
            )));
        }
        // Pixel edges scale, so centres map as u' + ½ = (u + ½)·s.
        Ok(Intrinsics {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
            width,
            height,
            distortion: self.distortion,
        })
    }

    /// Checks that the focal lengths are positive and every value finite.
    pub fn validate(&self) -> Result<()> {
        let finite = [self.fx, self.fy, self.cx, self.cy].iter().all(|v| v.is_finite());
        if !finite || self.fx <= 0.0 || self.fy <= 0.0 || self.width == 0 || self.height == 0 {
            return Err(Error::bad_input(format!(
                "invalid camera: fx {}, fy {}, cx {}, cy {} for {}×{} (focal lengths must be > 0, \
                 every value finite)",
                self.fx, self.fy, self.cx, self.cy, self.width, self.height
            )));
        }
        Ok(())
    }

    /// The ray through pixel coordinates `(u, v)` as `(x/z, y/z)` in the camera frame
    /// (x right, y down, z forward); `None` where the distortion cannot be inverted.
    pub fn ray(&self, u: f64, v: f64) -> Option<(f64, f64)> {
        let (xd, yd) = ((u - self.cx) / self.fx, (v - self.cy) / self.fy);
        self.distortion.undistort(xd, yd)
    }
}

/// The centre of a `width × height` image in pixel coordinates.
fn centre(width: u32, height: u32) -> (f64, f64) {
    ((f64::from(width) - 1.0) / 2.0, (f64::from(height) - 1.0) / 2.0)
}

/// Intrinsics given in pixels, possibly only in part: the focal lengths, and optionally the
/// principal point and the image size they were measured for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelCamera {
    pub fx: f64,
    /// `fx` when absent (square pixels).
    pub fy: Option<f64>,
    /// The image centre when absent.
    pub cx: Option<f64>,
    pub cy: Option<f64>,
    /// The image size the values are for; absent: whatever size the image has.
    pub width: Option<u32>,
    pub height: Option<u32>,
    pub distortion: Distortion,
}

/// depthkit's camera JSON file, field for field.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraJson {
    fx: f64,
    fy: Option<f64>,
    cx: Option<f64>,
    cy: Option<f64>,
    width: Option<u32>,
    height: Option<u32>,
    #[serde(default)]
    k1: f64,
    #[serde(default)]
    k2: f64,
    #[serde(default)]
    p1: f64,
    #[serde(default)]
    p2: f64,
}

impl PixelCamera {
    /// A camera with only the focal lengths and principal point (command-line flags).
    pub fn new(fx: f64, fy: Option<f64>, cx: Option<f64>, cy: Option<f64>) -> Self {
        PixelCamera { fx, fy, cx, cy, width: None, height: None, distortion: Distortion::default() }
    }

    /// The intrinsics for a `width × height` image (see [`Intrinsics::for_size`] when the
    /// camera names its own size).
    pub fn for_size(&self, width: u32, height: u32) -> Result<Intrinsics> {
        let (w, h) = match (self.width, self.height) {
            (Some(w), Some(h)) => (w, h),
            (None, None) => (width, height),
            _ => return Err(Error::bad_input("a camera needs both width and height, or neither")),
        };
        let (ccx, ccy) = centre(w, h);
        let intr = Intrinsics {
            fx: self.fx,
            fy: self.fy.unwrap_or(self.fx),
            cx: self.cx.unwrap_or(ccx),
            cy: self.cy.unwrap_or(ccy),
            width: w,
            height: h,
            distortion: self.distortion,
        };
        intr.validate()?;
        intr.for_size(width, height)
    }
}

/// Where a point cloud's camera comes from: what the user asked for, resolved per image by
/// [`CameraSpec::resolve`].
#[derive(Debug, Clone, PartialEq)]
pub enum CameraSpec {
    /// Pixels (flags, a JSON file, a COLMAP camera); `source` says which, for the report line.
    Pixels { camera: PixelCamera, source: String },
    /// Fields of view in degrees.
    Fov { x: Option<f64>, y: Option<f64> },
    /// The image's own EXIF tags ([`Intrinsics::from_exif`]).
    Exif,
}

/// A camera resolved for one image, with the line that says where it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub intrinsics: Intrinsics,
    pub source: String,
}

impl CameraSpec {
    /// The camera of the image at `path`, which is `width × height` upright.
    ///
    /// # Errors
    /// [`Error::Camera`] when the EXIF has no usable focal length, [`Error::BadInput`] for
    /// invalid values or a camera of another aspect ratio.
    pub fn resolve(&self, path: &Path, width: u32, height: u32) -> Result<Camera> {
        let (intrinsics, source) = match self {
            CameraSpec::Pixels { camera, source } => {
                let intr = camera.for_size(width, height)?;
                let scaled = match (camera.width, camera.height) {
                    (Some(w), Some(h)) if (w, h) != (width, height) => {
                        format!(" (scaled from {w}×{h} to {width}×{height})")
                    }
                    _ => String::new(),
                };
                let line = format!(
                    "{source}{scaled}: fx {:.1}, fy {:.1}, cx {:.1}, cy {:.1} px",
                    intr.fx, intr.fy, intr.cx, intr.cy
                );
                (intr, line)
            }
            CameraSpec::Fov { x, y } => {
                let intr = Intrinsics::from_fov(*x, *y, width, height)?;
                let deg = |a: &Option<f64>, n: &str| a.map(|v| format!("{n} {v}°"));
                let given: Vec<String> =
                    [deg(x, "--fov-x"), deg(y, "--fov-y")].into_iter().flatten().collect();
                let line = format!(
                    "{} → fx {:.1}, fy {:.1} px, principal point at the centre",
                    given.join(", "),
                    intr.fx,
                    intr.fy
                );
                (intr, line)
            }
            CameraSpec::Exif => {
                let exif = crate::image_io::exif::read_exif_camera(path)?;
                Intrinsics::from_exif(exif.as_ref(), width, height, path)?
            }
        };
        intrinsics.validate()?;
        Ok(Camera { intrinsics, source })
    }
}

/// Reads a camera file: depthkit's JSON (`{"fx": …, "fy": …, "cx": …, "cy": …, "width": …,
/// "height": …}`, optional `k1`, `k2`, `p1`, `p2`) or a COLMAP `cameras.txt`. A COLMAP file
/// with several cameras needs `camera_id`.
///
/// # Errors
/// [`Error::Camera`] naming the file (and line) for a malformed file, an unknown or unsupported
/// COLMAP model, a missing or ambiguous camera id.
pub fn read_camera_file(path: &Path, camera_id: Option<u32>) -> Result<CameraSpec> {
    let bytes = fsutil::read_bounded(path, fsutil::MAX_JSON_BYTES)?;
    let Ok(text) = String::from_utf8(bytes) else {
        return Err(Error::camera(
            path,
            "not a text file (a binary COLMAP cameras.bin? export it as text: colmap \
             model_converter --output_type TXT)",
        ));
    };
    if text.trim_start().starts_with('{') {
        if camera_id.is_some() {
            return Err(Error::camera(path, "--camera-id is for COLMAP cameras.txt files"));
        }
        let j: CameraJson = serde_json::from_str(&text)
            .map_err(|e| Error::camera(path, format!("not a camera JSON file: {e}")))?;
        let camera = PixelCamera {
            fx: j.fx,
            fy: j.fy,
            cx: j.cx,
            cy: j.cy,
            width: j.width,
            height: j.height,
            distortion: Distortion { k1: j.k1, k2: j.k2, p1: j.p1, p2: j.p2 },
        };
        let shown = fsutil::shown(path);
        validate_file_camera(&camera, path)?;
        return Ok(CameraSpec::Pixels { camera, source: format!("--intrinsics {shown}") });
    }
    let cameras = parse_colmap_cameras(&text, path)?;
    let chosen = match camera_id {
        Some(id) => cameras.iter().find(|c| c.id == id).ok_or_else(|| {
            let ids: Vec<String> = cameras.iter().map(|c| c.id.to_string()).collect();
            Error::camera(path, format!("no camera {id} (cameras: {})", ids.join(", ")))
        })?,
        None if cameras.len() == 1 => &cameras[0],
        None => {
            let ids: Vec<String> = cameras.iter().map(|c| c.id.to_string()).collect();
            return Err(Error::camera(
                path,
                format!(
                    "holds {} cameras ({}): choose one with --camera-id",
                    ids.len(),
                    ids.join(", ")
                ),
            ));
        }
    };
    Ok(CameraSpec::Pixels {
        camera: chosen.camera,
        source: format!(
            "COLMAP camera {} ({}) of {}",
            chosen.id,
            chosen.model,
            fsutil::shown(path)
        ),
    })
}

fn validate_file_camera(camera: &PixelCamera, path: &Path) -> Result<()> {
    let (w, h) = (camera.width.unwrap_or(1), camera.height.unwrap_or(1));
    let probe = camera.for_size(w, h);
    probe.map(|_| ()).map_err(|e| Error::camera(path, e.to_string()))
}

/// One camera of a COLMAP `cameras.txt`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColmapCamera {
    pub id: u32,
    pub model: &'static str,
    /// In depthkit's pixel convention (COLMAP's principal point − 0.5).
    pub camera: PixelCamera,
}

/// COLMAP's camera models (`src/colmap/sensor/models.h`): those depthkit unprojects, with their
/// parameter count, and those it does not.
const COLMAP_SUPPORTED: &[(&str, usize)] =
    &[("SIMPLE_PINHOLE", 3), ("PINHOLE", 4), ("SIMPLE_RADIAL", 4), ("RADIAL", 5), ("OPENCV", 8)];
const COLMAP_UNSUPPORTED: &[&str] = &[
    "FULL_OPENCV",
    "OPENCV_FISHEYE",
    "FOV",
    "SIMPLE_RADIAL_FISHEYE",
    "RADIAL_FISHEYE",
    "THIN_PRISM_FISHEYE",
    "RAD_TAN_THIN_PRISM_FISHEYE",
    "SIMPLE_DIVISION",
    "DIVISION",
    "SIMPLE_FISHEYE",
    "FISHEYE",
    "EUCM",
    "EQUIRECTANGULAR",
];

/// Parses a COLMAP `cameras.txt`: `CAMERA_ID MODEL WIDTH HEIGHT PARAMS…` per line, `#` comments.
///
/// # Errors
/// [`Error::Camera`] naming the file and line of the first bad camera, or a file with none.
pub fn parse_colmap_cameras(text: &str, path: &Path) -> Result<Vec<ColmapCamera>> {
    let mut cameras = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let bad = |m: String| Error::camera(path, format!("line {}: {m}", n + 1));
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.len() < 4 {
            return Err(bad(format!(
                "expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., got {line:?}"
            )));
        }
        let id =
            fields[0].parse::<u32>().map_err(|_| bad(format!("bad camera id {:?}", fields[0])))?;
        let name = fields[1];
        let Some(&(model, count)) = COLMAP_SUPPORTED.iter().find(|(m, _)| *m == name) else {
            let supported: Vec<&str> = COLMAP_SUPPORTED.iter().map(|(m, _)| *m).collect();
            let what = if COLMAP_UNSUPPORTED.contains(&name) { "unsupported" } else { "unknown" };
            return Err(bad(format!(
                "{what} COLMAP camera model {name} (depthkit reads {}; undistort the images \
                 first with colmap image_undistorter, whose cameras are PINHOLE)",
                supported.join(", ")
            )));
        };
        let size = |s: &str| s.parse::<u32>().ok().filter(|&v| v > 0);
        let (Some(width), Some(height)) = (size(fields[2]), size(fields[3])) else {
            return Err(bad(format!("bad image size {} {}", fields[2], fields[3])));
        };
        let params: Vec<f64> = fields[4..]
            .iter()
            .map(|s| s.parse::<f64>().ok().filter(|v| v.is_finite()))
            .collect::<Option<_>>()
            .ok_or_else(|| bad("a parameter is not a finite number".into()))?;
        if params.len() != count {
            return Err(bad(format!("{model} has {count} parameters, got {}", params.len())));
        }
        let p = &params;
        let (fx, fy, cx, cy, distortion) = match model {
            "SIMPLE_PINHOLE" => (p[0], p[0], p[1], p[2], Distortion::default()),
            "PINHOLE" => (p[0], p[1], p[2], p[3], Distortion::default()),
            "SIMPLE_RADIAL" => {
                (p[0], p[0], p[1], p[2], Distortion { k1: p[3], ..Default::default() })
            }
            "RADIAL" => {
                (p[0], p[0], p[1], p[2], Distortion { k1: p[3], k2: p[4], ..Default::default() })
            }
            _ => (p[0], p[1], p[2], p[3], Distortion { k1: p[4], k2: p[5], p1: p[6], p2: p[7] }),
        };
        let camera = PixelCamera {
            fx,
            fy: Some(fy),
            // COLMAP's pixel centres are at +0.5 (its FAQ, "Pixel coordinate convention").
            cx: Some(cx - 0.5),
            cy: Some(cy - 0.5),
            width: Some(width),
            height: Some(height),
            distortion,
        };
        camera.for_size(width, height).map_err(|e| bad(e.to_string()))?;
        if cameras.iter().any(|c: &ColmapCamera| c.id == id) {
            return Err(bad(format!("camera {id} appears twice")));
        }
        cameras.push(ColmapCamera { id, model, camera });
    }
    if cameras.is_empty() {
        return Err(Error::camera(
            path,
            "no camera in this file (expected a COLMAP cameras.txt or a JSON object)",
        ));
    }
    Ok(cameras)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image_io::exif::ExifCamera;

    fn p() -> &'static Path {
        Path::new("cameras.txt")
    }

    #[test]
    fn fov_spans_the_image_edge_to_edge() {
        // 90° across 640 pixels: the half width (320) at a focal length of 320.
        let i = Intrinsics::from_fov(Some(90.0), None, 640, 480).unwrap();
        assert!((i.fx - 320.0).abs() < 1e-9 && (i.fy - 320.0).abs() < 1e-9);
        assert_eq!((i.cx, i.cy), (319.5, 239.5));
        let i = Intrinsics::from_fov(Some(90.0), Some(60.0), 640, 480).unwrap();
        assert!((i.fy - 240.0 / (30f64).to_radians().tan()).abs() < 1e-9);
        assert!(Intrinsics::from_fov(Some(180.0), None, 10, 10).is_err());
        assert!(Intrinsics::from_fov(None, None, 10, 10).is_err());
    }

    #[test]
    fn exif_35mm_uses_the_diagonal() {
        // A 3:2 image: the diagonal rule equals the 36 mm width rule.
        let exif = ExifCamera { focal_length_35mm: Some(50.0), ..Default::default() };
        let (i, line) = Intrinsics::from_exif(Some(&exif), 3000, 2000, p()).unwrap();
        assert!((i.fx - 50.0 / 36.0 * 3000.0).abs() < 1e-6, "{}", i.fx);
        assert!(line.contains("diagonal"));
        // 4:3: √(4000² + 3000²) = 5000 px over 43.267 mm.
        let (i, _) = Intrinsics::from_exif(Some(&exif), 4000, 3000, p()).unwrap();
        assert!((i.fx - 50.0 * 5000.0 / FILM_35MM_DIAGONAL_MM).abs() < 1e-6);
    }

    #[test]
    fn exif_focal_plane_resolution_follows_resize_and_orientation() {
        let exif = ExifCamera {
            focal_length_mm: Some(4.0),
            focal_plane_px_per_mm: Some((1000.0, 800.0)),
            pixel_dimensions: Some((4000, 3000)),
            orientation: Some(6),
            ..Default::default()
        };
        // Stored 4000×3000, shown upright 1500×2000 (halved and turned).
        let (i, _) = Intrinsics::from_exif(Some(&exif), 1500, 2000, p()).unwrap();
        assert!((i.fx - 4.0 * 800.0 * 0.5).abs() < 1e-9, "{}", i.fx);
        assert!((i.fy - 4.0 * 1000.0 * 0.5).abs() < 1e-9, "{}", i.fy);
        let only_f = ExifCamera { focal_length_mm: Some(4.0), ..Default::default() };
        let e = Intrinsics::from_exif(Some(&only_f), 10, 10, p()).unwrap_err().to_string();
        assert!(e.contains("no sensor size"), "{e}");
        let e = Intrinsics::from_exif(None, 10, 10, p()).unwrap_err().to_string();
        assert!(e.contains("no EXIF"), "{e}");
    }

    #[test]
    fn colmap_models_and_pixel_convention() {
        let text = "# Camera list\n1 SIMPLE_PINHOLE 3072 2304 2559.81 1536 1152\n\
                    2 PINHOLE 3072 2304 2560.56 2560.56 1536 1152\n\
                    3 SIMPLE_RADIAL 3072 2304 2559.69 1536 1152 -0.0218531\n\
                    4 OPENCV 640 480 500 501 320 240 0.1 -0.01 0.001 0.002\n";
        let cams = parse_colmap_cameras(text, p()).unwrap();
        assert_eq!(cams.len(), 4);
        let i = cams[0].camera.for_size(3072, 2304).unwrap();
        assert_eq!((i.fx, i.fy, i.cx, i.cy), (2559.81, 2559.81, 1535.5, 1151.5));
        assert_eq!(cams[2].camera.distortion.k1, -0.0218531);
        assert_eq!(
            cams[3].camera.distortion,
            Distortion { k1: 0.1, k2: -0.01, p1: 0.001, p2: 0.002 }
        );
        // Half the size: the pixel edges scale, so the centre stays the centre.
        let half = cams[0].camera.for_size(1536, 1152).unwrap();
        assert_eq!((half.cx, half.cy), (767.5, 575.5));
        assert!((half.fx - 2559.81 / 2.0).abs() < 1e-9);
        assert!(cams[0].camera.for_size(1000, 1000).is_err());

        let e = parse_colmap_cameras("1 OPENCV_FISHEYE 10 10 1 1 5 5 0 0 0 0\n", p()).unwrap_err();
        assert!(
            e.to_string().contains("line 1: unsupported COLMAP camera model OPENCV_FISHEYE"),
            "{e}"
        );
        let e = parse_colmap_cameras("\n1 MY_MODEL 10 10 1\n", p()).unwrap_err();
        assert!(e.to_string().contains("line 2: unknown COLMAP camera model MY_MODEL"), "{e}");
        let e = parse_colmap_cameras("1 PINHOLE 10 10 1 1 5\n", p()).unwrap_err();
        assert!(e.to_string().contains("PINHOLE has 4 parameters, got 3"), "{e}");
        let e = parse_colmap_cameras("1 PINHOLE 10 10 -1 1 5 5\n", p()).unwrap_err();
        assert!(e.to_string().contains("invalid camera"), "{e}");
        assert!(parse_colmap_cameras("# nothing\n", p()).is_err());
    }

    #[test]
    fn camera_files_json_and_colmap_ids() {
        let dir = tempfile::tempdir().unwrap();
        let json = dir.path().join("cam.json");
        std::fs::write(
            &json,
            r#"{"fx": 500, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480}"#,
        )
        .unwrap();
        let CameraSpec::Pixels { camera, .. } = read_camera_file(&json, None).unwrap() else {
            panic!("pixels")
        };
        assert_eq!(camera.for_size(640, 480).unwrap().fy, 500.0);
        std::fs::write(&json, r#"{"fx": 500, "focal": 3}"#).unwrap();
        let e = read_camera_file(&json, None).unwrap_err().to_string();
        assert!(e.contains("unknown field `focal`"), "{e}");

        let txt = dir.path().join("cameras.txt");
        std::fs::write(&txt, "1 PINHOLE 10 10 5 5 5 5\n7 SIMPLE_PINHOLE 10 10 6 5 5\n").unwrap();
        let e = read_camera_file(&txt, None).unwrap_err().to_string();
        assert!(e.contains("holds 2 cameras (1, 7): choose one with --camera-id"), "{e}");
        let CameraSpec::Pixels { camera, source } = read_camera_file(&txt, Some(7)).unwrap() else {
            panic!("pixels")
        };
        assert_eq!(camera.fx, 6.0);
        assert!(source.contains("COLMAP camera 7 (SIMPLE_PINHOLE)"), "{source}");
        assert!(read_camera_file(&txt, Some(3)).unwrap_err().to_string().contains("no camera 3"));
    }

    #[test]
    fn undistort_inverts_distort() {
        let d = Distortion { k1: -0.2, k2: 0.05, p1: 0.001, p2: -0.002 };
        for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.5, 0.4), (0.6, 0.6)] {
            let ((xd, yd), _) = d.distort(x, y);
            let (ux, uy) = d.undistort(xd, yd).unwrap();
            assert!((ux - x).abs() < 1e-9 && (uy - y).abs() < 1e-9, "({x}, {y}) -> ({ux}, {uy})");
        }
    }
}
