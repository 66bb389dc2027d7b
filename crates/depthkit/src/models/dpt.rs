//! The DPT neck and depth head of Depth Anything V2, in the Hugging Face (`*-hf`) layout.
//!
//! Paper: Ranftl et al., "Vision Transformers for Dense Prediction" (2021); Yang et al.,
//! "Depth Anything V2" (2024). Reference: transformers 5.27.1
//! `models/depth_anything/modeling_depth_anything.py`, restated in
//! `docs/reference/depth-anything-v2.md` §4.6–§4.9.
//!
//! Names: `neck.reassemble_stage.layers.{j}.{projection,resize}`, `neck.convs.{j}`,
//! `neck.fusion_stage.layers.{k}.{projection,residual_layer1,residual_layer2}.convolution{1,2}`,
//! `head.conv{1,2,3}`. All sizes come from the input's patch grid, never from constants.

use crate::Result;
use candle::Tensor;
use candle_nn::{Conv2dConfig, ConvTranspose2dConfig, VarBuilder};

use super::config::{DepthAnythingConfig, DepthKind};
use super::interp;
use crate::ops::{profile, Conv2d, ConvTranspose2d, Precision};

/// A conv layer ([`Conv2d::forward_fused`], no activation), timed as `name` when profiling.
fn conv_fwd(c: &Conv2d, x: &Tensor, name: &'static str) -> candle::Result<Tensor> {
    conv_act(c, x, name, false)
}

/// [`conv_fwd`], then a ReLU if `relu`: bias and ReLU applied inside the convolution where the
/// kernels allow ([`Conv2d::forward_fused`]).
fn conv_act(c: &Conv2d, x: &Tensor, name: &'static str, relu: bool) -> candle::Result<Tensor> {
    let _s = if profile::enabled() {
        let (co, ci, kh, kw) = c.weight().dims4()?;
        let (b, _, h, w) = x.dims4()?;
        let (st, p) = (c.config().stride, c.config().padding);
        let st = st.max(1);
        let (ho, wo) =
            ((h + 2 * p).saturating_sub(kh) / st + 1, (w + 2 * p).saturating_sub(kw) / st + 1);
        Some(profile::scope(name, 2.0 * (b * co * ci * kh * kw * ho * wo) as f64))
    } else {
        None
    };
    c.forward_fused(x, relu)
}

fn conv(
    c_in: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    padding: usize,
    bias: bool,
    vb: VarBuilder,
) -> candle::Result<Conv2d> {
    let cfg = Conv2dConfig { stride, padding, ..Default::default() };
    Conv2d::load(vb, c_in, c_out, k, cfg, bias)
}

/// How a reassemble layer changes the resolution of its feature map.
#[derive(Debug, Clone)]
enum Resize {
    /// Factor > 1: a transposed convolution with kernel = stride = factor.
    Up(ConvTranspose2d),
    /// Factor 1.
    Identity,
    /// Factor < 1: a 3×3 convolution with stride 1/factor, padding 1.
    Down(Conv2d),
}

/// Projects one backbone stage to `N_j` channels and resizes it.
#[derive(Debug, Clone)]
struct ReassembleLayer {
    projection: Conv2d,
    resize: Resize,
}

impl ReassembleLayer {
    fn new(d: usize, channels: usize, factor: f64, vb: VarBuilder) -> Result<Self> {
        let projection = conv(d, channels, 1, 1, 0, true, vb.pp("projection"))?;
        let resize = if factor > 1.0 {
            let k = factor.round() as usize;
            let cfg = ConvTranspose2dConfig { stride: k, ..Default::default() };
            Resize::Up(ConvTranspose2d::load(vb.pp("resize"), channels, channels, k, cfg)?)
        } else if factor == 1.0 {
            Resize::Identity
        } else if factor > 0.0 {
            let stride = (1.0 / factor).round() as usize;
            Resize::Down(conv(channels, channels, 3, stride, 1, true, vb.pp("resize"))?)
        } else {
            return Err(crate::Error::bad_input(format!(
                "reassemble factor {factor} must be positive"
            )));
        };
        Ok(Self { projection, resize })
    }

