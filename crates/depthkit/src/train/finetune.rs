//! Fine-tuning Depth Anything V2: the [`FineTuneConfig`] of a run and the [`Parts`] it trains
//! with (the network from a checkpoint in a `VarMap`, AdamW with an encoder and a decoder rate,
//! SiLog or SSI), plus the Hugging Face files each checkpoint folder carries.
//!
//! The recipe follows the official `metric_depth/train.py` (Depth-Anything-V2 a561b84); where
//! it departs is in `docs/fine-tuning.md`.

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use candle::backprop::GradStore;
use candle::{DType, Device, Tensor};
use candle_nn::VarMap;

use super::checkpoint::{Extras, WEIGHTS_FILE};
use super::config::{FineTuneConfig, FineTuneTarget, InitFrom, TrainConfig};
use super::init::{trainable_var_builder, ParamSource};
use super::metrics::Scoring;
use super::optim::AdamW;
use super::parts::{Parts, TrainModel};
use super::progress::Progress;
use super::trainable_vars;
use crate::models::{DepthAnythingConfig, DepthAnythingV2};
use crate::ops::recompute::GradSink;
use crate::transform::{ProcessorConfig, IMAGENET_MEAN, IMAGENET_STD};
use crate::{hub, pipeline, weights, Error, Result};

/// The name of the encoder's parameters in the `-hf` layout (`pretrained.*` upstream).
pub const ENCODER_PREFIX: &str = "backbone.";
/// The weights' second name in a checkpoint folder, for transformers.
pub const HF_WEIGHTS_FILE: &str = "model.safetensors";
/// The model configuration in a checkpoint folder.
pub const HF_CONFIG_FILE: &str = "config.json";
/// The preprocessing configuration in a checkpoint folder.
pub const HF_PREPROCESSOR_FILE: &str = "preprocessor_config.json";

/// Depth Anything as a [`TrainModel`]: images in `[0, 1]` are normalised with the ImageNet
/// statistics (the processor's), and the `[b, h, w]` prediction gets its channel axis.
struct DepthAnythingTrain {
    model: DepthAnythingV2,
    mean: Tensor,
    std: Tensor,
    /// Where the recomputed encoder layers leave their weights' gradients (`--recompute`).
    recomputed: Option<GradSink>,
}

impl TrainModel for DepthAnythingTrain {
    fn forward_t(&self, images: &Tensor, _train: bool) -> Result<Tensor> {
        // No dropout and no BatchNorm: training and evaluation mode are the same network.
        let x = images.broadcast_sub(&self.mean)?.broadcast_div(&self.std)?;
        Ok(self.model.forward(&x)?.unsqueeze(1)?)
    }

    fn backward(&self, loss: &Tensor) -> Result<GradStore> {
        let mut grads = loss.backward()?;
        if let Some(sink) = &self.recomputed {
            sink.merge_into(&mut grads)?;
        }
        Ok(grads)
    }
}

/// The model configuration the run trains: the checkpoint's, with the target's head.
fn adapted(mut cfg: DepthAnythingConfig, ft: &FineTuneConfig) -> DepthAnythingConfig {
    match ft.target {
        FineTuneTarget::Metric => {
            cfg.depth_estimation_type = Some("metric".into());
            cfg.max_depth = Some(ft.max_depth);
        }
        FineTuneTarget::Relative => {
            cfg.depth_estimation_type = Some("relative".into());
        }
    }
    cfg
}

