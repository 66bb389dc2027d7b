//! A trained run as a predictor ([`TrainedModel`]); its evaluation against the mean-log-depth
//! baseline is [`crate::eval::baseline`].
//!
//! Prediction mirrors training: the image is resized to the training size with OpenCV
//! `INTER_LINEAR` weights and scaled to `[0, 1]` (as [`crate::data::target`] does), the network
//! runs with BatchNorm's running statistics, and `exp` of the predicted log-depth is resized
//! back to the image's own size with the same weights. The result is metric depth in metres.
//!
//! A stereo-trained run ([`TrainConfig::stereo`]) predicts the left view's disparity `d` (a
//! fraction of the width, so the same at any resize) and gives `Z = (fx / W) · B / d` with the
//! rig its `run.json` recorded: metres without alignment, for images of the training camera's
//! horizontal field of view (`fx / W`) and baseline. Another camera's image is resized to the
//! training size like any other, and its depth comes out in the training rig's scale.

use std::path::{Path, PathBuf};

use candle::{DType, Device, Tensor};
use image::RgbImage;

use super::checkpoint::{self, WEIGHTS_FILE};
use super::config::TrainConfig;
use super::run_info::RunInfo;
use crate::data::target::resize_linear;
use crate::models::disparity::DisparityUNet;
use crate::models::unet::ResNetUNet;
use crate::models::DepthKind;
use crate::pipeline::DepthMap;
use crate::run_dir::{BEST_DIR, LAST_DIR, RUN_FILE};
use crate::{weights, Error, Result};

/// Which checkpoint of a run to load.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WhichCheckpoint {
    /// `best` when it exists, else `last` (the default).
    #[default]
    BestOrLast,
    /// The best validation loss.
    Best,
    /// The latest.
    Last,
}

/// The network of a trained run.
#[derive(Debug, Clone)]
pub enum RunNetwork {
    /// The tutorial's U-Net: log-depth.
    Depth(ResNetUNet),
    /// The stereo-trained U-Net: both views' disparities at several scales.
    Stereo(DisparityUNet),
}

/// A trained ResNet U-Net with its configuration, ready to predict.
#[derive(Debug, Clone)]
pub struct TrainedModel {
    model: RunNetwork,
    config: TrainConfig,
    device: Device,
    checkpoint: PathBuf,
    epoch: u64,
    /// Monodepth's flipped-image post-processing in [`predict`](Self::predict).
    post_process: bool,
}

/// The folder of the checkpoint `which` of the run in `run_dir`, found without changing the
/// run (a training may be writing it); not yet verified.
///
/// # Errors
/// The run has no such checkpoint yet.
pub fn checkpoint_dir(run_dir: &Path, which: WhichCheckpoint) -> Result<PathBuf> {
    let best = run_dir.join(BEST_DIR);
    let last = run_dir.join(LAST_DIR);
    // `locate` also finds the checkpoint an interrupted save left beside its folder.
    let found = match which {
        WhichCheckpoint::Best => checkpoint::locate(&best)?.ok_or(best),
        WhichCheckpoint::Last => checkpoint::locate(&last)?.ok_or(last),
        WhichCheckpoint::BestOrLast => match checkpoint::locate(&best)? {
            Some(dir) => Ok(dir),
            None => checkpoint::locate(&last)?.ok_or(last),
        },
    };
    found.map_err(|missing| {
        Error::checkpoint(
            missing,
            "the run has no checkpoint yet (it stopped before its first save)",
        )
    })
}

/// The checkpoint folder of a Depth Anything fine-tuning run, verified (its manifest's sizes and
/// hashes, the Hugging Face weights included): a model folder to load; `None` for a U-Net run.
///
/// # Errors
/// An unreadable `run.json`, no checkpoint yet, or a damaged one.
pub fn fine_tuned_model_dir(run_dir: &Path, which: WhichCheckpoint) -> Result<Option<PathBuf>> {
    let info = RunInfo::read(run_dir)?;
    if info.config.finetune.is_none() {
        return Ok(None);
    }
    let dir = checkpoint_dir(run_dir, which)?;
    checkpoint::read_verified(&dir, &[super::finetune::HF_WEIGHTS_FILE])?;
    Ok(Some(dir))
}

impl TrainedModel {
    /// Loads the best (else the last) checkpoint of the run in `run_dir`, on the CPU.
    pub fn load(run_dir: &Path) -> Result<TrainedModel> {
        Self::load_with(run_dir, WhichCheckpoint::BestOrLast, &Device::Cpu)
    }