    /// The upsampling transposed convolution's product runs at `precision`.
    ///
    /// # Shapes
    /// tokens [B, 1 + gh·gw, D] → [B, N_j, gh·f, gw·f].
    fn forward(
        &self,
        tokens: &Tensor,
        gh: usize,
        gw: usize,
        precision: Precision,
    ) -> candle::Result<Tensor> {
        let (b, t, d) = tokens.dims3()?;
        let x = tokens.narrow(1, 1, t - 1)?; // drop CLS: [B, gh·gw, D]
        let x = x.reshape((b, gh, gw, d))?.permute((0, 3, 1, 2))?.contiguous()?; // [B, D, gh, gw]
        let x = conv_fwd(&self.projection, &x, "dpt.reassemble.projection (conv 1x1)")?;
        match &self.resize {
            Resize::Up(c) => {
                let flops = 2.0 * c.macs(&x)? as f64;
                let _s = profile::scope("dpt.reassemble.resize up (convT k=s)", flops);
                c.forward_at(&x, precision)
            }
            Resize::Identity => Ok(x),
            Resize::Down(c) => conv_fwd(c, &x, "dpt.reassemble.resize down (conv 3x3/2)"),
        }
    }
}

/// Pre-activation residual unit: `conv2(relu(conv1(relu(x)))) + x`.
#[derive(Debug, Clone)]
struct ResidualUnit {
    convolution1: Conv2d,
    convolution2: Conv2d,
}