/// `config.json` for the checkpoint folders: the source's JSON (every key transformers needs,
/// `model_type` included) with the head's two keys replaced, or, for a bare original
/// checkpoint, the configuration written out with the keys transformers needs added.
fn hf_config_json(source: Option<&Path>, cfg: &DepthAnythingConfig) -> Result<Vec<u8>> {
    use serde_json::Value;
    let fallback = || -> Result<Value> {
        let mut v = serde_json::to_value(cfg)
            .map_err(|e| Error::bad_input(format!("cannot write config.json: {e}")))?;
        v["model_type"] = Value::from("depth_anything");
        v["architectures"] = serde_json::json!(["DepthAnythingForDepthEstimation"]);
        if let Some(b) = v.get_mut("backbone_config").and_then(Value::as_object_mut) {
            b.insert("model_type".into(), Value::from("dinov2"));
        }
        Ok(v)
    };
    patched_json(source, fallback, HF_CONFIG_FILE, |map| {
        map.insert(
            "depth_estimation_type".into(),
            Value::from(cfg.depth_estimation_type.clone().unwrap_or_else(|| "relative".into())),
        );
        // transformers 5 types `max_depth` as an integer and refuses 20.0: integral values are
        // written as integers (a fractional one loads in depthkit only).
        let max_depth = match cfg.max_depth {
            None => Value::Null,
            Some(m) if m.fract() == 0.0 && m.abs() < 1e15 => Value::from(m as i64),
            Some(m) => Value::from(m),
        };
        map.insert("max_depth".into(), max_depth);
    })
}

/// `preprocessor_config.json` for the checkpoint folders: the source's (or the default) with
/// the size rule's target set to the training size, so that inference resizes images as
/// training did (the official recipe trains and predicts at 518; a run at another size must
/// predict at its own).
fn processor_json(
    source: Option<&Path>,
    processor: &ProcessorConfig,
    size: usize,
) -> Result<Vec<u8>> {
    let fallback = || {
        serde_json::to_value(processor)
            .map_err(|e| Error::bad_input(format!("cannot write the processor: {e}")))
    };
    patched_json(source, fallback, HF_PREPROCESSOR_FILE, |map| {
        map.insert("size".into(), serde_json::json!({"height": size, "width": size}));
    })
}

/// The JSON object of `source` (else `fallback`'s), changed by `patch`, as pretty bytes with a
/// final newline; `name` names the file in errors.
fn patched_json(
    source: Option<&Path>,
    fallback: impl FnOnce() -> Result<serde_json::Value>,
    name: &str,
    patch: impl FnOnce(&mut serde_json::Map<String, serde_json::Value>),
) -> Result<Vec<u8>> {
    let mut value = match source {
        Some(path) => {
            let text = crate::fsutil::read_json_text(path)?;
            serde_json::from_str(&text).map_err(|e| Error::config(path, e.to_string()))?
        }
        None => fallback()?,
    };
    let serde_json::Value::Object(map) = &mut value else {
        return Err(Error::bad_input(format!("the model's {name} is not a JSON object")));
    };
    patch(map);
    let mut bytes = serde_json::to_vec_pretty(&value)
        .map_err(|e| Error::bad_input(format!("cannot write {name}: {e}")))?;
    bytes.push(b'\n');
    Ok(bytes)
}

/// PyTorch's default initialisation of the parameters a checkpoint did not provide (the neck
/// and head with [`InitFrom::Encoder`]): convolution and linear weights (rank ≥ 2) and their
/// biases uniform in `±1/√fan_in` (`kaiming_uniform_(a=√5)` and the bias rule; `fan_in` is
/// `size(1) · kernel`, also for transposed convolutions, as torch computes it), other 1-D
/// weights 1 and biases 0. Seeded per name like every fresh variable.
fn torch_default_init(varmap: &VarMap, names: &BTreeSet<String>, seed: u64) -> Result<()> {
    let data =
        varmap.data().lock().map_err(|_| Error::bad_input("parameter store lock poisoned"))?;
    let fan_in = |weight: &str| -> Option<usize> {
        let dims = data.get(weight)?.dims().to_vec();
        (dims.len() >= 2).then(|| dims[1..].iter().product())
    };
    for name in names {
        let Some(var) = data.get(name) else { continue };
        let shape = var.shape().clone();
        let weight_name = name.strip_suffix(".bias").map(|p| format!("{p}.weight"));
        let bound = match (&weight_name, shape.rank()) {
            (None, r) if r >= 2 => fan_in(name).map(|f| 1.0 / (f.max(1) as f64).sqrt()),
            (Some(w), _) => fan_in(w).map(|f| 1.0 / (f.max(1) as f64).sqrt()),
            _ => None,
        };
        let value = match bound {
            Some(b) => super::init::seeded_init(
                &shape,
                candle_nn::Init::Uniform { lo: -b, up: b },
                seed,
                name,
            )?,
            None if weight_name.is_some() => {
                Tensor::zeros(shape.clone(), DType::F64, &Device::Cpu)?
            }
            None => Tensor::ones(shape.clone(), DType::F64, &Device::Cpu)?,
        };
        var.set(&value.to_dtype(var.dtype())?.to_device(var.device())?)?;
    }
    Ok(())
}

