//! Aligning a prediction to the ground truth before scoring.
//!
//! Metric models are scored as they are; relative models predict depth (or, like MiDaS and
//! Depth Anything, disparity) only up to an unknown scale and shift, which is fitted per image
//! on the valid pixels before the metrics are computed. Every alignment works in one of two
//! spaces:
//!
//! | alignment | space | fit (on valid pixels `x`, target `y`) | output depth |
//! | --- | --- | --- | --- |
//! | [`None`](Alignment::None) | depth | `s = 1, t = 0` | `x` |
//! | [`Median`](Alignment::Median) | depth | `s = median(g) / median(x)`, `t = 0` | `s·x` |
//! | [`LsqDepth`](Alignment::LsqDepth) | depth | least squares `min Σ(s·x + t − g)²` | `s·x + t` |
//! | [`LsqDisparity`](Alignment::LsqDisparity) | disparity | least squares `min Σ(s·x + t − 1/g)²` | `1/(s·x + t)` |
//!
//! `x` is the prediction converted to the alignment's space: a [`PredKind::Depth`] prediction
//! is used as is in depth space and inverted in disparity space, a [`PredKind::Disparity`] one
//! the other way round. So [`Alignment::None`] inverts a disparity prediction directly, and
//! [`Alignment::LsqDisparity`] is the MiDaS / Depth Anything protocol: the ground truth is
//! inverted, the fit runs on valid pixels in disparity space, and the aligned disparity is
//! inverted back to depth.
//!
//! # Edge cases (all documented behaviour, never NaN in the output, never a panic)
//! - Inversion: `1/v` for `v > 0`; `v ≤ 0` becomes `+∞` (zero or negative disparity is "beyond
//!   the far plane", zero or negative depth is "at the camera"); NaN stays NaN.
//! - The fit uses the pixels that are valid for scoring (mask set, ground truth finite and in
//!   range, see [`metrics`](crate::metrics)) and whose `x` is finite.
//! - No such pixel: the identity (`s = 1, t = 0`).
//! - Median: if `median(x) ≤ 0`, the identity.
//! - Least squares with a degenerate input (a constant prediction, a single pixel: the variance
//!   of `x` at most `1e-12·mean(x²)`): `s = 0` and `t = mean(target)`, the best constant;
//!   the output is then `t` everywhere (in depth) or `1/t` (in disparity).
//! - Output: in disparity space, `s·x + t ≤ 0` maps to `+∞` and hence to `max_depth`. Every
//!   output is finally sanitised like a prediction is for scoring: NaN → `min_depth`, then
//!   clamped to `[min_depth, max_depth]`.
//!
//! The fit runs in `f64`, on mean-centred sums.

use serde::{Deserialize, Serialize};

use crate::metrics::DepthRange;
use crate::{Error, Result};

/// What a prediction's values are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum PredKind {
    /// Depth: larger is farther (metric models, or relative depth).
    #[default]
    Depth,
    /// Disparity-like, inverse depth: larger is nearer (relative Depth Anything and MiDaS).
    Disparity,
}

/// The alignment requested by the user: a concrete [`Alignment`] or `Auto`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum AlignMode {
    /// [`Alignment::None`] for metric models, [`Alignment::LsqDisparity`] for relative ones
    /// (see [`AlignMode::resolve`]).
    #[default]
    Auto,
    /// [`Alignment::None`].
    None,
    /// [`Alignment::Median`].
    Median,
    /// [`Alignment::LsqDepth`].
    LsqDepth,
    /// [`Alignment::LsqDisparity`].
    LsqDisparity,
}

