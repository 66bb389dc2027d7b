//! The training loop: a [`Trainer`] driven by a [`TrainConfig`] and writing a run folder.
//!
//! ```text
//! RUN_DIR/run.json      the resolved configuration (written before the first step)
//! RUN_DIR/last/         the latest checkpoint (end of every epoch, and on interruption)
//! RUN_DIR/best/         the checkpoint with the lowest validation loss
//! RUN_DIR/metrics.csv   one row per epoch (see train::metrics)
//! RUN_DIR/loss.png      the curves, redrawn every epoch
//! ```
//!
//! The trainer's steps: [`Trainer::open_or_resume`] (checks, data, parts, `run.json`, the last
//! checkpoint), then per epoch a training pass, a validation pass and the checkpoints
//! ([`Trainer::run`]), and the [`TrainSummary`]. [`train`] is all of it in one call.
//!
//! Each step: learning rate from the schedule, forward in training mode (BatchNorm batch
//! statistics, running statistics updated), loss, backward, optimiser step. Each epoch ends
//! with a validation pass in evaluation mode, the metrics, and the checkpoints. What is trained
//! (network, loss, optimiser) comes from [`Parts`]; the loop knows only their traits.
//!
//! **Resume is exact.** The sample order, flips and colour transforms of epoch `e` depend only
//! on `(seed, e)`; a checkpoint holds every variable (BatchNorm statistics included), the
//! optimiser's moments and step count, and, when it was written in the middle of an epoch
//! (interruption), how many batches of that epoch were done and the partial loss sums.
//! Resuming replays the order and continues with the next batch, so `n` epochs in one go and
//! `k` + resume `n − k` give identical weights.
//!
//! **Failures keep the last good state.** A non-finite loss stops the run before the optimiser
//! step with an error naming the epoch and step; nothing is written, so `last` is the last good
//! checkpoint. An existing, non-empty `RUN_DIR` is refused unless resuming. Each checkpoint
//! is replaced as a whole (see [`checkpoint`]), `best` before `last`, so a kill at any instant
//! leaves a run that resumes; resuming first repairs what such a kill left.
//!
//! **A resumed run reads the same data.** `run.json` holds the dataset's canonical path and a
//! hash of the train and validation sample lists; a resume may point `data` at a moved copy,
//! but a dataset that no longer gives the recorded split is refused. One process at a time
//! trains a run (a lock on `RUN_DIR/.lock`).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use candle::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use super::checkpoint::{self, CheckpointState};
use super::config::TrainConfig;
use super::metrics::{self, EpochRecord, ValidationAccumulator, ValidationMetrics};
use super::optim::LrSchedule;
use super::parts::Parts;
use super::progress::{Progress, StepInfo};
use super::run_data::RunData;
use super::run_info::{check_resumable, differing_fields, RunInfo};
use crate::data::SkippedSample;
use crate::run_dir::{
    is_empty_dir, BEST_DIR, LAST_DIR, LOCK_FILE, METRICS_FILE, PLOT_FILE, RUN_FILE, RUN_FORMAT,
};
use crate::{Error, Result};

/// How to run [`train`].
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// Where the model runs.
    pub device: Device,
    /// Continue the run in `run_dir` instead of refusing an existing folder.
    pub resume: bool,
    /// Set (e.g. by a Ctrl-C handler) to stop after the current step, saving `last`.
    pub stop: Option<Arc<AtomicBool>>,
}

impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions { device: Device::Cpu, resume: false, stop: None }
    }
}

/// Why [`train`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// Every epoch is done.
    Finished,
    /// The stop flag was set; `last` holds the state after the last step.
    Interrupted,
}

/// What a run did.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainSummary {
    /// The run folder.
    pub run_dir: PathBuf,
    /// Why it returned.
    pub stop: StopReason,
    /// Completed epochs.
    pub epochs_done: u64,
    /// Optimiser steps taken in total.
    pub steps: u64,
    /// Every epoch's metrics, from the first epoch of the run.
    pub history: Vec<EpochRecord>,
    /// The best epoch (lowest validation loss).
    pub best: Option<EpochRecord>,
    /// Training samples.
    pub train_samples: usize,
    /// Validation samples.
    pub val_samples: usize,
}

/// What a checkpoint carries beyond weights and optimiser state (in `state.json`'s `extra`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
struct Progressed {
    history: Vec<EpochRecord>,
    best: Option<EpochRecord>,
    /// Batches of epoch `state.epoch` already done (0 at an epoch boundary).
    batches_done: usize,
    /// Sum of `loss × batch size` over those batches.
    loss_sum: f64,
    /// Samples in those batches.
    samples_done: usize,
}

