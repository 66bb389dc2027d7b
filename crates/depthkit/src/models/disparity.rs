//! The tutorial's U-Net as Monodepth's disparity network: the same ResNet encoder and decoder
//! stages as [`ResNetUNet`](super::unet::ResNetUNet), with a disparity head at several decoder
//! scales instead of the one log-depth head.
//!
//! Each head (`decoder.disp.{i}`, `i = 0` at full resolution, then ½, ¼, ⅛) is a 3×3 conv to
//! two channels, the left and the right view's disparity, through `max_disp · sigmoid`, as
//! Monodepth's `get_disp` (0.3): disparities in fractions of the image width
//! (`stereo::selfsup`'s units). The heads read the outputs of decoder stages 4, 3, 2 and 1.
//! Monodepth also feeds each upsampled coarser disparity into the next decoder stage; this
//! network does not (the decoder is the tutorial's, unchanged). Its stages use ReLU, the
//! tutorial's, or ELU as Monodepth's and Monodepth2's ([`DisparityUNet::with_decoder_elu`]).
//!
//! Parameter names: `encoder.*` (torchvision), `decoder.stages.{0..4}.conv{1,2}`,
//! `decoder.disp.{i}`; no `decoder.head`.

use candle::{ModuleT, Tensor};
use candle_nn::VarBuilder;

use super::resnet::{ResNet, ResNetConfig};
use super::unet::{
    conv_keras, normalised_input, DecoderStage, UNetConfig, IMAGENET_MEAN, IMAGENET_STD,
};
use crate::ops::Conv2d;
use crate::{Error, Result};

/// The most output scales (full resolution, ½, ¼, ⅛: Monodepth's four).
pub const MAX_DISP_SCALES: usize = 4;

/// ResNet encoder + U-Net decoder + disparity heads.
#[derive(Debug, Clone)]
pub struct DisparityUNet {
    encoder: ResNet,
    stages: Vec<DecoderStage>,
    heads: Vec<Conv2d>,
    config: UNetConfig,
    max_disp: f64,
    decoder_elu: bool,
    mean: Tensor,
    std: Tensor,
}

impl DisparityUNet {
    /// Builds the network from `vb` with `scales` heads (1 to [`MAX_DISP_SCALES`]) and the
    /// sigmoid scaled by `max_disp` (a fraction of the width, in (0, 1]).
    ///
    /// # Errors
    /// A bad `scales`, `max_disp` or `config`, or tensors `vb` cannot give.
    pub fn new(config: UNetConfig, scales: usize, max_disp: f64, vb: VarBuilder) -> Result<Self> {
        if !(1..=MAX_DISP_SCALES).contains(&scales) {
            return Err(Error::bad_input(format!(
                "disparity scales must be between 1 and {MAX_DISP_SCALES}, got {scales}"
            )));
        }
        if !(max_disp.is_finite() && max_disp > 0.0 && max_disp <= 1.0) {
            return Err(Error::bad_input(format!(
                "the largest disparity must be a fraction of the width in (0, 1], got {max_disp}"
            )));
        }
        let widths = config.decoder_widths()?;
        let enc = config.encoder.feature_channels();
        let encoder = ResNet::new(
            ResNetConfig { depth: config.encoder, num_classes: None },
            vb.pp("encoder"),
        )?;
        let dvb = vb.pp("decoder");
        // Skips per stage: layer3, layer2, layer1, stem, none (as the U-Net's decoder).
        let skips = [enc[3], enc[2], enc[1], enc[0], 0];
        let mut c_prev = enc[4];
        let mut stages = Vec::with_capacity(5);
        for (i, (&width, &skip)) in widths.iter().zip(skips.iter()).enumerate() {
            stages.push(DecoderStage::new(
                dvb.pp("stages").pp(i.to_string()),
                c_prev + skip,
                width,
            )?);
            c_prev = width;
        }
        let heads = (0..scales)
            .map(|i| conv_keras(dvb.pp("disp").pp(i.to_string()), widths[4 - i], 2, 3))
            .collect::<Result<Vec<_>>>()?;
        let mean = Tensor::new(&IMAGENET_MEAN, vb.device())?
            .to_dtype(vb.dtype())?
            .reshape((1, 3, 1, 1))?;
        let std =
            Tensor::new(&IMAGENET_STD, vb.device())?.to_dtype(vb.dtype())?.reshape((1, 3, 1, 1))?;
        Ok(Self { encoder, stages, heads, config, max_disp, decoder_elu: false, mean, std })
    }

