//! Stereo pairs (`depthkit synth --stereo BASELINE_M`): each view's right twin, the same scene
//! seen by the camera moved `baseline` metres along its own x axis, and the rig written to
//! `stereo.json`.
//!
//! The pair is rectified by construction (one intrinsic matrix, parallel optical axes, a
//! translation along x only), so a point at z-depth `Z` seen at left pixel `x` is seen at right
//! pixel `x − d` on the same row, with `d = fx · B / Z` exactly, and has the same z-depth in
//! both views. The right view has its own sensor grain and dropouts (a second camera), the
//! left view's exposure (a synchronised rig), and its own depth and mask, for evaluation only.
//!
//! Layout: the left views are the ordinary DIODE tree, `<out>/<split>/...`; the right views
//! are a DIODE tree of their own under `<out>/right/<split>/...`, at the same relative paths
//! with the same file names. `DiodeIndex::scan(<out>)` therefore sees the left views only
//! (`right/` holds no domain folder), and `<out>/right` can be scanned (or evaluated) alone.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::camera::Intrinsics;
use super::render::{add_dropouts, setup_view, trace_image, Render};
use crate::data::diode::Domain;
use crate::data::rng;
use crate::{Error, Result};

/// The rig's file in the dataset root.
pub const STEREO_FILE: &str = "stereo.json";

/// The folder, in the dataset root, of the right views' tree.
pub const RIGHT_DIR: &str = "right";

/// The largest baseline accepted, in metres: the clearance the scenes keep around every camera
/// position (0.35 m beyond each object's bounding sphere; walls are further), so the right
/// camera is always in free space.
pub const MAX_BASELINE_M: f32 = 0.35;

const RIGHT_STREAM: u64 = 0x0052_4947_4854; // "RIGHT"

/// What `stereo.json` records: the rectified rig shared by every pair of a synthetic dataset.
///
/// Intrinsics are in pixels of the written images with pixel centres at integer coordinates
/// (as `geometry::Intrinsics` and OpenCV have them), and are the same for both cameras.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StereoRig {
    /// Always `"depthkit"`: the file is depthkit's own output.
    pub software: String,
    /// Distance between the two optical centres, metres; the right camera is at `+x`.
    pub baseline_m: f32,
    /// Image width in pixels.
    pub width: usize,
    /// Image height in pixels.
    pub height: usize,
    /// Horizontal focal length (disparities are `fx · baseline_m / depth`).
    pub fx: f32,
    /// Vertical focal length.
    pub fy: f32,
    /// Principal point, x.
    pub cx: f32,
    /// Principal point, y.
    pub cy: f32,
    /// The left views' split folder, relative to the dataset root (`val`).
    pub left: String,
    /// The right views' split folder, relative to the dataset root (`right/val`).
    pub right: String,
}

impl StereoRig {
    /// The rig of a `width × height` synthetic dataset with this baseline and split.
    pub fn new(baseline_m: f32, width: usize, height: usize, split: &str) -> StereoRig {
        let k = Intrinsics::diode(width, height);
        StereoRig {
            software: "depthkit".into(),
            baseline_m,
            width,
            height,
            fx: k.fx,
            fy: k.fy,
            // The renderer's rays go through `u + ½ − cx`: its cx is at the pixel edge.
            cx: k.cx - 0.5,
            cy: k.cy - 0.5,
            left: split.to_string(),
            right: format!("{RIGHT_DIR}/{split}"),
        }
    }

    /// Reads `stereo.json` from a dataset root (or the file itself).
    ///
    /// # Errors
    /// If the file is missing, is not a rig, or has a non-positive size, focal length or
    /// baseline.
    pub fn read(path: impl AsRef<Path>) -> Result<StereoRig> {
        let path = path.as_ref();
        let file = if path.is_dir() { path.join(STEREO_FILE) } else { path.to_path_buf() };
        let text = std::fs::read_to_string(&file).map_err(|e| Error::io(&file, e))?;
        let rig: StereoRig = serde_json::from_str(&text)
            .map_err(|e| Error::dataset(&file, format!("not a stereo rig file: {e}")))?;
        let positive = |v: f32| v.is_finite() && v > 0.0;
        if !positive(rig.baseline_m) || !positive(rig.fx) || rig.width == 0 || rig.height == 0 {
            return Err(Error::dataset(
                &file,
                format!(
                    "baseline_m {}, fx {} and the size {}x{} must be positive",
                    rig.baseline_m, rig.fx, rig.width, rig.height
                ),
            ));
        }
        Ok(rig)
    }

    /// Disparity in pixels of the written images of a point at `depth_m`: `fx · B / Z`.
    pub fn disparity_px(&self, depth_m: f32) -> f32 {
        self.fx * self.baseline_m / depth_m
    }

