//! The training loader: parallel decode and preprocessing, a bounded prefetch window, per-epoch
//! reshuffle, seeded horizontal flips and colour augmentation, and a policy for bad samples.
//!
//! [`Loader::epoch`] starts worker threads that claim sample positions of the epoch's order one
//! at a time, load and preprocess them ([`load_sample`]) and hand them to the consumer, which
//! reassembles them **in order** into [`Batch`]es. A worker may only start on position `i` while
//! `i < consumed + prefetch_batches · batch_size`, so the samples held in memory are bounded by
//! that window and the number of workers, never by the size of the dataset (DIODE train is
//! 81 GB; the tutorial loads everything into RAM).
//!
//! **Determinism:** the epoch's order, its flips and its colour transforms come from ChaCha8
//! streams seeded by `(seed, epoch)`, one stream each; batches are assembled in order. The same seed gives the same batches with
//! any number of workers. With [`BadSamplePolicy::Skip`] a bad sample is left out (the next
//! good sample takes its place) and recorded in [`Epoch::skipped`]; with
//! [`BadSamplePolicy::Fail`] the iterator yields the error and stops.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;

use candle::{Device, Tensor};

use crate::{Error, Result};

use super::augment::{ColorAugment, ColorParams};
use super::crop::{crop_sample, CropOffset};
use super::diode::Sample;
use super::rng;
use super::target::{load_image, load_sample, Example, PreprocessConfig};

const ORDER_STREAM: u64 = 0x004F_5244_4552; // "ORDER"
const FLIP_STREAM: u64 = 0x464C_4950; // "FLIP"
const COLOR_STREAM: u64 = 0x0043_4F4C_4F52; // "COLOR"
const CROP_STREAM: u64 = 0x4352_4F50; // "CROP"

/// What to do with a sample that cannot be loaded (corrupt file, wrong shape, NaN depth, ...).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BadSamplePolicy {
    /// Leave it out, record it in [`Epoch::skipped`] and go on (the default).
    #[default]
    Skip,
    /// Yield the error and end the epoch.
    Fail,
}

/// Loader options.
#[derive(Debug, Clone, PartialEq)]
pub struct LoaderConfig {
    /// Samples per batch (default 32, the tutorial's).
    pub batch_size: usize,
    /// Training size.
    pub preprocess: PreprocessConfig,
    /// Reshuffle the samples every epoch (default true).
    pub shuffle: bool,
    /// Seed of the shuffles and flips (default 42).
    pub seed: u64,
    /// Random horizontal flip with probability 1/2 (training augmentation; default false).
    pub flip: bool,
    /// Colour augmentation of the images (training augmentation; default off, see
    /// [`augment`](super::augment)).
    pub color: ColorAugment,
    /// Worker threads; 0 means one per available core (default 0).
    pub workers: usize,
    /// How many batches may be prepared ahead of the consumer (default 2).
    pub prefetch_batches: usize,
    /// Bad-sample policy (default [`BadSamplePolicy::Skip`]).
    pub policy: BadSamplePolicy,
    /// Drop a last batch smaller than `batch_size` (default false).
    pub drop_last: bool,
    /// What a sample becomes (default: the tutorial's log-depth target).
    pub target: TargetKind,
}

/// What the loader makes of a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TargetKind {
    /// The tutorial's: image and log-depth target resized to the training size
    /// ([`load_sample`]).
    #[default]
    LogDepth,
    /// Depth Anything fine-tuning's: depth in metres, the aspect-keeping resize and a square
    /// crop of the training height ([`crop`](super::crop)), at a seeded random place per sample
    /// and epoch when `random`, else in the centre.
    MetricCrop {
        /// The side must be a multiple of this (14, the patch size).
        multiple: usize,
        /// Random crops (training) instead of the centre (validation).
        random: bool,
    },
    /// A rectified stereo pair for self-supervised training: the left image and the right
    /// view ([`Loader::with_right_views`]), both resized to the training size like the
    /// tutorial's image. With `depth` the left view's log-depth target and mask are loaded too
    /// (validation scoring); without, no depth file is opened and target and mask are 0.
    /// Flips mirror and swap the two views ([`Example::flip_stereo`]); colour augmentation
    /// applies the same transform to both.
    Stereo {
        /// Load the left view's depth target (validation), or not (training).
        depth: bool,
    },
}

