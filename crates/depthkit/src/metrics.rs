//! The standard depth metrics over a valid-pixel mask, and their accumulation over a dataset.
//!
//! The conventions follow Eigen et al. (2014) as implemented by Depth Anything V2's
//! `metric_depth/util/metric.py`. For the `n` valid pixels of one image, with prediction `p`
//! and ground truth `g` (both in metres) and `d = ln p − ln g`:
//!
//! | key | formula |
//! | --- | --- |
//! | `abs_rel` | `mean(|p − g| / g)` |
//! | `sq_rel` | `mean((p − g)² / g)` |
//! | `rmse` | `sqrt(mean((p − g)²))` |
//! | `rmse_log` | `sqrt(mean(d²))` |
//! | `log10` | `mean(|log10 p − log10 g|)` |
//! | `silog` | `sqrt(mean(d²) − λ·mean(d)²)`, λ = [`SILOG_LAMBDA`] = 0.5, **not** ×100 |
//! | `d1`, `d2`, `d3` | fraction of pixels with `max(p/g, g/p) < 1.25`, `1.25²`, `1.25³` |
//!
//! **Valid pixels** are those where the mask is set, `g` is finite and
//! `range.min() ≤ g ≤ range.max()` (compared in `f32`).
//!
//! **Predictions are sanitised** before scoring: NaN becomes `range.min()`, and every value is
//! clamped to `[range.min(), range.max()]` (so `p ≤ 0` and `−∞` become `min`, `+∞` becomes
//! `max`). This is the evaluation clamp of BTS / AdaBins / ZoeDepth; it guarantees finite
//! metrics, since `min > 0`.
//!
//! All sums are kept in `f64`. An image's metrics come from its [`PixelSums`]; a dataset's are
//! either the mean of the per-image metrics (the Depth Anything V2 convention, and the headline
//! number) or the same formulas over all valid pixels pooled ([`MetricAccumulator`] gives both).

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The λ of the scale-invariant log error: `silog = sqrt(mean(d²) − λ·mean(d)²)`.
///
/// 0.5 is the value Depth Anything V2 uses in `metric_depth/util/metric.py` (and in its
/// `SiLogLoss`), as Eigen et al. (2014) did; the result is **not** multiplied by 100. The other
/// common convention (KITTI benchmark, BTS, AdaBins evaluation) is `100·sqrt(mean(d²) − mean(d)²)`,
/// i.e. λ = 1 and ×100; its numbers are not comparable with ours.
pub const SILOG_LAMBDA: f64 = 0.5;

/// The δ thresholds: `1.25`, `1.25²`, `1.25³`.
const DELTA: [f64; 3] = [1.25, 1.25 * 1.25, 1.25 * 1.25 * 1.25];

/// The ground-truth depth range that is scored, in metres: `0 < min < max`, both finite.
///
/// Pixels whose ground truth lies outside `[min, max]` are not valid, and predictions are clamped
/// into it. [`DepthRange::DIODE`] (0.6 m to 350 m) is the default.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RawRange")]
pub struct DepthRange {
    min: f32,
    max: f32,
}

#[derive(Deserialize)]
struct RawRange {
    min: f32,
    max: f32,
}

impl TryFrom<RawRange> for DepthRange {
    type Error = Error;

    fn try_from(raw: RawRange) -> Result<Self> {
        DepthRange::new(raw.min, raw.max)
    }
}

impl DepthRange {
    /// DIODE's range: 0.6 m to 350 m, the specified range of its FARO Focus S350 laser scanner.
    pub const DIODE: DepthRange = DepthRange { min: 0.6, max: 350.0 };

    /// A range `[min, max]`; an error unless `0 < min < max` and both are finite.
    pub fn new(min: f32, max: f32) -> Result<Self> {
        if !(min.is_finite() && max.is_finite() && min > 0.0 && min < max) {
            return Err(Error::bad_input(format!(
                "invalid depth range [{min}, {max}]: need 0 < min < max, both finite"
            )));
        }
        Ok(DepthRange { min, max })
    }

    /// The smallest scored depth (metres).
    pub fn min(&self) -> f32 {
        self.min
    }

    /// The largest scored depth (metres).
    pub fn max(&self) -> f32 {
        self.max
    }

    /// Whether a ground-truth value is scored: finite and within `[min, max]`.
    pub fn contains(&self, gt: f32) -> bool {
        gt.is_finite() && gt >= self.min && gt <= self.max
    }

