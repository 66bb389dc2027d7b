//! The tutorial's depth network: a ResNet encoder and a U-Net decoder, predicting log-depth.
//!
//! Encoder: [`ResNet`] (18, 34 or 50), parameters under `encoder.` with torchvision names, so
//! ImageNet weights load from a torchvision/timm checkpoint with the prefix added.
//!
//! Decoder (`decoder.`): five stages `decoder.stages.{0..4}`; each upsamples ×2 (nearest, like
//! Keras `UpSampling2D`), concatenates `[upsampled, skip]` along channels (stages 0–3 take the
//! skips layer3, layer2, layer1 and the stem; stage 4 has none), then applies
//! `conv1` and `conv2`, both 3×3 "same" convs with bias followed by ReLU, with widths
//! 1024, 512, 256, 128, 64 divided by `width_scale`. Then `decoder.head`, a 1×1 linear conv to
//! one channel. For an `h × w` input the output is `h × w`.
//!
//! **Input boundary:** [`ResNetUNet::forward_t`] takes RGB in `[0, 1]` and applies the ImageNet
//! normalisation ([`IMAGENET_MEAN`], [`IMAGENET_STD`], torchvision's) itself, so callers never
//! normalise. `h` and `w` must be multiples of 32.
//!
//! Fresh decoder weights follow Keras's defaults (Glorot uniform kernels, zero biases).

use candle::{ModuleT, Tensor};
use candle_nn::{Conv2dConfig, Init, VarBuilder};
use serde::{Deserialize, Serialize};

use super::resnet::{ResNet, ResNetConfig, ResNetDepth};
use crate::ops::{profile, upsample2x_cat, Conv2d};
use crate::{Error, Result};

/// ImageNet channel means (RGB), as torchvision's weights expect.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB), as torchvision's weights expect.
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// `x` checked as a `[b, 3, h, w]` batch with `h` and `w` positive multiples of 32 (the
/// encoder's total stride) and normalised with `mean` and `std`: the input step of the U-Net
/// family.
pub(crate) fn normalised_input(x: &Tensor, mean: &Tensor, std: &Tensor) -> Result<Tensor> {
    let (_, c, h, w) = x.dims4().map_err(|_| {
        Error::bad_input(format!("model input must be [b, 3, h, w], got {:?}", x.dims()))
    })?;
    if c != 3 || h % 32 != 0 || w % 32 != 0 || h == 0 || w == 0 {
        return Err(Error::bad_input(format!(
            "model input must be [b, 3, h, w] with h and w positive multiples of 32, got {:?}",
            x.dims()
        )));
    }
    Ok(x.broadcast_sub(mean)?.broadcast_div(std)?)
}

/// The decoder widths of the tutorial, before `width_scale`.
pub const DECODER_WIDTHS: [usize; 5] = [1024, 512, 256, 128, 64];

/// Configuration of a [`ResNetUNet`]. Serialised into every run directory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct UNetConfig {
    /// The encoder.
    pub encoder: ResNetDepth,
    /// Divides every decoder width (1 = the tutorial's 1024…64).
    #[serde(default = "default_width_scale")]
    pub width_scale: usize,
}

fn default_width_scale() -> usize {
    1
}

impl Default for UNetConfig {
    /// The tutorial: ResNet50, full widths.
    fn default() -> Self {
        Self { encoder: ResNetDepth::Resnet50, width_scale: 1 }
    }
}

impl UNetConfig {
    /// The five decoder widths, `DECODER_WIDTHS / width_scale`.
    ///
    /// # Errors
    /// If `width_scale` is 0 or leaves a stage with no channel.
    pub fn decoder_widths(&self) -> Result<[usize; 5]> {
        if self.width_scale == 0 || self.width_scale > DECODER_WIDTHS[4] {
            return Err(Error::bad_input(format!(
                "width_scale must be between 1 and {}, got {}",
                DECODER_WIDTHS[4], self.width_scale
            )));
        }
        Ok(DECODER_WIDTHS.map(|w| w / self.width_scale))
    }
}

