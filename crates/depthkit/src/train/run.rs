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
//! checkpoint. An existing, non-empty `RUN_DIR` is refused unless resuming.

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
use super::trainable_vars;
use super::trained::load_pretrained;
use crate::data::diode::{self, DiodeIndex, ScanOptions};
use crate::data::{BadSamplePolicy, Batch, ColorAugment, Loader, LoaderConfig};
use crate::fsutil::write_atomic;
use crate::models::unet::ResNetUNet;
use crate::{Error, Result};

/// The configuration file of a run.
pub const RUN_FILE: &str = "run.json";
/// The latest checkpoint's folder.
pub const LAST_DIR: &str = "last";
/// The best checkpoint's folder.
pub const BEST_DIR: &str = "best";
/// The metrics file.
pub const METRICS_FILE: &str = "metrics.csv";
/// The curves.
pub const PLOT_FILE: &str = "loss.png";
/// The `format` value of `run.json`.
pub const RUN_FORMAT: &str = "depthkit-run";

/// `RUN_DIR/run.json`: what marks a folder as a depthkit run, and its configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    /// Always [`RUN_FORMAT`].
    pub format: String,
    /// Format version (1).
    pub version: u32,
    /// The depthkit version that started the run.
    pub depthkit: String,
    /// The resolved configuration.
    pub config: TrainConfig,
    /// Training samples after the split.
    pub train_samples: usize,
    /// Validation samples.
    pub val_samples: usize,
    /// The pretrained weights file used, if any.
    pub pretrained_file: Option<PathBuf>,
}

impl RunInfo {
    /// Reads `run_dir/run.json`.
    pub fn read(run_dir: &Path) -> Result<RunInfo> {
        let path = run_dir.join(RUN_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let info: RunInfo =
            serde_json::from_str(&text).map_err(|e| Error::config(&path, e.to_string()))?;
        if info.format != RUN_FORMAT {
            return Err(Error::config(
                &path,
                format!("not a depthkit run (format {:?})", info.format),
            ));
        }
        Ok(info)
    }

    fn write(&self, run_dir: &Path) -> Result<()> {
        let path = run_dir.join(RUN_FILE);
        write_atomic(&path, |w| {
            serde_json::to_writer_pretty(&mut *w, self)
                .map_err(|e| Error::config(&path, e.to_string()))?;
            w.write_all(b"\n").map_err(|e| Error::io(&path, e))
        })
    }
}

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

/// The data of a run: the index, split and loaders.
pub struct RunData {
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
            train: Loader::new(train, base, device)?,
            val: Loader::new(val, val_cfg, device)?,
        })
    }
}