impl Default for LoaderConfig {
    fn default() -> Self {
        Self {
            batch_size: 32,
            preprocess: PreprocessConfig::default(),
            shuffle: true,
            seed: super::DEFAULT_SEED,
            flip: false,
            color: ColorAugment::OFF,
            workers: 0,
            prefetch_batches: 2,
            policy: BadSamplePolicy::Skip,
            drop_last: false,
            target: TargetKind::LogDepth,
        }
    }
}

/// A sample left out under [`BadSamplePolicy::Skip`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SkippedSample {
    /// The sample's stem.
    pub stem: String,
    /// The error, naming the file and the problem.
    pub message: String,
}

/// A batch of training samples.
///
/// # Shapes
/// `images` is `[B, 3, H, W]` in `[0, 1]`; `targets` `[B, 1, H, W]` (log-depth, 0 where invalid);
/// `masks` `[B, 1, H, W]` (0/1); `right` `[B, 3, H, W]` for stereo pairs. All float32, on the
/// loader's device.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Images, `[B, 3, H, W]`.
    pub images: Tensor,
    /// Log-depth targets, `[B, 1, H, W]`.
    pub targets: Tensor,
    /// Validity masks, `[B, 1, H, W]`.
    pub masks: Tensor,
    /// The stems, in batch order.
    pub stems: Vec<String>,
    /// Each sample's `m = min(300, P99(depth))` in metres.
    pub max_depths: Vec<f32>,
    /// The right views of stereo pairs ([`TargetKind::Stereo`]), `[B, 3, H, W]`.
    pub right: Option<Tensor>,
}

/// A reusable loader over a list of samples.
#[derive(Debug, Clone)]
pub struct Loader {
    samples: Arc<Vec<Sample>>,
    /// Each sample's right view, for [`TargetKind::Stereo`].
    right: Option<Arc<Vec<PathBuf>>>,
    cfg: LoaderConfig,
    device: Device,
}

impl Loader {
    /// A loader over `samples`, producing tensors on `device`.
    pub fn new(samples: Vec<Sample>, cfg: LoaderConfig, device: &Device) -> Result<Loader> {
        if cfg.batch_size == 0 {
            return Err(Error::bad_input("batch size must be at least 1"));
        }
        if samples.is_empty() {
            return Err(Error::bad_input("the loader needs at least one sample"));
        }
        cfg.preprocess.validate()?;
        cfg.color.validate()?;
        if matches!(cfg.target, TargetKind::Stereo { .. }) {
            return Err(Error::bad_input(
                "a stereo loader needs the right views: use Loader::with_right_views",
            ));
        }
        Ok(Loader { samples: Arc::new(samples), right: None, cfg, device: device.clone() })
    }

    /// A loader of stereo pairs ([`TargetKind::Stereo`]): `right[i]` is the right view of
    /// `samples[i]`.
    ///
    /// # Errors
    /// As [`Loader::new`]; lists of different lengths; a target other than a stereo one.
    pub fn with_right_views(
        samples: Vec<Sample>,
        right: Vec<PathBuf>,
        cfg: LoaderConfig,
        device: &Device,
    ) -> Result<Loader> {
        if !matches!(cfg.target, TargetKind::Stereo { .. }) {
            return Err(Error::bad_input("right views are only loaded for a stereo target"));
        }
        if right.len() != samples.len() {
            return Err(Error::bad_input(format!(
                "{} right views for {} samples",
                right.len(),
                samples.len()
            )));
        }
        let mono = LoaderConfig { target: TargetKind::LogDepth, ..cfg.clone() };
        let mut loader = Loader::new(samples, mono, device)?;
        loader.cfg = cfg;
        loader.right = Some(Arc::new(right));
        Ok(loader)
    }

    /// The right views of a stereo loader, in the order of [`Loader::samples`].
    pub fn right_views(&self) -> Option<&[PathBuf]> {
        self.right.as_deref().map(Vec::as_slice)
    }

    /// The samples, in their original order.
    pub fn samples(&self) -> &[Sample] {
        &self.samples
    }

    /// The configuration.
    pub fn config(&self) -> &LoaderConfig {
        &self.cfg
    }

    /// Batches per epoch when no sample is skipped.
    pub fn batches_per_epoch(&self) -> usize {
        let (n, b) = (self.samples.len(), self.cfg.batch_size);
        if self.cfg.drop_last {
            n / b
        } else {
            n.div_ceil(b)
        }
    }