impl AlignMode {
    /// The concrete alignment. `Auto` gives [`Alignment::None`] for a metric model and
    /// [`Alignment::LsqDisparity`] for a relative one. When it is not known whether the model is
    /// metric (`metric = None`, e.g. saved predictions from another tool), the prediction kind
    /// decides: depth is taken as metric, disparity as relative.
    pub fn resolve(self, kind: PredKind, metric: Option<bool>) -> Alignment {
        match self {
            AlignMode::Auto => {
                let metric = metric.unwrap_or(kind == PredKind::Depth);
                if metric {
                    Alignment::None
                } else {
                    Alignment::LsqDisparity
                }
            }
            AlignMode::None => Alignment::None,
            AlignMode::Median => Alignment::Median,
            AlignMode::LsqDepth => Alignment::LsqDepth,
            AlignMode::LsqDisparity => Alignment::LsqDisparity,
        }
    }

    /// The command-line spelling: `auto`, `none`, `median`, `lsq-depth`, `lsq-disparity`.
    pub fn as_str(self) -> &'static str {
        match self {
            AlignMode::Auto => "auto",
            AlignMode::None => Alignment::None.as_str(),
            AlignMode::Median => Alignment::Median.as_str(),
            AlignMode::LsqDepth => Alignment::LsqDepth.as_str(),
            AlignMode::LsqDisparity => Alignment::LsqDisparity.as_str(),
        }
    }
}

impl std::str::FromStr for AlignMode {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "auto" => Ok(AlignMode::Auto),
            "none" => Ok(AlignMode::None),
            "median" => Ok(AlignMode::Median),
            "lsq-depth" => Ok(AlignMode::LsqDepth),
            "lsq-disparity" => Ok(AlignMode::LsqDisparity),
            other => Err(Error::bad_input(format!(
                "unknown alignment {other:?}: expected auto, none, median, lsq-depth or lsq-disparity"
            ))),
        }
    }
}

/// A concrete alignment (see the [module docs](self) for the definitions).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Alignment {
    /// No fit: depth is scored as predicted (a disparity prediction is inverted).
    None,
    /// Median scaling in depth: `s = median(g) / median(p)`.
    Median,
    /// Least-squares scale and shift in depth.
    LsqDepth,
    /// Least-squares scale and shift in disparity (MiDaS / Depth Anything protocol).
    LsqDisparity,
}

impl Alignment {
    /// The report spelling: `none`, `median`, `lsq-depth`, `lsq-disparity`.
    pub fn as_str(self) -> &'static str {
        match self {
            Alignment::None => "none",
            Alignment::Median => "median",
            Alignment::LsqDepth => "lsq-depth",
            Alignment::LsqDisparity => "lsq-disparity",
        }
    }

    fn space(self) -> PredKind {
        match self {
            Alignment::LsqDisparity => PredKind::Disparity,
            _ => PredKind::Depth,
        }
    }
}

