//! [`TrainConfig`]: everything a training run depends on, serialised into `RUN_DIR/run.json`
//! before the first step, with the tutorial's numbers and two small presets.
//!
//! | preset     | encoder  | `width_scale` | size | batch | epochs | pretrained              |
//! |------------|----------|---------------|------|-------|--------|-------------------------|
//! | `tutorial` | ResNet50 | 1             | 256² | 32    | 60     | `timm/resnet50.tv_in1k` |
//! | `small`    | ResNet18 | 4             | 128² | 8     | 6      | none                    |
//! | `tiny`     | ResNet18 | 8             | 64²  | 4     | 16     | none                    |
//!
//! `small` and `tiny` start from random weights because no ImageNet weights can be downloaded
//! on an offline machine; pass `pretrained` to use them. They use random flips, colour
//! augmentation ([`ColorAugment::STANDARD`]: Monodepth2's colour jitter and a random RGB channel
//! permutation, which keep a small set's colour coincidences from becoming depth cues) and a
//! cosine learning-rate decay over the whole run (to 5% of the base rate), which steadies the
//! last epochs of such short runs; the tutorial preset keeps Keras's constant rate and has no
//! augmentation. Every field has a default (the tutorial preset), so a partial JSON file is a
//! valid configuration.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::loss::LossMode;
use super::optim::{AdamConfig, LrSchedule};
use crate::data::{ColorAugment, PreprocessConfig};
use crate::models::resnet::ResNetDepth;
use crate::models::unet::UNetConfig;
use crate::{Error, Result};

/// The ImageNet weights of the tutorial preset (torchvision's ResNet50 V1 weights on the hub).
pub const TUTORIAL_PRETRAINED: &str = "timm/resnet50.tv_in1k";

/// A named set of defaults.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// The tutorial's numbers: ResNet50 (ImageNet), full widths, 256², batch 32, 60 epochs.
    #[default]
    Tutorial,
    /// ResNet18 from scratch, widths / 4, 128², batch 8, 6 epochs.
    Small,
    /// ResNet18 from scratch, widths / 8, 64², batch 4, 16 epochs: the offline demo.
    Tiny,
}

impl Preset {
    /// The preset's name (`tutorial`, `small`, `tiny`).
    pub fn name(self) -> &'static str {
        match self {
            Preset::Tutorial => "tutorial",
            Preset::Small => "small",
            Preset::Tiny => "tiny",
        }
    }

    /// Parses a preset name.
    pub fn parse(name: &str) -> Result<Preset> {
        match name {
            "tutorial" => Ok(Preset::Tutorial),
            "small" => Ok(Preset::Small),
            "tiny" => Ok(Preset::Tiny),
            other => {
                Err(Error::bad_input(format!("unknown preset {other:?} (tutorial, small, tiny)")))
            }
        }
    }
}

/// Everything a training run depends on. `RUN_DIR/run.json` holds it, so that a run can be
/// resumed and its model rebuilt for prediction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// The preset the other fields started from (informational).
    pub preset: Preset,
    /// The dataset (a DIODE root, split or domain folder).
    pub data: PathBuf,
    /// Epochs to train (60).
    pub epochs: u64,
    /// Samples per step (32).
    pub batch_size: usize,
    /// Training height and width in pixels, a multiple of 32 (256).
    pub img_size: usize,
    /// Fraction of the samples held out for validation (0.2).
    pub val_split: f64,
    /// Seed of the sample order, the split, the shuffles, the flips and the initialisation (42).
    pub seed: u64,
    /// The network: encoder depth and decoder `width_scale`.
    pub model: UNetConfig,
    /// ImageNet weights for the encoder: a hub id (`timm/resnet50.tv_in1k`), a local
    /// `.safetensors`/`.pth` file or folder, or `none` for random initialisation.
    pub pretrained: String,
    /// Adam's hyper-parameters (Keras's defaults, lr 1e-3).
    pub adam: AdamConfig,
    /// Learning-rate schedule over steps (constant). A cosine schedule with `decay_steps: 0`
    /// decays over the whole run (`epochs × steps per epoch`, resolved when training starts).
    pub schedule: LrSchedule,
    /// Loss averaging: valid pixels only (default) or all pixels (the tutorial's).
    pub loss: LossMode,
    /// Random horizontal flips of training samples (false; the tutorial has none).
    pub flip: bool,
    /// Colour augmentation of training images (off; the tutorial has none): Monodepth2's colour
    /// jitter and a random RGB channel permutation, drawn per sample from `seed` (see
    /// [`crate::data::augment`]). A `run.json` written before this field existed reads as off,
    /// which is how such runs were trained.
    pub color: ColorAugment,
    /// Loader worker threads; 0 = one per core.
    pub workers: usize,
    /// Use at most this many training samples (after the split); `None` = all.
    pub max_train_samples: Option<usize>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig::preset(Preset::Tutorial)
    }
}

