//! The `depth-estimation` pipeline: image in, depth map at the image's own size out.
//!
//! The same job as transformers' `pipeline("depth-estimation", model=...)`, step for step:
//! load (EXIF orientation, RGB) → [`transform::preprocess`] (size rule, torch's uint8
//! antialiased bicubic, fused rescale + normalise) → [`DepthAnythingV2::forward`] →
//! bicubic (A = −0.75) back to the original size ([`transform::resize_bicubic`]) →
//! `predicted_depth`; [`DepthMap::to_gray`] gives the pipeline's 8-bit `depth` image.

use std::path::Path;

use candle::{DType, Device, Tensor};
use image::{GrayImage, RgbImage};

use crate::hub::{self, ModelFiles};
use crate::models::{DepthAnythingConfig, DepthAnythingV2, DepthKind};
use crate::ops::Precision;
use crate::transform::{self, ProcessorConfig};
use crate::{weights, Error, Result};

/// How to load a model.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// Where the model runs.
    pub device: Device,
    /// The weights' dtype (F32 for parity with the reference).
    pub dtype: DType,
    /// The arithmetic of the matrix products of f32 weights on the CPU (linear layers,
    /// attention): [`Precision::F32`] for parity with the reference, or bf16 inputs with f32
    /// accumulation, which falls back to f32 where the CPU has no bf16 engine
    /// ([`DepthAnything::precision`] tells which one is in force).
    pub precision: Precision,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self { device: Device::Cpu, dtype: DType::F32, precision: Precision::F32 }
    }
}

/// A predicted depth map at the input image's (oriented) size.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Row-major values, `height × width`: the pipeline's `predicted_depth`.
    pub data: Vec<f32>,
    /// Relative (disparity-like, larger = nearer) or metric (metres).
    pub kind: DepthKind,
}

impl DepthMap {
    /// The pipeline's 8-bit `depth` image: min-max normalised, ×255, truncated.
    pub fn to_gray(&self) -> Result<GrayImage> {
        let bytes = transform::depth_to_u8(&self.data);
        GrayImage::from_raw(self.width as u32, self.height as u32, bytes)
            .ok_or_else(|| Error::bad_input("depth map size does not match its data"))
    }

    /// Minimum and maximum of the finite values, `None` when there are none.
    pub fn range(&self) -> Option<(f32, f32)> {
        let mut it = self.data.iter().copied().filter(|v| v.is_finite());
        let first = it.next()?;
        Some(it.fold((first, first), |(lo, hi), v| (lo.min(v), hi.max(v))))
    }
}

/// A Depth Anything V2 model together with its preprocessing.
#[derive(Debug, Clone)]
pub struct DepthAnything {
    model: DepthAnythingV2,
    processor: ProcessorConfig,
    device: Device,
    source: String,
}

impl DepthAnything {
    /// Loads a model by hub id (`depth-anything/Depth-Anything-V2-Small-hf`), local directory
    /// (`config.json` + `model.safetensors` [+ `preprocessor_config.json`]) or original
    /// checkpoint file (`depth_anything_v2_vits.pth`).
    pub fn from_pretrained(spec: &str, opts: &LoadOptions) -> Result<Self> {
        let files = hub::resolve(spec)?;
        Self::from_files(&files, opts)
    }

    /// Loads a model from resolved files.
    pub fn from_files(files: &ModelFiles, opts: &LoadOptions) -> Result<Self> {
        let config = model_config(files)?;
        let processor = match &files.preprocessor {
            Some(path) => ProcessorConfig::from_file(path)?,
            None => ProcessorConfig::default(),
        };
        let tensors = weights::read_tensors(&files.weights)?;
        let tensors = weights::canonical_depth_anything_names(tensors)
            .map_err(|e| Error::checkpoint(&files.weights, e.to_string()))?;
        let model =
            weights::build_audited(&files.weights, tensors, opts.dtype, &opts.device, |vb| {
                DepthAnythingV2::new(&config, vb)
            })?;
        let model = model.with_precision(opts.precision);
        Ok(Self { model, processor, device: opts.device.clone(), source: files.source.clone() })
    }

    /// The model with its matrix products at `precision` ([`DepthAnythingV2::with_precision`]).
    pub fn with_precision(self, precision: Precision) -> Self {
        Self { model: self.model.with_precision(precision), ..self }
    }

    /// The precision of the matrix products in force (bf16 only where the CPU has an engine).
    pub fn precision(&self) -> Precision {
        self.model.precision()
    }

    /// Wraps an already-built model.
    pub fn new(model: DepthAnythingV2, processor: ProcessorConfig, device: Device) -> Self {
        Self { model, processor, device, source: String::from("(in memory)") }
    }

    /// The network.
    pub fn model(&self) -> &DepthAnythingV2 {
        &self.model
    }

    /// The preprocessing configuration.
    pub fn processor(&self) -> &ProcessorConfig {
        &self.processor
    }

    /// How the model was named when loaded.
    pub fn source(&self) -> &str {
        &self.source
    }