    /// The sample order of `epoch` (indices into [`Loader::samples`]).
    pub fn epoch_order(&self, epoch: u64) -> Vec<usize> {
        let mut order: Vec<usize> = (0..self.samples.len()).collect();
        if self.cfg.shuffle {
            rng::shuffle(
                &mut rng::seeded(rng::mix(&[self.cfg.seed, epoch, ORDER_STREAM])),
                &mut order,
            );
        }
        order
    }

    /// Starts epoch `epoch`: an iterator of batches, prepared by worker threads.
    pub fn epoch(&self, epoch: u64) -> Epoch {
        let order = Arc::new(self.epoch_order(epoch));
        let n = order.len();
        let flips: Arc<Vec<bool>> = Arc::new(if self.cfg.flip {
            let mut r = rng::seeded(rng::mix(&[self.cfg.seed, epoch, FLIP_STREAM]));
            (0..n).map(|_| rng::unit(&mut r) < 0.5).collect()
        } else {
            vec![false; n]
        });
        let colors: Arc<Vec<ColorParams>> = Arc::new(if self.cfg.color.is_active() {
            let mut r = rng::seeded(rng::mix(&[self.cfg.seed, epoch, COLOR_STREAM]));
            (0..n).map(|_| self.cfg.color.draw(&mut r)).collect()
        } else {
            Vec::new()
        });
        let crops: Arc<Vec<CropOffset>> = Arc::new(match self.cfg.target {
            TargetKind::MetricCrop { random: true, .. } => {
                let mut r = rng::seeded(rng::mix(&[self.cfg.seed, epoch, CROP_STREAM]));
                (0..n)
                    .map(|_| {
                        let y = f64::from(rng::unit(&mut r));
                        CropOffset { y, x: f64::from(rng::unit(&mut r)) }
                    })
                    .collect()
            }
            _ => Vec::new(),
        });
        let workers = match self.cfg.workers {
            0 => std::thread::available_parallelism().map_or(1, |p| p.get()),
            w => w,
        }
        .min(n)
        .max(1);
        let window = self.cfg.prefetch_batches.max(1).saturating_mul(self.cfg.batch_size).max(1);
        let shared = Arc::new(Shared {
            next: AtomicUsize::new(0),
            consumed: Mutex::new(0),
            cv: Condvar::new(),
            stop: AtomicBool::new(false),
        });
        let (tx, rx) = channel();
        let mut handles = Vec::with_capacity(workers);
        for _ in 0..workers {
            let job = Job {
                samples: Arc::clone(&self.samples),
                order: Arc::clone(&order),
                flips: Arc::clone(&flips),
                colors: Arc::clone(&colors),
                crops: Arc::clone(&crops),
                right: self.right.clone(),
                target: self.cfg.target,
                shared: Arc::clone(&shared),
                tx: tx.clone(),
                preprocess: self.cfg.preprocess,
                window,
            };
            // A failed spawn only means fewer workers; with none at all `next` reports it.
            if let Ok(h) =
                std::thread::Builder::new().name("depthkit-loader".into()).spawn(move || job.run())
            {
                handles.push(h);
            }
        }
        drop(tx);
        Epoch {
            samples: Arc::clone(&self.samples),
            order,
            rx,
            pending: BTreeMap::new(),
            pos: 0,
            n,
            shared,
            handles,
            batch_size: self.cfg.batch_size,
            policy: self.cfg.policy,
            drop_last: self.cfg.drop_last,
            device: self.device.clone(),
            skipped: Vec::new(),
            done: false,
        }
    }
}

struct Shared {
    /// The next position of the epoch order that a worker may claim.
    next: AtomicUsize,
    /// Positions handed to the consumer so far.
    consumed: Mutex<usize>,
    cv: Condvar,
    stop: AtomicBool,
}

struct Job {
    samples: Arc<Vec<Sample>>,
    order: Arc<Vec<usize>>,
    flips: Arc<Vec<bool>>,
    /// One transform per position, or empty when colour augmentation is off.
    colors: Arc<Vec<ColorParams>>,
    /// One crop per position, or empty for centre crops.
    crops: Arc<Vec<CropOffset>>,
    right: Option<Arc<Vec<PathBuf>>>,
    target: TargetKind,
    shared: Arc<Shared>,
    tx: Sender<(usize, Result<Example>)>,
    preprocess: PreprocessConfig,
    window: usize,
}