impl TrainConfig {
    /// The configuration of a preset (see the [module docs](self)).
    pub fn preset(preset: Preset) -> TrainConfig {
        let base = TrainConfig {
            preset,
            data: PathBuf::new(),
            epochs: 60,
            batch_size: 32,
            img_size: 256,
            val_split: 0.2,
            seed: crate::data::DEFAULT_SEED,
            model: UNetConfig { encoder: ResNetDepth::Resnet50, width_scale: 1 },
            pretrained: TUTORIAL_PRETRAINED.to_string(),
            adam: AdamConfig::default(),
            schedule: LrSchedule::Constant,
            loss: LossMode::ValidPixels,
            flip: false,
            color: ColorAugment::OFF,
            workers: 0,
            max_train_samples: None,
        };
        match preset {
            Preset::Tutorial => base,
            Preset::Small => TrainConfig {
                epochs: 6,
                batch_size: 8,
                schedule: LrSchedule::Cosine { decay_steps: 0, alpha: 0.05 },
                flip: true,
                color: ColorAugment::STANDARD,
                img_size: 128,
                model: UNetConfig { encoder: ResNetDepth::Resnet18, width_scale: 4 },
                pretrained: "none".into(),
                ..base
            },
            Preset::Tiny => TrainConfig {
                epochs: 16,
                batch_size: 4,
                schedule: LrSchedule::Cosine { decay_steps: 0, alpha: 0.05 },
                flip: true,
                color: ColorAugment::STANDARD,
                img_size: 64,
                model: UNetConfig { encoder: ResNetDepth::Resnet18, width_scale: 8 },
                pretrained: "none".into(),
                ..base
            },
        }
    }

    /// The loader's preprocessing size.
    pub fn preprocess(&self) -> PreprocessConfig {
        PreprocessConfig { height: self.img_size, width: self.img_size }
    }

    /// Whether the encoder starts from pretrained weights.
    pub fn uses_pretrained(&self) -> bool {
        !matches!(self.pretrained.trim().to_ascii_lowercase().as_str(), "" | "none")
    }