    /// Sanitises a predicted depth: NaN → `min`, otherwise clamped to `[min, max]`.
    pub fn clamp(&self, pred: f32) -> f32 {
        if pred.is_nan() {
            self.min
        } else {
            pred.clamp(self.min, self.max)
        }
    }
}

impl Default for DepthRange {
    fn default() -> Self {
        DepthRange::DIODE
    }
}

/// The nine standard metrics of one image or one set of images (see the [module docs](self)
/// for the formulas). Lower is better except for `d1`, `d2`, `d3`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DepthMetrics {
    /// Mean absolute relative error, `mean(|p − g| / g)`.
    pub abs_rel: f64,
    /// Mean squared relative error, `mean((p − g)² / g)` (metres).
    pub sq_rel: f64,
    /// Root mean squared error (metres).
    pub rmse: f64,
    /// Root mean squared error of `ln p − ln g`.
    pub rmse_log: f64,
    /// Mean absolute error of `log10 p − log10 g`.
    pub log10: f64,
    /// Scale-invariant log error, `sqrt(mean(d²) − 0.5·mean(d)²)`, not ×100.
    pub silog: f64,
    /// Fraction of pixels with `max(p/g, g/p) < 1.25`.
    pub d1: f64,
    /// Fraction of pixels with `max(p/g, g/p) < 1.25²`.
    pub d2: f64,
    /// Fraction of pixels with `max(p/g, g/p) < 1.25³`.
    pub d3: f64,
}

impl DepthMetrics {
    /// The metric keys, in report order.
    pub const KEYS: [&'static str; 9] =
        ["abs_rel", "sq_rel", "rmse", "rmse_log", "log10", "silog", "d1", "d2", "d3"];

    /// The values in the order of [`DepthMetrics::KEYS`].
    pub fn values(&self) -> [f64; 9] {
        [
            self.abs_rel,
            self.sq_rel,
            self.rmse,
            self.rmse_log,
            self.log10,
            self.silog,
            self.d1,
            self.d2,
            self.d3,
        ]
    }

    fn from_values(v: [f64; 9]) -> Self {
        DepthMetrics {
            abs_rel: v[0],
            sq_rel: v[1],
            rmse: v[2],
            rmse_log: v[3],
            log10: v[4],
            silog: v[5],
            d1: v[6],
            d2: v[7],
            d3: v[8],
        }
    }

    /// The value of a metric by its key (one of [`DepthMetrics::KEYS`]).
    pub fn get(&self, key: &str) -> Option<f64> {
        Self::KEYS.iter().position(|k| *k == key).map(|i| self.values()[i])
    }
}

/// Running `f64` sums over valid pixels, from which [`DepthMetrics`] follow. Sums of several
/// images can be merged, which gives the pixel-pooled metrics.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PixelSums {
    /// Number of valid pixels.
    pub n: u64,
    abs_rel: f64,
    sq_rel: f64,
    sq_err: f64,
    log: f64,
    sq_log: f64,
    abs_log10: f64,
    below: [u64; 3],
}

impl PixelSums {
    /// Sums over the valid pixels of one image (see the [module docs](self) for the valid-pixel
    /// rule and the sanitising of `pred`).
    ///
    /// # Shapes
    /// `pred`, `gt` and `valid` are the same image, flattened, of equal length. If the lengths
    /// differ, the result is empty (`n == 0`); callers check shapes first, as
    /// [`evaluate`](crate::eval::evaluate) does.
    pub fn from_pixels(pred: &[f32], gt: &[f32], valid: &[bool], range: DepthRange) -> Self {
        let mut s = PixelSums::default();
        if pred.len() != gt.len() || gt.len() != valid.len() {
            return s;
        }
        for ((&p, &g), &ok) in pred.iter().zip(gt).zip(valid) {
            if ok && range.contains(g) {
                s.push(f64::from(range.clamp(p)), f64::from(g));
            }
        }
        s
    }

    /// Adds one pixel: prediction `p > 0` and ground truth `g > 0`, both finite.
    fn push(&mut self, p: f64, g: f64) {
        let diff = p - g;
        let dlog = p.ln() - g.ln();
        let ratio = (g / p).max(p / g);
        self.n += 1;
        self.abs_rel += diff.abs() / g;
        self.sq_rel += diff * diff / g;
        self.sq_err += diff * diff;
        self.log += dlog;
        self.sq_log += dlog * dlog;
        self.abs_log10 += (p.log10() - g.log10()).abs();
        for (count, t) in self.below.iter_mut().zip(DELTA) {
            if ratio < t {
                *count += 1;
            }
        }
    }

