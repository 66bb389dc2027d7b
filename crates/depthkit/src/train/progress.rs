//! What a training run reports while it runs ([`Progress`]); the CLI draws progress bars from
//! it, tests stop a run at a chosen moment with it.

use super::metrics::EpochRecord;

/// One optimiser step, for progress reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    /// 0-based epoch.
    pub epoch: u64,
    /// Total epochs.
    pub epochs: u64,
    /// 1-based step within the epoch.
    pub step: usize,
    /// Steps in the epoch.
    pub steps: usize,
    /// This step's loss.
    pub loss: f64,
    /// Mean loss of the epoch so far.
    pub mean_loss: f64,
    /// Training images per second over the epoch so far.
    pub images_per_s: f64,
}

/// Receives progress from a [`Trainer`](super::Trainer). Every method has an empty default.
pub trait Progress {
    /// Training starts (or resumes) at `first_epoch` (0-based) of `epochs`.
    fn start(&mut self, _first_epoch: u64, _epochs: u64, _steps_per_epoch: usize) {}
    /// An epoch starts.
    fn epoch_start(&mut self, _epoch: u64, _epochs: u64, _steps: usize) {}
    /// A step is done.
    fn step(&mut self, _info: &StepInfo) {}
    /// Validation starts, over `batches` batches.
    fn validation_start(&mut self, _batches: usize) {}
    /// An epoch is done and saved.
    fn epoch_end(&mut self, _record: &EpochRecord, _best: bool) {}
    /// Something worth telling (skipped samples, dataset warnings, what was loaded).
    fn message(&mut self, _text: &str) {}
}

/// A [`Progress`] that reports nothing.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoProgress;

impl Progress for NoProgress {}
