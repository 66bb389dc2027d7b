//! The training loop: a plain candle loop driven by a [`TrainConfig`] and writing a run folder.
//!
//! ```text
//! RUN_DIR/run.json      the resolved configuration (written before the first step)
//! RUN_DIR/last/         the latest checkpoint (end of every epoch, and on interruption)
//! RUN_DIR/best/         the checkpoint with the lowest validation loss
//! RUN_DIR/metrics.csv   one row per epoch (see train::metrics)
//! RUN_DIR/loss.png      the curves, redrawn every epoch
//! ```
//!
//! Each step: learning rate from the schedule, forward in training mode (BatchNorm batch
//! statistics, running statistics updated), loss, backward, Keras Adam. Each epoch ends with a
//! validation pass in evaluation mode, the metrics, and the checkpoints.
//!
//! **Resume is exact.** The sample order, flips and colour transforms of epoch `e` depend only
//! on `(seed, e)`; a checkpoint holds every variable (BatchNorm statistics included), Adam's
//! moments and step count, and, when it was written in the middle of an epoch (interruption),
//! how many batches of that epoch were done and the partial loss sums. Resuming replays the
//! order and continues with the next batch, so `n` epochs in one go and `k` + resume `n − k`
//! give identical weights.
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
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use super::checkpoint::{self, CheckpointState};
use super::config::TrainConfig;
use super::init::{trainable_var_builder, ParamSource};
use super::loss::depth_loss;
use super::metrics::{self, EpochRecord, ValidationAccumulator};
use super::optim::{Adam, LrSchedule};
use super::pretrained::load_pretrained;
use super::run_info::differing_fields;
use super::trainable_vars;
use crate::data::diode::{self, DiodeIndex, ScanOptions};
use crate::data::{BadSamplePolicy, Batch, ColorAugment, Loader, LoaderConfig, Sample};
use crate::models::unet::ResNetUNet;
use crate::run_dir::is_empty_dir;
use crate::{Error, Result};

// Kept at their old paths for the CLI.
pub use super::run_info::{check_resumable, run_config, RunInfo};
pub use crate::run_dir::{
    BEST_DIR, LAST_DIR, LOCK_FILE, METRICS_FILE, PLOT_FILE, RUN_FILE, RUN_FORMAT,
};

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

/// Receives progress from [`train`]; the CLI draws progress bars from it. Every method has an
/// empty default.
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

impl Progressed {
    /// This progress, `batches_done` batches into the current epoch (for a stop mid-epoch).
    fn mid_epoch(&self, batches_done: usize, loss_sum: f64, samples_done: usize) -> Progressed {
        Progressed {
            history: self.history.clone(),
            best: self.best,
            batches_done,
            loss_sum,
            samples_done,
        }
    }
}

/// The data of a run: the index, split and loaders.
pub struct RunData {
    /// [`split_hash`] of the two sample lists.
    pub split_hash: String,
    /// The training loader (shuffled, seeded).
    pub train: Loader,
    /// The validation loader (fixed order).
    pub val: Loader,
}

impl RunData {
    /// Scans `config.data`, splits it with `config.val_split` and `config.seed`, and builds the
    /// loaders. Dataset warnings go to `progress`.
    pub fn new(config: &TrainConfig, device: &Device, progress: &mut dyn Progress) -> Result<Self> {
        let opts = ScanOptions { seed: config.seed, ..ScanOptions::default() };
        let (index, warnings) = DiodeIndex::scan_with(&config.data, &opts)?;
        for w in &warnings {
            progress.message(&format!("warning: {w}"));
        }
        let (mut train, val) = diode::split(index.samples(), config.val_split, config.seed)?;
        if let Some(n) = config.max_train_samples {
            train.truncate(n);
        }
        if train.len() < 2 || val.is_empty() {
            return Err(Error::dataset(
                &config.data,
                format!(
                    "{} sample(s) give {} for training and {} for validation (split {}); \
                     training needs at least two (BatchNorm), validation one",
                    index.len(),
                    train.len(),
                    val.len(),
                    config.val_split
                ),
            ));
        }
        let base = LoaderConfig {
            batch_size: config.batch_size,
            preprocess: config.preprocess(),
            shuffle: true,
            seed: config.seed,
            flip: config.flip,
            color: config.color,
            workers: config.workers,
            prefetch_batches: 2,
            policy: BadSamplePolicy::Skip,
            // A last batch of one sample would put BatchNorm's training statistics on a single
            // image (and on 1×1 maps, nothing at all): skip it, as `validate` refuses batch 1.
            drop_last: train.len() % config.batch_size == 1,
        };
        let val_cfg = LoaderConfig {
            shuffle: false,
            flip: false,
            color: ColorAugment::OFF,
            drop_last: false,
            ..base.clone()
        };
        Ok(RunData {
            split_hash: split_hash(&train, &val),
            train: Loader::new(train, base, device)?,
            val: Loader::new(val, val_cfg, device)?,
        })
    }

