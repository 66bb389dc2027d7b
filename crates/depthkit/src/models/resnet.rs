//! ResNet-18/34/50 encoder with torchvision parameter names.
//!
//! He et al., "Deep Residual Learning for Image Recognition" (2015),
//! <https://arxiv.org/abs/1512.03385>; the layout is torchvision's
//! (`torchvision/models/resnet.py`, "ResNet v1.5": the stride of a bottleneck sits on its 3×3
//! conv). Parameter names are torchvision's, so a torchvision or timm `resnet50.tv_in1k` state
//! dict loads as is:
//! `conv1`, `bn1`, `layer{1..4}.{j}.{conv1,bn1,conv2,bn2[,conv3,bn3]}`,
//! `layer{k}.0.downsample.{0,1}`, and the optional classifier `fc`.
//! (`bn*.num_batches_tracked` buffers in a torchvision file are not used.)
//!
//! [`ResNet::forward_features`] returns the five feature maps a U-Net needs: the stem ReLU
//! (stride 2) and `layer1..4` (strides 4, 8, 16, 32).
//!
//! BatchNorm is candle-nn's [`BatchNorm`] through [`ModuleT`]: with `train = true` it
//! normalises with the batch statistics (biased variance) and updates the running statistics in
//! place (`momentum = 0.1`, unbiased variance, as PyTorch); with `train = false` it uses the
//! running statistics. Running statistics are variables of the [`candle_nn::VarMap`] a model was
//! built from but get no gradient, so an optimiser leaves them alone.
//!
//! Fresh weights follow torchvision's initialisation: Kaiming normal (fan-out, ReLU) for convs,
//! BatchNorm weight 1 and bias 0, running mean 0 and variance 1; `fc` as `nn.Linear`.

use candle::{DType, Module, ModuleT, Tensor};
use candle_nn::init::{FanInOut, NonLinearity, NormalOrUniform};
use candle_nn::{BatchNorm, BatchNormConfig, Conv2dConfig, Init, Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::ops::{max_pool2d, Conv2d};
use crate::{Error, Result};

/// Which ResNet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ResNetDepth {
    /// BasicBlocks `[2, 2, 2, 2]`, features 64/64/128/256/512.
    Resnet18,
    /// BasicBlocks `[3, 4, 6, 3]`, features 64/64/128/256/512.
    Resnet34,
    /// Bottlenecks `[3, 4, 6, 3]`, features 64/256/512/1024/2048.
    Resnet50,
}

impl ResNetDepth {
    /// Number of residual blocks in `layer1..4`.
    pub fn blocks(self) -> [usize; 4] {
        match self {
            ResNetDepth::Resnet18 => [2, 2, 2, 2],
            ResNetDepth::Resnet34 | ResNetDepth::Resnet50 => [3, 4, 6, 3],
        }
    }

    /// Whether the blocks are bottlenecks (expansion 4) rather than basic blocks.
    pub fn is_bottleneck(self) -> bool {
        matches!(self, ResNetDepth::Resnet50)
    }

    /// Channels of the five feature maps of [`ResNet::forward_features`]:
    /// stem, layer1, layer2, layer3, layer4.
    pub fn feature_channels(self) -> [usize; 5] {
        if self.is_bottleneck() {
            [64, 256, 512, 1024, 2048]
        } else {
            [64, 64, 128, 256, 512]
        }
    }

    /// The name used in configs and on the command line (`resnet50`).
    pub fn name(self) -> &'static str {
        match self {
            ResNetDepth::Resnet18 => "resnet18",
            ResNetDepth::Resnet34 => "resnet34",
            ResNetDepth::Resnet50 => "resnet50",
        }
    }
}

impl std::str::FromStr for ResNetDepth {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "resnet18" | "18" => Ok(ResNetDepth::Resnet18),
            "resnet34" | "34" => Ok(ResNetDepth::Resnet34),
            "resnet50" | "50" => Ok(ResNetDepth::Resnet50),
            _ => Err(Error::bad_input(format!(
                "unknown encoder {s:?}: expected resnet18, resnet34 or resnet50"
            ))),
        }
    }
}

/// ResNet configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ResNetConfig {
    /// The variant.
    pub depth: ResNetDepth,
    /// Build the classifier `fc` with this many classes (1000 for ImageNet); `None` for an
    /// encoder only.
    #[serde(default)]
    pub num_classes: Option<usize>,
}

