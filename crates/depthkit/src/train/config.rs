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
//! augmentation.
//!
//! A configuration file ([`TrainConfig::from_json_file_with`]) is layered: the preset (the one
//! asked for, else the file's own `"preset"`, else `tutorial`), then the file's keys over it,
//! then (in the CLI) the command-line flags. So a partial file is a valid configuration; it
//! must be a JSON object, and a key that is no field (at any depth) is an error naming it.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::finetune_loss::{SiLog, Ssi};
use super::loss::{LossMode, Objective};
use super::optim::{AdamConfig, LrSchedule};
use crate::data::{ColorAugment, PreprocessConfig};
use crate::metrics::DepthRange;
use crate::models::resnet::ResNetDepth;
use crate::models::unet::UNetConfig;
use crate::{Error, Result};

/// The most loader threads a configuration may ask for.
pub const MAX_WORKERS: usize = 1024;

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
    /// Fine-tune Depth Anything V2 instead of training the U-Net (`model` and `pretrained`
    /// are then unused); see [`TrainConfig::fine_tune`]. Absent in the U-Net's `run.json`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub finetune: Option<FineTuneConfig>,
    /// Train self-supervised from rectified stereo pairs (Monodepth) instead of on depth: the
    /// U-Net (`model`, `pretrained`) with disparity heads; `loss` is unused. Absent in a
    /// depth-supervised `run.json`. See [`StereoTrainConfig`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stereo: Option<StereoTrainConfig>,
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
            finetune: None,
            stereo: None,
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

    /// The official Depth Anything V2 metric fine-tuning recipe starting from `model` (a hub
    /// id, folder or `.pth`): 518² crops, batch 4, AdamW (lr 5e-6 for the encoder, 10× for the
    /// rest, betas 0.9/0.999, eps 1e-8, weight decay 0.01), polynomial decay (power 0.9) over
    /// the run, random flips, 40 epochs (upstream's defaults; upstream's batch is 2 per GPU).
    pub fn fine_tune(model: &str) -> TrainConfig {
        TrainConfig {
            epochs: 40,
            batch_size: 4,
            img_size: 518,
            pretrained: "none".into(),
            adam: AdamConfig { lr: 5e-6, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01 },
            schedule: LrSchedule::Poly { total_steps: 0, power: 0.9 },
            flip: true,
            color: ColorAugment::OFF,
            finetune: Some(FineTuneConfig { model: model.to_string(), ..Default::default() }),
            ..TrainConfig::preset(Preset::Tutorial)
        }
    }

    /// The loader's preprocessing size.
    pub fn preprocess(&self) -> PreprocessConfig {
        PreprocessConfig { height: self.img_size, width: self.img_size }
    }

    /// Whether the encoder starts from pretrained (ImageNet) weights; a fine-tuning starts
    /// from its `finetune.model` instead.
    pub fn uses_pretrained(&self) -> bool {
        self.finetune.is_none()
            && !matches!(self.pretrained.trim().to_ascii_lowercase().as_str(), "" | "none")
    }

    /// Checks every field; the error names the field and the allowed values.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::bad_input(m));
        if self.epochs == 0 {
            return bad("epochs must be at least 1".into());
        }
        if self.finetune.is_some() && self.stereo.is_some() {
            return bad(
                "a run fine-tunes Depth Anything or trains from stereo pairs, not both".into()
            );
        }
        if self.batch_size < 2 && self.finetune.is_none() {
            // BatchNorm in training mode needs more than one value per channel at layer4.
            return bad(format!("batch size must be at least 2, got {}", self.batch_size));
        }
        self.validate_model()?;
        if !(self.val_split > 0.0 && self.val_split < 1.0) {
            return bad(format!(
                "validation split must be strictly between 0 and 1, got {}",
                self.val_split
            ));
        }
        match self.schedule {
            LrSchedule::Constant => {}
            LrSchedule::Cosine { alpha, .. } => {
                if !(alpha.is_finite() && (0.0..=1.0).contains(&alpha)) {
                    return bad(format!(
                        "schedule.alpha (the final rate as a fraction of lr) must lie in [0, 1], \
                         got {alpha}"
                    ));
                }
            }
            LrSchedule::Poly { power, .. } => {
                if !(power.is_finite() && power > 0.0) {
                    return bad(format!("schedule.power must be positive, got {power}"));
                }
            }
            LrSchedule::Step { every, gamma } => {
                if every == 0 {
                    return bad("schedule.every must be at least 1 step".into());
                }
                if !(gamma.is_finite() && gamma > 0.0) {
                    return bad(format!("schedule.gamma must be positive, got {gamma}"));
                }
            }
        }
        if self.workers > MAX_WORKERS {
            return bad(format!(
                "workers must be at most {MAX_WORKERS} (0 = one per core), got {}",
                self.workers
            ));
        }
        self.check_memory()?;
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

    /// Checks what prediction with a trained run depends on: the image size and the network.
    pub fn validate_model(&self) -> Result<()> {
        if let Some(ft) = &self.finetune {
            if self.img_size == 0 || !self.img_size.is_multiple_of(14) || self.img_size > 4102 {
                return Err(Error::bad_input(format!(
                    "image size must be a positive multiple of 14 (Depth Anything's patch), at \
                     most 4102, got {}",
                    self.img_size
                )));
            }
            return ft.validate();
        }
        if self.img_size == 0 || !self.img_size.is_multiple_of(32) || self.img_size > 4096 {
            return Err(Error::bad_input(format!(
                "image size must be a positive multiple of 32 (the encoder's stride), at most \
                 4096, got {}",
                self.img_size
            )));
        }
        self.model.decoder_widths()?;
        if let Some(st) = &self.stereo {
            st.validate()?;
        }
        Ok(())
    }

    /// A lower bound of the memory one training step needs: the batch's images, targets and
    /// masks (5 floats a pixel) and the encoder's first feature map (64 channels at half the
    /// resolution, 16 floats a pixel), in bytes.
    pub fn step_memory_floor(&self) -> u128 {
        let pixels = (self.img_size as u128).pow(2);
        self.batch_size as u128 * pixels * 21 * 4
    }

    /// Refuses a batch that cannot fit in this machine's memory (RAM and swap) before anything
    /// is allocated: an allocation failure aborts the process without a message.
    fn check_memory(&self) -> Result<()> {
        // Without /proc/meminfo, 1 TiB stands for "more than any machine has".
        let limit = physical_memory().unwrap_or(1 << 40);
        let need = self.step_memory_floor();
        if need > u128::from(limit) {
            let gib = |b: u128| b as f64 / f64::from(1u32 << 30);
            return Err(Error::bad_input(format!(
                "batch size {} at {}×{} needs at least {:.1} GiB for one training step, more \
                 than this machine's {:.1} GiB; lower the batch size or the image size",
                self.batch_size,
                self.img_size,
                self.img_size,
                gib(need),
                gib(u128::from(limit))
            )));
        }
        Ok(())
    }

    /// Reads a configuration file over the preset the file names (else the tutorial); see
    /// [`TrainConfig::from_json_file_with`].
    pub fn from_json_file(path: &Path) -> Result<TrainConfig> {
        Self::from_json_file_with(path, None)
    }

    /// Reads a configuration file layered over a preset: `preset` when given (a command-line
    /// choice), else the file's `"preset"`, else the tutorial. The file's keys replace the
    /// preset's values; `model`, `adam` and `color` key by key, `schedule` as a whole. The
    /// result records the preset used. Not validated ([`TrainConfig::validate`]).
    ///
    /// # Errors
    /// [`Error::Config`] naming the file: unreadable, not JSON, not an object, a key that is no
    /// field (named, with its path, e.g. `model.widths`), or a value of the wrong type (named).
    pub fn from_json_file_with(path: &Path, preset: Option<Preset>) -> Result<TrainConfig> {
        let text = crate::fsutil::read_json_text(path)?;
        let value: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| Error::config(path, e.to_string()))?;
        layered(&value, preset).map_err(|m| Error::config(path, m))
    }
}

