//! The DINOv2 ViT backbone of Depth Anything V2, in the Hugging Face (`*-hf`) layout.
//!
//! Paper: Oquab et al., "DINOv2: Learning Robust Visual Features without Supervision" (2023).
//! Reference: transformers 5.27.1 `models/dinov2/modeling_dinov2.py`; the exact behaviour is
//! written up in `docs/reference/depth-anything-v2.md` §4.1–§4.5.
//!
//! Tensor names mirror the checkpoint: `embeddings.{cls_token, mask_token, position_embeddings,
//! patch_embeddings.projection}`, `encoder.layer.{i}.{norm1, attention.attention.{query,key,value},
//! attention.output.dense, layer_scale1.lambda1, norm2, mlp.fc1, mlp.fc2, layer_scale2.lambda1}`,
//! `layernorm`. (The transformers-5 spellings `q_proj/k_proj/v_proj/o_proj` are renamed to these at
//! load time, in [`crate::weights`].)

use crate::Result;
use candle::{DType, Module, Tensor, D};
use candle_nn::{Conv2dConfig, VarBuilder};

use super::config::BackboneConfig;
use super::interp;
use super::layers::LayerNorm;
use crate::ops::recompute::{recompute, Block, GradSink};
use crate::ops::{attention_qkv, profile, Activation, Conv2d, Linear, Precision};
use std::sync::Arc;

/// Patch embedding: a `patch × patch` convolution with stride `patch`.
#[derive(Debug, Clone)]
struct PatchEmbeddings {
    projection: Conv2d,
}

impl PatchEmbeddings {
    fn new(cfg: &BackboneConfig, vb: VarBuilder) -> Result<Self> {
        let conv_cfg = Conv2dConfig { stride: cfg.patch_size, ..Default::default() };
        let projection = Conv2d::load(
            vb.pp("projection"),
            cfg.num_channels,
            cfg.hidden_size,
            cfg.patch_size,
            conv_cfg,
            true,
        )?;
        Ok(Self { projection })
    }
}

/// Tokens, CLS token and (interpolated) position embeddings.
#[derive(Debug, Clone)]
struct Embeddings {
    cls_token: Tensor,
    /// Present in every checkpoint, never used at inference (no masked positions).
    _mask_token: Tensor,
    position_embeddings: Tensor,
    patch_embeddings: PatchEmbeddings,
    /// Side of the square grid the position table was trained for (37 for 518 px).
    grid: usize,
    /// `Some(offset)`: the original DINOv2 resize of the table (a scale factor of
    /// `(g + offset) / grid` per side) instead of transformers' resize to the size.
    scale_factor_offset: Option<f64>,
}

impl Embeddings {
    fn new(cfg: &BackboneConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden_size;
        let cls_token = vb.get((1, 1, d), "cls_token")?;
        let mask_token = vb.get((1, d), "mask_token")?;
        // The number of rows decides the grid; the config's image_size defaults to 224 and is
        // not to be trusted (`docs/reference/depth-anything-v2.md` §2.2), so read the table's own
        // shape.
        // A `VarMap` (training) cannot say a tensor's shape: there the table is transformers'
        // `1 + (image_size / patch_size)²` rows, and a held table of another shape is an error.
        let rows = match vb.get_unchecked("position_embeddings") {
            Ok(t) => t.dim(1)?,
            Err(_) => 1 + (cfg.image_size / cfg.patch_size.max(1)).pow(2),
        };
        let grid = isqrt(rows.saturating_sub(1));
        if rows == 0 || grid * grid + 1 != rows {
            return Err(crate::Error::bad_input(format!(
                "position_embeddings has {rows} rows; expected 1 + n² for a square grid of patches"
            )));
        }
        let position_embeddings = vb.get((1, rows, d), "position_embeddings")?;
        let patch_embeddings = PatchEmbeddings::new(cfg, vb.pp("patch_embeddings"))?;
        Ok(Self {
            cls_token,
            _mask_token: mask_token,
            position_embeddings,
            patch_embeddings,
            grid,
            scale_factor_offset: None,
        })
    }

