//! The data of a run ([`RunData`]): the dataset scanned, split and behind two loaders, and the
//! hash of the split that a resume checks.

use candle::Device;

use super::checkpoint;
use super::config::FineTuneConfig;
use super::config::TrainConfig;
use super::progress::Progress;
use super::stereo;
use crate::data::diode::{self, DiodeIndex, ScanOptions};
use crate::data::{BadSamplePolicy, ColorAugment, Loader, LoaderConfig, Sample, TargetKind};
use crate::{Error, Result};

/// Depth Anything's patch size: fine-tuning crops are multiples of it.
const PATCH: usize = 14;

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
            drop_last: config.finetune.is_none() && train.len() % config.batch_size == 1,
            target: match (&config.finetune, &config.stereo) {
                (Some(_), _) => TargetKind::MetricCrop { multiple: PATCH, random: true },
                // The training pairs without depth: no depth file is opened for the loss.
                (None, Some(_)) => TargetKind::Stereo { depth: false },
                (None, None) => TargetKind::LogDepth,
            },
        };
        let val_cfg = LoaderConfig {
            shuffle: false,
            flip: false,
            color: ColorAugment::OFF,
            drop_last: false,
            target: match base.target {
                TargetKind::MetricCrop { multiple, .. } => {
                    TargetKind::MetricCrop { multiple, random: false }
                }
                // Validation reads the left view's depth, for the reported metrics only.
                TargetKind::Stereo { .. } => TargetKind::Stereo { depth: true },
                other => other,
            },
            ..base.clone()
        };
        let split_hash = split_hash(&train, &val);
        if let Some(st) = &config.stereo {
            // Every pair found and of one size, before any work.
            let right_train = stereo::right_views(&config.data, &train)?;
            let right_val = stereo::right_views(&config.data, &val)?;
            stereo::check_pair_sizes(&train, &right_train, st)?;
            stereo::check_pair_sizes(&val, &right_val, st)?;
            return Ok(RunData {
                split_hash,
                train: Loader::with_right_views(train, right_train, base, device)?,
                val: Loader::with_right_views(val, right_val, val_cfg, device)?,
            });
        }
        Ok(RunData {
            split_hash,
            train: Loader::new(train, base, device)?,
            val: Loader::new(val, val_cfg, device)?,
        })
    }

    /// Loads samples until `train` holds two usable ones (BatchNorm) and `val` one, so that a
    /// dataset whose every sample would be skipped (e.g. all masks empty) is refused before the
    /// first step, not found out as a NaN validation loss.
    pub fn check_usable(&self, config: &TrainConfig) -> Result<()> {
        if let Some(ft) = &config.finetune {
            return self.check_fine_tuning(config, ft);
        }
        let pre = config.preprocess();
        for (loader, need, what) in
            [(&self.train, 2usize, "training"), (&self.val, 1usize, "validation")]
        {
            let (mut good, mut first_error) = (0usize, None);
            let stereo_train = config.stereo.is_some() && what == "training";
            for s in loader.samples() {
                // A stereo training sample is its image pair (checked already); no depth.
                let loaded = if stereo_train {
                    crate::data::target::load_image(&s.image, &pre).map(|_| ())
                } else {
                    crate::data::load_sample(s, &pre).map(|_| ())
                };
                match loaded {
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

impl RunData {
    /// [`check_usable`](Self::check_usable) for a Depth Anything fine-tuning: every image at
    /// least as large as the crop (read from the file headers), a sample of each part with a
    /// valid pixel in `[min_depth, max_depth]`, and no such sample whose depth goes beyond
    /// `max_depth` (its 99th percentile), which the metric head could never predict.
    fn check_fine_tuning(&self, config: &TrainConfig, ft: &FineTuneConfig) -> Result<()> {
        let size = config.img_size;
        for s in self.train.samples().iter().chain(self.val.samples()) {
            let (w, h) = image::image_dimensions(&s.image)
                .map_err(|e| Error::dataset(&s.image, format!("cannot read the image: {e}")))?;
            if (w as usize) < size || (h as usize) < size {
                return Err(Error::dataset(
                    &s.image,
                    format!(
                        "the image is {w}×{h}, smaller than the {size}×{size} training crop; \
                         use a smaller --img-size (a multiple of {PATCH}) or larger images"
                    ),
                ));
            }
        }
        for (loader, what) in [(&self.train, "training"), (&self.val, "validation")] {
            let mut first_error = None;
            let mut found = false;
            for s in loader.samples() {
                let raw = match crate::data::load_raw(s) {
                    Ok(r) => r,
                    Err(e) => {
                        first_error.get_or_insert(e.to_string());
                        continue;
                    }
                };
                let mut depths: Vec<f32> = raw
                    .depth
                    .iter()
                    .zip(&raw.mask)
                    .filter(|(d, &m)| m && d.is_finite() && **d > 0.0)
                    .map(|(&d, _)| d)
                    .collect();
                let in_range = depths
                    .iter()
                    .filter(|&&d| f64::from(d) >= ft.min_depth && f64::from(d) <= ft.max_depth)
                    .count();
                if in_range == 0 {
                    first_error.get_or_insert(format!(
                        "{}: no valid depth in [{}, {}] m",
                        s.stem, ft.min_depth, ft.max_depth
                    ));
                    continue;
                }
                let k = (depths.len() - 1) * 99 / 100;
                let (_, p99, _) = depths.select_nth_unstable_by(k, f32::total_cmp);
                if f64::from(*p99) > ft.max_depth {
                    return Err(Error::dataset(
                        &s.depth,
                        format!(
                            "the data's depth reaches {:.1} m (99th percentile of {}), beyond \
                             the max depth {} m: raise --max-depth to cover the data (the metric \
                             head predicts at most max-depth), or use data of that range",
                            p99, s.stem, ft.max_depth
                        ),
                    ));
                }
                found = true;
                break;
            }
            if !found {
                let n = loader.samples().len();
                let why = first_error.map(|e| format!("; the first: {e}")).unwrap_or_default();
                return Err(Error::NoUsableSamples {
                    path: config.data.clone(),
                    part: what.into(),
                    usable: 0,
                    total: n,
                    message: format!(
                        "no usable {what} samples: none of the {n} has a valid depth in [{}, {}] \
                         m{why}",
                        ft.min_depth, ft.max_depth
                    ),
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