    /// The network with ELU (`elu`) or ReLU (the default, the tutorial's) after the decoder's
    /// convolutions: the same parameters either way.
    pub fn with_decoder_elu(self, elu: bool) -> Self {
        Self { decoder_elu: elu, ..self }
    }

    /// The encoder and decoder configuration.
    pub fn config(&self) -> &UNetConfig {
        &self.config
    }

    /// The number of output scales.
    pub fn scales(&self) -> usize {
        self.heads.len()
    }

    /// The disparities of both views at every scale, finest first. `train` selects
    /// BatchNorm's mode.
    ///
    /// # Shapes
    /// `x`: `[b, 3, h, w]` RGB in `[0, 1]` (the left view), `h` and `w` multiples of 32 →
    /// `[b, 2, h / 2^i, w / 2^i]` for `i` in `0..scales` (channel 0 the left view's, 1 the
    /// right view's), in `(0, max_disp)`.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let x = normalised_input(x, &self.mean, &self.std)?;
        let f = self.encoder.forward_features(&x, train)?;
        let skips = [Some(&f.layer3), Some(&f.layer2), Some(&f.layer1), Some(&f.stem), None];
        let mut y = f.layer4.clone();
        let mut outs = Vec::with_capacity(5);
        for (stage, skip) in self.stages.iter().zip(skips) {
            y = stage.forward_with(&y, skip, self.decoder_elu)?;
            outs.push(y.clone());
        }
        let mut disps = Vec::with_capacity(self.heads.len());
        for (i, head) in self.heads.iter().enumerate() {
            let logits = head.forward(&outs[4 - i])?;
            disps.push(candle_nn::ops::sigmoid(&logits)?.affine(self.max_disp, 0.0)?);
        }
        Ok(disps)
    }

    /// The left view's disparity at full resolution.
    ///
    /// # Shapes
    /// `x`: `[b, 3, h, w]` → `[b, 1, h, w]`.
    pub fn left_disparity(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        Ok(self.forward_t(x, train)?[0].narrow(1, 0, 1)?)
    }
}

impl ModuleT for DisparityUNet {
    /// The left view's full-resolution disparity.
    fn forward_t(&self, x: &Tensor, train: bool) -> candle::Result<Tensor> {
        self.left_disparity(x, train).map_err(|e| match e {
            Error::Candle(e) => e,
            other => candle::Error::Msg(other.to_string()),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::resnet::ResNetDepth;
    use candle::{DType, Device};

    #[test]
    fn scales_shapes_and_range() {
        let varmap = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let cfg = UNetConfig { encoder: ResNetDepth::Resnet18, width_scale: 16 };
        let model = DisparityUNet::new(cfg, 4, 0.3, vb).unwrap();
        let x = Tensor::rand(0f32, 1f32, (2, 3, 64, 96), &Device::Cpu).unwrap();
        let d = model.forward_t(&x, true).unwrap();
        let dims: Vec<Vec<usize>> = d.iter().map(|t| t.dims().to_vec()).collect();
        assert_eq!(dims, [[2, 2, 64, 96], [2, 2, 32, 48], [2, 2, 16, 24], [2, 2, 8, 12]]);
        for t in &d {
            let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert!(v.iter().all(|&x| x > 0.0 && x < 0.3), "outside (0, 0.3)");
        }
        let names: Vec<String> = varmap.data().lock().unwrap().keys().cloned().collect();
        assert!(names.iter().any(|n| n == "decoder.disp.3.weight"));
        assert!(!names.iter().any(|n| n.starts_with("decoder.head")));
        let vb = VarBuilder::zeros(DType::F32, &Device::Cpu);
        assert!(DisparityUNet::new(cfg, 5, 0.3, vb.clone()).is_err());
        assert!(DisparityUNet::new(cfg, 4, 1.5, vb).is_err());
    }
}