/// The fields that a file sets key by key rather than as a whole.
const NESTED: [&str; 5] = ["model", "adam", "color", "finetune", "stereo"];

fn json_kind(v: &serde_json::Value) -> &'static str {
    match v {
        serde_json::Value::Null => "null",
        serde_json::Value::Bool(_) => "a boolean",
        serde_json::Value::Number(_) => "a number",
        serde_json::Value::String(_) => "a string",
        serde_json::Value::Array(_) => "an array",
        serde_json::Value::Object(_) => "an object",
    }
}

/// The keys of `file` that `template` (a serialised value of the same type) lacks, as
/// `prefix.key`, descending into the nested objects.
fn unknown_keys(
    file: &serde_json::Map<String, serde_json::Value>,
    template: &serde_json::Map<String, serde_json::Value>,
    prefix: &str,
    out: &mut Vec<String>,
) {
    for (k, v) in file {
        let name = format!("{prefix}{k}");
        match (template.get(k), v) {
            (None, _) => out.push(name),
            (Some(serde_json::Value::Object(t)), serde_json::Value::Object(f))
                if prefix.is_empty() && NESTED.contains(&k.as_str()) =>
            {
                unknown_keys(f, t, &format!("{name}."), out)
            }
            _ => {}
        }
    }
}

/// The schedule's keys: those of its `kind` (an unknown kind is left to serde's message).
fn schedule_unknown_keys(file: &serde_json::Value, out: &mut Vec<String>) {
    let serde_json::Value::Object(f) = file else { return };
    let kind = f.get("kind").and_then(|k| k.as_str()).unwrap_or("");
    let templates = [
        LrSchedule::Constant,
        LrSchedule::Cosine { decay_steps: 0, alpha: 0.0 },
        LrSchedule::Poly { total_steps: 0, power: 0.9 },
        LrSchedule::Step { every: 1, gamma: 1.0 },
    ];
    for t in templates {
        if let Ok(serde_json::Value::Object(t)) = serde_json::to_value(t) {
            if t.get("kind").and_then(|k| k.as_str()) == Some(kind) {
                unknown_keys(f, &t, "schedule.", out);
            }
        }
    }
}