impl Job {
    fn run(self) {
        let n = self.order.len();
        loop {
            if self.shared.stop.load(Ordering::Acquire) {
                return;
            }
            let i = self.shared.next.fetch_add(1, Ordering::AcqRel);
            if i >= n {
                return;
            }
            {
                let mut consumed = self.shared.consumed.lock().unwrap_or_else(|e| e.into_inner());
                while i >= *consumed + self.window && !self.shared.stop.load(Ordering::Acquire) {
                    consumed = self.shared.cv.wait(consumed).unwrap_or_else(|e| e.into_inner());
                }
            }
            if self.shared.stop.load(Ordering::Acquire) {
                return;
            }
            let k = self.order.get(i).copied().unwrap_or(usize::MAX);
            let result = match self.samples.get(k) {
                Some(sample) => {
                    let right = self.right.as_ref().and_then(|r| r.get(k));
                    let flip = self.flips.get(i).copied().unwrap_or(false);
                    let color = self.colors.get(i).copied();
                    let pre = self.preprocess;
                    let crop = self.crops.get(i).copied().unwrap_or(CropOffset::CENTRE);
                    let target = self.target;
                    let work = std::panic::AssertUnwindSafe(|| {
                        let mut ex = match target {
                            TargetKind::LogDepth => load_sample(sample, &pre)?,
                            TargetKind::MetricCrop { multiple, .. } => {
                                let raw = super::diode::load_raw(sample)?;
                                crop_sample(&raw, pre.height, multiple, crop)
                                    .map_err(|m| Error::dataset(&sample.image, m))?
                            }
                            TargetKind::Stereo { depth } => load_pair(sample, right, &pre, depth)?,
                        };
                        match (flip, target) {
                            (false, _) => {}
                            (true, TargetKind::Stereo { .. }) => ex.flip_stereo(),
                            (true, _) => ex.flip_horizontal(),
                        }
                        if let Some(c) = color {
                            c.apply(&mut ex.image);
                            c.apply(&mut ex.right);
                        }
                        Ok(ex)
                    });
                    std::panic::catch_unwind(work).unwrap_or_else(|_| {
                        Err(Error::dataset(&sample.image, "internal error while loading (panic)"))
                    })
                }
                None => Err(Error::bad_input(format!("loader: position {i} out of range"))),
            };
            if self.tx.send((i, result)).is_err() {
                return;
            }
        }
    }
}

/// A stereo pair's example: the left view (with its depth target when `depth`, else 0 and
/// invalid, no depth file opened) and the right view, of the same size.
fn load_pair(
    sample: &Sample,
    right: Option<&PathBuf>,
    pre: &PreprocessConfig,
    depth: bool,
) -> Result<Example> {
    let right_path = right.ok_or_else(|| {
        Error::dataset(&sample.image, "no right view for this sample (a stereo loader's bug)")
    })?;
    let (image, lw, lh) = load_image(&sample.image, pre)?;
    let (right, rw, rh) = load_image(right_path, pre)?;
    if (lw, lh) != (rw, rh) {
        return Err(Error::dataset(
            right_path,
            format!("the right view is {rw}×{rh}, the left view {lw}×{lh}"),
        ));
    }
    let mut ex = if depth {
        load_sample(sample, pre)?
    } else {
        let plane = pre.height * pre.width;
        Example {
            stem: sample.stem.clone(),
            height: pre.height,
            width: pre.width,
            image: Vec::new(),
            target: vec![0.0; plane],
            mask: vec![0.0; plane],
            max_depth: 0.0,
            right: Vec::new(),
        }
    };
    ex.image = image;
    ex.right = right;
    Ok(ex)
}

/// One epoch's batches; see [`Loader::epoch`]. Dropping it stops the workers.
pub struct Epoch {
    samples: Arc<Vec<Sample>>,
    order: Arc<Vec<usize>>,
    rx: Receiver<(usize, Result<Example>)>,
    pending: BTreeMap<usize, Result<Example>>,
    pos: usize,
    n: usize,
    shared: Arc<Shared>,
    handles: Vec<JoinHandle<()>>,
    batch_size: usize,
    policy: BadSamplePolicy,
    drop_last: bool,
    device: Device,
    skipped: Vec<SkippedSample>,
    done: bool,
}

impl Epoch {
    /// The samples skipped so far (bad samples under [`BadSamplePolicy::Skip`]).
    pub fn skipped(&self) -> &[SkippedSample] {
        &self.skipped
    }

    /// Number of samples consumed so far (delivered or skipped).
    pub fn position(&self) -> usize {
        self.pos
    }

