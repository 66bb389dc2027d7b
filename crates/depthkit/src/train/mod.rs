//! Training: a [`Trainer`] with named steps over parts behind small traits, checkpoints, and
//! the run folder's record.
//!
//! - [`run`]: the [`Trainer`] (open or resume, epochs, validation, checkpoints, summary) and
//!   [`train`], all of it in one call; `progress`: what it reports ([`Progress`]).
//! - `parts`: what it trains with ([`Parts`]): a [`TrainModel`], an [`Objective`] and an
//!   [`Optimizer`]; the one place that knows the network is the ResNet U-Net.
//! - [`init`]: a `VarBuilder` that fills a `VarMap` from pretrained tensors or seeded init;
//!   [`pretrained`]: ImageNet encoder weights from a file, folder or hub id.
//! - [`loss`]: MSE + 0.1·Huber on valid pixels (and the tutorial's unmasked variant).
//! - [`finetune`]: fine-tuning Depth Anything V2 ([`FineTuneConfig`]): its parts and the
//!   Hugging Face files of its checkpoints; [`finetune_loss`]: SiLog and MiDaS's SSI.
//! - [`stereo`]: self-supervised training from rectified stereo pairs (Monodepth): the
//!   disparity U-Net, the stereo loss, the rig from `stereo.json`.
//! - [`optim`]: Adam with Keras's defaults and update formula; LR schedules.
//! - [`checkpoint`]: weights, optimiser state and progress, replaced as a whole and verified
//!   against a manifest before use.
//! - [`config`]: [`TrainConfig`] (serde, presets `tutorial`, `small`, `tiny`);
//!   `run_info`: `run.json` ([`RunInfo`]) and the checks a resume makes;
//!   `run_data`: the split and loaders of a run (internal).
//! - [`metrics`]: validation metrics, `metrics.csv` and `loss.png`.
//! - `trained`: [`TrainedModel`], predicting with a run.
//!
//! One training step, in outline:
//! ```no_run
//! # use candle::{DType, Device, Tensor};
//! # use candle_nn::VarMap;
//! # use depthkit::models::unet::{ResNetUNet, UNetConfig};
//! # use depthkit::train::{init, loss, optim, trainable_vars};
//! # fn main() -> depthkit::Result<()> {
//! # let (images, targets, masks) = (Tensor::zeros((2, 3, 64, 64), DType::F32, &Device::Cpu)?,
//! #     Tensor::zeros((2, 1, 64, 64), DType::F32, &Device::Cpu)?, Tensor::ones((2, 1, 64, 64), DType::F32, &Device::Cpu)?);
//! let varmap = VarMap::new();
//! let source = init::ParamSource { seed: 42, ..Default::default() };
//! let (vb, _report) = init::trainable_var_builder(&varmap, source, DType::F32, &Device::Cpu);
//! let model = ResNetUNet::new(UNetConfig::default(), vb)?;
//! let mut adam = optim::Adam::new(trainable_vars(&varmap)?, optim::AdamConfig::default())?;
//! let pred = model.forward_t(&images, true)?; // updates BatchNorm running stats
//! let l = loss::masked_loss(&pred, &targets, &masks)?;
//! adam.step(&l.backward()?)?;
//! # Ok(()) }
//! ```

pub mod checkpoint;
pub mod config;
pub mod finetune;
pub mod finetune_loss;
pub mod init;
pub mod loss;
pub mod metrics;
pub mod optim;
pub(crate) mod parts;
pub mod pretrained;
pub(crate) mod progress;
pub mod run;
pub(crate) mod run_data;
pub(crate) mod run_info;
pub mod stereo;
pub(crate) mod trained;

pub use config::{
    FineTuneConfig, FineTuneTarget, InitFrom, Preset, StereoTrainConfig, TrainConfig,
};
pub use finetune::build_parts as fine_tuning_parts;
pub use loss::Objective;
pub use metrics::EpochRecord;
pub use optim::Optimizer;
pub use parts::{Parts, TrainModel};
pub use progress::{NoProgress, Progress, StepInfo};
pub use run::{train, StopReason, TrainOptions, TrainSummary, Trainer};
pub use run_info::{check_resumable, run_config, RunInfo};
pub use trained::{RunNetwork, TrainedModel, WhichCheckpoint};

use candle::Var;
use candle_nn::VarMap;

use crate::{Error, Result};

/// Whether a variable name is a BatchNorm buffer (running statistics), not a parameter.
pub fn is_buffer(name: &str) -> bool {
    name.ends_with(".running_mean")
        || name.ends_with(".running_var")
        || name.ends_with(".num_batches_tracked")
}

/// The trainable variables of `varmap`, by name and sorted: everything except BatchNorm
/// running statistics (which the forward pass updates itself).
pub fn trainable_vars(varmap: &VarMap) -> Result<Vec<(String, Var)>> {
    let data =
        varmap.data().lock().map_err(|_| Error::bad_input("parameter store lock poisoned"))?;
    let mut vars: Vec<(String, Var)> =
        data.iter().filter(|(k, _)| !is_buffer(k)).map(|(k, v)| (k.clone(), v.clone())).collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(vars)
}