    /// Adds the pixels of `other`.
    pub fn merge(&mut self, other: &PixelSums) {
        self.n += other.n;
        self.abs_rel += other.abs_rel;
        self.sq_rel += other.sq_rel;
        self.sq_err += other.sq_err;
        self.log += other.log;
        self.sq_log += other.sq_log;
        self.abs_log10 += other.abs_log10;
        for (a, b) in self.below.iter_mut().zip(other.below) {
            *a += b;
        }
    }

    /// The metrics of these pixels; `None` when there are none.
    pub fn metrics(&self) -> Option<DepthMetrics> {
        if self.n == 0 {
            return None;
        }
        let n = self.n as f64;
        let mean_log = self.log / n;
        let mean_sq_log = self.sq_log / n;
        let [b1, b2, b3] = self.below.map(|c| c as f64 / n);
        Some(DepthMetrics {
            abs_rel: self.abs_rel / n,
            sq_rel: self.sq_rel / n,
            rmse: (self.sq_err / n).sqrt(),
            rmse_log: mean_sq_log.sqrt(),
            log10: self.abs_log10 / n,
            // Mathematically ≥ 0.5·mean(d²) ≥ 0; the max only guards rounding.
            silog: (mean_sq_log - SILOG_LAMBDA * mean_log * mean_log).max(0.0).sqrt(),
            d1: b1,
            d2: b2,
            d3: b3,
        })
    }
}

/// The metrics of one image: `pred` (depth in metres) against `gt` on the valid pixels.
///
/// A pixel is valid when `valid` is set, `gt` is finite and `range.min() ≤ gt ≤ range.max()`;
/// predictions are sanitised (NaN → `min`, clamped to the range). Returns `None` when no pixel
/// is valid.
///
/// # Shapes
/// `pred`, `gt`, `valid`: one image, flattened, all of the same length; `None` if they differ.
pub fn compute_metrics(
    pred: &[f32],
    gt: &[f32],
    valid: &[bool],
    range: DepthRange,
) -> Option<DepthMetrics> {
    PixelSums::from_pixels(pred, gt, valid, range).metrics()
}

/// Dataset-level metrics from a [`MetricAccumulator`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AccumulatedMetrics {
    /// Images that had at least one valid pixel.
    pub n_images: usize,
    /// Valid pixels over those images.
    pub n_pixels: u64,
    /// The mean over images of the per-image metrics (the headline numbers).
    pub mean: DepthMetrics,
    /// The metrics over all valid pixels pooled together.
    pub pooled: DepthMetrics,
}

/// Accumulates metrics image by image: the mean over images of the per-image metrics, and the
/// metrics of all valid pixels pooled. Images without a valid pixel are not counted.
#[derive(Debug, Clone, Default)]
pub struct MetricAccumulator {
    n_images: usize,
    metric_sums: [f64; 9],
    pooled: PixelSums,
}

impl MetricAccumulator {
    /// An empty accumulator.
    pub fn new() -> Self {
        Self::default()
    }

    /// Scores one image (as [`compute_metrics`]) and adds it. Returns its metrics, or `None`
    /// (and adds nothing) when it has no valid pixel.
    pub fn add(
        &mut self,
        pred: &[f32],
        gt: &[f32],
        valid: &[bool],
        range: DepthRange,
    ) -> Option<DepthMetrics> {
        self.add_sums(&PixelSums::from_pixels(pred, gt, valid, range))
    }

    /// Adds one image given its pixel sums. Returns its metrics, or `None` (and adds nothing)
    /// when the sums hold no pixel.
    pub fn add_sums(&mut self, sums: &PixelSums) -> Option<DepthMetrics> {
        let m = sums.metrics()?;
        self.n_images += 1;
        for (acc, v) in self.metric_sums.iter_mut().zip(m.values()) {
            *acc += v;
        }
        self.pooled.merge(sums);
        Some(m)
    }

    /// Number of images added so far (with at least one valid pixel).
    pub fn n_images(&self) -> usize {
        self.n_images
    }