/// A 3×3 "same" conv with bias and Keras's init (Glorot uniform kernel, zero bias).
pub(crate) fn conv_keras(vb: VarBuilder, c_in: usize, c_out: usize, k: usize) -> Result<Conv2d> {
    let fan_in = c_in * k * k;
    let fan_out = c_out * k * k;
    let limit = (6.0 / (fan_in + fan_out) as f64).sqrt();
    let weight =
        vb.get_with_hints((c_out, c_in, k, k), "weight", Init::Uniform { lo: -limit, up: limit })?;
    let bias = vb.get_with_hints(c_out, "bias", Init::Const(0.0))?;
    let cfg = Conv2dConfig { padding: k / 2, ..Default::default() };
    Ok(Conv2d::new(weight, Some(bias), cfg))
}

/// One decoder stage: upsample ×2, concatenate the skip, two conv + ReLU.
#[derive(Debug, Clone)]
pub struct DecoderStage {
    conv1: Conv2d,
    conv2: Conv2d,
}

impl DecoderStage {
    /// A stage taking `c_in` channels (upsampled input plus skip) to `width`.
    pub fn new(vb: VarBuilder, c_in: usize, width: usize) -> Result<Self> {
        Ok(Self {
            conv1: conv_keras(vb.pp("conv1"), c_in, width, 3)?,
            conv2: conv_keras(vb.pp("conv2"), width, width, 3)?,
        })
    }

    /// # Shapes
    /// `x`: `[b, c, h, w]`, `skip`: `[b, s, 2h, 2w]` → `[b, width, 2h, 2w]`.
    pub fn forward(&self, x: &Tensor, skip: Option<&Tensor>) -> Result<Tensor> {
        self.forward_with(x, skip, false)
    }

    /// [`Self::forward`] with ELU (α = 1) after each conv instead of ReLU when `elu`: the
    /// activation of Monodepth's and Monodepth2's decoders, whose units cannot die (a ReLU unit
    /// whose input stays negative gets no gradient again; `docs/self-supervised.md`).
    ///
    /// # Shapes
    /// As [`Self::forward`].
    pub fn forward_with(&self, x: &Tensor, skip: Option<&Tensor>, elu: bool) -> Result<Tensor> {
        let (_, _, h, w) = x.dims4()?;
        if let Some(s) = skip {
            let (_, _, sh, sw) = s.dims4()?;
            if (sh, sw) != (2 * h, 2 * w) {
                return Err(Error::bad_input(format!(
                    "decoder: skip is {sh}×{sw} but the upsampled input is {}×{}",
                    2 * h,
                    2 * w
                )));
            }
        }
        let y = upsample2x_cat(x, skip)?;
        let _s = if profile::enabled() {
            let (b, ci, h2, w2) = y.dims4()?;
            let co = self.conv1.weight().dim(0)?;
            let flops = 2.0 * (b * h2 * w2 * 9 * co * (ci + co)) as f64;
            Some(profile::scope("unet.decoder 2 × (conv 3x3 + bias + relu), fwd", flops))
        } else {
            None
        };
        if elu {
            let y = self.conv1.forward_fused(&y, false)?.elu(1.0)?;
            return Ok(self.conv2.forward_fused(&y, false)?.elu(1.0)?);
        }
        let y = self.conv1.forward_fused(&y, true)?;
        Ok(self.conv2.forward_fused(&y, true)?)
    }
}

/// The U-Net decoder: five [`DecoderStage`]s and the 1×1 `head`.
#[derive(Debug, Clone)]
pub struct UNetDecoder {
    stages: Vec<DecoderStage>,
    head: Conv2d,
}

impl UNetDecoder {
    /// A decoder for encoder features with channels `enc` (stem, layer1..4).
    pub fn new(vb: VarBuilder, enc: [usize; 5], widths: [usize; 5]) -> Result<Self> {
        // Skips per stage: layer3, layer2, layer1, stem, none.
        let skips = [enc[3], enc[2], enc[1], enc[0], 0];
        let mut c_prev = enc[4];
        let mut stages = Vec::with_capacity(5);
        for (i, (&width, &skip)) in widths.iter().zip(skips.iter()).enumerate() {
            stages.push(DecoderStage::new(
                vb.pp("stages").pp(i.to_string()),
                c_prev + skip,
                width,
            )?);
            c_prev = width;
        }
        let head = conv_keras(vb.pp("head"), c_prev, 1, 1)?;
        Ok(Self { stages, head })
    }