impl Parts {
    /// The parts of a run: [`build_parts`] with `config.finetune`, else the U-Net's
    /// ([`Parts::build`]). `resume_from` is the run's last checkpoint, for a resumed
    /// fine-tuning's network.
    ///
    /// # Errors
    /// As [`Parts::build`] and [`build_parts`].
    pub fn for_config(
        config: &TrainConfig,
        device: &Device,
        fresh: bool,
        pretrained_file: Option<PathBuf>,
        resume_from: Option<&Path>,
        progress: &mut dyn Progress,
    ) -> Result<Parts> {
        if let Some(st) = &config.stereo {
            return super::stereo::build_parts(
                config,
                st,
                device,
                fresh,
                pretrained_file,
                progress,
            );
        }
        let Some(ft) = &config.finetune else {
            return Parts::build(config, device, fresh, pretrained_file, progress);
        };
        let mut parts =
            build_parts(config, ft, device, if fresh { None } else { resume_from }, progress)?;
        if !fresh {
            parts.pretrained_file = pretrained_file;
        }
        Ok(parts)
    }
}

/// The parts of a fine-tuning run. A fresh run (`resume_from` `None`) resolves `ft.model`,
/// loads its tensors into the `VarMap` (all of them, or the encoder's), audits them and reports
/// what was loaded and what initialised; a resumed one builds the network from its last
/// checkpoint's `config.json` and lets the checkpoint fill every variable.
///
/// # Errors
/// An unknown or unreadable model, or a checkpoint whose tensors do not fit the configuration
/// (a missing encoder tensor, a shape, tensors nothing uses): all before anything is written.
pub fn build_parts(
    config: &TrainConfig,
    ft: &FineTuneConfig,
    device: &Device,
    resume_from: Option<&Path>,
    progress: &mut dyn Progress,
) -> Result<Parts> {
    let (model_cfg, processor, source_config, source_processor, tensors, weights_file) =
        match resume_from {
            Some(dir) => {
                let cfg_path = dir.join(HF_CONFIG_FILE);
                let pre_path = dir.join(HF_PREPROCESSOR_FILE);
                let processor = ProcessorConfig::from_file(&pre_path)?;
                (
                    DepthAnythingConfig::from_file(&cfg_path)?,
                    processor,
                    Some(cfg_path),
                    Some(pre_path),
                    HashMap::new(),
                    None,
                )
            }
            None => {
                let files = hub::resolve(&ft.model)?;
                let cfg = pipeline::model_config(&files)?;
                let processor = match &files.preprocessor {
                    Some(p) => ProcessorConfig::from_file(p)?,
                    None => ProcessorConfig::default(),
                };
                let tensors = weights::read_tensors(&files.weights)?;
                let tensors = weights::canonical_depth_anything_names(tensors)
                    .map_err(|e| Error::checkpoint(&files.weights, e.to_string()))?;
                let kept: HashMap<String, Tensor> = match ft.init {
                    InitFrom::All => tensors,
                    InitFrom::Encoder => {
                        tensors.into_iter().filter(|(k, _)| k.starts_with(ENCODER_PREFIX)).collect()
                    }
                };
                (
                    cfg,
                    processor,
                    files.config.clone(),
                    files.preprocessor.clone(),
                    kept,
                    Some(files.weights),
                )
            }
        };
    let model_cfg = adapted(model_cfg, ft);
    let fresh = resume_from.is_none();
    let source = ParamSource {
        seed: config.seed,
        tensors,
        require_prefix: fresh.then(|| ENCODER_PREFIX.to_string()),
        frozen_prefix: ft.freeze_encoder.then(|| ENCODER_PREFIX.to_string()),
    };
    let varmap = VarMap::new();
    let (vb, report) = trainable_var_builder(&varmap, source.clone(), DType::F32, device);
    let where_ = weights_file.clone().unwrap_or_else(|| PathBuf::from(&ft.model));
    let mut model = DepthAnythingV2::new(&model_cfg, vb).map_err(|e| match e {
        Error::Candle(e) => Error::checkpoint(
            &where_,
            format!("{e} (is it a Depth Anything V2 checkpoint of this configuration?)"),
        ),
        other => other,
    })?;
    let report = report.lock().map_err(|_| Error::bad_input("init report lock poisoned"))?.clone();
    if fresh {
        let unused = report.unused(&source);
        if !unused.is_empty() {
            let shown: Vec<&str> = unused.iter().take(8).copied().collect();
            return Err(Error::checkpoint(
                &where_,
                format!(
                    "{} tensor(s) are not used by the model its config.json describes: {} \
                     (another architecture?)",
                    unused.len(),
                    shown.join(", ")
                ),
            ));
        }
        torch_default_init(&varmap, &report.initialised, config.seed)?;
        // The initialised parameters by part (`neck.fusion_stage`, `head.conv3`).
        let groups: BTreeSet<String> = report
            .initialised
            .iter()
            .map(|n| n.split('.').take(2).collect::<Vec<_>>().join("."))
            .collect();
        let groups = if groups.is_empty() {
            "none".to_string()
        } else {
            groups.into_iter().collect::<Vec<_>>().join(", ")
        };
        progress.message(&format!(
            "loaded {} tensors from {}; initialised {} as PyTorch does: {groups}",
            report.loaded.len(),
            where_.display(),
            report.initialised.len(),
        ));
    }
    let vars = trainable_vars(&varmap)?
        .into_iter()
        .filter(|(name, _)| !(ft.freeze_encoder && name.starts_with(ENCODER_PREFIX)))
        .map(|(name, var)| {
            let mult = if name.starts_with(ENCODER_PREFIX) { 1.0 } else { ft.head_lr_mult };
            (name, var, mult)
        })
        .collect();
    let optimizer = AdamW::new(vars, config.adam)?;
    let recomputed = ft.recompute.then(GradSink::new);
    model.recompute_encoder(recomputed.clone());
    // The processor's statistics (one value stands for all three channels, as it does there).
    let channels = |v: &[f64], default: [f64; 3]| -> Result<Tensor> {
        let c: Vec<f32> = (0..3)
            .map(|i| v.get(if v.len() == 1 { 0 } else { i }).copied().unwrap_or(default[i]) as f32)
            .collect();
        Ok(Tensor::new(c, device)?.reshape((1, 3, 1, 1))?)
    };
    let mean = channels(&processor.image_mean, IMAGENET_MEAN)?;
    let std = channels(&processor.image_std, IMAGENET_STD)?;
    let config_bytes = hf_config_json(source_config.as_deref(), &model_cfg)?;
    let processor_bytes = processor_json(source_processor.as_deref(), &processor, config.img_size)?;
    let scoring = match ft.target {
        FineTuneTarget::Metric => Scoring::Metres(ft.range()?),
        FineTuneTarget::Relative => Scoring::Disparity(ft.range()?),
    };
    debug_assert_ne!(WEIGHTS_FILE, HF_WEIGHTS_FILE);
    Ok(Parts {
        varmap,
        model: Box::new(DepthAnythingTrain { model, mean, std, recomputed }),
        objective: ft.objective(),
        optimizer: Box::new(optimizer),
        pretrained_file: weights_file,
        scoring,
        extras: Extras {
            files: vec![
                (HF_CONFIG_FILE.to_string(), config_bytes),
                (HF_PREPROCESSOR_FILE.to_string(), processor_bytes),
            ],
            weights_alias: Some(HF_WEIGHTS_FILE.to_string()),
        },
    })
}
