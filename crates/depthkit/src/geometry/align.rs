//! Metric depth from a relative model: a robust scale-and-shift fit in disparity against a
//! metric depth map that may be sparse (projected LiDAR, a depth camera, a few measured points).
//!
//! Relative Depth Anything models predict disparity up to an unknown scale and shift. The recipe
//! their authors give (Depth-Anything-V2 issue #157, as for MiDaS in its issue #37) is a least
//! squares fit of `1 / depth = s · prediction + t` on the pixels with a known depth, then
//! `depth = 1 / (s · prediction + t)`. Sparse sensors add outliers (LiDAR returns through glass,
//! mixed pixels at edges, a map not quite registered to the image), which pull a plain least
//! squares fit; so the fit here trims them, deterministically:
//!
//! 1. Known pixels: map value finite and > 0 (0, NaN and ±∞ mean unknown) and prediction finite
//!    (for a metric prediction also > 0; it is inverted to a disparity first). At least
//!    [`MIN_KNOWN`] are needed.
//! 2. `(s, t)` = least squares of `y = 1 / depth` on `x` over all known pixels.
//! 3. Up to [`MAX_ITERATIONS`] times: relative residuals `e = |s·x + t − y| / y` over all known
//!    pixels (the relative depth error, to first order, so near and far points count alike);
//!    `σ = 1.4826 · median(e)` (the MAD scale of a normal distribution); inliers are the known
//!    pixels with `e ≤ max(3σ, 10⁻⁶)`; stop when the inliers are those of the previous fit (or
//!    fewer than [`MIN_KNOWN`]); else refit `(s, t)` on the inliers.
//! 4. A scale `s ≤ 0` is an error (the prediction does not grow with the map's disparity: a map
//!    for another image, upside down, or holding disparity instead of depth).
//!
//! `crates/depthkit-cli/tests/python/align_reference.py` implements the same steps in numpy;
//! the CLI test compares the two.

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::models::DepthKind;
use crate::{npy, output, Error, Result};

/// The fewest known pixels a fit is made from.
pub const MIN_KNOWN: usize = 3;
/// The most trimming rounds.
pub const MAX_ITERATIONS: usize = 20;

