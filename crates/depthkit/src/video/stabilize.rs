//! [`Stabilizer`]: one robust scale and shift per frame, in disparity, against a running
//! reference.

use serde::Serialize;

use crate::{Error, Result};

/// How a [`Stabilizer`] fits and updates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StabilizerConfig {
    /// Weight of a new stabilised frame in the reference (exponential moving average): 1
    /// follows the last frame only, smaller values smooth over more frames (default 0.3).
    pub reference_weight: f32,
    /// Share of the largest residuals dropped before the refit (default 0.2): moving objects,
    /// disocclusions and the edges where the camera's motion shifts the scene.
    pub trim: f64,
    /// Refits after trimming (default 2).
    pub refits: usize,
    /// At most about this many pixels enter a fit (a regular grid of them; default 16384).
    pub max_fit_pixels: usize,
    /// Fit a shift as well as a scale (default true: a relative model's disparity is known up
    /// to both). A metric model's is fitted by scale alone, which keeps depths positive.
    pub shift: bool,
}

impl Default for StabilizerConfig {
    fn default() -> Self {
        StabilizerConfig {
            reference_weight: 0.3,
            trim: 0.2,
            refits: 2,
            max_fit_pixels: 16384,
            shift: true,
        }
    }
}

/// A frame's fit: `stabilised = scale · disparity + shift`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FrameFit {
    /// The scale.
    pub scale: f64,
    /// The shift.
    pub shift: f64,
    /// Pixels the final fit used (after trimming); 0 for the first frame, which is kept.
    pub inliers: usize,
}

/// Aligns each frame of a video to a running reference (see the module docs of
/// [`crate::video`]).
#[derive(Debug, Clone)]
pub struct Stabilizer {
    cfg: StabilizerConfig,
    size: Option<(usize, usize)>,
    reference: Vec<f32>,
    last: FrameFit,
}

impl Stabilizer {
    /// A stabiliser before its first frame.
    pub fn new(cfg: StabilizerConfig) -> Self {
        Stabilizer {
            cfg,
            size: None,
            reference: Vec::new(),
            last: FrameFit { scale: 1.0, shift: 0.0, inliers: 0 },
        }
    }

    /// Stabilises one frame in place: `disparity` (larger = nearer; ≤ 0 or non-finite = no
    /// value, left as it is) is replaced by `scale · disparity + shift`, fitted against the
    /// reference, which is then updated. A frame with too few usable pixels keeps the last
    /// fit.
    ///
    /// # Errors
    /// A frame whose size differs from the first frame's, or whose data is not `width ×
    /// height` values.
    pub fn push(&mut self, disparity: &mut [f32], width: usize, height: usize) -> Result<FrameFit> {
        if disparity.len() != width * height {
            return Err(Error::shape(
                "stabilize",
                format!("{} values for {width}x{height}", width * height),
                disparity.len().to_string(),
            ));
        }
        match self.size {
            None => {
                self.size = Some((width, height));
                self.reference = disparity.to_vec();
                self.last = FrameFit { scale: 1.0, shift: 0.0, inliers: 0 };
                return Ok(self.last);
            }
            Some(s) if s != (width, height) => {
                return Err(Error::bad_input(format!(
                    "a frame of {width}x{height} in a video of {}x{} frames",
                    s.0, s.1
                )))
            }
            Some(_) => {}
        }
        let fit = self.fit(disparity).unwrap_or(FrameFit { inliers: 0, ..self.last });
        let (s, t) = (fit.scale as f32, fit.shift as f32);
        let w = self.cfg.reference_weight.clamp(0.0, 1.0);
        for (v, r) in disparity.iter_mut().zip(self.reference.iter_mut()) {
            if usable(*v) {
                *v = s * *v + t;
                *r = if usable(*r) { (1.0 - w) * *r + w * *v } else { *v };
            }
        }
        self.last = fit;
        Ok(fit)
    }

    /// The robust fit of `x` to the reference on a grid of usable pixels, `None` when it is
    /// degenerate (fewer than 16 pixels, no spread, or a scale that is not positive).
    fn fit(&self, x: &[f32]) -> Option<FrameFit> {
        let step = (x.len() / self.cfg.max_fit_pixels.max(1)).max(1);
        let mut pts: Vec<(f64, f64)> = x
            .iter()
            .zip(&self.reference)
            .step_by(step)
            .filter(|(v, r)| usable(**v) && usable(**r))
            .map(|(&v, &r)| (f64::from(v), f64::from(r)))
            .collect();
        let shift = self.cfg.shift;
        let (mut s, mut t) = lsq(&pts, shift)?;
        for _ in 0..self.cfg.refits {
            let mut res: Vec<f64> = pts.iter().map(|&(v, r)| (s * v + t - r).abs()).collect();
            let keep = ((1.0 - self.cfg.trim.clamp(0.0, 0.9)) * res.len() as f64).ceil() as usize;
            if keep < 16 || keep >= res.len() {
                break;
            }
            let (_, cut, _) = res.select_nth_unstable_by(keep - 1, f64::total_cmp);
            let cut = *cut;
            pts.retain(|&(v, r)| (s * v + t - r).abs() <= cut);
            (s, t) = lsq(&pts, shift)?;
        }
        (s > 0.0 && s.is_finite() && t.is_finite()).then_some(FrameFit {
            scale: s,
            shift: t,
            inliers: pts.len(),
        })
    }
}