/// The training pass of one epoch, so far or complete.
#[derive(Debug, Clone, Copy, Default)]
struct EpochTraining {
    /// Batches of the epoch done (replayed ones of a resumed epoch included).
    batches: usize,
    /// Sum of `loss × batch size` (the resumed part included).
    loss_sum: f64,
    /// Samples in those batches.
    samples: usize,
    /// Images trained on in this process (for the throughput).
    trained_images: usize,
    /// Seconds of the training pass.
    seconds: f64,
}

impl EpochTraining {
    fn mean_loss(&self) -> f64 {
        self.loss_sum / self.samples.max(1) as f64
    }
}

/// How a pass ended.
enum Pass<T> {
    Done(T),
    /// The stop flag was set; `last` is saved.
    Interrupted,
}

/// Which pass of an epoch, for what it reports.
#[derive(Debug, Clone, Copy)]
enum PassKind {
    Training,
    Validation,
}

/// A training run: everything [`Trainer::open_or_resume`] set up, and the progress so far.
pub struct Trainer {
    /// The configuration, `data` canonical.
    config: TrainConfig,
    run_dir: PathBuf,
    stop: Option<Arc<AtomicBool>>,
    data: RunData,
    parts: Parts,
    /// The schedule with its length resolved ([`effective_schedule`]).
    schedule: LrSchedule,
    info: RunInfo,
    /// Completed epochs when the trainer opened.
    first_epoch: u64,
    progressed: Progressed,
    /// Held while the trainer lives.
    _lock: std::fs::File,
}

/// Trains the model of `config` into `run_dir` (see the [module docs](self)):
/// [`Trainer::open_or_resume`], then [`Trainer::run`].
///
/// # Errors
/// A bad configuration or dataset (none of whose samples can be used, or, when resuming, one
/// that no longer gives the run's split), an existing `run_dir` without `opts.resume`, a
/// `run_dir` that is no run with it, a resumed run whose configuration differs (other than
/// `epochs`, `workers` and `data`), another process training the run, unreadable pretrained
/// weights, an incomplete checkpoint, a non-finite loss (the last good checkpoint is kept), or
/// a failed write.
pub fn train(
    config: &TrainConfig,
    run_dir: &Path,
    opts: &TrainOptions,
    progress: &mut dyn Progress,
) -> Result<TrainSummary> {
    Trainer::open_or_resume(config, run_dir, opts, progress)?.run(progress)
}