/// The five feature maps of a ResNet.
///
/// # Shapes
/// For an input `[b, 3, h, w]` and channels `c = depth.feature_channels()`:
/// `stem` `[b, c0, h/2, w/2]`, `layer1` `[b, c1, h/4, w/4]`, `layer2` `[b, c2, h/8, w/8]`,
/// `layer3` `[b, c3, h/16, w/16]`, `layer4` `[b, c4, h/32, w/32]` (sizes rounded up).
#[derive(Debug, Clone)]
pub struct ResNetFeatures {
    /// After `conv1`, `bn1`, ReLU (before the max-pool), stride 2.
    pub stem: Tensor,
    /// Output of `layer1`, stride 4.
    pub layer1: Tensor,
    /// Output of `layer2`, stride 8.
    pub layer2: Tensor,
    /// Output of `layer3`, stride 16.
    pub layer3: Tensor,
    /// Output of `layer4`, stride 32.
    pub layer4: Tensor,
}

/// A bias-free conv with torchvision's init (Kaiming normal, fan-out, ReLU).
fn conv(
    vb: VarBuilder,
    c_in: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    padding: usize,
) -> Result<Conv2d> {
    let init = Init::Kaiming {
        dist: NormalOrUniform::Normal,
        fan: FanInOut::FanOut,
        non_linearity: NonLinearity::ReLU,
    };
    let weight = vb.get_with_hints((c_out, c_in, k, k), "weight", init)?;
    let cfg = Conv2dConfig { stride, padding, ..Default::default() };
    Ok(Conv2d::new(weight, None, cfg))
}

fn bn(vb: VarBuilder, c: usize) -> Result<BatchNorm> {
    let cfg = BatchNormConfig { eps: 1e-5, momentum: 0.1, ..Default::default() };
    Ok(candle_nn::batch_norm(c, cfg, vb)?)
}

/// BatchNorm (then a ReLU if `relu`) with PyTorch's guard: training needs more than one value
/// per channel. In training mode on f32 CPU tensors, one fused op ([`crate::ops::batch_norm_train`]).
fn bn_t(bn: &BatchNorm, x: &Tensor, train: bool, relu: bool) -> Result<Tensor> {
    if train {
        let c = x.dim(1)?;
        if x.elem_count() <= c {
            return Err(Error::bad_input(format!(
                "BatchNorm in training mode needs more than one value per channel, got input {:?}; \
                 use a larger batch or image",
                x.dims()
            )));
        }
    }
    if train {
        if let Some((w, b)) = bn.weight_and_bias() {
            if let Some((y, stats)) = crate::ops::batch_norm_train(x, w, b, bn.eps(), relu)? {
                update_running_stats(bn, &stats)?;
                return Ok(y);
            }
        }
    }
    let y = bn.forward_t(x, train)?;
    Ok(if relu { y.relu()? } else { y })
}

/// PyTorch's running averages after a training-mode batch: `r ← (1 − m)·r + m·s`, with the
/// unbiased variance `var · n / (n − 1)` (what candle's `forward_train` does too).
fn update_running_stats(bn: &BatchNorm, stats: &crate::ops::BatchStats) -> Result<()> {
    let m = bn.momentum();
    let n = stats.count as f64;
    let unbias = if stats.count > 1 { n / (n - 1.0) } else { 1.0 };
    for (running, batch, factor) in
        [(bn.running_mean(), &stats.mean, 1.0), (bn.running_var(), &stats.var, unbias)]
    {
        let old = running.to_dtype(DType::F32)?.to_vec1::<f32>()?;
        let new: Vec<f32> = old
            .iter()
            .zip(batch)
            .map(|(&r, &s)| ((1.0 - m) * r as f64 + m * factor * s as f64) as f32)
            .collect();
        let new = Tensor::from_vec(new, old.len(), running.device())?.to_dtype(running.dtype())?;
        candle::Var::from_tensor(running)?.set(&new)?;
    }
    Ok(())
}

/// `downsample`: 1×1 conv (`0`) + BatchNorm (`1`) on the shortcut.
#[derive(Debug, Clone)]
struct Downsample {
    conv: Conv2d,
    bn: BatchNorm,
}

impl Downsample {
    fn new(vb: VarBuilder, c_in: usize, c_out: usize, stride: usize) -> Result<Self> {
        Ok(Self { conv: conv(vb.pp("0"), c_in, c_out, 1, stride, 0)?, bn: bn(vb.pp("1"), c_out)? })
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        bn_t(&self.bn, &self.conv.forward(x)?, train, false)
    }
}

/// One residual block: basic (two 3×3) or bottleneck (1×1, 3×3 with the stride, 1×1 ×4).
#[derive(Debug, Clone)]
struct Block {
    conv1: Conv2d,
    bn1: BatchNorm,
    conv2: Conv2d,
    bn2: BatchNorm,
    /// Only in bottlenecks.
    conv3: Option<(Conv2d, BatchNorm)>,
    downsample: Option<Downsample>,
}