/// The preset, then the file's keys (see [`TrainConfig::from_json_file_with`]).
fn layered(
    value: &serde_json::Value,
    preset: Option<Preset>,
) -> std::result::Result<TrainConfig, String> {
    use serde_json::Value;
    let Value::Object(file) = value else {
        return Err(format!(
            "a training configuration must be a JSON object such as {{\"epochs\": 10}}, not {}",
            json_kind(value)
        ));
    };
    let own = match file.get("preset") {
        Some(v) => Some(
            serde_json::from_value::<Preset>(v.clone())
                .map_err(|e| format!("key \"preset\": {e}"))?,
        ),
        None => None,
    };
    // A file with a "finetune" object and no preset layers over the fine-tuning recipe.
    let fine_tune = preset.is_none() && own.is_none() && file.contains_key("finetune");
    let preset = preset.or(own).unwrap_or_default();
    let base = if fine_tune { TrainConfig::fine_tune("") } else { TrainConfig::preset(preset) };
    let Ok(Value::Object(mut merged)) = serde_json::to_value(base) else {
        return Err("cannot serialise the preset".into());
    };
    if !merged.contains_key("finetune") {
        // Known as a key (null in a U-Net configuration), so that it is layered, not unknown.
        merged.insert("finetune".into(), Value::Null);
    }
    if !merged.contains_key("stereo") {
        merged.insert("stereo".into(), Value::Null);
    }
    let mut unknown = Vec::new();
    unknown_keys(file, &merged, "", &mut unknown);
    if let Some(s) = file.get("schedule") {
        schedule_unknown_keys(s, &mut unknown);
    }
    if !unknown.is_empty() {
        let known: Vec<&str> = merged.keys().map(String::as_str).collect();
        return Err(format!(
            "unknown key{} {} (the fields are {})",
            if unknown.len() > 1 { "s" } else { "" },
            unknown.iter().map(|k| format!("\"{k}\"")).collect::<Vec<_>>().join(", "),
            known.join(", ")
        ));
    }
    for (k, v) in file {
        match (merged.get_mut(k), v) {
            (Some(Value::Object(base)), Value::Object(over)) if NESTED.contains(&k.as_str()) => {
                for (ik, iv) in over {
                    base.insert(ik.clone(), iv.clone());
                }
            }
            _ => {
                merged.insert(k.clone(), v.clone());
            }
        }
    }
    merged.insert("preset".into(), Value::String(preset.name().into()));
    let merged = Value::Object(merged);
    serde_json::from_value::<TrainConfig>(merged.clone()).map_err(|e| {
        // serde_json's value errors do not say where; find the key whose value is refused.
        let culprit = file.keys().find(|k| {
            let mut one = serde_json::Map::new();
            one.insert((*k).clone(), merged[k.as_str()].clone());
            serde_json::from_value::<TrainConfig>(Value::Object(one)).is_err()
        });
        match culprit {
            Some(k) => format!("key \"{k}\": {e}"),
            None => e.to_string(),
        }
    })
}