    /// The mean-over-images and pooled metrics; `None` when no image was added.
    pub fn finish(&self) -> Option<AccumulatedMetrics> {
        let pooled = self.pooled.metrics()?;
        let n = self.n_images as f64;
        Some(AccumulatedMetrics {
            n_images: self.n_images,
            n_pixels: self.pooled.n,
            mean: DepthMetrics::from_values(self.metric_sums.map(|s| s / n)),
            pooled,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perfect_prediction() {
        let gt = [1.0, 2.0, 4.0, 8.0];
        let m = compute_metrics(&gt, &gt, &[true; 4], DepthRange::DIODE).unwrap();
        for (k, v) in DepthMetrics::KEYS.iter().zip(m.values()) {
            let want = if k.starts_with('d') { 1.0 } else { 0.0 };
            assert_eq!(v, want, "{k}");
        }
    }

    #[test]
    fn hand_computed_values() {
        // p = 2g everywhere: d = ln 2, ratio 2.
        let gt = [1.0, 3.0];
        let pred = [2.0, 6.0];
        let m = compute_metrics(&pred, &gt, &[true; 2], DepthRange::DIODE).unwrap();
        assert!((m.abs_rel - 1.0).abs() < 1e-12);
        assert!((m.sq_rel - (1.0 + 9.0 / 3.0) / 2.0).abs() < 1e-12);
        assert!((m.rmse - 5f64.sqrt()).abs() < 1e-12);
        let l2 = 2f64.ln();
        assert!((m.rmse_log - l2).abs() < 1e-12);
        assert!((m.log10 - 2f64.log10()).abs() < 1e-12);
        assert!((m.silog - (l2 * l2 * 0.5).sqrt()).abs() < 1e-12);
        // A ratio of 2 exceeds 1.25³ = 1.953125.
        assert_eq!((m.d1, m.d2, m.d3), (0.0, 0.0, 0.0));
        // Ratios 1.5 (< 1.25²) and 1/1.2 (< 1.25).
        let m = compute_metrics(&[1.5, 1.0], &[1.0, 1.2], &[true; 2], DepthRange::DIODE).unwrap();
        assert_eq!((m.d1, m.d2, m.d3), (0.5, 1.0, 1.0));
    }

    #[test]
    fn invalid_pixels_are_ignored_and_bad_predictions_stay_finite() {
        let r = DepthRange::new(1.0, 10.0).unwrap();
        let gt = [0.0, 0.5, 11.0, f32::NAN, 2.0, 3.0, 4.0, 5.0];
        let valid = [true, true, true, true, false, true, true, true];
        let pred = [1.0, 1.0, 1.0, 1.0, 1.0, -3.0, f32::NAN, f32::INFINITY];
        let s = PixelSums::from_pixels(&pred, &gt, &valid, r);
        assert_eq!(s.n, 3);
        let m = s.metrics().unwrap();
        assert!(m.values().iter().all(|v| v.is_finite()));
        // -3 → 1, NaN → 1, +inf → 10.
        let want = ((3.0 - 1.0) / 3.0 + (4.0 - 1.0) / 4.0 + (10.0 - 5.0) / 5.0) / 3.0;
        assert!((m.abs_rel - want).abs() < 1e-12);
        assert!(compute_metrics(&pred, &gt, &[false; 8], r).is_none());
        assert!(compute_metrics(&pred[..2], &gt, &valid, r).is_none());
    }

    #[test]
    fn range_validation() {
        assert!(DepthRange::new(0.0, 1.0).is_err());
        assert!(DepthRange::new(2.0, 1.0).is_err());
        assert!(DepthRange::new(1.0, f32::INFINITY).is_err());
        assert!(serde_json::from_str::<DepthRange>(r#"{"min": -1, "max": 3}"#).is_err());
        let r: DepthRange = serde_json::from_str(r#"{"min": 0.5, "max": 3}"#).unwrap();
        assert_eq!((r.min(), r.max()), (0.5, 3.0));
    }

    #[test]
    fn accumulator_mean_and_pooled() {
        let r = DepthRange::DIODE;
        let mut acc = MetricAccumulator::new();
        // Image 1: one pixel with abs_rel 1. Image 2: three perfect pixels.
        acc.add(&[2.0], &[1.0], &[true], r).unwrap();
        acc.add(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0], &[true; 3], r).unwrap();
        assert!(acc.add(&[1.0], &[1.0], &[false], r).is_none());
        let out = acc.finish().unwrap();
        assert_eq!((out.n_images, out.n_pixels), (2, 4));
        assert!((out.mean.abs_rel - 0.5).abs() < 1e-12);
        assert!((out.pooled.abs_rel - 0.25).abs() < 1e-12);
        assert!(MetricAccumulator::new().finish().is_none());
    }
}