    /// Checks every field; the error names the field and the allowed values.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::bad_input(m));
        if self.epochs == 0 {
            return bad("epochs must be at least 1".into());
        }
        if self.batch_size < 2 {
            // BatchNorm in training mode needs more than one value per channel at layer4.
            return bad(format!("batch size must be at least 2, got {}", self.batch_size));
        }
        if self.img_size == 0 || !self.img_size.is_multiple_of(32) || self.img_size > 4096 {
            return bad(format!(
                "image size must be a positive multiple of 32 (the encoder's stride), at most \
                 4096, got {}",
                self.img_size
            ));
        }
        if !(self.val_split > 0.0 && self.val_split < 1.0) {
            return bad(format!(
                "validation split must be strictly between 0 and 1, got {}",
                self.val_split
            ));
        }
        self.model.decoder_widths()?;
        let a = &self.adam;
        let finite_pos = |v: f64| v.is_finite() && v > 0.0;
        if !finite_pos(a.lr) || !finite_pos(a.eps) {
            return bad(format!(
                "learning rate and epsilon must be positive, got {} and {}",
                a.lr, a.eps
            ));
        }
        if !(0.0..1.0).contains(&a.beta1) || !(0.0..1.0).contains(&a.beta2) {
            return bad(format!("Adam betas must lie in [0, 1), got {} and {}", a.beta1, a.beta2));
        }
        if !(a.weight_decay.is_finite() && a.weight_decay >= 0.0) {
            return bad(format!("weight decay must be >= 0, got {}", a.weight_decay));
        }
        self.color.validate()?;
        if self.max_train_samples == Some(0) {
            return bad("max_train_samples must be at least 1".into());
        }
        Ok(())
    }

    /// Reads a configuration from a JSON file (missing fields take the tutorial's defaults).
    pub fn from_json_file(path: &Path) -> Result<TrainConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        serde_json::from_str(&text).map_err(|e| Error::config(path, e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip() {
        for p in [Preset::Tutorial, Preset::Small, Preset::Tiny] {
            let c = TrainConfig::preset(p);
            c.validate().unwrap();
            let json = serde_json::to_string(&c).unwrap();
            assert_eq!(serde_json::from_str::<TrainConfig>(&json).unwrap(), c);
            assert_eq!(Preset::parse(p.name()).unwrap(), p);
        }
        let t = TrainConfig::default();
        assert_eq!((t.epochs, t.batch_size, t.img_size), (60, 32, 256));
        assert_eq!(t.model.encoder, ResNetDepth::Resnet50);
        assert!(t.uses_pretrained() && !TrainConfig::preset(Preset::Tiny).uses_pretrained());
    }

    #[test]
    fn partial_json_takes_defaults_and_bad_values_are_named() {
        let c: TrainConfig = serde_json::from_str(r#"{"epochs": 3, "img_size": 64}"#).unwrap();
        assert_eq!((c.epochs, c.img_size, c.batch_size), (3, 64, 32));
        assert!(serde_json::from_str::<TrainConfig>(r#"{"epoch": 3}"#).is_err());
        let e = TrainConfig { img_size: 100, ..c.clone() }.validate().unwrap_err().to_string();
        assert!(e.contains("multiple of 32"), "{e}");
        assert!(TrainConfig { val_split: 1.0, ..c.clone() }.validate().is_err());
        assert!(TrainConfig { batch_size: 1, ..c }.validate().is_err());
    }

    #[test]
    fn colour_augmentation_defaults_off_and_old_run_files_read_as_trained() {
        assert_eq!(TrainConfig::default().color, ColorAugment::OFF);
        assert_eq!(TrainConfig::preset(Preset::Tiny).color, ColorAugment::STANDARD);
        assert_eq!(TrainConfig::preset(Preset::Small).color, ColorAugment::STANDARD);
        // A tiny run.json written before the field existed: it was trained without colour
        // augmentation, and resuming it must go on without.
        let mut old = serde_json::to_value(TrainConfig::preset(Preset::Tiny)).unwrap();
        old.as_object_mut().unwrap().remove("color");
        let c: TrainConfig = serde_json::from_value(old).unwrap();
        assert_eq!(c.color, ColorAugment::OFF);
        let c: TrainConfig =
            serde_json::from_str(r#"{"color": {"channel_shuffle": 1.0}}"#).unwrap();
        assert_eq!(c.color, ColorAugment { channel_shuffle: 1.0, ..ColorAugment::OFF });
        assert!(serde_json::from_str::<TrainConfig>(r#"{"color": {"shuffle": 1}}"#).is_err());
        let e = TrainConfig { color: ColorAugment { probability: 2.0, ..c.color }, ..c }
            .validate()
            .unwrap_err()
            .to_string();
        assert!(e.contains("color.probability"), "{e}");
    }
}