    /// Loads samples until `train` holds two usable ones (BatchNorm) and `val` one, so that a
    /// dataset whose every sample would be skipped (e.g. all masks empty) is refused before the
    /// first step, not found out as a NaN validation loss.
    pub fn check_usable(&self, config: &TrainConfig) -> Result<()> {
        let pre = config.preprocess();
        for (loader, need, what) in
            [(&self.train, 2usize, "training"), (&self.val, 1usize, "validation")]
        {
            let (mut good, mut first_error) = (0usize, None);
            for s in loader.samples() {
                match crate::data::load_sample(s, &pre) {
                    Ok(_) => good += 1,
                    Err(e) => {
                        first_error.get_or_insert(e.to_string());
                    }
                }
                if good >= need {
                    break;
                }
            }
            if good < need {
                let n = loader.samples().len();
                let why = first_error.map(|e| format!("; the first: {e}")).unwrap_or_default();
                let head = if good == 0 {
                    format!("no usable {what} samples")
                } else {
                    format!("only {good} usable {what} sample, {need} needed")
                };
                return Err(Error::NoUsableSamples {
                    path: config.data.clone(),
                    part: what.into(),
                    usable: good,
                    total: n,
                    message: format!("{head}: {} of the {n} cannot be used{why}", n - good),
                });
            }
        }
        Ok(())
    }
}

