//! One front door for "a model that turns an image into a depth map": a Depth Anything V2
//! model, a Video Depth Anything model or a depthkit training run. `depthkit predict` and `depthkit eval` both open their
//! `--model` here, so the choice between the two is made in one place.

use std::path::Path;

use image::RgbImage;

use crate::models::DepthKind;
use crate::ops::Precision;
use crate::pipeline::{DepthAnything, DepthMap, LoadOptions};
use crate::train::trained::{fine_tuned_model_dir, TrainedModel, WhichCheckpoint};
use crate::video::vda::VideoDepth;
use crate::Result;

/// A loaded model that predicts a [`DepthMap`] at an image's own size.
#[derive(Debug)]
pub enum Predictor {
    /// Depth Anything V2 through the transformers `depth-estimation` pipeline's steps:
    /// disparity-like values for relative models, metres for metric ones.
    DepthAnything(Box<DepthAnything>),
    /// The tutorial's ResNet U-Net from a `depthkit train` run folder: metres.
    Run(Box<TrainedModel>),
    /// Video Depth Anything: videos through its windows or streaming mode
    /// ([`Predictor::video`]); an image alone as a clip of one frame.
    Video(Box<VideoDepth>),
}

impl Predictor {
    /// Opens `spec`: a `depthkit train` run folder (its best, else last, checkpoint, verified),
    /// or a Depth Anything V2 model (hub id with an optional `@revision`, local folder, or an
    /// original `.pth` / `.safetensors` checkpoint), on `opts.device`, its matrix products at
    /// `opts.precision` (a run's U-Net has convolutions only, which stay f32).
    ///
    /// # Errors
    /// Whatever [`TrainedModel::load_with`] or [`DepthAnything::from_pretrained`] reports.
    pub fn open(spec: &str, opts: &LoadOptions) -> Result<Self> {
        let path = Path::new(spec);
        if crate::run_dir::is_run_dir(path) {
            // A fine-tuned Depth Anything's checkpoint folder is a model folder.
            if let Some(dir) = fine_tuned_model_dir(path, WhichCheckpoint::BestOrLast)? {
                let model = DepthAnything::from_pretrained(&dir.to_string_lossy(), opts)?;
                return Ok(Predictor::DepthAnything(Box::new(model)));
            }
            let model = TrainedModel::load_with(path, WhichCheckpoint::BestOrLast, &opts.device)?;
            return Ok(Predictor::Run(Box::new(model)));
        }
        if let Some(video) = VideoDepth::open(spec, opts)? {
            return Ok(Predictor::Video(Box::new(video)));
        }
        Ok(Predictor::DepthAnything(Box::new(DepthAnything::from_pretrained(spec, opts)?)))
    }

    /// A Video Depth Anything model with another network input size (the official
    /// `input_size`, 518 by default: the frames' shorter side is resized to at least this).
    ///
    /// # Errors
    /// A size below 14, or any other kind of model (whose input size its own rule sets).
    pub fn with_input_size(self, size: usize) -> Result<Self> {
        match self {
            Predictor::Video(m) if size >= 14 => {
                Ok(Predictor::Video(Box::new(m.with_input_size(size))))
            }
            Predictor::Video(_) => Err(crate::Error::bad_input(format!(
                "an input size of {size} pixels is too small (at least one 14-pixel patch)"
            ))),
            _ => Err(crate::Error::bad_input(
                "an input size applies to Video Depth Anything models only",
            )),
        }
    }

    /// The Video Depth Anything model, when this is one.
    pub fn video(&self) -> Option<&VideoDepth> {
        match self {
            Predictor::Video(m) => Some(m),
            _ => None,
        }
    }

    /// The predictor with its matrix products at `precision` (see
    /// [`DepthAnything::with_precision`]; a training run's U-Net and Video Depth Anything,
    /// f32 only, are unchanged).
    pub fn with_precision(self, precision: Precision) -> Self {
        match self {
            Predictor::DepthAnything(m) => {
                Predictor::DepthAnything(Box::new(m.with_precision(precision)))
            }
            other => other,
        }
    }