    /// The position table for a `gh × gw` grid (`docs/reference/depth-anything-v2.md` §4.3):
    /// unchanged when the input is the square training size, otherwise bicubic-resized
    /// (A = −0.75, align_corners = False).
    fn interpolated_positions(&self, gh: usize, gw: usize, square: bool) -> candle::Result<Tensor> {
        let n0 = self.grid * self.grid;
        if gh * gw == n0 && square {
            return Ok(self.position_embeddings.clone());
        }
        let d = self.position_embeddings.dim(2)?;
        let cls = self.position_embeddings.narrow(1, 0, 1)?;
        let grid = self.position_embeddings.narrow(1, 1, n0)?.reshape((self.grid, self.grid, d))?;
        // [g, g, D] -> rows: Wy [gh, g] · grid -> [gh, g, D]; cols: Wx [gw, g].
        let dev = grid.device();
        let dtype = grid.dtype();
        let matrix = |n_out: usize| -> candle::Result<Tensor> {
            let shape = (n_out, self.grid);
            if let Some(offset) = self.scale_factor_offset {
                // The original code asks for `floor(grid · factor)` rows, n_out by construction.
                let factor = (n_out as f64 + offset) / self.grid as f64;
                if (self.grid as f64 * factor).floor() as usize != n_out {
                    candle::bail!("position table: no scale factor gives {n_out} rows");
                }
                let m = interp::bicubic_matrix_scale_factor(self.grid, n_out, factor);
                return Tensor::from_vec(m, shape, dev)?.to_dtype(dtype);
            }
            if dtype == DType::F64 {
                // torch's float64 weights (the gradient tests' f64 model).
                return Tensor::from_vec(interp::bicubic_matrix_f64(self.grid, n_out), shape, dev);
            }
            Tensor::from_vec(interp::bicubic_matrix(self.grid, n_out), shape, dev)?.to_dtype(dtype)
        };
        let (wy, wx) = (matrix(gh)?, matrix(gw)?);
        // Columns first (torch interpolates along the width inside each row), then rows.
        let by_cols = wx.broadcast_left(self.grid)?.matmul(&grid)?; // [g, gw, D]
        let by_cols = by_cols.reshape((self.grid, gw * d))?;
        let out = wy.matmul(&by_cols)?.reshape((1, gh * gw, d))?; // [1, gh·gw, D]
        Tensor::cat(&[cls, out], 1)
    }

    /// # Shapes
    /// `pixel_values` [B, 3, H, W] → tokens [B, 1 + (H/14)·(W/14), D].
    fn forward(&self, pixel_values: &Tensor) -> candle::Result<Tensor> {
        let (b, _c, h, w) = pixel_values.dims4()?;
        let proj = &self.patch_embeddings.projection;
        let x = {
            let (_, c, p, _) = proj.weight().dims4()?;
            let (d, n) = (proj.weight().dim(0)?, b * (h / p.max(1)) * (w / p.max(1)));
            let _s = profile::scope(
                "dinov2.patch_embed (conv 14x14/14)",
                2.0 * (n * d * c * p * p) as f64,
            );
            proj.forward(pixel_values)? // [B, D, gh, gw]
        };
        let (_, d, gh, gw) = x.dims4()?;
        let x = x.flatten_from(2)?.transpose(1, 2)?; // [B, gh·gw, D]
        let cls = self.cls_token.broadcast_as((b, 1, d))?;
        let x = Tensor::cat(&[&cls, &x], 1)?; // [B, 1 + gh·gw, D]
        let pos = self.interpolated_positions(gh, gw, h == w)?;
        x.broadcast_add(&pos)
    }
}

/// Multi-head self-attention. The checkpoint's separate query/key/value projections are stacked
/// into one `[3·D, D]` layer at load, so one product makes all three and attention reads them
/// in place.
#[derive(Debug, Clone)]
struct Attention {
    qkv: Linear,
    /// The separate query, key and value layers when they are trainable variables: the stacked
    /// copy in `qkv` would not see an optimiser's updates, so they are stacked again on every
    /// forward (the gradient flows through the concatenation back to each).
    trainable: Option<[candle_nn::Linear; 3]>,
    dense: Linear,
    heads: usize,
    scale: f64,
    /// Of the two products of attention itself (the projections carry their own).
    precision: Precision,
}