impl ResidualUnit {
    fn new(f: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            convolution1: conv(f, f, 3, 1, 1, true, vb.pp("convolution1"))?,
            convolution2: conv(f, f, 3, 1, 1, true, vb.pp("convolution2"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> candle::Result<Tensor> {
        let h = conv_act(
            &self.convolution1,
            &crate::ops::relu(x)?,
            "dpt.fusion.residual (conv 3x3)",
            true,
        )?;
        let h = conv_fwd(&self.convolution2, &h, "dpt.fusion.residual (conv 3x3)")?;
        h + x
    }
}

/// One fusion layer: merge a skip, refine, upsample (bilinear, align_corners), project.
#[derive(Debug, Clone)]
struct FusionLayer {
    projection: Conv2d,
    /// Refines the skip input. Present in every checkpoint, unused by the first layer.
    residual_layer1: ResidualUnit,
    residual_layer2: ResidualUnit,
}

impl FusionLayer {
    fn new(f: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            projection: conv(f, f, 1, 1, 0, true, vb.pp("projection"))?,
            residual_layer1: ResidualUnit::new(f, vb.pp("residual_layer1"))?,
            residual_layer2: ResidualUnit::new(f, vb.pp("residual_layer2"))?,
        })
    }

    /// `out_hw` is the next skip's spatial size; `None` doubles the size.
    ///
    /// # Shapes
    /// x [B, F, h, w], skip [B, F, h, w] → [B, F, out_h, out_w].
    fn forward(
        &self,
        x: &Tensor,
        skip: Option<&Tensor>,
        out_hw: Option<(usize, usize)>,
    ) -> candle::Result<Tensor> {
        let h = match skip {
            Some(s) => (x + self.residual_layer1.forward(s)?)?,
            None => x.clone(),
        };
        let h = self.residual_layer2.forward(&h)?;
        let (_, _, hh, hw) = h.dims4()?;
        let (oh, ow) = out_hw.unwrap_or((2 * hh, 2 * hw));
        // The reference projects after upsampling. The two commute: the 1×1 convolution mixes
        // channels pixel by pixel, the upsampling mixes pixels channel by channel with weights
        // that sum to 1 (so the bias passes through), hence projecting first (at a quarter of
        // the pixels when the upsampling doubles the size) gives the same map up to rounding
        // (parity tests unchanged).
        let h = conv_fwd(&self.projection, &h, "dpt.fusion.projection (conv 1x1)")?;
        let _s = profile::scope("dpt.fusion.upsample (bilinear)", 0.0);
        interp::upsample_bilinear_ac(&h, oh, ow)
    }
}

/// Reassemble stage, neck convolutions and fusion stage.
#[derive(Debug, Clone)]
pub struct Neck {
    reassemble: Vec<ReassembleLayer>,
    convs: Vec<Conv2d>,
    fusion: Vec<FusionLayer>,
    /// Of the upsampling transposed convolutions, which are matrix products.
    precision: Precision,
}

impl Neck {
    /// Builds the neck under `vb` (the `neck.` prefix).
    pub fn new(cfg: &DepthAnythingConfig, vb: VarBuilder) -> Result<Self> {
        let n = cfg.neck_hidden_sizes.len();
        if cfg.reassemble_factors.len() != n {
            return Err(crate::Error::bad_input(format!(
                "reassemble_factors has {} entries but neck_hidden_sizes has {n}",
                cfg.reassemble_factors.len()
            )));
        }
        let d = cfg.reassemble_hidden_size;
        let f = cfg.fusion_hidden_size;
        let rvb = vb.pp("reassemble_stage.layers");
        let reassemble = cfg
            .neck_hidden_sizes
            .iter()
            .zip(&cfg.reassemble_factors)
            .enumerate()
            .map(|(j, (&c, &factor))| ReassembleLayer::new(d, c, factor, rvb.pp(j)))
            .collect::<Result<Vec<_>>>()?;
        let convs = cfg
            .neck_hidden_sizes
            .iter()
            .enumerate()
            .map(|(j, &c)| conv(c, f, 3, 1, 1, false, vb.pp(format!("convs.{j}"))))
            .collect::<candle::Result<Vec<_>>>()?;
        let fusion = (0..n)
            .map(|k| FusionLayer::new(f, vb.pp(format!("fusion_stage.layers.{k}"))))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { reassemble, convs, fusion, precision: Precision::F32 })
    }

    /// Sets the precision of the matrix products: the reassemble stage's `k = s` transposed
    /// convolutions (one matmul each); the other convolutions stay f32.
    pub fn set_precision(&mut self, p: Precision) {
        self.precision = p;
    }

    /// # Shapes
    /// stages: [B, 1 + gh·gw, D] each → the finest fused map [B, F, 8·gh, 8·gw]
    /// (for the default factors).
    pub fn forward(&self, stages: &[Tensor], gh: usize, gw: usize) -> candle::Result<Tensor> {
        let features = self
            .reassemble(stages, gh, gw)?
            .iter()
            .enumerate()
            .map(|(j, x)| self.project(j, x))
            .collect::<candle::Result<Vec<_>>>()?;
        // Coarsest first: features[n-1] (stride 28) ... features[0] (stride 3.5).
        let n = features.len();
        let mut fused: Option<Tensor> = None;
        for k in 0..n {
            let next = (k + 1 < n).then(|| &features[n - 2 - k]);
            fused = Some(self.fuse(k, fused.as_ref(), &features[n - 1 - k], next)?);
        }
        fused.ok_or_else(|| candle::Error::msg("the neck has no fusion layers"))
    }

    /// The reassemble stage alone: each backbone stage projected and resized (the original
    /// code's `projects` and `resize_layers`), before the neck convolutions.
    ///
    /// # Shapes
    /// stages: [B, 1 + gh·gw, D] each → [B, N_j, gh·f_j, gw·f_j] each.
    pub fn reassemble(
        &self,
        stages: &[Tensor],
        gh: usize,
        gw: usize,
    ) -> candle::Result<Vec<Tensor>> {
        if stages.len() != self.reassemble.len() {
            candle::bail!(
                "the neck takes {} backbone stages, got {}",
                self.reassemble.len(),
                stages.len()
            );
        }
        stages
            .iter()
            .zip(&self.reassemble)
            .map(|(s, r)| r.forward(s, gh, gw, self.precision))
            .collect()
    }