/// RAM plus swap in bytes, from `/proc/meminfo` (Linux); `None` elsewhere.
fn physical_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let kib = |key: &str| -> Option<u64> {
        let line = text.lines().find(|l| l.starts_with(key))?;
        line.split_whitespace().nth(1)?.parse().ok()
    };
    Some(kib("MemTotal:")?.saturating_add(kib("SwapTotal:").unwrap_or(0)).saturating_mul(1024))
}

/// What a fine-tuned Depth Anything predicts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FineTuneTarget {
    /// Depth in metres: the metric head (sigmoid × `max_depth`), SiLog (the official recipe).
    #[default]
    Metric,
    /// Affine-invariant disparity: the relative head (ReLU), MiDaS's SSI loss.
    Relative,
}

/// Which of the checkpoint's tensors the network starts from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InitFrom {
    /// Every tensor of the checkpoint (encoder, neck and head).
    #[default]
    All,
    /// The encoder only, the neck and head initialised as PyTorch does (what the official
    /// script does: it loads the `pretrained.*` tensors of a relative checkpoint).
    Encoder,
}

/// The Depth Anything part of a [`TrainConfig`] (`"finetune"` in `run.json`): present, the
/// run fine-tunes Depth Anything V2 instead of training the U-Net.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FineTuneConfig {
    /// The checkpoint to start from: a hub id, a model folder or an original `.pth` /
    /// `.safetensors` file.
    pub model: String,
    /// Metric or relative.
    pub target: FineTuneTarget,
    /// The metric head's `max_depth` and the largest depth scored, metres (20).
    pub max_depth: f64,
    /// The smallest depth scored, metres (0.001).
    pub min_depth: f64,
    /// The decoder's (neck and head) learning rate as a multiple of the encoder's (10).
    pub head_lr_mult: f64,
    /// Train the neck and head only.
    pub freeze_encoder: bool,
    /// Which tensors of the checkpoint to start from.
    pub init: InitFrom,
    /// SiLog's λ (0.5).
    pub silog_lambda: f64,
    /// SSI: fraction of each image's largest residuals left out (0.2, MiDaS's trimmed loss).
    pub ssi_trim: f64,
    /// SSI: weight of the multi-scale gradient matching term (0.5, MiDaS's α; 0 = off).
    pub ssi_gradient_weight: f64,
    /// Keep only each encoder layer's input for the backward and run the layer again there
    /// (activation recomputation: less memory, one more encoder forward per step).
    pub recompute: bool,
}

impl Default for FineTuneConfig {
    fn default() -> Self {
        FineTuneConfig {
            model: String::new(),
            target: FineTuneTarget::Metric,
            max_depth: 20.0,
            min_depth: 0.001,
            head_lr_mult: 10.0,
            freeze_encoder: false,
            init: InitFrom::All,
            silog_lambda: 0.5,
            ssi_trim: 0.2,
            ssi_gradient_weight: 0.5,
            recompute: false,
        }
    }
}