impl Block {
    fn new(
        vb: VarBuilder,
        bottleneck: bool,
        c_in: usize,
        planes: usize,
        stride: usize,
    ) -> Result<Self> {
        let expansion = if bottleneck { 4 } else { 1 };
        let c_out = planes * expansion;
        let downsample = if stride != 1 || c_in != c_out {
            Some(Downsample::new(vb.pp("downsample"), c_in, c_out, stride)?)
        } else {
            None
        };
        if bottleneck {
            Ok(Self {
                conv1: conv(vb.pp("conv1"), c_in, planes, 1, 1, 0)?,
                bn1: bn(vb.pp("bn1"), planes)?,
                conv2: conv(vb.pp("conv2"), planes, planes, 3, stride, 1)?,
                bn2: bn(vb.pp("bn2"), planes)?,
                conv3: Some((
                    conv(vb.pp("conv3"), planes, c_out, 1, 1, 0)?,
                    bn(vb.pp("bn3"), c_out)?,
                )),
                downsample,
            })
        } else {
            Ok(Self {
                conv1: conv(vb.pp("conv1"), c_in, planes, 3, stride, 1)?,
                bn1: bn(vb.pp("bn1"), planes)?,
                conv2: conv(vb.pp("conv2"), planes, planes, 3, 1, 1)?,
                bn2: bn(vb.pp("bn2"), planes)?,
                conv3: None,
                downsample,
            })
        }
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = bn_t(&self.bn1, &self.conv1.forward(x)?, train, true)?;
        let y = match &self.conv3 {
            Some((conv3, bn3)) => {
                let y = bn_t(&self.bn2, &self.conv2.forward(&y)?, train, true)?;
                bn_t(bn3, &conv3.forward(&y)?, train, false)?
            }
            None => bn_t(&self.bn2, &self.conv2.forward(&y)?, train, false)?,
        };
        let shortcut = match &self.downsample {
            Some(d) => d.forward_t(x, train)?,
            None => x.clone(),
        };
        Ok(crate::ops::add_relu(&y, &shortcut)?)
    }
}

/// A torchvision ResNet (18, 34 or 50) exposing its intermediate features.
#[derive(Debug, Clone)]
pub struct ResNet {
    conv1: Conv2d,
    bn1: BatchNorm,
    layers: [Vec<Block>; 4],
    fc: Option<Linear>,
    config: ResNetConfig,
}

impl ResNet {
    /// Builds the network from `vb` (a checkpoint, or a [`candle_nn::VarMap`] for fresh
    /// weights), with torchvision names relative to `vb`'s prefix.
    pub fn new(config: ResNetConfig, vb: VarBuilder) -> Result<Self> {
        let depth = config.depth;
        let bottleneck = depth.is_bottleneck();
        let expansion = if bottleneck { 4 } else { 1 };
        let conv1 = conv(vb.pp("conv1"), 3, 64, 7, 2, 3)?;
        let bn1 = bn(vb.pp("bn1"), 64)?;
        let mut c_in = 64;
        let mut layers: [Vec<Block>; 4] = Default::default();
        for (k, (layer, n_blocks)) in layers.iter_mut().zip(depth.blocks()).enumerate() {
            let planes = 64 << k;
            let vb_layer = vb.pp(format!("layer{}", k + 1));
            for j in 0..n_blocks {
                let stride = if j == 0 && k > 0 { 2 } else { 1 };
                layer.push(Block::new(
                    vb_layer.pp(j.to_string()),
                    bottleneck,
                    c_in,
                    planes,
                    stride,
                )?);
                c_in = planes * expansion;
            }
        }
        let fc = match config.num_classes {
            Some(n) => Some(linear_torch_init(c_in, n, vb.pp("fc"))?),
            None => None,
        };
        Ok(Self { conv1, bn1, layers, fc, config })
    }

    /// The configuration this network was built with.
    pub fn config(&self) -> &ResNetConfig {
        &self.config
    }

