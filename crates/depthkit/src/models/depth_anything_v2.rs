//! Depth Anything V2 = DINOv2 backbone + DPT neck + depth head, built from `config.json`.
//!
//! Paper: Yang et al., "Depth Anything V2" (NeurIPS 2024), <https://arxiv.org/abs/2406.09414>.
//! Reference: transformers 5.27.1 `DepthAnythingForDepthEstimation` (the `depth-estimation`
//! pipeline's model) and the original repository `DepthAnything/Depth-Anything-V2`. The exact
//! behaviour this port reproduces is written up in `docs/reference/depth-anything-v2.md`.
//!
//! Command line: `depthkit predict --model depth-anything/Depth-Anything-V2-Small-hf image.jpg`.

use crate::ops::Precision;
use crate::Result;
use candle::{Module, Tensor};
use candle_nn::VarBuilder;

// Re-exported so that `models::depth_anything_v2::DepthAnythingConfig` keeps working.
use super::config::DepthAnythingConfig;
use super::dinov2::Dinov2;
use super::dpt::{Head, Neck};

/// The Depth Anything V2 network (`DepthAnythingForDepthEstimation`).
#[derive(Debug, Clone)]
pub struct DepthAnythingV2 {
    backbone: Dinov2,
    neck: Neck,
    head: Head,
    config: DepthAnythingConfig,
    precision: Precision,
}

impl DepthAnythingV2 {
    /// Builds the model from `config` with weights from `vb` (root of the `-hf` names).
    pub fn new(config: &DepthAnythingConfig, vb: VarBuilder) -> Result<Self> {
        let backbone = Dinov2::new(&config.backbone(), vb.pp("backbone"))?;
        let neck = Neck::new(config, vb.pp("neck"))?;
        let head = Head::new(config, vb.pp("head"))?;
        Ok(Self { backbone, neck, head, config: config.clone(), precision: Precision::F32 })
    }

    /// Recompute each encoder layer's activations in the backward instead of keeping them
    /// ([`super::dinov2::Dinov2::recompute_layers`]); the layers' weight gradients wait in `sink`.
    pub fn recompute_encoder(&mut self, sink: Option<crate::ops::recompute::GradSink>) {
        self.backbone.recompute_layers(sink);
    }

    /// The model with its matrix products (linear layers, attention, the neck's `k = s`
    /// transposed convolutions) at `precision`, resolved for this CPU: bf16 needs a bf16
    /// engine (AMX or AVX512-BF16) and is f32 without one. Convolutions, normalisation and
    /// activations stay f32. The weights are shared with `self`'s clones, and each layer packs
    /// them once per precision.
    pub fn with_precision(mut self, precision: Precision) -> Self {
        let p = precision.resolved();
        self.backbone.set_precision(p);
        self.neck.set_precision(p);
        self.precision = p;
        self
    }

    /// The precision of the matrix products (as resolved by [`Self::with_precision`]).
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// The configuration the model was built from.
    pub fn config(&self) -> &DepthAnythingConfig {
        &self.config
    }

    /// The raw model output (`outputs.predicted_depth`).
    ///
    /// Inputs whose sides are not multiples of the patch size are rejected (transformers would
    /// silently drop the remainder).
    ///
    /// # Shapes
    /// `pixel_values` [B, 3, H, W] (H, W multiples of 14) → [B, H, W].
    pub fn forward(&self, pixel_values: &Tensor) -> candle::Result<Tensor> {
        let (_b, c, h, w) = pixel_values.dims4()?;
        let p = self.config.patch_size;
        if c != 3 || h % p != 0 || w % p != 0 || h == 0 || w == 0 {
            candle::bail!(
                "pixel_values must be [B, 3, H, W] with H and W positive multiples of {p}, got {:?}",
                pixel_values.dims()
            );
        }
        let (gh, gw) = (h / p, w / p);
        let x = pixel_values.to_dtype(self.backbone.dtype())?;
        let stages = self.backbone.forward_features(&x)?;
        let fused = self.neck.forward(&stages, gh, gw)?;
        self.head.forward(&fused, gh, gw)
    }
}

impl Module for DepthAnythingV2 {
    fn forward(&self, xs: &Tensor) -> candle::Result<Tensor> {
        DepthAnythingV2::forward(self, xs)
    }
}
