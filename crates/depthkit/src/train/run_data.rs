//! The data of a run ([`RunData`]): the dataset scanned, split and behind two loaders, and the
//! hash of the split that a resume checks.

use candle::Device;

use super::checkpoint;
use super::config::TrainConfig;
use super::progress::Progress;
use crate::data::diode::{self, DiodeIndex, ScanOptions};
use crate::data::{BadSamplePolicy, ColorAugment, Loader, LoaderConfig, Sample};
use crate::{Error, Result};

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