/// Self-supervised training from rectified stereo pairs (`"stereo"` in `run.json`), after
/// Monodepth (`docs/self-supervised.md`): the left image in, both views' disparities out at
/// `scales` scales, [`crate::stereo::stereo_loss`] with these weights.
///
/// The rig (`baseline_m`, `fx`, `rig_width`) is read from the dataset's `stereo.json` when the
/// run opens and recorded here, so that a trained run turns disparity (a fraction of the
/// width) into metres without the dataset: `Z = (fx / rig_width) · baseline_m / d`. Zero means
/// "not read yet" (a configuration before the run opens).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StereoTrainConfig {
    /// Distance between the two cameras, metres (from `stereo.json`).
    pub baseline_m: f64,
    /// Horizontal focal length in pixels of `rig_width`-wide images (from `stereo.json`).
    pub fx: f64,
    /// The image width `fx` refers to (from `stereo.json`).
    pub rig_width: usize,
    /// The heads' largest disparity, a fraction of the width: `max_disp · sigmoid` (0.3,
    /// Monodepth's).
    pub max_disp: f64,
    /// Output scales, 1 to 4 (4: full resolution, ½, ¼, ⅛).
    pub scales: usize,
    /// SSIM's share of the appearance term, α (0.85).
    pub alpha: f64,
    /// Edge-aware smoothness weight at full resolution (0.1, divided by each scale's factor).
    pub smoothness: f64,
    /// Left-right consistency weight (1).
    pub left_right: f64,
    /// Smooth along y as well as x (the paper's; false: the released code's x only).
    pub smooth_y: bool,
    /// The warps read the nearest border pixel outside the other view (true, Monodepth2's
    /// choice) instead of zeros (false, Monodepth's): with zeros the views' border bands
    /// collapse to zero disparity, infinite depth (measured: `docs/self-supervised.md`).
    pub border_padding: bool,
    /// Score every scale at the input's size (Monodepth2's multi-scale estimation): each
    /// coarser disparity is resized bilinearly to the training size before the warps, so its
    /// appearance and left-right terms are full-resolution ones (the smoothness stays at its
    /// scale). False: each scale at its own size, Monodepth's.
    pub full_res_scales: bool,
    /// ELU after the decoder's convolutions (Monodepth's and Monodepth2's activation) instead
    /// of the tutorial U-Net's ReLU (false), whose units can die for good: the proof run's
    /// full-resolution stage did (`docs/self-supervised.md`).
    pub decoder_elu: bool,
}

impl Default for StereoTrainConfig {
    fn default() -> Self {
        let w = crate::stereo::SelfSupWeights::default();
        StereoTrainConfig {
            baseline_m: 0.0,
            fx: 0.0,
            rig_width: 0,
            max_disp: 0.3,
            scales: crate::models::disparity::MAX_DISP_SCALES,
            alpha: w.alpha,
            smoothness: w.smoothness,
            left_right: w.left_right,
            smooth_y: w.smooth_y,
            border_padding: true,
            full_res_scales: w.full_res_scales,
            decoder_elu: false,
        }
    }
}