impl Trainer {
    /// Opens a fresh run in `run_dir` (which must be missing or empty) or, with `opts.resume`,
    /// the run there: checks the configuration and the dataset, builds the loaders and the
    /// [`Parts`], writes `run.json` and takes the run's lock; a resume first repairs what a
    /// kill during a save left, then restores the last checkpoint. Nothing is trained yet; a
    /// fresh run's folder appears only after every check.
    ///
    /// # Errors
    /// See [`train`].
    pub fn open_or_resume(
        config: &TrainConfig,
        run_dir: &Path,
        opts: &TrainOptions,
        progress: &mut dyn Progress,
    ) -> Result<Trainer> {
        config.validate()?;
        let run_file = run_dir.join(RUN_FILE);
        let resuming = opts.resume;
        if resuming {
            check_resumable(run_dir)?;
        }
        if !resuming && !is_empty_dir(run_dir)? {
            return Err(Error::config(
                run_dir,
                "run folder already exists and is not empty; pass --resume to continue that \
                 run, or choose a new folder (a run is never overwritten)",
            ));
        }
        // A fresh run takes the lock once its folder exists.
        let lock = if resuming { Some(lock_run(run_dir)?) } else { None };
        let previous = if resuming { Some(RunInfo::read(run_dir)?) } else { None };
        // The canonical path, so that the run resumes from any working directory.
        let data_path = std::fs::canonicalize(&config.data).map_err(|e| {
            let hint = if resuming {
                "; if the dataset moved, resume with its new location (--data)"
            } else {
                ""
            };
            Error::dataset(&config.data, format!("cannot open the dataset: {e}{hint}"))
        })?;
        let config = TrainConfig { data: data_path, ..config.clone() };
        // A stereo run's rig, from the dataset's stereo.json (checked against run.json's).
        let config = super::stereo::with_rig(&config)?;
        if let Some(prev) = &previous {
            let diff = differing_fields(&config, &prev.config);
            if !diff.is_empty() {
                return Err(Error::config(
                    &run_file,
                    format!(
                        "the resumed run was started with another configuration ({}); only \
                         the number of epochs may change",
                        diff.join("; ")
                    ),
                ));
            }
        }

        let data = RunData::new(&config, &opts.device, progress)?;
        if let Some(prev) = &previous {
            check_same_split(prev, &data, &config, run_dir)?;
        }
        data.check_usable(&config)?;
        let last_dir = run_dir.join(LAST_DIR);
        if resuming {
            // Whatever a kill during a save left: the complete checkpoint back in place, the
            // rest removed.
            checkpoint::recover(&run_dir.join(BEST_DIR))?;
            checkpoint::recover(&last_dir)?;
            crate::fsutil::remove_stale_temporaries(run_dir)?;
        }
        let has_checkpoint = resuming && last_dir.is_dir();
        if has_checkpoint {
            let done = checkpoint::read_state(&last_dir)?.epoch;
            if done > config.epochs {
                return Err(Error::config(
                    &run_file,
                    format!(
                        "the run has already trained {done} epochs; {} epochs would train none \
                         (ask for more than {done} to continue)",
                        config.epochs
                    ),
                ));
            }
        }

        // A checkpoint replaces every value, so only a fresh run reads pretrained weights.
        let previous_pretrained = previous.as_ref().and_then(|p| p.pretrained_file.clone());
        let mut parts = Parts::for_config(
            &config,
            &opts.device,
            !has_checkpoint,
            previous_pretrained,
            Some(&last_dir),
            progress,
        )?;
        let info = RunInfo {
            format: RUN_FORMAT.into(),
            version: 1,
            depthkit: env!("CARGO_PKG_VERSION").into(),
            config: config.clone(),
            train_samples: data.train.samples().len(),
            val_samples: data.val.samples().len(),
            pretrained_file: parts.pretrained_file.clone(),
            split_hash: Some(data.split_hash.clone()),
        };
        std::fs::create_dir_all(run_dir).map_err(|e| Error::io(run_dir, e))?;
        if previous.as_ref() != Some(&info) {
            info.write(run_dir)?;
        }
        let lock = match lock {
            Some(lock) => lock,
            None => lock_run(run_dir)?,
        };

        let (mut first_epoch, mut progressed) = (0, Progressed::default());
        if has_checkpoint {
            let state = checkpoint::load(&last_dir, &parts.varmap, parts.optimizer.as_mut())?;
            progressed = serde_json::from_value(state.extra.clone()).map_err(|e| {
                Error::checkpoint(
                    last_dir.join(checkpoint::STATE_FILE),
                    format!("bad progress: {e}"),
                )
            })?;
            progress.message(&format!(
                "resuming after epoch {} (+{} batches), step {}",
                state.epoch, progressed.batches_done, state.step
            ));
            first_epoch = state.epoch;
            // A kill after the checkpoint but before these were rewritten left them behind it.
            if !progressed.history.is_empty() {
                metrics::write_csv(&run_dir.join(METRICS_FILE), &progressed.history)?;
                metrics::write_plot(&run_dir.join(PLOT_FILE), &progressed.history)?;
            }
        }
        let schedule = effective_schedule(&config, data.train.batches_per_epoch());
        Ok(Trainer {
            config,
            run_dir: run_dir.to_path_buf(),
            stop: opts.stop.clone(),
            data,
            parts,
            schedule,
            info,
            first_epoch,
            progressed,
            _lock: lock,
        })
    }