impl std::fmt::Display for Alignment {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A prediction mapped to metric depth by [`align`].
#[derive(Debug, Clone, PartialEq)]
pub struct AlignedPrediction {
    /// Depth in metres, finite and within the depth range; same length as the input.
    pub depth: Vec<f32>,
    /// The fitted scale `s` (1 for [`Alignment::None`]), in the alignment's space.
    pub scale: f64,
    /// The fitted shift `t` (0 for [`Alignment::None`] and [`Alignment::Median`]).
    pub shift: f64,
}

/// `1/v` for `v > 0`, `+∞` for `v ≤ 0`, NaN for NaN.
fn reciprocal(v: f64) -> f64 {
    if v.is_nan() {
        f64::NAN
    } else if v > 0.0 {
        1.0 / v
    } else {
        f64::INFINITY
    }
}

/// NaN → `min`, then clamped to `[min, max]`, as `f32`.
fn sanitize(v: f64, range: DepthRange) -> f32 {
    let (lo, hi) = (f64::from(range.min()), f64::from(range.max()));
    if v.is_nan() {
        range.min()
    } else {
        v.clamp(lo, hi) as f32
    }
}

/// Median of a non-empty slice (the mean of the two middle values for an even length, as
/// `numpy.median`). Reorders the slice.
fn median(values: &mut [f64]) -> Option<f64> {
    let n = values.len();
    if n == 0 {
        return None;
    }
    let (_, &mut upper, _) = values.select_nth_unstable_by(n / 2, f64::total_cmp);
    if n % 2 == 1 {
        return Some(upper);
    }
    // The lower middle is the largest value below position n/2.
    let lower = values[..n / 2].iter().copied().fold(f64::NEG_INFINITY, f64::max);
    Some((lower + upper) / 2.0)
}

/// Least-squares `(s, t)` minimising `Σ(s·x + t − y)²`, with the documented degenerate rule.
fn least_squares(xs: &[f64], ys: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    if xs.is_empty() {
        return (1.0, 0.0);
    }
    let mean_x = xs.iter().sum::<f64>() / n;
    let mean_y = ys.iter().sum::<f64>() / n;
    let (mut var, mut cov, mut sq) = (0.0, 0.0, 0.0);
    for (&x, &y) in xs.iter().zip(ys) {
        let dx = x - mean_x;
        var += dx * dx;
        cov += dx * (y - mean_y);
        sq += x * x;
    }
    if var <= DEGENERATE_VAR * sq {
        return (0.0, mean_y);
    }
    let s = cov / var;
    let t = mean_y - s * mean_x;
    if s.is_finite() && t.is_finite() {
        (s, t)
    } else {
        (0.0, mean_y)
    }
}

/// A least-squares input whose variance is at most this fraction of its mean square is
/// degenerate (constant up to `f32` rounding).
const DEGENERATE_VAR: f64 = 1e-12;

/// Aligns a prediction to the ground truth and returns it as depth (see the
/// [module docs](self) for each alignment and every edge case).
///
/// `valid` is the dataset's mask; the fit further requires the ground truth to be finite and
/// within `range`, exactly as scoring does.
///
/// # Shapes
/// `pred`, `gt`, `valid`: one image, flattened, all of the same length (an error otherwise).
/// The output `depth` has that length too.
pub fn align(
    pred: &[f32],
    gt: &[f32],
    valid: &[bool],
    alignment: Alignment,
    kind: PredKind,
    range: DepthRange,
) -> Result<AlignedPrediction> {
    if pred.len() != gt.len() || gt.len() != valid.len() {
        return Err(Error::bad_input(format!(
            "align: prediction has {} values, ground truth {}, mask {}",
            pred.len(),
            gt.len(),
            valid.len()
        )));
    }
    let space = alignment.space();
    let x: Vec<f64> = pred
        .iter()
        .map(|&p| {
            let p = f64::from(p);
            if kind == space {
                p
            } else {
                reciprocal(p)
            }
        })
        .collect();

    // The fit's pixels: valid for scoring, with a finite prediction in the fit's space.
    let mut xs = Vec::new();
    let mut ys = Vec::new();
    for ((&xv, &g), &ok) in x.iter().zip(gt).zip(valid) {
        if ok && range.contains(g) && xv.is_finite() {
            xs.push(xv);
            let g = f64::from(g);
            ys.push(if space == PredKind::Disparity { 1.0 / g } else { g });
        }
    }

    let (scale, shift) = match alignment {
        Alignment::None => (1.0, 0.0),
        Alignment::Median => match (median(&mut xs), median(&mut ys)) {
            (Some(mx), Some(my)) if mx > 0.0 && (my / mx).is_finite() && my / mx > 0.0 => {
                (my / mx, 0.0)
            }
            _ => (1.0, 0.0),
        },
        Alignment::LsqDepth | Alignment::LsqDisparity => least_squares(&xs, &ys),
    };

    let depth = x
        .iter()
        .map(|&xv| {
            // With s = 0 the output is t everywhere, also where x is infinite.
            let y = if scale == 0.0 { shift } else { scale * xv + shift };
            let d = if space == PredKind::Disparity { reciprocal(y) } else { y };
            sanitize(d, range)
        })
        .collect();
    Ok(AlignedPrediction { depth, scale, shift })
}

#[cfg(test)]
mod tests {
    use super::*;