    /// # Shapes
    /// Features of an `h × w` image (see [`super::resnet::ResNetFeatures`]) → `[b, 1, h, w]`.
    pub fn forward(&self, f: &super::resnet::ResNetFeatures) -> Result<Tensor> {
        let skips = [Some(&f.layer3), Some(&f.layer2), Some(&f.layer1), Some(&f.stem), None];
        let mut y = f.layer4.clone();
        for (stage, skip) in self.stages.iter().zip(skips) {
            y = stage.forward(&y, skip)?;
        }
        Ok(self.head.forward(&y)?)
    }
}

/// ResNet encoder + U-Net decoder (the tutorial's model).
#[derive(Debug, Clone)]
pub struct ResNetUNet {
    /// Under `encoder.`.
    pub encoder: ResNet,
    /// Under `decoder.`.
    pub decoder: UNetDecoder,
    config: UNetConfig,
    mean: Tensor,
    std: Tensor,
}

impl ResNetUNet {
    /// Builds the model from `vb` (checkpoint or fresh [`candle_nn::VarMap`]); names are
    /// `encoder.*` (torchvision) and `decoder.*`.
    pub fn new(config: UNetConfig, vb: VarBuilder) -> Result<Self> {
        let widths = config.decoder_widths()?;
        let encoder = ResNet::new(
            ResNetConfig { depth: config.encoder, num_classes: None },
            vb.pp("encoder"),
        )?;
        let decoder =
            UNetDecoder::new(vb.pp("decoder"), config.encoder.feature_channels(), widths)?;
        let mean = Tensor::new(&IMAGENET_MEAN, vb.device())?
            .to_dtype(vb.dtype())?
            .reshape((1, 3, 1, 1))?;
        let std =
            Tensor::new(&IMAGENET_STD, vb.device())?.to_dtype(vb.dtype())?.reshape((1, 3, 1, 1))?;
        Ok(Self { encoder, decoder, config, mean, std })
    }

    /// The configuration this model was built with.
    pub fn config(&self) -> &UNetConfig {
        &self.config
    }

    /// Predicted log-depth. `train` selects BatchNorm's mode (batch statistics and running-stat
    /// updates, or running statistics).
    ///
    /// # Shapes
    /// `x`: `[b, 3, h, w]` RGB in `[0, 1]`, `h` and `w` multiples of 32 → `[b, 1, h, w]`.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let x = normalised_input(x, &self.mean, &self.std)?;
        let features = self.encoder.forward_features(&x, train)?;
        self.decoder.forward(&features)
    }
}

impl ModuleT for ResNetUNet {
    fn forward_t(&self, x: &Tensor, train: bool) -> candle::Result<Tensor> {
        ResNetUNet::forward_t(self, x, train).map_err(|e| match e {
            Error::Candle(e) => e,
            other => candle::Error::Msg(other.to_string()),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::{DType, Device};

    #[test]
    fn output_matches_input_size_non_square() {
        let vb = VarBuilder::zeros(DType::F32, &Device::Cpu);
        let cfg = UNetConfig { encoder: ResNetDepth::Resnet18, width_scale: 16 };
        let model = ResNetUNet::new(cfg, vb).unwrap();
        let x = Tensor::zeros((2, 3, 64, 96), DType::F32, &Device::Cpu).unwrap();
        assert_eq!(model.forward_t(&x, false).unwrap().dims(), &[2, 1, 64, 96]);
        let bad = Tensor::zeros((1, 3, 48, 64), DType::F32, &Device::Cpu).unwrap();
        assert!(model.forward_t(&bad, false).is_err());
    }

    #[test]
    fn widths_and_config_serde() {
        let cfg = UNetConfig { encoder: ResNetDepth::Resnet50, width_scale: 4 };
        assert_eq!(cfg.decoder_widths().unwrap(), [256, 128, 64, 32, 16]);
        assert!(UNetConfig { width_scale: 0, ..cfg }.decoder_widths().is_err());
        let parsed: UNetConfig = serde_json::from_str(r#"{"encoder": "resnet34"}"#).unwrap();
        assert_eq!(parsed, UNetConfig { encoder: ResNetDepth::Resnet34, width_scale: 1 });
    }
}