/// A metric depth map to align to: metres, `height × width`, 0 or NaN where unknown.
#[derive(Debug, Clone, PartialEq)]
pub struct MetricMap {
    pub path: PathBuf,
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl MetricMap {
    /// The pixels with a depth: finite and > 0.
    pub fn known(&self) -> usize {
        self.data.iter().filter(|v| is_known(**v)).count()
    }

    /// Checks that the map is `width × height` (the image's size).
    ///
    /// # Errors
    /// [`Error::Alignment`] naming both sizes.
    pub fn check_size(&self, width: usize, height: usize) -> Result<()> {
        if (self.width, self.height) != (width, height) {
            return Err(Error::alignment(
                &self.path,
                self.known(),
                format!(
                    "the depth map to align to is {}×{}, the image is {width}×{height} (it must \
                     be the image's depth, pixel for pixel, upright as the image is shown)",
                    self.width, self.height
                ),
            ));
        }
        Ok(())
    }
}

fn is_known(v: f32) -> bool {
    v.is_finite() && v > 0.0
}

/// Reads a metric depth map: a 2-D `.npy` (`[H, W]`, or `[H, W, 1]` / `[1, H, W]`) of metres,
/// a 16-bit PNG that depthkit wrote for a metric model (`--png16`, its range in text chunks),
/// or any 16-bit grayscale PNG with `png_scale` metres per unit (e.g. 0.001 for millimetres;
/// 0 = unknown).
///
/// # Errors
/// [`Error::Alignment`] (or [`Error::Npy`] / [`Error::Image`]) naming the file: another format
/// or shape, an 8-bit PNG, a raw PNG without `png_scale`, negative values, no known pixel.
pub fn read_metric_map(path: &Path, png_scale: Option<f64>) -> Result<MetricMap> {
    let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    let bad = |m: String| Error::alignment(path, 0, m);
    let (width, height, data) = match ext.as_deref() {
        Some("npy") => {
            if png_scale.is_some() {
                return Err(bad("--align-scale is for 16-bit PNGs; a .npy holds metres".into()));
            }
            let a = npy::read_npy(path)?;
            let (h, w) = match a.shape.as_slice() {
                [h, w] | [h, w, 1] | [1, h, w] => (*h, *w),
                other => {
                    return Err(Error::npy(
                        path,
                        format!("shape {other:?}: expected a depth map [H, W]"),
                    ))
                }
            };
            (w, h, a.data)
        }
        Some("png") => read_png_metres(path, png_scale)?,
        _ => return Err(bad("expected a .npy of metres or a 16-bit .png".into())),
    };
    if width == 0 || height == 0 {
        return Err(bad("empty depth map".into()));
    }
    let negative = data.iter().filter(|v| **v < 0.0).count();
    if negative > 0 {
        return Err(bad(format!(
            "{negative} negative values: a metric depth map holds metres ≥ 0 (0 or NaN = unknown)"
        )));
    }
    let map = MetricMap { path: path.to_path_buf(), width, height, data };
    let known = map.known();
    if known < MIN_KNOWN {
        return Err(Error::alignment(
            path,
            known,
            format!(
                "{known} pixels with a depth (finite and > 0; 0, NaN and infinity are unknown), \
                 at least {MIN_KNOWN} are needed"
            ),
        ));
    }
    Ok(map)
}

/// A 16-bit grayscale PNG as metres: depthkit's own range chunks, else `scale` per unit.
fn read_png_metres(path: &Path, scale: Option<f64>) -> Result<(usize, usize, Vec<f32>)> {
    let img = |m: String| Error::image(path, m);
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut reader = png::Decoder::new(std::io::BufReader::new(file))
        .read_info()
        .map_err(|e| img(format!("cannot read PNG: {e}")))?;
    let info = reader.info();
    let (w, h) = (info.width as usize, info.height as usize);
    if info.bit_depth != png::BitDepth::Sixteen || info.color_type != png::ColorType::Grayscale {
        return Err(Error::alignment(
            path,
            0,
            format!(
                "a {:?}-bit {:?} PNG: a depth map to align to is a 16-bit grayscale PNG",
                info.bit_depth as u8, info.color_type
            ),
        ));
    }
    let own = info.uncompressed_latin1_text.iter().any(|t| t.keyword == "depthkit:min");
    if own {
        if scale.is_some() {
            return Err(Error::alignment(
                path,
                0,
                "a depthkit 16-bit PNG carries its own range; --align-scale is for other PNGs",
            ));
        }
        let map = output::read_png16(path)?;
        if map.kind != DepthKind::Metric {
            return Err(Error::alignment(
                path,
                0,
                "a relative model's 16-bit PNG (disparity), not metric depth",
            ));
        }
        return Ok((map.width, map.height, map.data));
    }
    let Some(scale) = scale.filter(|s| s.is_finite() && *s > 0.0) else {
        return Err(Error::alignment(
            path,
            0,
            "a 16-bit PNG without depthkit's range: pass --align-scale METRES_PER_UNIT \
             (0.001 for millimetres, as most depth cameras write; 0.00390625 = 1/256 for KITTI)",
        ));
    };
    let mut buf = vec![0u8; reader.output_buffer_size().unwrap_or(0)];
    reader.next_frame(&mut buf).map_err(|e| img(format!("cannot decode PNG: {e}")))?;
    let data = buf[..w * h * 2]
        .chunks_exact(2)
        .map(|b| (f64::from(u16::from_be_bytes([b[0], b[1]])) * scale) as f32)
        .collect();
    Ok((w, h, data))
}

/// A fitted `1 / depth = scale · x + shift`, with what it rests on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DisparityFit {
    /// `s`, in the prediction's disparity units per 1/m.
    pub scale: f64,
    /// `t`, in 1/m.
    pub shift: f64,
    /// Pixels with a known depth and a finite prediction.
    pub known: usize,
    /// Known pixels the final fit was made on.
    pub inliers: usize,
    /// Trimming rounds run (refits after the first fit).
    pub iterations: usize,
    /// False when the rounds ran out before the inliers stopped changing.
    pub converged: bool,
    /// `1.4826 · median(e)` of the final fit over all known pixels: a robust relative depth
    /// error.
    pub sigma: f64,
    /// Mean `|fitted − known| / known` depth error over the inliers.
    pub abs_rel: f64,
    /// The prediction's kind: a relative disparity, or a metric depth inverted first.
    pub prediction: DepthKind,
}

