//! [`RangeTracker`]: one colour range for a whole video instead of each frame's min-max.

use serde::Serialize;

/// The robust range of one frame: its `low` and `high` percentiles (0..100) over the finite
/// values, by sorting (nearest rank); `None` without a finite value.
pub fn percentiles(values: &[f32], low: f64, high: f64) -> Option<(f32, f32)> {
    let mut v: Vec<f32> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_unstable_by(f32::total_cmp);
    let at = |p: f64| {
        v[((p / 100.0) * (v.len() - 1) as f64).round().clamp(0.0, (v.len() - 1) as f64) as usize]
    };
    Some((at(low), at(high)))
}

/// The colour range of a video: the union of the frames' 1st–99th percentile ranges (a fixed
/// range, for a second pass over frames already written), or, when streaming, their
/// exponential moving average.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RangeTracker {
    /// The range so far, `None` before a frame with a finite value.
    pub range: Option<(f32, f32)>,
    /// `None`: the union of all frames; `Some(w)`: moving average with weight `w` per frame.
    pub smoothing: Option<f32>,
}

impl RangeTracker {
    /// The union of every frame's robust range (for two passes).
    pub fn fixed() -> Self {
        RangeTracker { range: None, smoothing: None }
    }

    /// A moving average with weight `weight` (0..1] for each new frame (for streams).
    pub fn smoothed(weight: f32) -> Self {
        RangeTracker { range: None, smoothing: Some(weight.clamp(1e-3, 1.0)) }
    }

    /// Adds a frame; returns the range to colour it with.
    pub fn add(&mut self, values: &[f32]) -> Option<(f32, f32)> {
        if let Some((lo, hi)) = percentiles(values, 1.0, 99.0) {
            self.range = Some(match (self.range, self.smoothing) {
                (None, _) => (lo, hi),
                (Some((a, b)), None) => (a.min(lo), b.max(hi)),
                (Some((a, b)), Some(w)) => (a + w * (lo - a), b + w * (hi - b)),
            });
        }
        self.range
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_union_or_follow() {
        let a: Vec<f32> = (0..=100).map(|i| i as f32).collect();
        assert_eq!(percentiles(&a, 1.0, 99.0), Some((1.0, 99.0)));
        assert_eq!(percentiles(&[f32::NAN], 1.0, 99.0), None);
        let b: Vec<f32> = a.iter().map(|v| v + 50.0).collect();
        let mut fixed = RangeTracker::fixed();
        fixed.add(&a);
        assert_eq!(fixed.add(&b), Some((1.0, 149.0)));
        let mut s = RangeTracker::smoothed(0.5);
        s.add(&a);
        assert_eq!(s.add(&b), Some((26.0, 124.0)));
    }
}