    /// Trains the remaining epochs: each a training pass, a validation pass and the
    /// checkpoints, until the last epoch or the stop flag.
    ///
    /// # Errors
    /// See [`train`].
    pub fn run(mut self, progress: &mut dyn Progress) -> Result<TrainSummary> {
        let epochs = self.config.epochs;
        progress.start(self.first_epoch, epochs, self.data.train.batches_per_epoch());
        let untouched = self.first_epoch == 0
            && self.progressed.history.is_empty()
            && self.progressed.batches_done == 0;
        if self.config.finetune.is_some() && untouched {
            // The starting checkpoint's own score, the yardstick of the first epochs.
            let Pass::Done(v) = self.validate(0, &EpochTraining::default(), progress)? else {
                return Ok(self.summary(StopReason::Interrupted, 0));
            };
            progress.message(&format!(
                "before fine-tuning: val loss {:.4}  val MAE(log) {:.4}  AbsRel {:.4}  δ1 {:.3}",
                v.loss, v.mae_log, v.abs_rel, v.delta1
            ));
        }
        for epoch in self.first_epoch..epochs {
            let start = Instant::now();
            let Pass::Done(trained) = self.run_epoch(epoch, start, progress)? else {
                return Ok(self.summary(StopReason::Interrupted, epoch));
            };
            let Pass::Done(val) = self.validate(epoch, &trained, progress)? else {
                return Ok(self.summary(StopReason::Interrupted, epoch));
            };
            let record = EpochRecord {
                epoch: epoch + 1,
                train_loss: trained.mean_loss(),
                val_loss: val.loss,
                val_mae_log: val.mae_log,
                val_abs_rel: val.abs_rel,
                val_delta1: val.delta1,
                lr: self.parts.optimizer.learning_rate(),
                seconds: start.elapsed().as_secs_f64(),
                images_per_s: trained.trained_images as f64 / trained.seconds.max(1e-9),
            };
            let best = self.end_epoch(record)?;
            progress.epoch_end(&record, best);
            if self.stop_requested() && epoch + 1 < epochs {
                return Ok(self.summary(StopReason::Interrupted, epoch + 1));
            }
        }
        Ok(self.summary(StopReason::Finished, epochs.max(self.first_epoch)))
    }

    /// The training pass of `epoch` (started at `start`): the batches a resumed epoch already
    /// did are replayed without training, then one optimiser step per batch.
    fn run_epoch(
        &mut self,
        epoch: u64,
        start: Instant,
        progress: &mut dyn Progress,
    ) -> Result<Pass<EpochTraining>> {
        let steps = self.data.train.batches_per_epoch();
        progress.epoch_start(epoch, self.config.epochs, steps);
        let skip = std::mem::take(&mut self.progressed.batches_done);
        let mut done = EpochTraining {
            loss_sum: std::mem::take(&mut self.progressed.loss_sum),
            samples: std::mem::take(&mut self.progressed.samples_done),
            ..EpochTraining::default()
        };
        let mut it = self.data.train.epoch(epoch);
        while let Some(batch) = it.next() {
            let batch = batch?;
            done.batches += 1;
            if done.batches <= skip {
                continue;
            }
            let parts = &mut self.parts;
            let lr = self.schedule.lr(self.config.adam.lr, parts.optimizer.iterations());
            parts.optimizer.set_learning_rate(lr);
            let out = parts.model.forward_output(&batch.images, true)?;
            let loss = parts.objective.batch_loss(&out, &batch)?;
            drop(out);
            let value = scalar(&loss)?;
            if !value.is_finite() {
                let optimizer_step = parts.optimizer.iterations() + 1;
                return Err(Error::Diverged {
                    epoch: epoch + 1,
                    step: Some(done.batches),
                    loss: value,
                    message: format!(
                        "training diverged: the loss is {value} at epoch {}, step {} \
                         (optimiser step {}); stopped before updating the weights, {}. Try a \
                         lower learning rate (--lr), or check the data.",
                        epoch + 1,
                        done.batches,
                        optimizer_step,
                        kept(&self.run_dir)
                    ),
                });
            }
            parts.optimizer.step(&parts.model.backward(&loss)?)?;
            let n = batch.stems.len();
            done.loss_sum += value * n as f64;
            done.samples += n;
            done.trained_images += n;
            let secs = start.elapsed().as_secs_f64().max(1e-9);
            progress.step(&StepInfo {
                epoch,
                epochs: self.config.epochs,
                step: done.batches,
                steps,
                loss: value,
                mean_loss: done.mean_loss(),
                images_per_s: done.trained_images as f64 / secs,
            });
            if self.stop_requested() {
                drop(it);
                self.save_interrupted(epoch, &done)?;
                return Ok(Pass::Interrupted);
            }
        }
        let skipped = it.skipped().to_vec();
        drop(it);
        self.report_skipped(PassKind::Training, epoch, &skipped, done.samples > 0, progress)?;
        done.seconds = start.elapsed().as_secs_f64();
        Ok(Pass::Done(done))
    }