    /// Depth in metres from a disparity in the self-supervised losses' units (a fraction of the
    /// image width, `stereo::selfsup`), at any resolution: `Z = (fx / width) · B / d`.
    pub fn depth_from_width_disparity(&self, d: f32) -> f32 {
        self.fx / self.width as f32 * self.baseline_m / d
    }
}

/// Checks a baseline: finite, positive, at most [`MAX_BASELINE_M`].
pub(super) fn check_baseline(baseline_m: f32, split: &str) -> Result<()> {
    if !(baseline_m.is_finite() && baseline_m > 0.0 && baseline_m <= MAX_BASELINE_M) {
        return Err(Error::bad_input(format!(
            "stereo baseline must be in (0, {MAX_BASELINE_M}] metres, got {baseline_m}"
        )));
    }
    if split == RIGHT_DIR {
        return Err(Error::bad_input(format!(
            "split name {split:?} is taken by the right views' folder with --stereo; choose \
             another split name"
        )));
    }
    Ok(())
}

/// Renders a view ([`super::render_view`]'s, identical to it) and its right twin, the camera
/// moved `baseline_m` along its x axis. `None` when a surface lies between the two camera
/// positions (the right camera would stand inside or behind an object; never within
/// [`MAX_BASELINE_M`], checked all the same).
#[allow(clippy::too_many_arguments)]
pub fn render_stereo_view(
    domain: Domain,
    scene_seed: u64,
    scan_seed: u64,
    view_seed: u64,
    view: u64,
    views: u64,
    width: usize,
    height: usize,
    baseline_m: f32,
) -> Option<(Render, Render)> {
    let mut s = setup_view(domain, scene_seed, scan_seed, view_seed, view, views, width, height);
    let right_cam = s.cam.shifted_right(baseline_m);
    if s.scene.occluded(s.cam.o, s.cam.right, baseline_m) {
        return None;
    }
    let mut left = trace_image(&s.scene, &s.cam, width, height, s.exposure, view_seed);
    add_dropouts(&mut left, &mut s.vrng);
    let right_seed = rng::mix(&[view_seed, RIGHT_STREAM]);
    let mut right = trace_image(&s.scene, &right_cam, width, height, s.exposure, right_seed);
    add_dropouts(&mut right, &mut rng::seeded(right_seed));
    Some((left, right))
}

#[cfg(test)]
mod tests {
    use super::super::render::render_view;
    use super::*;

    fn pair(domain: Domain, seed: u64, w: usize, h: usize, b: f32) -> (Render, Render) {
        render_stereo_view(domain, seed, seed + 1, seed + 2, 0, 4, w, h, b).unwrap()
    }

    /// Bilinear sample of channel `c` of row `y` at column `x` (None outside the row).
    fn sample(r: &Render, y: usize, x: f32, c: usize) -> Option<f32> {
        if x < 0.0 || x > (r.width - 1) as f32 {
            return None;
        }
        let x0 = (x.floor() as usize).min(r.width - 2);
        let t = x - x0 as f32;
        let at = |xi: usize| f32::from(r.rgb[(y * r.width + xi) * 3 + c]);
        Some(at(x0) * (1.0 - t) + at(x0 + 1) * t)
    }

    /// For every valid left pixel seen by the right camera too (the right view's depth at
    /// `x − d` equals the left depth: not occluded, not a dropout), the right image at `x − d`
    /// is the left image: a median error under one grey level, in both domains.
    #[test]
    fn right_image_at_x_minus_disparity_is_the_left_image() {
        for (domain, seed, b) in [(Domain::Indoors, 3, 0.3), (Domain::Outdoor, 8, 0.35)] {
            let (w, h) = (96, 72);
            let (left, right) = pair(domain, seed, w, h, b);
            let rig = StereoRig::new(b, w, h, "val");
            let (mut errs, mut occluded, mut zs) = (Vec::new(), 0usize, Vec::new());
            for y in 0..h {
                for x in 0..w {
                    let i = y * w + x;
                    if left.mask[i] == 0.0 {
                        continue;
                    }
                    let z = left.depth[i];
                    let xr = x as f32 - rig.disparity_px(z);
                    let xn = xr.round();
                    if xn < 0.0 || xn >= w as f32 {
                        continue;
                    }
                    let zr = right.depth[y * w + xn as usize];
                    if right.mask[y * w + xn as usize] == 0.0 || (zr - z).abs() > 0.01 * z {
                        occluded += 1;
                        continue;
                    }
                    zs.push(rig.disparity_px(z));
                    for c in 0..3 {
                        if let Some(v) = sample(&right, y, xr, c) {
                            errs.push((v - f32::from(left.rgb[i * 3 + c])).abs());
                        }
                    }
                }
            }
            errs.sort_by(f32::total_cmp);
            zs.sort_by(f32::total_cmp);
            let median = errs[errs.len() / 2];
            let p90 = errs[errs.len() * 9 / 10];
            let (dmin, dmax) = (zs[0], zs[zs.len() - 1]);
            eprintln!(
                "{domain}: {} samples, {occluded} occluded, disparity {dmin:.2}..{dmax:.2} px, \
                 |error| median {median:.3}, p90 {p90:.3} grey levels",
                errs.len()
            );
            assert!(errs.len() > 3 * w * h / 4, "too few matched pixels: {}", errs.len());
            assert!(dmax > 2.0, "disparities too small to test: {dmax}");
            assert!(median < 1.0 && p90 < 6.0, "median {median}, p90 {p90}");
        }
    }