    /// Loads a checkpoint of the run in `run_dir` on `device`. The weights go through the key
    /// audit ([`weights::build_audited`]): a missing, unused or mis-shaped tensor is an error.
    pub fn load_with(run_dir: &Path, which: WhichCheckpoint, device: &Device) -> Result<Self> {
        let info = RunInfo::read(run_dir)?;
        if info.config.finetune.is_some() {
            return Err(Error::config(
                run_dir.join(RUN_FILE),
                "the run fine-tunes Depth Anything; open it as a model (depthkit predict --model \
                 RUN_DIR, or its best/ folder)",
            ));
        }
        // An edited run.json must not make the input tensor's size (img_size²) abort.
        info.config
            .validate_model()
            .map_err(|e| Error::config(run_dir.join(RUN_FILE), e.to_string()))?;
        let dir = checkpoint_dir(run_dir, which)?;
        // Size, hash and id checks before a single value is used.
        let verified = checkpoint::read_verified(&dir, &[WEIGHTS_FILE])?;
        let path = dir.join(WEIGHTS_FILE);
        let tensors = candle::safetensors::load_buffer(&verified.files[WEIGHTS_FILE], &Device::Cpu)
            .map_err(|e| Error::checkpoint(&path, format!("cannot read checkpoint: {e}")))?;
        let cfg = info.config.model;
        let model = match &info.config.stereo {
            None => RunNetwork::Depth(weights::build_audited(
                &path,
                tensors,
                DType::F32,
                device,
                |vb| ResNetUNet::new(cfg, vb),
            )?),
            Some(st) => {
                if st.depth_per_inverse_disparity().is_none() {
                    return Err(Error::config(
                        run_dir.join(RUN_FILE),
                        "the stereo run records no rig (baseline, focal length): its disparity \
                         cannot be turned into metres",
                    ));
                }
                RunNetwork::Stereo(weights::build_audited(
                    &path,
                    tensors,
                    DType::F32,
                    device,
                    |vb| {
                        Ok(DisparityUNet::new(cfg, st.scales, st.max_disp, vb)?
                            .with_decoder_elu(st.decoder_elu))
                    },
                )?)
            }
        };
        let state = verified.state;
        Ok(TrainedModel {
            model,
            config: info.config,
            device: device.clone(),
            checkpoint: dir,
            epoch: state.epoch,
            post_process: false,
        })
    }

    /// The model with Monodepth's post-processing in [`predict`](Self::predict) turned on or
    /// off ([`predict_log_depth_post_processed`](Self::predict_log_depth_post_processed)).
    ///
    /// # Errors
    /// Turning it on for a depth-supervised run.
    pub fn with_post_process(mut self, on: bool) -> Result<Self> {
        if on && !matches!(self.model, RunNetwork::Stereo(_)) {
            return Err(Error::bad_input(
                "post-processing (--post-process) applies to stereo-trained runs \
                 (--supervision stereo)",
            ));
        }
        self.post_process = on;
        Ok(self)
    }

    /// The run's configuration.
    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// The network.
    pub fn network(&self) -> &RunNetwork {
        &self.model
    }

    /// The checkpoint folder the weights came from.
    pub fn checkpoint(&self) -> &Path {
        &self.checkpoint
    }

    /// Completed epochs of that checkpoint.
    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    /// The image at the training size, channel-first in `[0, 1]`, as the loader makes it.
    ///
    /// # Shapes
    /// `image` `h × w` RGB → `[1, 3, S, S]` with `S = img_size`.
    pub fn input_tensor(&self, image: &RgbImage) -> Result<Tensor> {
        let (w, h) = (image.width() as usize, image.height() as usize);
        if w == 0 || h == 0 {
            return Err(Error::bad_input("cannot predict an empty image"));
        }
        let s = self.config.img_size;
        let raw = image.as_raw();
        let mut chw = Vec::with_capacity(3 * s * s);
        for c in 0..3 {
            let plane: Vec<f32> = raw.iter().skip(c).step_by(3).map(|&v| f32::from(v)).collect();
            let resized = resize_linear(&plane, h, w, s, s)?;
            chw.extend(resized.into_iter().map(|v| v / 255.0));
        }
        Ok(Tensor::from_vec(chw, (1, 3, s, s), &self.device)?)
    }