impl Attention {
    fn new(cfg: &BackboneConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden_size;
        if cfg.num_attention_heads == 0 || !d.is_multiple_of(cfg.num_attention_heads) {
            return Err(crate::Error::bad_input(format!(
                "hidden_size {d} is not a multiple of num_attention_heads {}",
                cfg.num_attention_heads
            )));
        }
        let att = vb.pp("attention");
        let linear = |name: &str, vb: &VarBuilder| {
            candle_nn::linear_b(d, d, cfg.qkv_bias || name == "dense", vb.pp(name))
        };
        let head_dim = d / cfg.num_attention_heads;
        let (q, k, v) = (linear("query", &att)?, linear("key", &att)?, linear("value", &att)?);
        let weight = Tensor::cat(&[q.weight(), k.weight(), v.weight()], 0)?;
        let bias = match (q.bias(), k.bias(), v.bias()) {
            (Some(q), Some(k), Some(v)) => Some(Tensor::cat(&[q, k, v], 0)?),
            _ => None,
        };
        let trainable = [&q, &k, &v]
            .iter()
            .any(|l| l.weight().is_variable() || l.bias().is_some_and(|b| b.is_variable()))
            .then_some([q, k, v]);
        Ok(Self {
            qkv: Linear::new(weight, bias),
            trainable,
            dense: packed(linear("dense", &vb.pp("output"))?),
            heads: cfg.num_attention_heads,
            scale: (head_dim as f64).powf(-0.5),
            precision: Precision::F32,
        })
    }

    fn detached(&self) -> Self {
        let plain = |l: &candle_nn::Linear| {
            candle_nn::Linear::new(l.weight().detach(), l.bias().map(Tensor::detach))
        };
        Self {
            qkv: self.qkv.detached(),
            trainable: self.trainable.as_ref().map(|p| p.each_ref().map(plain)),
            dense: self.dense.detached(),
            ..*self
        }
    }

    fn set_precision(&mut self, p: Precision) {
        self.qkv = self.qkv.clone().with_precision(p);
        self.dense = self.dense.clone().with_precision(p);
        self.precision = p;
    }

    /// `residual + scale ⊙ attention(x)` (the LayerScale and residual add fused into the
    /// output projection).
    ///
    /// # Shapes
    /// `x`, `residual`: [B, T, D], `scale`: [D] → [B, T, D].
    fn forward(&self, x: &Tensor, scale: &Tensor, residual: &Tensor) -> candle::Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        let (bt, btt) = ((b * t) as f64, (b * t * t) as f64);
        let qkv = {
            let _s = profile::scope("dinov2.attn.qkv (fused linear)", 6.0 * bt * (d * d) as f64);
            match &self.trainable {
                Some(parts) => stacked(parts)?.with_precision(self.precision).forward(x)?,
                None => self.qkv.forward(x)?, // [B, T, 3·D]
            }
        };
        let o = {
            let _s = profile::scope(
                "dinov2.attn.core (qkᵀ, softmax, pv; blocked)",
                4.0 * btt * d as f64,
            );
            attention_qkv(&qkv, self.heads, self.scale, self.precision)? // [B, T, D]
        };
        let _s =
            profile::scope("dinov2.attn.dense + layerscale + residual", 2.0 * bt * (d * d) as f64);
        self.dense.forward_scaled_residual(&o, scale, residual)
    }
}

