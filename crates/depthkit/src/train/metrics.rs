//! Per-epoch metrics of a training run: validation scoring, `metrics.csv` and `loss.png`.
//!
//! Validation, on the loader's valid pixels (mask > 0.5) at the training size:
//! - `val_loss`: the training loss, averaged over the validation samples (each batch's loss
//!   weighted by its number of samples, as Keras does);
//! - `val_mae_log`: mean absolute error of the predicted log-depth, pooled over valid pixels
//!   (the tutorial's metric, restricted to valid pixels);
//! - `val_abs_rel`, `val_delta1`: depth-space AbsRel and δ < 1.25 of `exp(pred)` against
//!   `exp(target)`, as [`crate::metrics::compute_metrics`] computes them (mean over images, DIODE's
//!   depth range).
//!
//! Depth Anything fine-tuning ([`Scoring`]) scores depth in metres instead: a metric model's
//! prediction as it is, a relative model's after the evaluation protocol's per-image alignment
//! in disparity; `val_mae_log` is then the MAE of `ln` depth on the pixels in the range.

use std::fmt::Write as _;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::align::{align, Alignment, PredKind};
use crate::fsutil::write_atomic;
use crate::metrics::{DepthRange, MetricAccumulator};
use crate::viz::{self, PlotOptions, Series};
use crate::{Error, Result};

/// One row of `metrics.csv`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    /// 1-based epoch.
    pub epoch: u64,
    /// Mean training loss over the epoch's steps.
    pub train_loss: f64,
    /// Validation loss.
    pub val_loss: f64,
    /// Validation MAE in log-depth.
    pub val_mae_log: f64,
    /// Validation AbsRel in depth.
    pub val_abs_rel: f64,
    /// Validation δ < 1.25.
    pub val_delta1: f64,
    /// Learning rate at the end of the epoch.
    pub lr: f64,
    /// Wall time of the epoch (training and validation), seconds.
    pub seconds: f64,
    /// Training throughput, images per second.
    pub images_per_s: f64,
}

/// The CSV header of `metrics.csv`.
pub const CSV_HEADER: &str =
    "epoch,train_loss,val_loss,val_mae_log,val_abs_rel,val_delta1,lr,seconds,images_per_s";

/// Writes `rows` as `metrics.csv` (atomically, the whole file).
pub fn write_csv(path: &Path, rows: &[EpochRecord]) -> Result<()> {
    let mut text = String::with_capacity(64 * (rows.len() + 1));
    text.push_str(CSV_HEADER);
    text.push('\n');
    for r in rows {
        let _ = writeln!(
            text,
            "{},{:.6},{:.6},{:.6},{:.6},{:.6},{:e},{:.2},{:.2}",
            r.epoch,
            r.train_loss,
            r.val_loss,
            r.val_mae_log,
            r.val_abs_rel,
            r.val_delta1,
            r.lr,
            r.seconds,
            r.images_per_s
        );
    }
    write_atomic(path, |w| w.write_all(text.as_bytes()).map_err(|e| Error::io(path, e)))
}

/// Draws the curves (training and validation loss, validation MAE) into `loss.png`.
pub fn write_plot(path: &Path, rows: &[EpochRecord]) -> Result<()> {
    let pts = |f: fn(&EpochRecord) -> f64| -> Vec<(f64, f64)> {
        rows.iter().map(|r| (r.epoch as f64, f(r))).collect()
    };
    let series = [
        Series::new("train loss", pts(|r| r.train_loss)),
        Series::new("val loss", pts(|r| r.val_loss)),
        Series::new("val MAE (log-depth)", pts(|r| r.val_mae_log)),
    ];
    let opts = PlotOptions {
        title: "Training curves".into(),
        x_label: "epoch".into(),
        y_label: "loss / MAE".into(),
        ..PlotOptions::default()
    };
    viz::save_png(&viz::line_plot(&series, &opts), path)
}

/// What a network's validation predictions and targets are, and so how they are scored.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Scoring {
    /// The U-Net's: predicted and target log-depth; metrics of `exp` of both, DIODE's range.
    #[default]
    LogDepth,
    /// A metric model's: depth in metres against depth in metres, on pixels in the range.
    Metres(DepthRange),
    /// A relative model's disparity against depth in metres, aligned per image first with the
    /// evaluation protocol's least squares in disparity ([`Alignment::LsqDisparity`]).
    Disparity(DepthRange),
    /// A stereo-trained network's disparity (a fraction of the width) against the loader's
    /// log-depth target: depth `k / d` through the rig, **no alignment**; DIODE's range.
    StereoDisparity {
        /// `k = (fx / width) · baseline`, metres.
        depth_per_inverse_disparity: f64,
    },
}

/// Depth in metres of a disparity `d` (a fraction of the width): `k / d`, with `d` kept above
/// 1e-9 (a sigmoid that underflowed) so that the depth stays finite.
pub fn disparity_to_depth(d: f32, k: f64) -> f32 {
    (k / f64::from(d).max(1e-9)) as f32
}

/// Accumulates the validation metrics batch by batch.
#[derive(Debug, Clone, Default)]
pub struct ValidationAccumulator {
    scoring: Scoring,
    loss_sum: f64,
    samples: usize,
    abs_log_sum: f64,
    pixels: u64,
    depth: MetricAccumulator,
}