    /// Relative or metric.
    pub fn kind(&self) -> DepthKind {
        self.model.config().kind()
    }

    /// The device the model runs on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The `(H, W)` the network sees for an image of `width × height` (the size rule, then
    /// any padding): images with equal input sizes share a forward in
    /// [`predict_batch`](Self::predict_batch).
    ///
    /// # Errors
    /// [`Error::BadInput`] for an empty image or one too elongated for the size rule.
    pub fn input_size(&self, width: usize, height: usize) -> Result<(usize, usize)> {
        transform::input_size(height, width, &self.processor)
    }

    /// `pixel_values` for one image, as a [1, 3, H, W] tensor on the model's device.
    pub fn pixel_values(&self, image: &RgbImage) -> Result<Tensor> {
        let pv = transform::preprocess(image, &self.processor)?;
        Ok(Tensor::from_vec(pv.data, (1, 3, pv.height, pv.width), &self.device)?)
    }

    /// Predicts the depth of one image: the pipeline's `predicted_depth` at the image's size.
    pub fn predict(&self, image: &RgbImage) -> Result<DepthMap> {
        let pixel_values = {
            let _s = crate::ops::profile::scope("predict.preprocess (resize, normalise)", 0.0);
            self.pixel_values(image)?
        };
        let raw = self.model.forward(&pixel_values)?; // [1, h, w]
        let _s = crate::ops::profile::scope("predict.postprocess (bicubic to input size)", 0.0);
        self.postprocess(&raw.squeeze(0)?, image.height() as usize, image.width() as usize)
    }

    /// Predicts the depth of any decoded image (converted to RGB as Pillow's `convert("RGB")`
    /// does: alpha dropped, gray replicated). EXIF orientation is the caller's business here;
    /// [`predict_file`](Self::predict_file) applies it.
    pub fn predict_image(&self, image: &image::DynamicImage) -> Result<DepthMap> {
        self.predict(&image.to_rgb8())
    }

    /// Predicts a batch. Images that preprocess to the same size run through the network
    /// together; the results match [`predict`](Self::predict) image by image up to f32 rounding.
    pub fn predict_batch(&self, images: &[RgbImage]) -> Result<Vec<DepthMap>> {
        let mut inputs = Vec::with_capacity(images.len());
        for img in images {
            inputs.push(transform::preprocess(img, &self.processor)?);
        }
        let mut out: Vec<Option<DepthMap>> = vec![None; images.len()];
        let mut done = vec![false; images.len()];
        for i in 0..images.len() {
            if done[i] {
                continue;
            }
            let (h, w) = (inputs[i].height, inputs[i].width);
            let group: Vec<usize> = (i..images.len())
                .filter(|&j| !done[j] && inputs[j].height == h && inputs[j].width == w)
                .collect();
            let mut data = Vec::with_capacity(group.len() * 3 * h * w);
            for &j in &group {
                data.extend_from_slice(&inputs[j].data);
                done[j] = true;
            }
            let batch = Tensor::from_vec(data, (group.len(), 3, h, w), &self.device)?;
            let raw = self.model.forward(&batch)?; // [n, h', w']
            for (k, &j) in group.iter().enumerate() {
                let img = &images[j];
                out[j] = Some(self.postprocess(
                    &raw.get(k)?,
                    img.height() as usize,
                    img.width() as usize,
                )?);
            }
        }
        out.into_iter()
            .map(|d| d.ok_or_else(|| Error::bad_input("internal: an image was not predicted")))
            .collect()
    }

    /// Loads an image file as the pipeline does and predicts its depth.
    pub fn predict_file(&self, path: &Path) -> Result<DepthMap> {
        let image = crate::image_io::load_rgb(path, &crate::image_io::ImageLimits::default())?;
        self.predict(&image)
    }

    /// Resizes a raw [h, w] output to `out_h × out_w` (bicubic, A = −0.75, no antialias).
    fn postprocess(&self, raw: &Tensor, out_h: usize, out_w: usize) -> Result<DepthMap> {
        let (h, w) = raw.dims2()?;
        let values = raw.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let data = transform::resize_bicubic(&values, 1, h, w, out_h, out_w)?;
        Ok(DepthMap { width: out_w, height: out_h, data, kind: self.kind() })
    }
}

/// The model configuration of resolved files: their `config.json`, or for a bare original
/// checkpoint the variant its file name says.
///
/// # Errors
/// An unreadable or unsupported `config.json`, or a bare checkpoint whose name says no variant.
pub fn model_config(files: &ModelFiles) -> Result<DepthAnythingConfig> {
    match &files.config {
        Some(path) => DepthAnythingConfig::from_file(path),
        None => {
            let name = files.weights.file_name().and_then(|n| n.to_str()).unwrap_or("");
            DepthAnythingConfig::from_original_file_name(name).ok_or_else(|| {
                Error::config(
                    &files.weights,
                    "a bare checkpoint needs a config.json beside it, or a name that says its \
                     variant (vits, vitb, vitl; metric_hypersim / metric_vkitti)",
                )
            })
        }
    }
}