impl StereoTrainConfig {
    /// Checks every field; the error names it.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::bad_input(m));
        let max = crate::models::disparity::MAX_DISP_SCALES;
        if !(1..=max).contains(&self.scales) {
            return bad(format!("stereo.scales must be between 1 and {max}, got {}", self.scales));
        }
        if !(self.max_disp.is_finite() && self.max_disp > 0.0 && self.max_disp <= 1.0) {
            return bad(format!(
                "stereo.max_disp (a fraction of the width) must lie in (0, 1], got {}",
                self.max_disp
            ));
        }
        if !(self.alpha.is_finite() && (0.0..=1.0).contains(&self.alpha)) {
            return bad(format!("stereo.alpha must lie in [0, 1], got {}", self.alpha));
        }
        for (name, v) in [("smoothness", self.smoothness), ("left_right", self.left_right)] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(format!("stereo.{name} must be >= 0, got {v}"));
            }
        }
        for (name, v) in [("baseline_m", self.baseline_m), ("fx", self.fx)] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(format!(
                    "stereo.{name} must be positive (or 0: from stereo.json), got {v}"
                ));
            }
        }
        Ok(())
    }

    /// The loss's weights.
    pub fn weights(&self) -> crate::stereo::SelfSupWeights {
        crate::stereo::SelfSupWeights {
            alpha: self.alpha,
            appearance: 1.0,
            smoothness: self.smoothness,
            left_right: self.left_right,
            smooth_y: self.smooth_y,
            padding: if self.border_padding {
                crate::ops::GridPadding::Border
            } else {
                crate::ops::GridPadding::Zeros
            },
            full_res_scales: self.full_res_scales,
        }
    }

    /// Metres per unit of inverse disparity: `Z = k / d` with `k = (fx / rig_width) · B` and `d`
    /// a fraction of the width; `None` before the rig is read.
    pub fn depth_per_inverse_disparity(&self) -> Option<f64> {
        let k = self.fx / self.rig_width as f64 * self.baseline_m;
        (self.rig_width > 0 && k.is_finite() && k > 0.0).then_some(k)
    }
}