    /// The predictor with Monodepth's flipped-image post-processing on or off (a stereo-trained
    /// run's; see [`TrainedModel::with_post_process`]).
    ///
    /// # Errors
    /// Turning it on for anything but a stereo-trained run.
    pub fn with_post_process(self, on: bool) -> Result<Self> {
        match self {
            Predictor::Run(m) => Ok(Predictor::Run(Box::new(m.with_post_process(on)?))),
            Predictor::DepthAnything(_) | Predictor::Video(_) if on => {
                Err(crate::Error::bad_input(
                    "post-processing (--post-process) applies to stereo-trained runs \
                     (depthkit train --supervision stereo), not to Depth Anything",
                ))
            }
            other => Ok(other),
        }
    }

    /// The precision of the matrix products in force (f32 for a training run).
    pub fn precision(&self) -> Precision {
        match self {
            Predictor::DepthAnything(m) => m.precision(),
            Predictor::Run(_) | Predictor::Video(_) => Precision::F32,
        }
    }

    /// The depth map of `image`, at its size.
    ///
    /// # Errors
    /// The image is too elongated for the model's size rule, or the forward fails.
    pub fn predict(&self, image: &RgbImage) -> Result<DepthMap> {
        match self {
            Predictor::DepthAnything(m) => m.predict(image),
            Predictor::Run(m) => m.predict(image),
            Predictor::Video(m) => m.predict(image),
        }
    }

    /// The depth maps of `images`, each at its own size. Depth Anything runs the images that
    /// preprocess to the same size ([`input_size`](Self::input_size)) through the network
    /// together ([`DepthAnything::predict_batch`]); a training run predicts them one by one.
    ///
    /// # Errors
    /// As [`predict`](Self::predict), for the first image that fails (no result is returned).
    pub fn predict_batch(&self, images: &[RgbImage]) -> Result<Vec<DepthMap>> {
        match self {
            Predictor::DepthAnything(m) => m.predict_batch(images),
            Predictor::Run(m) => images.iter().map(|image| m.predict(image)).collect(),
            Predictor::Video(m) => images.iter().map(|image| m.predict(image)).collect(),
        }
    }

    /// The `(H, W)` the network sees for an image of `width × height`; images with equal input
    /// sizes can share a batch. A training run's U-Net sees every image at its training size.
    ///
    /// # Errors
    /// [`Error::BadInput`](crate::Error::BadInput) for an empty image, or one too elongated for
    /// Depth Anything's size rule (refused here before any work).
    pub fn input_size(&self, width: usize, height: usize) -> Result<(usize, usize)> {
        match self {
            Predictor::DepthAnything(m) => m.input_size(width, height),
            Predictor::Run(_) if width == 0 || height == 0 => {
                Err(crate::Error::bad_input(format!("image has no pixels ({height}x{width})")))
            }
            Predictor::Run(m) => Ok((m.config().img_size, m.config().img_size)),
            Predictor::Video(m) => m.input_size(width, height),
        }
    }

    /// What the values are: relative (disparity-like, larger = nearer) or metric (metres).
    pub fn kind(&self) -> DepthKind {
        match self {
            Predictor::DepthAnything(m) => m.kind(),
            Predictor::Run(_) => DepthKind::Metric,
            Predictor::Video(m) => m.kind(),
        }
    }

    /// The largest depth a metric Depth Anything model can give (its `max_depth`: the head is
    /// a sigmoid times it, which saturates there for the sky); `None` for relative models and
    /// training runs.
    pub fn depth_ceiling(&self) -> Option<f64> {
        match self {
            Predictor::DepthAnything(m) if m.kind() == DepthKind::Metric => {
                Some(m.model().config().resolved_max_depth())
            }
            _ => None,
        }
    }

    /// Where the weights came from: the model's source, or the run's checkpoint folder.
    pub fn source(&self) -> String {
        match self {
            Predictor::DepthAnything(m) => m.source().to_string(),
            Predictor::Run(m) => m.checkpoint().display().to_string(),
            Predictor::Video(m) => m.source().to_string(),
        }
    }

    /// The training run, when this is one.
    pub fn run(&self) -> Option<&TrainedModel> {
        match self {
            Predictor::Run(m) => Some(m),
            Predictor::DepthAnything(_) | Predictor::Video(_) => None,
        }
    }
}

impl From<DepthAnything> for Predictor {
    fn from(m: DepthAnything) -> Self {
        Predictor::DepthAnything(Box::new(m))
    }
}

impl From<TrainedModel> for Predictor {
    fn from(m: TrainedModel) -> Self {
        Predictor::Run(Box::new(m))
    }
}