    const R: DepthRange = DepthRange::DIODE;

    #[test]
    fn median_matches_numpy_convention() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), Some(2.5));
        assert_eq!(median(&mut [5.0]), Some(5.0));
        assert_eq!(median(&mut []), None);
    }

    #[test]
    fn lsq_disparity_recovers_an_exact_affine_disparity() {
        let gt: Vec<f32> = (1..=50).map(|i| i as f32 * 0.5 + 0.6).collect();
        let pred: Vec<f32> = gt.iter().map(|g| 3.0 / g + 0.2).collect();
        let a = align(&pred, &gt, &[true; 50], Alignment::LsqDisparity, PredKind::Disparity, R)
            .unwrap();
        assert!((a.scale - 1.0 / 3.0).abs() < 1e-6, "{}", a.scale);
        assert!((a.shift + 0.2 / 3.0).abs() < 1e-6, "{}", a.shift);
        for (d, g) in a.depth.iter().zip(&gt) {
            assert!((d - g).abs() <= 1e-4 * g, "{d} vs {g}");
        }
    }

    #[test]
    fn none_inverts_disparity_and_guards_nonpositive_values() {
        let pred = [0.5, 0.0, -1.0, f32::NAN, f32::INFINITY];
        let a =
            align(&pred, &[1.0; 5], &[true; 5], Alignment::None, PredKind::Disparity, R).unwrap();
        assert_eq!(a.depth, vec![2.0, 350.0, 350.0, 0.6, 0.6]);
        assert_eq!((a.scale, a.shift), (1.0, 0.0));
    }

    #[test]
    fn degenerate_fits() {
        let gt = [1.0, 2.0, 4.0];
        // Constant prediction: the best constant.
        let a = align(&[5.0; 3], &gt, &[true; 3], Alignment::LsqDepth, PredKind::Depth, R).unwrap();
        assert_eq!(a.scale, 0.0);
        assert!((a.shift - 7.0 / 3.0).abs() < 1e-12);
        // No fit pixel: identity.
        for al in [Alignment::Median, Alignment::LsqDepth, Alignment::LsqDisparity] {
            let a = align(&[5.0; 3], &gt, &[false; 3], al, PredKind::Depth, R).unwrap();
            assert_eq!((a.scale, a.shift), (1.0, 0.0));
            assert_eq!(a.depth, vec![5.0; 3]);
        }
        // Median of a non-positive prediction: identity, clamped.
        let a = align(&[-1.0; 3], &gt, &[true; 3], Alignment::Median, PredKind::Depth, R).unwrap();
        assert_eq!((a.scale, a.shift), (1.0, 0.0));
        assert_eq!(a.depth, vec![0.6; 3]);
        assert!(align(&[1.0; 2], &gt, &[true; 3], Alignment::None, PredKind::Depth, R).is_err());
    }

    #[test]
    fn auto_resolution() {
        use PredKind::*;
        assert_eq!(AlignMode::Auto.resolve(Depth, Some(true)), Alignment::None);
        assert_eq!(AlignMode::Auto.resolve(Disparity, Some(false)), Alignment::LsqDisparity);
        assert_eq!(AlignMode::Auto.resolve(Depth, Some(false)), Alignment::LsqDisparity);
        assert_eq!(AlignMode::Auto.resolve(Depth, None), Alignment::None);
        assert_eq!(AlignMode::Auto.resolve(Disparity, None), Alignment::LsqDisparity);
        assert_eq!(AlignMode::Median.resolve(Disparity, Some(true)), Alignment::Median);
        for m in ["auto", "none", "median", "lsq-depth", "lsq-disparity"] {
            assert_eq!(m.parse::<AlignMode>().unwrap().as_str(), m);
        }
        assert!("lsq".parse::<AlignMode>().is_err());
    }
}