impl DisparityFit {
    /// Metric depth from a prediction: `1 / (s · x + t)`, `+∞` where that is ≤ 0 (beyond the
    /// far plane, where a relative model puts the sky) and where the prediction is not finite.
    pub fn depth(&self, prediction: &[f32]) -> Vec<f32> {
        prediction
            .iter()
            .map(|&p| match to_disparity(p, self.prediction) {
                Some(x) => {
                    let d = self.scale * x + self.shift;
                    if d > 0.0 {
                        (1.0 / d) as f32
                    } else {
                        f32::INFINITY
                    }
                }
                None => f32::INFINITY,
            })
            .collect()
    }
}

/// The prediction in disparity: as it is for a relative model, inverted for a metric one.
fn to_disparity(p: f32, kind: DepthKind) -> Option<f64> {
    let p = f64::from(p);
    match kind {
        DepthKind::Relative if p.is_finite() => Some(p),
        DepthKind::Metric if p.is_finite() && p > 0.0 => Some(1.0 / p),
        _ => None,
    }
}

/// Fits `1 / map = s · x + t` robustly (see the [module docs](self) for the steps).
///
/// # Shapes
/// `prediction` has the map's `height × width` values.
///
/// # Errors
/// [`Error::Alignment`] naming the map: another size, fewer than [`MIN_KNOWN`] usable pixels,
/// a constant prediction over them, a scale ≤ 0.
pub fn fit_disparity(prediction: &[f32], kind: DepthKind, map: &MetricMap) -> Result<DisparityFit> {
    if prediction.len() != map.data.len() {
        return Err(Error::alignment(
            &map.path,
            map.known(),
            format!(
                "{} prediction values for a {}×{} depth map",
                prediction.len(),
                map.width,
                map.height
            ),
        ));
    }
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    for (&p, &g) in prediction.iter().zip(&map.data) {
        if let (Some(x), true) = (to_disparity(p, kind), is_known(g)) {
            xs.push(x);
            ys.push(1.0 / f64::from(g));
        }
    }
    let known = xs.len();
    let fail = |m: String| Error::alignment(&map.path, known, m);
    if known < MIN_KNOWN {
        return Err(fail(format!(
            "{known} pixels have both a known depth and a finite prediction, at least \
             {MIN_KNOWN} are needed"
        )));
    }
    let all = vec![true; known];
    let (mut s, mut t) = least_squares(&xs, &ys, &all).ok_or_else(|| {
        fail(
            "the prediction is constant over the pixels with a known depth: no scale can be fitted"
                .into(),
        )
    })?;
    let mut inliers = all;
    let (mut iterations, mut converged) = (0, false);
    let mut e = vec![0.0; known];
    loop {
        relative_residuals(&xs, &ys, s, t, &mut e);
        let threshold = (3.0 * mad_sigma(&e)).max(1e-6);
        let next: Vec<bool> = e.iter().map(|&r| r <= threshold).collect();
        if next == inliers {
            converged = true;
            break;
        }
        if iterations == MAX_ITERATIONS || next.iter().filter(|&&b| b).count() < MIN_KNOWN {
            break;
        }
        let Some((ns, nt)) = least_squares(&xs, &ys, &next) else { break };
        (s, t, inliers) = (ns, nt, next);
        iterations += 1;
    }
    if !(s > 0.0 && s.is_finite() && t.is_finite()) {
        return Err(fail(format!(
            "the fit's scale is {s:.4} (≤ 0): the prediction does not grow with the map's \
             disparity (a map of another image, turned, or holding disparity instead of metres?)"
        )));
    }
    relative_residuals(&xs, &ys, s, t, &mut e);
    let sigma = mad_sigma(&e);
    let (mut sum, mut n) = (0.0, 0usize);
    for ((&x, &y), &keep) in xs.iter().zip(&ys).zip(&inliers) {
        let d = s * x + t;
        if keep && d > 0.0 {
            sum += ((1.0 / d) - 1.0 / y).abs() * y;
            n += 1;
        }
    }
    let inlier_count = inliers.iter().filter(|&&b| b).count();
    let abs_rel = if n > 0 { sum / n as f64 } else { f64::NAN };
    Ok(DisparityFit {
        scale: s,
        shift: t,
        known,
        inliers: inlier_count,
        iterations,
        converged,
        sigma,
        abs_rel,
        prediction: kind,
    })
}