    /// Neck convolution `j` (the original `scratch.layer{j+1}_rn`): N_j → F channels.
    pub fn project(&self, j: usize, x: &Tensor) -> candle::Result<Tensor> {
        let c = self.convs.get(j).ok_or_else(|| candle::Error::msg(format!("no neck conv {j}")))?;
        conv_fwd(c, x, "dpt.neck.convs (conv 3x3)")
    }

    /// Fusion layer `k` (the original `scratch.refinenet{n−k}`): `prev` (none for the first)
    /// plus the refined `skip`, resized to `next`'s size (doubled when there is none).
    ///
    /// # Shapes
    /// prev, skip: [B, F, h, w] → [B, F, h', w'].
    pub fn fuse(
        &self,
        k: usize,
        prev: Option<&Tensor>,
        skip: &Tensor,
        next: Option<&Tensor>,
    ) -> candle::Result<Tensor> {
        let layer =
            self.fusion.get(k).ok_or_else(|| candle::Error::msg(format!("no fusion layer {k}")))?;
        let out_hw = match next {
            Some(t) => {
                let (_, _, h, w) = t.dims4()?;
                Some((h, w))
            }
            None => None,
        };
        match prev {
            None => layer.forward(skip, None, out_hw),
            Some(p) => layer.forward(p, Some(skip), out_hw),
        }
    }
}

/// The depth head: conv, upsample to the patch grid × patch size, conv + ReLU, 1×1 conv,
/// ReLU (relative) or sigmoid (metric), times `max_depth`.
#[derive(Debug, Clone)]
pub struct Head {
    conv1: Conv2d,
    conv2: Conv2d,
    conv3: Conv2d,
    kind: DepthKind,
    max_depth: f64,
    patch_size: usize,
}

impl Head {
    /// Builds the head under `vb` (the `head.` prefix).
    pub fn new(cfg: &DepthAnythingConfig, vb: VarBuilder) -> Result<Self> {
        let f = cfg.fusion_hidden_size;
        let half = f / 2;
        Ok(Self {
            conv1: conv(f, half, 3, 1, 1, true, vb.pp("conv1"))?,
            conv2: conv(half, cfg.head_hidden_size, 3, 1, 1, true, vb.pp("conv2"))?,
            conv3: conv(cfg.head_hidden_size, 1, 1, 1, 0, true, vb.pp("conv3"))?,
            kind: cfg.kind(),
            max_depth: cfg.resolved_max_depth(),
            patch_size: cfg.patch_size,
        })
    }

    /// # Shapes
    /// [B, F, h, w] → [B, patch·gh, patch·gw].
    pub fn forward(&self, x: &Tensor, gh: usize, gw: usize) -> candle::Result<Tensor> {
        let x = conv_fwd(&self.conv1, x, "dpt.head.conv1 (conv 3x3)")?;
        let x = {
            let _s = profile::scope("dpt.head.upsample (bilinear)", 0.0);
            interp::upsample_bilinear_ac(&x, gh * self.patch_size, gw * self.patch_size)?
        };
        let x = conv_act(&self.conv2, &x, "dpt.head.conv2 (conv 3x3)", true)?;
        let x = conv_fwd(&self.conv3, &x, "dpt.head.conv3 (conv 1x1)")?;
        let x = match self.kind {
            DepthKind::Relative => crate::ops::relu(&x)?,
            DepthKind::Metric => candle_nn::ops::sigmoid(&x)?,
        };
        let x = if self.max_depth == 1.0 { x } else { (x * self.max_depth)? };
        x.squeeze(1)
    }
}