/// A hash of the sorted train and validation sample lists (`split/domain/stem`, which do not
/// change when the dataset moves): what a resume checks that the dataset still gives.
pub fn split_hash(train: &[Sample], val: &[Sample]) -> String {
    let mut text = String::new();
    for (tag, list) in [("train", train), ("val", val)] {
        let mut names: Vec<String> =
            list.iter().map(|s| format!("{}/{}/{}", s.split, s.domain.as_str(), s.stem)).collect();
        names.sort();
        text.push_str(tag);
        text.push('\n');
        for n in names {
            text.push_str(&n);
            text.push('\n');
        }
    }
    format!("fnv1a64:{:016x}", checkpoint::fnv1a64(text.as_bytes()))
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

/// The schedule with a cosine `decay_steps` of 0 resolved to the whole run
/// (`epochs × steps_per_epoch`).
pub fn effective_schedule(config: &TrainConfig, steps_per_epoch: usize) -> LrSchedule {
    match config.schedule {
        LrSchedule::Cosine { decay_steps: 0, alpha } => LrSchedule::Cosine {
            decay_steps: config.epochs.saturating_mul(steps_per_epoch as u64).max(1),
            alpha,
        },
        other => other,
    }
}

fn stop_requested(opts: &TrainOptions) -> bool {
    opts.stop.as_ref().is_some_and(|s| s.load(Ordering::SeqCst))
}

/// Per-sample rows of a `[b, 1, h, w]` tensor.
fn rows(t: &Tensor) -> Result<Vec<Vec<f32>>> {
    let b = t.dim(0)?;
    Ok(t.to_dtype(DType::F32)?.reshape((b, ()))?.to_vec2::<f32>()?)
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(f64::from(t.to_dtype(DType::F32)?.to_scalar::<f32>()?))
}

/// Trains the model of `config` into `run_dir` (see the [module docs](self)).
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
    config.validate()?;
    let run_file = run_dir.join(RUN_FILE);
    let resuming = opts.resume;
    if resuming {
        check_resumable(run_dir)?;
    }
    if !resuming && !is_empty_dir(run_dir)? {
        return Err(Error::config(
            run_dir,
            "run folder already exists and is not empty; pass --resume to continue that run, \
             or choose a new folder (a run is never overwritten)",
        ));
    }
    // Held until the function returns; a fresh run takes it once its folder exists.
    let mut _lock = if resuming { Some(lock_run(run_dir)?) } else { None };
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
    let config = &TrainConfig { data: data_path, ..config.clone() };
    if let Some(prev) = &previous {
        let diff = differing_fields(config, &prev.config);
        if !diff.is_empty() {
            return Err(Error::config(
                &run_file,
                format!(
                    "the resumed run was started with another configuration ({}); only the \
                     number of epochs may change",
                    diff.join("; ")
                ),
            ));
        }
    }

    let data = RunData::new(config, &opts.device, progress)?;
    if let Some(recorded) = previous.as_ref().and_then(|p| p.split_hash.as_deref()) {
        if recorded != data.split_hash {
            let prev = previous.as_ref().map_or((0, 0), |p| (p.train_samples, p.val_samples));
            let now = (data.train.samples().len(), data.val.samples().len());
            return Err(Error::SplitMismatch {
                path: config.data.clone(),
                run_dir: run_dir.to_path_buf(),
                now,
                recorded: prev,
                message: format!(
                    "the dataset no longer gives the split of the run in {} ({} train / {} val \
                     samples now, {} / {} recorded, or the same counts of other samples): \
                     samples were added, removed or renamed; resume with the run's dataset",
                    run_dir.display(),
                    now.0,
                    now.1,
                    prev.0,
                    prev.1
                ),
            });
        }
    }
    data.check_usable(config)?;
    let last_dir = run_dir.join(LAST_DIR);
    let best_dir = run_dir.join(BEST_DIR);
    if resuming {
        // Whatever a kill during a save left: the complete checkpoint back in place, the rest
        // removed.
        checkpoint::recover(&best_dir)?;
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

    // The model: pretrained encoder (fresh runs only; a checkpoint replaces every value).
    let mut source = ParamSource { seed: config.seed, ..Default::default() };
    let mut pretrained_file = previous.as_ref().and_then(|p| p.pretrained_file.clone());
    if config.uses_pretrained() && !has_checkpoint {
        let (tensors, path) = load_pretrained(&config.pretrained)?;
        progress.message(&format!("encoder weights from {}", path.display()));
        source.tensors = tensors;
        source.require_prefix = Some("encoder.".into());
        pretrained_file = Some(path);
    }
    let varmap = VarMap::new();
    let (vb, report) = trainable_var_builder(&varmap, source.clone(), DType::F32, &opts.device);
    let model = ResNetUNet::new(config.model, vb)?;
    if !source.tensors.is_empty() {
        let report = report.lock().map_err(|_| Error::bad_input("init report lock poisoned"))?;
        let unused = report.unused(&source);
        if !unused.is_empty() {
            let shown: Vec<&str> = unused.iter().take(8).copied().collect();
            return Err(Error::checkpoint(
                pretrained_file.as_deref().unwrap_or(Path::new(&config.pretrained)),
                format!(
                    "{} tensor(s) are not used by a {} encoder: {} (another architecture?)",
                    unused.len(),
                    config.model.encoder.name(),
                    shown.join(", ")
                ),
            ));
        }
    }
    let mut adam = Adam::new(trainable_vars(&varmap)?, config.adam)?;

    let info = RunInfo {
        format: RUN_FORMAT.into(),
        version: 1,
        depthkit: env!("CARGO_PKG_VERSION").into(),
        config: config.clone(),
        train_samples: data.train.samples().len(),
        val_samples: data.val.samples().len(),
        pretrained_file,
        split_hash: Some(data.split_hash.clone()),
    };
    // A fresh run's folder appears only now, after every check and the slow set-up.
    std::fs::create_dir_all(run_dir).map_err(|e| Error::io(run_dir, e))?;
    if previous.as_ref() != Some(&info) {
        info.write(run_dir)?;
    }
    if _lock.is_none() {
        _lock = Some(lock_run(run_dir)?);
    }

    let mut state = CheckpointState {
        checkpoint_id: String::new(),
        epoch: 0,
        step: 0,
        lr: config.adam.lr,
        metrics: Default::default(),
        extra: serde_json::Value::Null,
    };
    let mut prog = Progressed::default();
    if has_checkpoint {
        state = checkpoint::load(&last_dir, &varmap, &mut adam)?;
        prog = serde_json::from_value(state.extra.clone()).map_err(|e| {
            Error::checkpoint(last_dir.join(checkpoint::STATE_FILE), format!("bad progress: {e}"))
        })?;
        progress.message(&format!(
            "resuming after epoch {} (+{} batches), step {}",
            state.epoch, prog.batches_done, state.step
        ));
        // A kill after the checkpoint but before these were rewritten left them behind it.
        if !prog.history.is_empty() {
            metrics::write_csv(&run_dir.join(METRICS_FILE), &prog.history)?;
            metrics::write_plot(&run_dir.join(PLOT_FILE), &prog.history)?;
        }
    }

    let steps_per_epoch = data.train.batches_per_epoch();
    let schedule = effective_schedule(config, steps_per_epoch);
    progress.start(state.epoch, config.epochs, steps_per_epoch);
    let save =
        |dir: &Path, adam: &Adam, epoch: u64, prog: &Progressed, last: Option<&EpochRecord>| {
            let mut metrics = std::collections::BTreeMap::new();
            if let Some(r) = last {
                metrics.insert("train_loss".into(), r.train_loss);
                metrics.insert("val_loss".into(), r.val_loss);
                metrics.insert("val_mae_log".into(), r.val_mae_log);
                metrics.insert("val_abs_rel".into(), r.val_abs_rel);
                metrics.insert("val_delta1".into(), r.val_delta1);
            }
            let st = CheckpointState {
                checkpoint_id: String::new(),
                epoch,
                step: adam.iterations(),
                lr: schedule.lr(config.adam.lr, adam.iterations()),
                metrics,
                extra: serde_json::to_value(prog).map_err(|e| {
                    Error::checkpoint(dir, format!("cannot serialise progress: {e}"))
                })?,
            };
            checkpoint::save(dir, &varmap, adam, &st)
        };
    let summary =
        |stop: StopReason, epochs_done: u64, adam: &Adam, prog: &Progressed| TrainSummary {
            run_dir: run_dir.to_path_buf(),
            stop,
            epochs_done,
            steps: adam.iterations(),
            history: prog.history.clone(),
            best: prog.best,
            train_samples: info.train_samples,
            val_samples: info.val_samples,
        };
    let kept = |last_dir: &Path| {
        if last_dir.is_dir() {
            format!("the last good checkpoint is kept in {}", last_dir.display())
        } else {
            "no checkpoint had been written yet".to_string()
        }
    };

    for epoch in state.epoch..config.epochs {
        let start = Instant::now();
        progress.epoch_start(epoch, config.epochs, steps_per_epoch);
        let skip = std::mem::take(&mut prog.batches_done);
        let mut loss_sum = std::mem::take(&mut prog.loss_sum);
        let mut samples = std::mem::take(&mut prog.samples_done);
        let mut trained_images = 0usize;
        let mut it = data.train.epoch(epoch);
        let mut i = 0usize;
        while let Some(batch) = it.next() {
            let batch: Batch = batch?;
            i += 1;
            if i <= skip {
                continue;
            }
            let lr = schedule.lr(config.adam.lr, adam.iterations());
            adam.set_learning_rate(lr);
            let pred = model.forward_t(&batch.images, true)?;
            let loss = depth_loss(&pred, &batch.targets, &batch.masks, config.loss)?;
            let value = scalar(&loss)?;
            if !value.is_finite() {
                return Err(Error::Diverged {
                    epoch: epoch + 1,
                    step: Some(i),
                    loss: value,
                    message: format!(
                        "training diverged: the loss is {value} at epoch {}, step {i} (optimiser \
                         step {}); stopped before updating the weights, {}. Try a lower \
                         learning rate (--lr), or check the data.",
                        epoch + 1,
                        adam.iterations() + 1,
                        kept(&last_dir)
                    ),
                });
            }
            adam.step(&loss.backward()?)?;
            let n = batch.stems.len();
            loss_sum += value * n as f64;
            samples += n;
            trained_images += n;
            let secs = start.elapsed().as_secs_f64().max(1e-9);
            progress.step(&StepInfo {
                epoch,
                epochs: config.epochs,
                step: i,
                steps: steps_per_epoch,
                loss: value,
                mean_loss: loss_sum / samples.max(1) as f64,
                images_per_s: trained_images as f64 / secs,
            });
            if stop_requested(opts) {
                let partial = prog.mid_epoch(i, loss_sum, samples);
                drop(it);
                save(&last_dir, &adam, epoch, &partial, prog.history.last())?;
                return Ok(summary(StopReason::Interrupted, epoch, &adam, &prog));
            }
        }
        for s in it.skipped() {
            progress.message(&format!("skipped sample {}: {}", s.stem, s.message));
        }
        let first_skip =
            it.skipped().first().map(|s| format!("; the first: {}: {}", s.stem, s.message));
        drop(it);
        if samples == 0 {
            return Err(Error::NoUsableSamples {
                path: config.data.clone(),
                part: "training".into(),
                usable: 0,
                total: data.train.samples().len(),
                message: format!(
                    "no usable training samples in epoch {}: every sample was skipped{}",
                    epoch + 1,
                    first_skip.unwrap_or_default()
                ),
            });
        }
        let train_secs = start.elapsed().as_secs_f64();

        // Validation, BatchNorm in evaluation mode.
        progress.validation_start(data.val.batches_per_epoch());
        let mut acc = ValidationAccumulator::new();
        let mut vit = data.val.epoch(0);
        let mut val_batches = 0usize;
        for batch in vit.by_ref() {
            let batch = batch?;
            let pred = model.forward_t(&batch.images, false)?;
            let loss = scalar(&depth_loss(&pred, &batch.targets, &batch.masks, config.loss)?)?;
            acc.add_batch(loss, &rows(&pred)?, &rows(&batch.targets)?, &rows(&batch.masks)?)?;
            val_batches += 1;
            if stop_requested(opts) {
                // Saved as "every batch of the epoch trained": a resume validates again.
                let partial = prog.mid_epoch(i, loss_sum, samples);
                drop(vit);
                save(&last_dir, &adam, epoch, &partial, prog.history.last())?;
                return Ok(summary(StopReason::Interrupted, epoch, &adam, &prog));
            }
        }
        for s in vit.skipped() {
            progress.message(&format!("skipped validation sample {}: {}", s.stem, s.message));
        }
        let first_skip =
            vit.skipped().first().map(|s| format!("; the first: {}: {}", s.stem, s.message));
        drop(vit);
        if val_batches == 0 {
            return Err(Error::NoUsableSamples {
                path: config.data.clone(),
                part: "validation".into(),
                usable: 0,
                total: data.val.samples().len(),
                message: format!(
                    "no usable validation samples after epoch {}: every sample was skipped{}",
                    epoch + 1,
                    first_skip.unwrap_or_default()
                ),
            });
        }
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
                    kept(&last_dir)
                ),
            });
        }
        let record = EpochRecord {
            epoch: epoch + 1,
            train_loss: loss_sum / samples.max(1) as f64,
            val_loss: v.loss,
            val_mae_log: v.mae_log,
            val_abs_rel: v.abs_rel,
            val_delta1: v.delta1,
            lr: adam.learning_rate(),
            seconds: start.elapsed().as_secs_f64(),
            images_per_s: trained_images as f64 / train_secs.max(1e-9),
        };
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
            save(&best_dir, &adam, epoch + 1, &done, Some(&record))?;
        }
        save(&last_dir, &adam, epoch + 1, &done, Some(&record))?;
        metrics::write_csv(&run_dir.join(METRICS_FILE), &prog.history)?;
        metrics::write_plot(&run_dir.join(PLOT_FILE), &prog.history)?;
        progress.epoch_end(&record, improved);
        if stop_requested(opts) && epoch + 1 < config.epochs {
            return Ok(summary(StopReason::Interrupted, epoch + 1, &adam, &prog));
        }
    }
    Ok(summary(StopReason::Finished, config.epochs.max(state.epoch), &adam, &prog))
}