fn usable(v: f32) -> bool {
    v.is_finite() && v > 0.0
}

/// Least squares `r ≈ s·v + t` on mean-centred sums (or `r ≈ s·v` without `shift`); `None`
/// with fewer than 16 points or no spread in `v`.
fn lsq(pts: &[(f64, f64)], shift: bool) -> Option<(f64, f64)> {
    if pts.len() < 16 {
        return None;
    }
    if !shift {
        let (vv, vr) = pts.iter().fold((0.0, 0.0), |(a, b), &(v, r)| (a + v * v, b + v * r));
        return (vv > 0.0).then(|| (vr / vv, 0.0));
    }
    let n = pts.len() as f64;
    let (mv, mr) = pts.iter().fold((0.0, 0.0), |(a, b), &(v, r)| (a + v, b + r));
    let (mv, mr) = (mv / n, mr / n);
    let (mut svv, mut svr) = (0.0, 0.0);
    for &(v, r) in pts {
        svv += (v - mv) * (v - mv);
        svr += (v - mv) * (r - mr);
    }
    if svv <= 1e-12 * pts.iter().map(|p| p.0 * p.0).sum::<f64>() {
        return None;
    }
    let s = svr / svv;
    Some((s, mr - s * mv))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene(n: usize, phase: f32) -> Vec<f32> {
        (0..n).map(|i| 1.0 + ((i as f32 * 0.37 + phase).sin() + 1.0) * 2.0).collect()
    }

    #[test]
    fn per_frame_scale_and_shift_are_undone() {
        let (w, h) = (32, 16);
        let truth = scene(w * h, 0.0);
        let mut st = Stabilizer::new(StabilizerConfig::default());
        let mut first = truth.clone();
        st.push(&mut first, w, h).unwrap();
        for (a, b) in [(1.3f32, 0.4f32), (0.7, -0.2), (2.0, 1.0)] {
            let mut frame: Vec<f32> = truth.iter().map(|v| a * v + b).collect();
            // A few outliers (a moving object) must not move the fit.
            for v in frame.iter_mut().take(40) {
                *v *= 3.0;
            }
            let fit = st.push(&mut frame, w, h).unwrap();
            assert!((fit.scale - 1.0 / f64::from(a)).abs() < 1e-3, "{fit:?}");
            let err =
                frame.iter().zip(&truth).skip(40).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
            assert!(err < 1e-3, "{err}");
        }
    }

    #[test]
    fn scale_only_for_metric_depth() {
        let (w, h) = (32, 16);
        let truth = scene(w * h, 1.0);
        let mut st = Stabilizer::new(StabilizerConfig { shift: false, ..Default::default() });
        st.push(&mut truth.clone(), w, h).unwrap();
        let mut frame: Vec<f32> = truth.iter().map(|v| 0.8 * v).collect();
        let fit = st.push(&mut frame, w, h).unwrap();
        assert!((fit.scale - 1.25).abs() < 1e-4 && fit.shift == 0.0, "{fit:?}");
    }

    #[test]
    fn invalid_pixels_stay_and_sizes_must_match() {
        let (w, h) = (8, 4);
        let mut st = Stabilizer::new(StabilizerConfig::default());
        st.push(&mut scene(32, 0.0), w, h).unwrap();
        let mut frame = scene(32, 0.0);
        frame[3] = f32::NAN;
        frame[5] = 0.0;
        st.push(&mut frame, w, h).unwrap();
        assert!(frame[3].is_nan() && frame[5] == 0.0);
        assert!(st.push(&mut scene(30, 0.0), 6, 5).is_err());
        // Too few pixels: the last fit is kept.
        let mut tiny = Stabilizer::new(StabilizerConfig::default());
        tiny.push(&mut [1.0, 2.0], 2, 1).unwrap();
        let fit = tiny.push(&mut [2.0, 4.0], 2, 1).unwrap();
        assert_eq!((fit.scale, fit.shift, fit.inliers), (1.0, 0.0, 0));
    }
}