    /// The validation pass after `epoch`'s training pass, BatchNorm in evaluation mode.
    fn validate(
        &mut self,
        epoch: u64,
        trained: &EpochTraining,
        progress: &mut dyn Progress,
    ) -> Result<Pass<ValidationMetrics>> {
        progress.validation_start(self.data.val.batches_per_epoch());
        let mut acc = ValidationAccumulator::with_scoring(self.parts.scoring);
        let mut it = self.data.val.epoch(0);
        let mut batches = 0usize;
        for batch in it.by_ref() {
            let batch = batch?;
            let out = self.parts.model.forward_output(&batch.images, false)?;
            let loss = scalar(&self.parts.objective.batch_loss(&out, &batch)?)?;
            acc.add_batch(loss, &rows(&out.pred)?, &rows(&batch.targets)?, &rows(&batch.masks)?)?;
            batches += 1;
            if self.stop_requested() {
                // Saved as "every batch of the epoch trained": a resume validates again.
                drop(it);
                self.save_interrupted(epoch, trained)?;
                return Ok(Pass::Interrupted);
            }
        }
        let skipped = it.skipped().to_vec();
        drop(it);
        self.report_skipped(PassKind::Validation, epoch, &skipped, batches > 0, progress)?;
        let v = acc.finish();
        if !v.loss.is_finite() {
            return Err(Error::Diverged {
                epoch: epoch + 1,
                step: None,
                loss: v.loss,
                message: format!(
                    "training diverged: the validation loss is {} after epoch {}; {}. Try a \
                     lower learning rate (--lr).",
                    v.loss,
                    epoch + 1,
                    kept(&self.run_dir)
                ),
            });
        }
        Ok(Pass::Done(v))
    }

    /// Records a finished epoch: the history and best epoch, the `best` checkpoint when it
    /// improved, `last`, `metrics.csv` and `loss.png`. Returns whether it is the best so far.
    fn end_epoch(&mut self, record: EpochRecord) -> Result<bool> {
        let prog = &mut self.progressed;
        let improved = prog.best.is_none_or(|b| record.val_loss < b.val_loss);
        prog.history.push(record);
        if improved {
            prog.best = Some(record);
        }
        let done =
            Progressed { history: prog.history.clone(), best: prog.best, ..Default::default() };
        // `best` first: a kill between the two saves resumes from the previous `last`, redoes
        // this epoch exactly and saves both again; the other order could leave a `best` older
        // than the best epoch `last` records.
        if improved {
            self.checkpoint(&self.run_dir.join(BEST_DIR), record.epoch, &done, Some(&record))?;
        }
        self.checkpoint(&self.run_dir.join(LAST_DIR), record.epoch, &done, Some(&record))?;
        metrics::write_csv(&self.run_dir.join(METRICS_FILE), &done.history)?;
        metrics::write_plot(&self.run_dir.join(PLOT_FILE), &done.history)?;
        Ok(improved)
    }

    /// Saves `last` in the middle of `epoch`, after the batches of `done`.
    fn save_interrupted(&self, epoch: u64, done: &EpochTraining) -> Result<()> {
        let prog = &self.progressed;
        let partial = Progressed {
            history: prog.history.clone(),
            best: prog.best,
            batches_done: done.batches,
            loss_sum: done.loss_sum,
            samples_done: done.samples,
        };
        self.checkpoint(&self.run_dir.join(LAST_DIR), epoch, &partial, prog.history.last())
    }

    /// Writes a checkpoint of the parts and `prog` as `dir`, after `epoch` complete epochs;
    /// `last` gives its metrics.
    fn checkpoint(
        &self,
        dir: &Path,
        epoch: u64,
        prog: &Progressed,
        last: Option<&EpochRecord>,
    ) -> Result<()> {
        let mut metrics = std::collections::BTreeMap::new();
        if let Some(r) = last {
            metrics.insert("train_loss".into(), r.train_loss);
            metrics.insert("val_loss".into(), r.val_loss);
            metrics.insert("val_mae_log".into(), r.val_mae_log);
            metrics.insert("val_abs_rel".into(), r.val_abs_rel);
            metrics.insert("val_delta1".into(), r.val_delta1);
        }
        let optimizer = self.parts.optimizer.as_ref();
        let state = CheckpointState {
            checkpoint_id: String::new(),
            epoch,
            step: optimizer.iterations(),
            lr: self.schedule.lr(self.config.adam.lr, optimizer.iterations()),
            metrics,
            extra: serde_json::to_value(prog)
                .map_err(|e| Error::checkpoint(dir, format!("cannot serialise progress: {e}")))?,
        };
        checkpoint::save_with(dir, &self.parts.varmap, optimizer, &state, &self.parts.extras)
    }