impl FineTuneConfig {
    /// Checks every field; the error names it.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::bad_input(m));
        if self.model.trim().is_empty() {
            return bad("finetune.model: name the Depth Anything checkpoint to start from".into());
        }
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(self.min_depth) || !pos(self.max_depth) || self.min_depth >= self.max_depth {
            return bad(format!(
                "depth range: min depth {} and max depth {} must be positive with min < max",
                self.min_depth, self.max_depth
            ));
        }
        if !pos(self.head_lr_mult) {
            return bad(format!(
                "head learning-rate multiple must be positive, got {}",
                self.head_lr_mult
            ));
        }
        if !(self.silog_lambda.is_finite() && (0.0..=1.0).contains(&self.silog_lambda)) {
            return bad(format!("silog_lambda must lie in [0, 1], got {}", self.silog_lambda));
        }
        if !(self.ssi_trim.is_finite() && (0.0..1.0).contains(&self.ssi_trim)) {
            return bad(format!("ssi_trim must lie in [0, 1), got {}", self.ssi_trim));
        }
        if !(self.ssi_gradient_weight.is_finite() && self.ssi_gradient_weight >= 0.0) {
            return bad(format!(
                "ssi_gradient_weight must be >= 0, got {}",
                self.ssi_gradient_weight
            ));
        }
        Ok(())
    }

    /// The depth range scored.
    pub fn range(&self) -> Result<DepthRange> {
        DepthRange::new(self.min_depth as f32, self.max_depth as f32)
    }

    /// The loss: SiLog (metric) or SSI (relative).
    pub fn objective(&self) -> Box<dyn Objective> {
        match self.target {
            FineTuneTarget::Metric => Box::new(SiLog {
                lambda: self.silog_lambda,
                min_depth: self.min_depth,
                max_depth: self.max_depth,
            }),
            FineTuneTarget::Relative => Box::new(Ssi {
                trim: self.ssi_trim,
                gradient_weight: self.ssi_gradient_weight,
                min_depth: self.min_depth,
                max_depth: self.max_depth,
            }),
        }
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

    fn from_text(text: &str, preset: Option<Preset>) -> Result<TrainConfig> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cfg.json");
        std::fs::write(&path, text).unwrap();
        TrainConfig::from_json_file_with(&path, preset)
    }

    #[test]
    fn a_config_file_is_layered_over_the_preset_it_names_or_is_given() {
        // The command line's preset, then the file.
        let c = from_text(r#"{"epochs": 3, "model": {"width_scale": 16}}"#, Some(Preset::Tiny))
            .unwrap();
        let tiny = TrainConfig::preset(Preset::Tiny);
        assert_eq!(c.preset, Preset::Tiny);
        assert_eq!((c.epochs, c.img_size, c.batch_size), (3, tiny.img_size, tiny.batch_size));
        assert_eq!(c.model, UNetConfig { width_scale: 16, ..tiny.model });
        assert_eq!(
            (c.pretrained.as_str(), c.schedule, c.color),
            ("none", tiny.schedule, tiny.color)
        );
        // The file's own preset applies when none is given, and the flag's wins over it.
        let c = from_text(r#"{"preset": "small", "seed": 5}"#, None).unwrap();
        assert_eq!(c, TrainConfig { seed: 5, ..TrainConfig::preset(Preset::Small) });
        let c = from_text(r#"{"preset": "small"}"#, Some(Preset::Tiny)).unwrap();
        assert_eq!(c, TrainConfig::preset(Preset::Tiny));
        let c = from_text("{}", None).unwrap();
        assert_eq!(c, TrainConfig::preset(Preset::Tutorial));
        // A schedule is replaced as a whole.
        let c = from_text(r#"{"schedule": {"kind": "constant"}}"#, Some(Preset::Tiny)).unwrap();
        assert_eq!(c.schedule, LrSchedule::Constant);
    }

    #[test]
    fn a_config_file_must_be_an_object_of_known_keys() {
        for (text, want) in [
            ("[]", "must be a JSON object"),
            ("3", "must be a JSON object"),
            (r#"{"epoch": 3}"#, "\"epoch\""),
            (r#"{"model": {"widht_scale": 4}}"#, "\"model.widht_scale\""),
            (r#"{"adam": {"learning_rate": 0.1}}"#, "\"adam.learning_rate\""),
            (
                r#"{"schedule": {"kind": "cosine", "decay_steps": 0, "alpha": 0.1, "a": 1}}"#,
                "\"schedule.a\"",
            ),
            (r#"{"epochs": "ten"}"#, "key \"epochs\""),
            (r#"{"preset": "huge"}"#, "key \"preset\""),
        ] {
            let e = from_text(text, None).unwrap_err().to_string();
            assert!(e.contains(want) && e.contains("cfg.json"), "{text}: {e}");
            assert!(!e.contains('\n'), "one line: {e}");
        }
    }

    #[test]
    fn every_field_is_range_checked() {
        let ok = TrainConfig::preset(Preset::Tiny);
        ok.validate().unwrap();
        let cosine = |alpha| LrSchedule::Cosine { decay_steps: 0, alpha };
        let bad = [
            (TrainConfig { schedule: cosine(-0.5), ..ok.clone() }, "schedule.alpha"),
            (TrainConfig { schedule: cosine(1.5), ..ok.clone() }, "schedule.alpha"),
            (TrainConfig { schedule: cosine(f64::NAN), ..ok.clone() }, "schedule.alpha"),
            (
                TrainConfig { schedule: LrSchedule::Step { every: 0, gamma: 0.5 }, ..ok.clone() },
                "schedule.every",
            ),
            (
                TrainConfig { schedule: LrSchedule::Step { every: 2, gamma: -1.0 }, ..ok.clone() },
                "schedule.gamma",
            ),
            (
                TrainConfig { adam: AdamConfig { lr: -1e-3, ..ok.adam }, ..ok.clone() },
                "learning rate",
            ),
            (
                TrainConfig { adam: AdamConfig { lr: f64::INFINITY, ..ok.adam }, ..ok.clone() },
                "learning rate",
            ),
            (TrainConfig { epochs: 0, ..ok.clone() }, "epochs"),
            (TrainConfig { img_size: 0, ..ok.clone() }, "image size"),
            (TrainConfig { img_size: 100_000, ..ok.clone() }, "image size"),
            (TrainConfig { val_split: 0.0, ..ok.clone() }, "validation split"),
            (
                TrainConfig { model: UNetConfig { width_scale: 0, ..ok.model }, ..ok.clone() },
                "width_scale",
            ),
            (TrainConfig { workers: 1 << 20, ..ok.clone() }, "workers"),
            // Refused before anything is allocated (at 4096² one sample alone needs 1.3 GiB).
            (TrainConfig { batch_size: 100_000, img_size: 4096, ..ok.clone() }, "GiB"),
        ];
        for (c, want) in bad {
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(want), "{want}: {e}");
        }
        assert!(ok.step_memory_floor() < 1 << 30);
    }
}