    /// The five feature maps (see [`ResNetFeatures`]). `train` selects BatchNorm's mode.
    ///
    /// # Shapes
    /// `x`: `[b, 3, h, w]` (already normalised); outputs as in [`ResNetFeatures`].
    pub fn forward_features(&self, x: &Tensor, train: bool) -> Result<ResNetFeatures> {
        let (_, c, _, _) = x.dims4().map_err(|_| {
            Error::bad_input(format!("ResNet input must be [b, 3, h, w], got {:?}", x.dims()))
        })?;
        if c != 3 {
            return Err(Error::bad_input(format!(
                "ResNet input must have 3 channels, got {:?}",
                x.dims()
            )));
        }
        let stem = bn_t(&self.bn1, &self.conv1.forward(x)?, train, true)?;
        let mut y = max_pool2d(&stem, 3, 2, 1)?;
        let mut outs = Vec::with_capacity(4);
        for layer in &self.layers {
            for block in layer {
                y = block.forward_t(&y, train)?;
            }
            outs.push(y.clone());
        }
        let mut outs = outs.into_iter();
        let mut next = || outs.next().ok_or_else(|| Error::bad_input("ResNet has four layers"));
        Ok(ResNetFeatures {
            stem,
            layer1: next()?,
            layer2: next()?,
            layer3: next()?,
            layer4: next()?,
        })
    }

    /// Classification logits: features, global average pool, `fc`.
    ///
    /// # Shapes
    /// `x`: `[b, 3, h, w]` → `[b, num_classes]`.
    ///
    /// # Errors
    /// If the network was built without `fc` (`num_classes: None`).
    pub fn forward_logits(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let fc = self
            .fc
            .as_ref()
            .ok_or_else(|| Error::bad_input("this ResNet was built without a classifier (fc)"))?;
        let f = self.forward_features(x, train)?;
        let pooled = f.layer4.mean((2, 3))?; // [b, c4]
        Ok(fc.forward(&pooled)?)
    }
}

impl ModuleT for ResNet {
    /// Logits when `fc` exists (see [`ResNet::forward_logits`]).
    fn forward_t(&self, x: &Tensor, train: bool) -> candle::Result<Tensor> {
        self.forward_logits(x, train).map_err(|e| match e {
            Error::Candle(e) => e,
            other => candle::Error::Msg(other.to_string()),
        })
    }
}

/// `nn.Linear`'s default init: weight and bias uniform in `±1/sqrt(fan_in)`.
fn linear_torch_init(c_in: usize, c_out: usize, vb: VarBuilder) -> Result<Linear> {
    let bound = 1.0 / (c_in as f64).sqrt();
    let init = Init::Uniform { lo: -bound, up: bound };
    let weight = vb.get_with_hints((c_out, c_in), "weight", init)?;
    let bias = vb.get_with_hints(c_out, "bias", init)?;
    Ok(Linear::new(weight, Some(bias)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::{DType, Device};

    #[test]
    fn feature_shapes_non_square() {
        for depth in [ResNetDepth::Resnet18, ResNetDepth::Resnet50] {
            let vb = VarBuilder::zeros(DType::F32, &Device::Cpu);
            let net = ResNet::new(ResNetConfig { depth, num_classes: Some(10) }, vb).unwrap();
            let x = Tensor::zeros((1, 3, 64, 96), DType::F32, &Device::Cpu).unwrap();
            let f = net.forward_features(&x, false).unwrap();
            let c = depth.feature_channels();
            assert_eq!(f.stem.dims(), &[1, c[0], 32, 48]);
            assert_eq!(f.layer1.dims(), &[1, c[1], 16, 24]);
            assert_eq!(f.layer2.dims(), &[1, c[2], 8, 12]);
            assert_eq!(f.layer3.dims(), &[1, c[3], 4, 6]);
            assert_eq!(f.layer4.dims(), &[1, c[4], 2, 3]);
            assert_eq!(net.forward_logits(&x, false).unwrap().dims(), &[1, 10]);
        }
    }

    #[test]
    fn no_fc_means_no_logits_and_bad_input_is_an_error() {
        let vb = VarBuilder::zeros(DType::F32, &Device::Cpu);
        let net = ResNet::new(ResNetConfig { depth: ResNetDepth::Resnet18, num_classes: None }, vb)
            .unwrap();
        let x = Tensor::zeros((1, 3, 32, 32), DType::F32, &Device::Cpu).unwrap();
        assert!(net.forward_logits(&x, false).is_err());
        let bad = Tensor::zeros((1, 1, 32, 32), DType::F32, &Device::Cpu).unwrap();
        assert!(net.forward_features(&bad, false).is_err());
        // One value per channel at layer4 in training mode: PyTorch refuses, so do we.
        assert!(net.forward_features(&x, true).is_err());
    }

    #[test]
    fn depth_names_parse() {
        assert_eq!("resnet50".parse::<ResNetDepth>().unwrap(), ResNetDepth::Resnet50);
        assert_eq!("34".parse::<ResNetDepth>().unwrap(), ResNetDepth::Resnet34);
        assert!("resnet101".parse::<ResNetDepth>().is_err());
        let json = serde_json::to_string(&ResNetDepth::Resnet18).unwrap();
        assert_eq!(json, "\"resnet18\"");
    }
}