fn is_empty_dir(dir: &Path) -> Result<bool> {
    match std::fs::read_dir(dir) {
        Ok(mut rd) => Ok(rd.next().is_none()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(true),
        Err(e) => Err(Error::io(dir, e)),
    }
}

/// The fields of `a` and `b` that differ (by their JSON names), `epochs` excluded.
fn differing_fields(a: &TrainConfig, b: &TrainConfig) -> Vec<String> {
    let (Ok(serde_json::Value::Object(a)), Ok(serde_json::Value::Object(b))) =
        (serde_json::to_value(a), serde_json::to_value(b))
    else {
        return vec!["(unserialisable configuration)".into()];
    };
    a.iter()
        .filter(|(k, v)| k.as_str() != "epochs" && b.get(k.as_str()) != Some(v))
        .map(|(k, v)| {
            format!(
                "{k}: run has {}, asked {v}",
                b.get(k.as_str()).unwrap_or(&serde_json::Value::Null)
            )
        })
        .collect()
}

/// The configuration of the run in `run_dir` (for `--resume`).
pub fn run_config(run_dir: &Path) -> Result<TrainConfig> {
    Ok(RunInfo::read(run_dir)?.config)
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
/// A bad configuration or dataset, an existing `run_dir` without `opts.resume`, a resumed run
/// whose configuration differs (other than `epochs`), unreadable pretrained weights, a
/// non-finite loss (the last good checkpoint is kept), or a failed write.
pub fn train(
    config: &TrainConfig,
    run_dir: &Path,
    opts: &TrainOptions,
    progress: &mut dyn Progress,
) -> Result<TrainSummary> {
    config.validate()?;
    let run_file = run_dir.join(RUN_FILE);
    let resuming = opts.resume && run_file.is_file();
    if opts.resume && !resuming && !is_empty_dir(run_dir)? {
        return Err(Error::config(
            run_dir,
            "cannot resume: the folder exists but has no run.json (not a depthkit run)",
        ));
    }
    if !opts.resume && !is_empty_dir(run_dir)? {
        return Err(Error::config(
            run_dir,
            "run folder already exists and is not empty; pass --resume to continue that run, \
             or choose a new folder (a run is never overwritten)",
        ));
    }
    let previous = if resuming { Some(RunInfo::read(run_dir)?) } else { None };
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
    std::fs::create_dir_all(run_dir).map_err(|e| Error::io(run_dir, e))?;

    let data = RunData::new(config, &opts.device, progress)?;
    let last_dir = run_dir.join(LAST_DIR);
    let has_checkpoint = resuming && last_dir.join(checkpoint::STATE_FILE).is_file();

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
    };
    if previous.as_ref() != Some(&info) {
        info.write(run_dir)?;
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
                let kept = if last_dir.join(checkpoint::STATE_FILE).is_file() {
                    format!("the last good checkpoint is kept in {}", last_dir.display())
                } else {
                    "no checkpoint had been written yet".to_string()
                };
                return Err(Error::bad_input(format!(
                    "training diverged: the loss is {value} at epoch {}, step {i} (optimiser step \
                     {}); stopped before updating the weights, {kept}. Try a lower learning rate \
                     (--lr), or check the data.",
                    epoch + 1,
                    adam.iterations() + 1
                )));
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
                let partial = Progressed {
                    history: prog.history.clone(),
                    best: prog.best,
                    batches_done: i,
                    loss_sum,
                    samples_done: samples,
                };
                drop(it);
                save(&last_dir, &adam, epoch, &partial, prog.history.last())?;
                return Ok(TrainSummary {
                    run_dir: run_dir.to_path_buf(),
                    stop: StopReason::Interrupted,
                    epochs_done: epoch,
                    steps: adam.iterations(),
                    history: prog.history,
                    best: prog.best,
                    train_samples: info.train_samples,
                    val_samples: info.val_samples,
                });
            }
        }
        for s in it.skipped() {
            progress.message(&format!("skipped sample {}: {}", s.stem, s.message));
        }
        drop(it);
        let train_secs = start.elapsed().as_secs_f64();

        // Validation, BatchNorm in evaluation mode.
        progress.validation_start(data.val.batches_per_epoch());
        let mut acc = ValidationAccumulator::new();
        let mut vit = data.val.epoch(0);
        for batch in vit.by_ref() {
            let batch = batch?;
            let pred = model.forward_t(&batch.images, false)?;
            let loss = scalar(&depth_loss(&pred, &batch.targets, &batch.masks, config.loss)?)?;
            acc.add_batch(loss, &rows(&pred)?, &rows(&batch.targets)?, &rows(&batch.masks)?)?;
        }
        drop(vit);
        let v = acc.finish();
        if !v.loss.is_finite() {
            return Err(Error::bad_input(format!(
                "training diverged: the validation loss is {} after epoch {}; the checkpoint of \
                 epoch {} is kept in {}. Try a lower learning rate (--lr).",
                v.loss,
                epoch + 1,
                epoch,
                last_dir.display()
            )));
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
        save(&last_dir, &adam, epoch + 1, &done, Some(&record))?;
        if improved {
            save(&run_dir.join(BEST_DIR), &adam, epoch + 1, &done, Some(&record))?;
        }
        metrics::write_csv(&run_dir.join(METRICS_FILE), &prog.history)?;
        metrics::write_plot(&run_dir.join(PLOT_FILE), &prog.history)?;
        progress.epoch_end(&record, improved);
        if stop_requested(opts) && epoch + 1 < config.epochs {
            return Ok(TrainSummary {
                run_dir: run_dir.to_path_buf(),
                stop: StopReason::Interrupted,
                epochs_done: epoch + 1,
                steps: adam.iterations(),
                history: prog.history,
                best: prog.best,
                train_samples: info.train_samples,
                val_samples: info.val_samples,
            });
        }
    }
    Ok(TrainSummary {
        run_dir: run_dir.to_path_buf(),
        stop: StopReason::Finished,
        epochs_done: config.epochs.max(state.epoch),
        steps: adam.iterations(),
        history: prog.history,
        best: prog.best,
        train_samples: info.train_samples,
        val_samples: info.val_samples,
    })
}