    /// Predicted log-depth at the training size, BatchNorm in evaluation mode (a stereo run's:
    /// `ln k − ln d` of its left disparity `d`, `k = (fx / W) · B`).
    ///
    /// # Shapes
    /// `images`: `[b, 3, S, S]` in `[0, 1]` → `[b, 1, S, S]`.
    pub fn predict_log_depth(&self, images: &Tensor) -> Result<Tensor> {
        match &self.model {
            RunNetwork::Depth(m) => m.forward_t(images, false),
            RunNetwork::Stereo(m) => {
                let d = m.left_disparity(images, false)?;
                self.log_depth_of_disparity(&d)
            }
        }
    }

    /// A stereo run's log-depth of a disparity map: `ln k − ln max(d, 1e-9)`.
    fn log_depth_of_disparity(&self, d: &Tensor) -> Result<Tensor> {
        let k = self
            .config
            .stereo
            .as_ref()
            .and_then(|s| s.depth_per_inverse_disparity())
            .ok_or_else(|| Error::bad_input("not a stereo run"))?;
        Ok(d.maximum(1e-9)?.log()?.affine(-1.0, k.ln())?)
    }

    /// Monodepth's post-processing of a stereo run's disparity (`--post-process`): the
    /// disparity of the image and of its mirror image (mirrored back) averaged, except in the
    /// left and right 5% of the width, where the mirror's (left) or the image's own (right)
    /// is taken, ramping over the next 5%: each is the one that sees those borders without the
    /// occlusion band a single view leaves. Log-depth as [`predict_log_depth`](Self::predict_log_depth).
    ///
    /// # Shapes
    /// `images`: `[b, 3, S, S]` in `[0, 1]` → `[b, 1, S, S]`.
    ///
    /// # Errors
    /// A depth-supervised run (it predicts depth, not a disparity to post-process).
    pub fn predict_log_depth_post_processed(&self, images: &Tensor) -> Result<Tensor> {
        let RunNetwork::Stereo(m) = &self.model else {
            return Err(Error::bad_input(
                "post-processing applies to stereo-trained runs (--supervision stereo)",
            ));
        };
        let d = m.left_disparity(images, false)?;
        let flipped = m.left_disparity(&images.flip(&[3])?, false)?.flip(&[3])?;
        let (b, _, h, w) = d.dims4()?;
        // Monodepth's l_mask: 1 − clip(20 (x − 0.05), 0, 1) over x = linspace(0, 1, w).
        let l: Vec<f32> = (0..w)
            .map(|i| {
                let x = if w > 1 { i as f64 / (w - 1) as f64 } else { 0.0 };
                (1.0 - (20.0 * (x - 0.05)).clamp(0.0, 1.0)) as f32
            })
            .collect();
        let r: Vec<f32> = l.iter().rev().copied().collect();
        let dev = d.device();
        let l_mask = Tensor::from_vec(l, (1, 1, 1, w), dev)?.broadcast_as((b, 1, h, w))?;
        let r_mask = Tensor::from_vec(r, (1, 1, 1, w), dev)?.broadcast_as((b, 1, h, w))?;
        let mean = ((&d + &flipped)? * 0.5)?;
        let rest = ((l_mask.ones_like()? - &l_mask)? - &r_mask)?;
        let pp = ((r_mask.mul(&d)? + l_mask.mul(&flipped)?)? + rest.mul(&mean)?)?;
        self.log_depth_of_disparity(&pp)
    }

    /// Metric depth (metres) for `image`, at the image's own size.
    pub fn predict(&self, image: &RgbImage) -> Result<DepthMap> {
        self.predict_with(image, self.post_process)
    }

    /// [`predict`](Self::predict), with Monodepth's post-processing when `post_process`
    /// ([`predict_log_depth_post_processed`](Self::predict_log_depth_post_processed)).
    ///
    /// # Errors
    /// `post_process` for a depth-supervised run.
    pub fn predict_with(&self, image: &RgbImage, post_process: bool) -> Result<DepthMap> {
        let (w, h) = (image.width() as usize, image.height() as usize);
        let x = self.input_tensor(image)?;
        let log = if post_process {
            self.predict_log_depth_post_processed(&x)?
        } else {
            self.predict_log_depth(&x)?
        };
        let log = log.flatten_all()?.to_vec1::<f32>()?;
        let depth: Vec<f32> = log.iter().map(|v| v.exp()).collect();
        let s = self.config.img_size;
        let data = resize_linear(&depth, s, s, h, w)?;
        Ok(DepthMap { width: w, height: h, data, kind: DepthKind::Metric })
    }
}