    /// A wrong disparity (half the true one) does not reproduce the left image: the test above
    /// measures the geometry, not the smoothness of the textures.
    #[test]
    fn half_the_disparity_does_not_match() {
        let (w, h, b) = (96, 72, 0.3);
        let (left, right) = pair(Domain::Indoors, 3, w, h, b);
        let rig = StereoRig::new(b, w, h, "val");
        let median_at = |scale: f32| {
            let mut errs = Vec::new();
            for y in 0..h {
                for x in 0..w {
                    let i = y * w + x;
                    if left.mask[i] > 0.0 {
                        let xr = x as f32 - scale * rig.disparity_px(left.depth[i]);
                        if let Some(v) = sample(&right, y, xr, 1) {
                            errs.push((v - f32::from(left.rgb[i * 3 + 1])).abs());
                        }
                    }
                }
            }
            errs.sort_by(f32::total_cmp);
            errs[errs.len() / 2]
        };
        let (true_d, half_d) = (median_at(1.0), median_at(0.5));
        assert!(half_d > 2.0 * true_d, "median error {true_d} at d, {half_d} at d/2");
    }

    #[test]
    fn the_left_view_is_the_plain_view() {
        let (left, right) = pair(Domain::Outdoor, 5, 40, 30, 0.3);
        assert_eq!(left, render_view(Domain::Outdoor, 5, 6, 7, 0, 4, 40, 30));
        assert_ne!(left.rgb, right.rgb);
    }

    /// The tree: left views where `generate` puts them (the same bytes), right views under
    /// `right/` with the same names, the rig last; a scan of the root sees the left views only.
    #[test]
    fn generate_stereo_writes_both_trees_and_the_rig() {
        use crate::data::{generate, generate_stereo, DiodeIndex, SynthConfig};
        let dir = tempfile::tempdir().unwrap();
        let cfg = |out: &str| SynthConfig {
            out: dir.path().join(out),
            domains: vec![Domain::Indoors],
            scenes: 1,
            scans_per_scene: 1,
            images_per_scan: 2,
            width: 24,
            height: 16,
            ..SynthConfig::default()
        };
        generate_stereo(&cfg("s"), 0.2).unwrap();
        generate(&cfg("m")).unwrap();
        let root = dir.path().join("s");
        let rig = StereoRig::read(&root).unwrap();
        assert_eq!(rig, StereoRig::new(0.2, 24, 16, "val"));
        assert_eq!((rig.left.as_str(), rig.right.as_str()), ("val", "right/val"));
        let (left, _) = DiodeIndex::scan(&root).unwrap();
        let (right, _) = DiodeIndex::scan(root.join(&rig.right)).unwrap();
        let (mono, _) = DiodeIndex::scan(dir.path().join("m")).unwrap();
        assert_eq!((left.len(), right.len()), (2, 2));
        for ((l, r), m) in left.samples().iter().zip(right.samples()).zip(mono.samples()) {
            assert_eq!(l.stem, r.stem);
            assert_eq!(std::fs::read(&l.image).unwrap(), std::fs::read(&m.image).unwrap());
            assert_eq!(r.image, root.join(RIGHT_DIR).join(l.image.strip_prefix(&root).unwrap()));
        }
        assert!(generate_stereo(&cfg("t"), 0.5).is_err());
        assert!(!dir.path().join("t").exists(), "a refused run writes nothing");
    }

    #[test]
    fn baselines_are_checked() {
        for b in [0.0, -0.1, 0.36, f32::NAN] {
            assert!(check_baseline(b, "val").is_err(), "{b}");
        }
        assert!(check_baseline(0.2, "right").is_err());
        assert!(check_baseline(0.2, "train").is_ok());
    }
}