    /// The result for the current position, waiting for the workers when needed.
    fn take_current(&mut self) -> Result<Example> {
        if let Some(r) = self.pending.remove(&self.pos) {
            return r;
        }
        loop {
            match self.rx.recv() {
                Ok((i, r)) if i == self.pos => return r,
                Ok((i, r)) => {
                    self.pending.insert(i, r);
                }
                Err(_) => {
                    return Err(Error::bad_input(
                        "data loader: the worker threads stopped before the epoch was complete",
                    ))
                }
            }
        }
    }

    fn advance(&mut self) {
        self.pos += 1;
        let mut consumed = self.shared.consumed.lock().unwrap_or_else(|e| e.into_inner());
        *consumed = self.pos;
        self.shared.cv.notify_all();
    }

    fn stop(&mut self) {
        self.done = true;
        self.shared.stop.store(true, Ordering::Release);
        let _guard = self.shared.consumed.lock().unwrap_or_else(|e| e.into_inner());
        self.shared.cv.notify_all();
    }
}

impl Iterator for Epoch {
    type Item = Result<Batch>;

    fn next(&mut self) -> Option<Result<Batch>> {
        if self.done {
            return None;
        }
        let mut examples = Vec::with_capacity(self.batch_size);
        while examples.len() < self.batch_size && self.pos < self.n {
            let r = self.take_current();
            self.advance();
            match r {
                Ok(ex) => examples.push(ex),
                Err(e) => match self.policy {
                    BadSamplePolicy::Skip => {
                        let stem = self
                            .order
                            .get(self.pos - 1)
                            .and_then(|&k| self.samples.get(k))
                            .map(|s| s.stem.clone())
                            .unwrap_or_default();
                        self.skipped.push(SkippedSample { stem, message: e.to_string() });
                    }
                    BadSamplePolicy::Fail => {
                        self.stop();
                        return Some(Err(e));
                    }
                },
            }
        }
        if examples.is_empty() || (self.drop_last && examples.len() < self.batch_size) {
            self.stop();
            return None;
        }
        if self.pos >= self.n {
            self.done = true;
        }
        let batch = make_batch(examples, &self.device);
        if batch.is_err() {
            self.stop();
        }
        Some(batch)
    }
}

impl Drop for Epoch {
    fn drop(&mut self) {
        self.stop();
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}

/// Stacks examples of one size into a [`Batch`].
///
/// # Shapes
/// Each example is `[3, H, W]` / `[H, W]` / `[H, W]`; the batch is `[B, 3, H, W]`,
/// `[B, 1, H, W]`, `[B, 1, H, W]`.
pub fn make_batch(examples: Vec<Example>, device: &Device) -> Result<Batch> {
    let b = examples.len();
    let (h, w) = match examples.first() {
        Some(e) => (e.height, e.width),
        None => return Err(Error::bad_input("cannot make an empty batch")),
    };
    let plane = h * w;
    let mut images = Vec::with_capacity(b * 3 * plane);
    let mut targets = Vec::with_capacity(b * plane);
    let mut masks = Vec::with_capacity(b * plane);
    let mut stems = Vec::with_capacity(b);
    let mut max_depths = Vec::with_capacity(b);
    let stereo = examples.iter().all(|e| !e.right.is_empty());
    let mut right = Vec::with_capacity(if stereo { b * 3 * plane } else { 0 });
    for e in examples {
        if e.height != h
            || e.width != w
            || e.image.len() != 3 * plane
            || e.target.len() != plane
            || e.mask.len() != plane
            || (stereo && e.right.len() != 3 * plane)
        {
            return Err(Error::bad_input(format!(
                "{}: example is {}x{}, the batch is {w}x{h}",
                e.stem, e.width, e.height
            )));
        }
        images.extend_from_slice(&e.image);
        targets.extend_from_slice(&e.target);
        masks.extend_from_slice(&e.mask);
        if stereo {
            right.extend_from_slice(&e.right);
        }
        stems.push(e.stem);
        max_depths.push(e.max_depth);
    }
    Ok(Batch {
        images: Tensor::from_vec(images, (b, 3, h, w), device)?,
        targets: Tensor::from_vec(targets, (b, 1, h, w), device)?,
        masks: Tensor::from_vec(masks, (b, 1, h, w), device)?,
        stems,
        max_depths,
        right: if stereo { Some(Tensor::from_vec(right, (b, 3, h, w), device)?) } else { None },
    })
}