/// `|s·x + t − y| / y` for every known pixel.
fn relative_residuals(xs: &[f64], ys: &[f64], s: f64, t: f64, out: &mut [f64]) {
    for ((o, &x), &y) in out.iter_mut().zip(xs).zip(ys) {
        *o = (s * x + t - y).abs() / y;
    }
}

/// `1.4826 · median(values)` (numpy's median: the mean of the middle two for an even count).
fn mad_sigma(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    let n = v.len();
    v.sort_unstable_by(f64::total_cmp);
    let median = if n % 2 == 1 { v[n / 2] } else { (v[n / 2 - 1] + v[n / 2]) / 2.0 };
    1.4826 * median
}

/// Least squares `(s, t)` of `y ≈ s·x + t` over the selected points, on centred sums;
/// `None` when `x` is constant there (up to rounding).
fn least_squares(xs: &[f64], ys: &[f64], keep: &[bool]) -> Option<(f64, f64)> {
    let pts = || xs.iter().zip(ys).zip(keep).filter(|(_, &k)| k).map(|(p, _)| p);
    let n = pts().count() as f64;
    if n < 2.0 {
        return None;
    }
    let mx = pts().map(|(x, _)| x).sum::<f64>() / n;
    let my = pts().map(|(_, y)| y).sum::<f64>() / n;
    let (mut var, mut cov, mut sq) = (0.0, 0.0, 0.0);
    for (&x, &y) in pts() {
        var += (x - mx) * (x - mx);
        cov += (x - mx) * (y - my);
        sq += x * x;
    }
    if var <= 1e-12 * sq || var == 0.0 {
        return None;
    }
    let s = cov / var;
    Some((s, my - s * mx))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(data: Vec<f32>, w: usize) -> MetricMap {
        let h = data.len() / w;
        MetricMap { path: PathBuf::from("lidar.npy"), width: w, height: h, data }
    }

    /// A deterministic pseudo-random sequence in [0, 1).
    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (*seed >> 11) as f64 / (1u64 << 53) as f64
    }

    #[test]
    fn recovers_scale_and_shift_despite_outliers_and_holes() {
        let (s0, t0) = (0.05, 0.02);
        let mut seed = 7;
        let pred: Vec<f32> = (0..4000).map(|_| (1.0 + 20.0 * lcg(&mut seed)) as f32).collect();
        let mut gt: Vec<f32> =
            pred.iter().map(|&x| (1.0 / (s0 * f64::from(x) + t0)) as f32).collect();
        for (i, g) in gt.iter_mut().enumerate() {
            let r = lcg(&mut seed);
            if i % 3 != 0 {
                *g = if i % 2 == 0 { 0.0 } else { f32::NAN }; // sparse: a third known
            } else if r < 0.1 {
                // 10 % gross outliers, nearer than the surface (LiDAR-camera parallax puts
                // foreground returns on background pixels).
                *g *= (0.2 + 0.5 * lcg(&mut seed)) as f32;
            } else {
                *g *= (1.0 + 0.01 * (lcg(&mut seed) - 0.5)) as f32; // 0.5 % noise
            }
        }
        let m = map(gt, 40);
        let fit = fit_disparity(&pred, DepthKind::Relative, &m).unwrap();
        assert!((fit.scale / s0 - 1.0).abs() < 0.01, "{fit:?}");
        assert!((fit.shift - t0).abs() < 0.002, "{fit:?}");
        assert_eq!(fit.known, 1334);
        assert!(fit.inliers > 1100 && fit.inliers < 1250, "{fit:?}");
        assert!(fit.converged && fit.abs_rel < 0.01, "{fit:?}");
        // A plain least-squares fit is pulled far off by the same outliers.
        let keep = vec![true; 4000];
        let (xs, ys): (Vec<f64>, Vec<f64>) = pred
            .iter()
            .zip(&m.data)
            .filter(|(_, g)| is_known(**g))
            .map(|(&p, &g)| (f64::from(p), 1.0 / f64::from(g)))
            .unzip();
        let (s, t) = least_squares(&xs, &ys, &keep[..xs.len()]).unwrap();
        assert!((s / s0 - 1.0).abs() > 0.1, "plain least squares {s} {t}");
    }

    #[test]
    fn metric_predictions_are_inverted_and_depth_maps_back() {
        let pred: Vec<f32> = (1..=20).map(|i| i as f32).collect(); // metres
        let gt: Vec<f32> = pred.iter().map(|z| 2.0 * z).collect();
        let fit = fit_disparity(&pred, DepthKind::Metric, &map(gt, 5)).unwrap();
        assert!((fit.scale - 0.5).abs() < 1e-12 && fit.shift.abs() < 1e-12, "{fit:?}");
        let d = fit.depth(&[4.0, -1.0, f32::NAN]);
        assert!((d[0] - 8.0).abs() < 1e-5);
        assert_eq!(&d[1..], &[f32::INFINITY, f32::INFINITY]);
    }

    #[test]
    fn refuses_what_cannot_be_fitted() {
        let e = fit_disparity(&[1.0; 6], DepthKind::Relative, &map(vec![1.0; 6], 3)).unwrap_err();
        assert!(e.to_string().contains("constant"), "{e}");
        let e =
            fit_disparity(&[1.0, 2.0], DepthKind::Relative, &map(vec![0.0, 1.0], 2)).unwrap_err();
        assert!(e.to_string().contains("1 pixels have both"), "{e}");
        // Disparity given where depth belongs: the scale comes out negative.
        let pred: Vec<f32> = (1..=9).map(|i| i as f32).collect();
        let e = fit_disparity(&pred, DepthKind::Relative, &map(pred.clone(), 3)).unwrap_err();
        assert!(e.to_string().contains("≤ 0"), "{e}");
        assert!(map(vec![1.0; 6], 3).check_size(2, 3).is_err());
    }

    #[test]
    fn reads_npy_and_png_maps() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.npy");
        npy::write_npy_f32(&p, &[2, 3, 1], &[0.0, 1.0, 2.0, f32::NAN, 4.0, 5.0]).unwrap();
        let m = read_metric_map(&p, None).unwrap();
        assert_eq!((m.width, m.height, m.known()), (3, 2, 4));
        npy::write_npy_f32(&p, &[1, 3], &[1.0, -2.0, 3.0]).unwrap();
        let e = read_metric_map(&p, None).unwrap_err().to_string();
        assert!(e.contains("1 negative values"), "{e}");
        npy::write_npy_f32(&p, &[1, 3], &[0.0, f32::NAN, 0.0]).unwrap();
        let e = read_metric_map(&p, None).unwrap_err().to_string();
        assert!(e.contains("0 pixels with a depth"), "{e}");

        // A raw 16-bit PNG in millimetres.
        let png = dir.path().join("m.png");
        let mut bytes = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut bytes, 2, 2);
            enc.set_color(png::ColorType::Grayscale);
            enc.set_depth(png::BitDepth::Sixteen);
            let mut w = enc.write_header().unwrap();
            let data: Vec<u8> =
                [0u16, 1500, 2000, 65535].iter().flat_map(|v| v.to_be_bytes()).collect();
            w.write_image_data(&data).unwrap();
        }
        std::fs::write(&png, &bytes).unwrap();
        let e = read_metric_map(&png, None).unwrap_err().to_string();
        assert!(e.contains("--align-scale"), "{e}");
        let m = read_metric_map(&png, Some(0.001)).unwrap();
        assert_eq!(m.data, vec![0.0, 1.5, 2.0, 65.535]);
        assert_eq!(m.known(), 3);
    }
}