/// The validation metrics of one epoch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValidationMetrics {
    /// Sample-weighted mean loss.
    pub loss: f64,
    /// Pooled MAE of log-depth on valid pixels.
    pub mae_log: f64,
    /// Mean over images of AbsRel (depth).
    pub abs_rel: f64,
    /// Mean over images of δ < 1.25.
    pub delta1: f64,
}

impl ValidationAccumulator {
    /// An empty accumulator for the U-Net ([`Scoring::LogDepth`]).
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty accumulator that scores as `scoring` says.
    pub fn with_scoring(scoring: Scoring) -> Self {
        Self { scoring, ..Self::default() }
    }

    /// Adds one batch: its mean loss and, per sample, the predicted and target log-depth with
    /// the mask.
    ///
    /// # Shapes
    /// `pred`, `target`, `mask`: `[b, h·w]` flattened per sample (equal lengths).
    pub fn add_batch(
        &mut self,
        loss: f64,
        pred: &[Vec<f32>],
        target: &[Vec<f32>],
        mask: &[Vec<f32>],
    ) -> Result<()> {
        if pred.len() != target.len() || pred.len() != mask.len() {
            return Err(Error::bad_input("validation: batch parts of different sizes"));
        }
        self.loss_sum += loss * pred.len() as f64;
        self.samples += pred.len();
        for ((p, t), m) in pred.iter().zip(target).zip(mask) {
            if p.len() != t.len() || p.len() != m.len() {
                return Err(Error::bad_input("validation: prediction and target sizes differ"));
            }
            let valid: Vec<bool> = m.iter().map(|&v| v > 0.5).collect();
            let (pd, td, range) = match self.scoring {
                Scoring::LogDepth => {
                    let pd: Vec<f32> = p.iter().map(|v| v.exp()).collect();
                    let td: Vec<f32> = t.iter().map(|v| v.exp()).collect();
                    (pd, td, DepthRange::DIODE)
                }
                Scoring::Metres(range) => (p.clone(), t.clone(), range),
                Scoring::StereoDisparity { depth_per_inverse_disparity: k } => {
                    let pd: Vec<f32> = p.iter().map(|&d| disparity_to_depth(d, k)).collect();
                    let td: Vec<f32> = t.iter().map(|v| v.exp()).collect();
                    (pd, td, DepthRange::DIODE)
                }
                Scoring::Disparity(range) => {
                    let a =
                        align(p, t, &valid, Alignment::LsqDisparity, PredKind::Disparity, range)?;
                    (a.depth, t.clone(), range)
                }
            };
            if self.scoring == Scoring::LogDepth {
                for ((&pv, &tv), &ok) in p.iter().zip(t).zip(&valid) {
                    if ok {
                        self.abs_log_sum += f64::from((pv - tv).abs());
                        self.pixels += 1;
                    }
                }
            } else {
                for ((&pv, &tv), &ok) in pd.iter().zip(&td).zip(&valid) {
                    if ok && range.contains(tv) {
                        let lp = f64::from(range.clamp(pv)).ln();
                        self.abs_log_sum += (lp - f64::from(tv).ln()).abs();
                        self.pixels += 1;
                    }
                }
            }
            self.depth.add(&pd, &td, &valid, range);
        }
        Ok(())
    }

    /// The metrics; NaN where nothing was accumulated.
    pub fn finish(&self) -> ValidationMetrics {
        let depth = self.depth.finish();
        ValidationMetrics {
            loss: if self.samples > 0 { self.loss_sum / self.samples as f64 } else { f64::NAN },
            mae_log: if self.pixels > 0 { self.abs_log_sum / self.pixels as f64 } else { f64::NAN },
            abs_rel: depth.map_or(f64::NAN, |d| d.mean.abs_rel),
            delta1: depth.map_or(f64::NAN, |d| d.mean.d1),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_metrics_by_hand() {
        let mut acc = ValidationAccumulator::new();
        // One image: targets ln 2, ln 4 (valid), a masked pixel; predictions ln 2, ln 4.5.
        let t = vec![2f32.ln(), 4f32.ln(), 9.0];
        let p = vec![2f32.ln(), 4.5f32.ln(), 0.0];
        let m = vec![1.0, 1.0, 0.0];
        acc.add_batch(0.5, &[p], &[t], &[m]).unwrap();
        let r = acc.finish();
        assert!((r.loss - 0.5).abs() < 1e-12);
        assert!((r.mae_log - (4.5f64.ln() - 4f64.ln()) / 2.0).abs() < 1e-6, "{r:?}");
        assert!((r.abs_rel - 0.0625).abs() < 1e-6, "{r:?}");
        assert!((r.delta1 - 1.0).abs() < 1e-12);
    }

    #[test]
    fn csv_and_plot_are_written() {
        let dir = tempfile::tempdir().unwrap();
        let row = EpochRecord {
            epoch: 1,
            train_loss: 1.0,
            val_loss: 0.9,
            val_mae_log: 0.5,
            val_abs_rel: 0.3,
            val_delta1: 0.6,
            lr: 1e-3,
            seconds: 1.5,
            images_per_s: 10.0,
        };
        let csv = dir.path().join("metrics.csv");
        write_csv(&csv, &[row, EpochRecord { epoch: 2, ..row }]).unwrap();
        let text = std::fs::read_to_string(&csv).unwrap();
        assert_eq!(text.lines().count(), 3);
        assert!(text.starts_with(CSV_HEADER) && text.contains("\n2,1.000000,0.900000"), "{text}");
        write_plot(&dir.path().join("loss.png"), &[row]).unwrap();
        assert!(image::open(dir.path().join("loss.png")).is_ok());
    }
}