    /// Tells `progress` about every sample a pass skipped; a pass that used none is an error
    /// naming the first.
    fn report_skipped(
        &self,
        pass: PassKind,
        epoch: u64,
        skipped: &[SkippedSample],
        used_any: bool,
        progress: &mut dyn Progress,
    ) -> Result<()> {
        let (what, part, when, loader) = match pass {
            PassKind::Training => ("sample", "training", "in", &self.data.train),
            PassKind::Validation => ("validation sample", "validation", "after", &self.data.val),
        };
        for s in skipped {
            progress.message(&format!("skipped {what} {}: {}", s.stem, s.message));
        }
        if used_any {
            return Ok(());
        }
        let first = skipped.first().map(|s| format!("; the first: {}: {}", s.stem, s.message));
        Err(Error::NoUsableSamples {
            path: self.config.data.clone(),
            part: part.into(),
            usable: 0,
            total: loader.samples().len(),
            message: format!(
                "no usable {part} samples {when} epoch {}: every sample was skipped{}",
                epoch + 1,
                first.unwrap_or_default()
            ),
        })
    }

    fn stop_requested(&self) -> bool {
        self.stop.as_ref().is_some_and(|s| s.load(Ordering::SeqCst))
    }

    /// The run so far, after `epochs_done` complete epochs.
    pub fn summary(&self, stop: StopReason, epochs_done: u64) -> TrainSummary {
        TrainSummary {
            run_dir: self.run_dir.clone(),
            stop,
            epochs_done,
            steps: self.parts.optimizer.iterations(),
            history: self.progressed.history.clone(),
            best: self.progressed.best,
            train_samples: self.info.train_samples,
            val_samples: self.info.val_samples,
        }
    }
}

/// What a run in `run_dir` that stops with an error leaves.
fn kept(run_dir: &Path) -> String {
    let last_dir = run_dir.join(LAST_DIR);
    if last_dir.is_dir() {
        format!("the last good checkpoint is kept in {}", last_dir.display())
    } else {
        "no checkpoint had been written yet".to_string()
    }
}

/// Refuses a resume whose dataset no longer gives the split `previous` recorded.
fn check_same_split(
    previous: &RunInfo,
    data: &RunData,
    config: &TrainConfig,
    run_dir: &Path,
) -> Result<()> {
    let Some(recorded) = previous.split_hash.as_deref() else { return Ok(()) };
    if recorded == data.split_hash {
        return Ok(());
    }
    let prev = (previous.train_samples, previous.val_samples);
    let now = (data.train.samples().len(), data.val.samples().len());
    Err(Error::SplitMismatch {
        path: config.data.clone(),
        run_dir: run_dir.to_path_buf(),
        now,
        recorded: prev,
        message: format!(
            "the dataset no longer gives the split of the run in {} ({} train / {} val samples \
             now, {} / {} recorded, or the same counts of other samples): samples were added, \
             removed or renamed; resume with the run's dataset",
            run_dir.display(),
            now.0,
            now.1,
            prev.0,
            prev.1
        ),
    })
}

/// Holds [`LOCK_FILE`] of `run_dir` (released when the file is dropped).
fn lock_run(run_dir: &Path) -> Result<std::fs::File> {
    let path = run_dir.join(LOCK_FILE);
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(|e| Error::io(&path, e))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => Err(Error::config(
            run_dir,
            "another depthkit process is training this run; wait until it stops",
        )),
        // A file system without locks: train unguarded, as before locks existed.
        Err(std::fs::TryLockError::Error(_)) => Ok(file),
    }
}

/// The schedule with a cosine `decay_steps` or a polynomial `total_steps` of 0 resolved to
/// the whole run (`epochs × steps_per_epoch`).
fn effective_schedule(config: &TrainConfig, steps_per_epoch: usize) -> LrSchedule {
    match config.schedule {
        LrSchedule::Cosine { decay_steps: 0, alpha } => LrSchedule::Cosine {
            decay_steps: config.epochs.saturating_mul(steps_per_epoch as u64).max(1),
            alpha,
        },
        LrSchedule::Poly { total_steps: 0, power } => LrSchedule::Poly {
            total_steps: config.epochs.saturating_mul(steps_per_epoch as u64).max(1),
            power,
        },
        other => other,
    }
}

/// Per-sample rows of a `[b, 1, h, w]` tensor.
fn rows(t: &Tensor) -> Result<Vec<Vec<f32>>> {
    let b = t.dim(0)?;
    Ok(t.to_dtype(DType::F32)?.reshape((b, ()))?.to_vec2::<f32>()?)
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(f64::from(t.to_dtype(DType::F32)?.to_scalar::<f32>()?))
}