/// fc1 → exact (erf) GELU → fc2.
#[derive(Debug, Clone)]
struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    fn new(cfg: &BackboneConfig, vb: VarBuilder) -> Result<Self> {
        let hidden = (cfg.hidden_size as f64 * cfg.mlp_ratio) as usize;
        Ok(Self {
            fc1: packed(candle_nn::linear(cfg.hidden_size, hidden, vb.pp("fc1"))?),
            fc2: packed(candle_nn::linear(hidden, cfg.hidden_size, vb.pp("fc2"))?),
        })
    }

    fn detached(&self) -> Self {
        Self { fc1: self.fc1.detached(), fc2: self.fc2.detached() }
    }

    fn set_precision(&mut self, p: Precision) {
        self.fc1 = self.fc1.clone().with_precision(p);
        self.fc2 = self.fc2.clone().with_precision(p);
    }

    /// `residual + scale ⊙ mlp(x)`.
    fn forward(&self, x: &Tensor, scale: &Tensor, residual: &Tensor) -> candle::Result<Tensor> {
        let (n, d) = (x.elem_count() / x.dim(D::Minus1)?, x.dim(D::Minus1)?);
        let hidden = self.fc1.weight().dim(0)?;
        let macs = (n * d * hidden) as f64;
        let h = {
            let _s = profile::scope("dinov2.mlp.fc1 + gelu_erf (fused)", 2.0 * macs);
            self.fc1.forward_act(x, Activation::GeluErf)?
        };
        let _s = profile::scope("dinov2.mlp.fc2 + layerscale + residual", 2.0 * macs);
        self.fc2.forward_scaled_residual(&h, scale, residual)
    }
}

/// One pre-norm transformer layer with LayerScale.
#[derive(Debug, Clone)]
struct Layer {
    norm1: LayerNorm,
    attention: Attention,
    layer_scale1: Tensor,
    norm2: LayerNorm,
    mlp: Mlp,
    layer_scale2: Tensor,
}

impl Layer {
    fn new(cfg: &BackboneConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden_size;
        let ln = |name: &str| LayerNorm::new(d, cfg.layer_norm_eps, vb.pp(name));
        Ok(Self {
            norm1: ln("norm1")?,
            attention: Attention::new(cfg, vb.pp("attention"))?,
            layer_scale1: vb.get(d, "layer_scale1.lambda1")?,
            norm2: ln("norm2")?,
            mlp: Mlp::new(cfg, vb.pp("mlp"))?,
            layer_scale2: vb.get(d, "layer_scale2.lambda1")?,
        })
    }

    /// The same layer on detached copies of its weights (the recomputed blocks' first forward).
    fn detached(&self) -> Self {
        Self {
            norm1: self.norm1.detached(),
            attention: self.attention.detached(),
            layer_scale1: self.layer_scale1.detach(),
            norm2: self.norm2.detached(),
            mlp: self.mlp.detached(),
            layer_scale2: self.layer_scale2.detach(),
        }
    }

    fn forward(&self, x: &Tensor) -> candle::Result<Tensor> {
        let ln = |norm: &LayerNorm, x: &Tensor| {
            let _s = profile::scope("dinov2.layernorm", 0.0);
            norm.forward(x)
        };
        let x = self.attention.forward(&ln(&self.norm1, x)?, &self.layer_scale1, x)?;
        self.mlp.forward(&ln(&self.norm2, &x)?, &self.layer_scale2, &x)
    }
}

/// The DINOv2 backbone: embeddings, transformer layers and the shared final LayerNorm.
#[derive(Debug, Clone)]
pub struct Dinov2 {
    embeddings: Embeddings,
    layers: Vec<Layer>,
    layernorm: LayerNorm,
    /// 1-based stage numbers whose hidden states are returned (stage s = output of layer s).
    out_indices: Vec<usize>,
    apply_layernorm: bool,
    /// Recompute each layer's activations in the backward, leaving the weights' gradients here
    /// ([`Dinov2::recompute_layers`]).
    recompute: Option<GradSink>,
}

