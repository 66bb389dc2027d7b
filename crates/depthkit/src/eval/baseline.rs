//! A training run scored the way the demo reports it: the model against the constant
//! prediction of the training samples' mean log-depth, on samples at their full resolution.

use crate::data::diode::{load_raw, Sample};
use crate::data::target::load_sample;
use crate::data::PreprocessConfig;
use crate::metrics::{AccumulatedMetrics, DepthRange, MetricAccumulator};
use crate::train::TrainedModel;
use crate::{Error, Result};

/// The mean log-depth target over the valid pixels of `samples` at the training size: the
/// constant prediction of the baseline.
pub fn mean_log_depth(samples: &[Sample], preprocess: &PreprocessConfig) -> Result<f64> {
    let (mut sum, mut n) = (0f64, 0u64);
    for s in samples {
        let ex = load_sample(s, preprocess)?;
        for (&t, &m) in ex.target.iter().zip(&ex.mask) {
            if m > 0.5 {
                sum += f64::from(t);
                n += 1;
            }
        }
    }
    if n == 0 {
        return Err(Error::bad_input("no valid depth pixel in the training samples"));
    }
    Ok(sum / n as f64)
}

/// The model's and the baseline's metrics on a set of samples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Evaluation {
    /// The trained model.
    pub model: AccumulatedMetrics,
    /// The constant prediction `exp(baseline_log_depth)` everywhere.
    pub baseline: AccumulatedMetrics,
    /// The baseline's log-depth.
    pub baseline_log_depth: f64,
}

/// Scores `model` on `samples` at their full resolution against the raw depth and mask
/// ([`MetricAccumulator`], DIODE's depth range), and the constant baseline
/// `exp(baseline_log_depth)` on the same pixels.
pub fn evaluate_samples(
    model: &TrainedModel,
    samples: &[Sample],
    baseline_log_depth: f64,
) -> Result<Evaluation> {
    let range = DepthRange::DIODE;
    let mut acc = MetricAccumulator::new();
    let mut base = MetricAccumulator::new();
    let constant = baseline_log_depth.exp() as f32;
    for s in samples {
        let raw = load_raw(s)?;
        let pred = model.predict(&raw.image)?;
        acc.add(&pred.data, &raw.depth, &raw.mask, range);
        let flat = vec![constant; raw.depth.len()];
        base.add(&flat, &raw.depth, &raw.mask, range);
    }
    let none = || Error::bad_input("no sample with a valid pixel in the depth range to evaluate");
    Ok(Evaluation {
        model: acc.finish().ok_or_else(none)?,
        baseline: base.finish().ok_or_else(none)?,
        baseline_log_depth,
    })
}
