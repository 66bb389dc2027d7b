//! What a [`Trainer`](super::Trainer) trains with ([`Parts`]): the network, the loss and the
//! optimiser, each behind a small trait ([`TrainModel`], [`Objective`], [`Optimizer`]), over
//! one `VarMap` that checkpoints hold. The loop, validation, checkpoints and exact resume do not
//! depend on which network it is; [`Parts::for_config`] is the one place that knows: the
//! tutorial's ResNet U-Net, MSE + 0.1·Huber and Keras Adam ([`Parts::build`]), or a Depth
//! Anything fine-tuning ([`finetune`](super::finetune)).

use std::path::{Path, PathBuf};

use candle::backprop::GradStore;
use candle::{DType, Device, Tensor};
use candle_nn::VarMap;

use super::checkpoint::Extras;
use super::config::TrainConfig;
use super::init::{trainable_var_builder, ParamSource};
use super::loss::{ModelOutput, Objective};
use super::metrics::Scoring;
use super::optim::{Adam, Optimizer};
use super::pretrained::load_pretrained;
use super::progress::Progress;
use super::trainable_vars;
use crate::models::unet::ResNetUNet;
use crate::{Error, Result};

/// A network a [`Trainer`](super::Trainer) trains: images in, a prediction of the target's
/// shape out.
pub trait TrainModel {
    /// The forward pass; `train` selects training mode (BatchNorm batch statistics, running
    /// statistics updated) over evaluation mode.
    ///
    /// # Shapes
    /// `images`: `[b, 3, h, w]` → `[b, 1, h, w]`.
    fn forward_t(&self, images: &Tensor, train: bool) -> Result<Tensor>;

    /// Everything the loss reads; by default the prediction alone
    /// ([`ModelOutput::single`] of [`forward_t`](TrainModel::forward_t)).
    fn forward_output(&self, images: &Tensor, train: bool) -> Result<ModelOutput> {
        Ok(ModelOutput::single(self.forward_t(images, train)?))
    }

    /// The gradients of `loss` (a scalar from this network's last forward) for the optimiser.
    /// A network that recomputes activations adds the gradients its recomputed blocks left
    /// aside.
    fn backward(&self, loss: &Tensor) -> Result<GradStore> {
        Ok(loss.backward()?)
    }
}

impl TrainModel for ResNetUNet {
    fn forward_t(&self, images: &Tensor, train: bool) -> Result<Tensor> {
        ResNetUNet::forward_t(self, images, train)
    }
}

/// The network, loss and optimiser of a run.
pub struct Parts {
    /// Every variable of the network (parameters and BatchNorm statistics), by its checkpoint
    /// name: what a checkpoint saves and a resume restores.
    pub varmap: VarMap,
    /// The network.
    pub model: Box<dyn TrainModel>,
    /// The loss.
    pub objective: Box<dyn Objective>,
    /// The optimiser over the trainable variables of `varmap`.
    pub optimizer: Box<dyn Optimizer>,
    /// The pretrained weights file the network started from, if any.
    pub pretrained_file: Option<PathBuf>,
    /// How validation scores the network's predictions.
    pub scoring: Scoring,
    /// What each checkpoint folder carries besides the checkpoint (a fine-tuned Depth
    /// Anything's Hugging Face files).
    pub extras: Extras,
}

impl Parts {
    /// The parts `config` describes, on `device`. A fresh run (`fresh`) starts the encoder
    /// from `config.pretrained` when it names weights (reported to `progress`); a resumed one
    /// starts from seeded values that its checkpoint then replaces, and keeps
    /// `pretrained_file`, the file its `run.json` records.
    ///
    /// (The U-Net's; [`Parts::for_config`] picks between them and a Depth Anything
    /// fine-tuning's.)
    ///
    /// # Errors
    /// Unreadable pretrained weights, or weights with tensors the encoder does not use.
    pub fn build(
        config: &TrainConfig,
        device: &Device,
        fresh: bool,
        pretrained_file: Option<PathBuf>,
        progress: &mut dyn Progress,
    ) -> Result<Parts> {
        let (source, pretrained_file) =
            Self::encoder_source(config, fresh, pretrained_file, progress)?;
        let varmap = VarMap::new();
        let (vb, report) = trainable_var_builder(&varmap, source.clone(), DType::F32, device);
        let model = ResNetUNet::new(config.model, vb)?;
        check_all_used(config, &source, &report, pretrained_file.as_deref())?;
        let optimizer = Adam::new(trainable_vars(&varmap)?, config.adam)?;
        Ok(Parts {
            varmap,
            model: Box::new(model),
            objective: Box::new(config.loss),
            optimizer: Box::new(optimizer),
            pretrained_file,
            scoring: Scoring::LogDepth,
            extras: Extras::default(),
        })
    }

    /// Where the U-Net's variables start: seeded init, and for a fresh run with
    /// `config.pretrained` the encoder's weights (reported to `progress`), with the file.
    pub(crate) fn encoder_source(
        config: &TrainConfig,
        fresh: bool,
        pretrained_file: Option<PathBuf>,
        progress: &mut dyn Progress,
    ) -> Result<(ParamSource, Option<PathBuf>)> {
        let mut source = ParamSource { seed: config.seed, ..Default::default() };
        let mut pretrained_file = pretrained_file;
        if config.uses_pretrained() && fresh {
            let (tensors, path) = load_pretrained(&config.pretrained)?;
            progress.message(&format!("encoder weights from {}", path.display()));
            source.tensors = tensors;
            source.require_prefix = Some("encoder.".into());
            pretrained_file = Some(path);
        }
        Ok((source, pretrained_file))
    }
}

/// Refuses pretrained weights with tensors the encoder did not use (another architecture).
pub(crate) fn check_all_used(
    config: &TrainConfig,
    source: &ParamSource,
    report: &std::sync::Mutex<super::init::InitReport>,
    pretrained_file: Option<&Path>,
) -> Result<()> {
    if !source.tensors.is_empty() {
        let report = report.lock().map_err(|_| Error::bad_input("init report lock poisoned"))?;
        let unused = report.unused(source);
        if !unused.is_empty() {
            let shown: Vec<&str> = unused.iter().take(8).copied().collect();
            return Err(Error::checkpoint(
                pretrained_file.unwrap_or(Path::new(&config.pretrained)),
                format!(
                    "{} tensor(s) are not used by a {} encoder: {} (another architecture?)",
                    unused.len(),
                    config.model.encoder.name(),
                    shown.join(", ")
                ),
            ));
        }
    }
    Ok(())
}