impl Dinov2 {
    /// Builds the backbone under `vb` (the `backbone.` prefix).
    pub fn new(cfg: &BackboneConfig, vb: VarBuilder) -> Result<Self> {
        let out_indices = cfg.resolved_out_indices().map_err(candle::Error::msg)?;
        let embeddings = Embeddings::new(cfg, vb.pp("embeddings"))?;
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| Layer::new(cfg, vb.pp(format!("encoder.layer.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        let layernorm = LayerNorm::new(cfg.hidden_size, cfg.layer_norm_eps, vb.pp("layernorm"))?;
        Ok(Self {
            embeddings,
            layers,
            layernorm,
            out_indices,
            apply_layernorm: cfg.apply_layernorm,
            recompute: None,
        })
    }

    /// Keeps only each layer's input for the backward and runs the layer again there
    /// ([`crate::ops::recompute`]); the layers' weight gradients wait in `sink` until the
    /// caller merges them. `None` keeps every activation (the default).
    pub fn recompute_layers(&mut self, sink: Option<GradSink>) {
        self.recompute = sink;
    }

    /// Resizes the position table as the original DINOv2 code does (Video Depth Anything's
    /// backbone): `F.interpolate(scale_factor = (g + offset) / grid)` per side, whose source
    /// step is `1 / scale_factor`, instead of transformers' `size = (gh, gw)`.
    pub(crate) fn use_scale_factor_positions(&mut self, offset: f64) {
        self.embeddings.scale_factor_offset = Some(offset);
    }

    /// Sets the precision of every matrix product (the linear layers and attention; the patch
    /// embedding is a convolution and stays f32).
    pub fn set_precision(&mut self, p: Precision) {
        for layer in &mut self.layers {
            layer.attention.set_precision(p);
            layer.mlp.set_precision(p);
        }
    }

    /// Runs the backbone and returns the (normalised) hidden states of the selected stages.
    ///
    /// # Shapes
    /// `pixel_values` [B, 3, H, W] → one [B, 1 + (H/14)·(W/14), D] tensor per out index.
    pub fn forward_features(&self, pixel_values: &Tensor) -> candle::Result<Vec<Tensor>> {
        let last = self.out_indices.iter().copied().max().unwrap_or(0);
        let mut x = self.embeddings.forward(pixel_values)?;
        let mut stages: Vec<(usize, Tensor)> = Vec::with_capacity(self.out_indices.len());
        if self.out_indices.contains(&0) {
            stages.push((0, x.clone()));
        }
        for (i, layer) in self.layers.iter().enumerate().take(last) {
            x = match &self.recompute {
                Some(sink) => {
                    let layer = layer.clone();
                    let block: Block = Arc::new(move |x: &Tensor, tracked: bool| {
                        if tracked {
                            layer.forward(x)
                        } else {
                            layer.detached().forward(x)
                        }
                    });
                    recompute(&x, block, sink)?
                }
                None => layer.forward(&x)?,
            };
            if self.out_indices.contains(&(i + 1)) {
                stages.push((i + 1, x.clone()));
            }
        }
        self.out_indices
            .iter()
            .map(|s| {
                let h = stages
                    .iter()
                    .find(|(k, _)| k == s)
                    .map(|(_, t)| t.clone())
                    .ok_or_else(|| candle::Error::msg(format!("stage {s} was not computed")))?;
                if self.apply_layernorm {
                    self.layernorm.forward(&h)
                } else {
                    Ok(h)
                }
            })
            .collect()
    }

    /// The dtype of the weights.
    pub fn dtype(&self) -> DType {
        self.embeddings.cls_token.dtype()
    }
}

fn isqrt(n: usize) -> usize {
    let mut r = (n as f64).sqrt() as usize;
    while r * r > n {
        r -= 1;
    }
    while (r + 1) * (r + 1) <= n {
        r += 1;
    }
    r
}

/// The query, key and value layers as one `[3·D, D]` layer (weights and biases stacked).
fn stacked(parts: &[candle_nn::Linear; 3]) -> candle::Result<Linear> {
    let weight = Tensor::cat(&parts.each_ref().map(|l| l.weight()), 0)?;
    let biases: Option<Vec<&Tensor>> = parts.iter().map(|l| l.bias()).collect();
    let bias = biases.map(|b| Tensor::cat(&b, 0)).transpose()?;
    Ok(Linear::new(weight, bias))
}

/// A checkpoint's `Linear` on depthkit's kernels (weight packed once, on first use).
fn packed(l: candle_nn::Linear) -> Linear {
    Linear::new(l.weight().clone(), l.bias().cloned())
}
