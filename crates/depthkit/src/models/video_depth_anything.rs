//! Video Depth Anything: Depth Anything V2's DINOv2 and DPT with a temporal head, four
//! motion modules (temporal self-attention across the frames of a clip) inside the DPT.
//!
//! Paper: Chen et al., "Video Depth Anything: Consistent Depth Estimation for Super-Long Videos"
//! (CVPR 2025), <https://arxiv.org/abs/2501.12375>. Reference: the official code,
//! github.com/DepthAnything/Video-Depth-Anything at 4f5ae23 (`video_depth_anything/
//! video_depth.py`, `dpt_temporal.py`, `motion_module/`), reproduced on random weights by
//! `tests/video_depth_anything.rs` (fixtures from `scripts/reference/export_video_depth_anything.py`).
//! What it follows and where it departs: `docs/video.md`, "Video Depth Anything".
//!
//! Where the motion modules sit (official names): after the reassemble stage on layers 3 and 4
//! (`head.motion_modules.{0,1}`), and after the first two fusion layers, `refinenet4` and
//! `refinenet3` (`.{2,3}`). Each is a GroupNorm, a linear layer in, one transformer block of two
//! self-attentions along time (each pixel of the feature map attends to itself in the other
//! frames, with a sinusoidal position table added first) and a GEGLU feed-forward, a linear layer
//! out, and a residual around all of it.
//!
//! Names (after [`crate::weights::canonical_video_depth_anything_names`]): the backbone, neck
//! and head as Depth Anything V2's `*-hf` names, the motion modules as
//! `neck.motion_modules.{i}.temporal_transformer.…` with the official names inside.

use std::path::Path;

use candle::{DType, Module, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::config::{BackboneConfig, DepthAnythingConfig, Variant};
use super::dinov2::Dinov2;
use super::dpt::{Head, Neck};
use super::layers::LayerNorm;
use crate::ops::{attention, Linear, Precision};
use crate::{Error, Result};

/// The heads of every motion module's attention (fixed by the official head).
pub const MOTION_HEADS: usize = 8;
/// GroupNorm groups of a motion module (the official default).
const MOTION_GROUPS: usize = 32;
/// The motion modules' GroupNorm epsilon (TemporalTransformer3DModel's).
const GROUP_NORM_EPS: f64 = 1e-6;
/// nn.LayerNorm's default epsilon, which the transformer block's norms keep.
const LAYER_NORM_EPS: f64 = 1e-5;
/// The offset the original DINOv2 adds before resizing the position table.
const POSITION_OFFSET: f64 = 0.1;
/// Cached tensors per frame in streaming: 4 modules × 1 block × 2 attentions.
pub const CACHE_TENSORS: usize = 8;

/// A Video Depth Anything model's geometry: depthkit's `config.json` for it (the official
/// checkpoints carry none; [`VideoDepthAnythingConfig::from_checkpoint_name`] knows them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct VideoDepthAnythingConfig {
    /// `"video_depth_anything"`: tells this file from a Depth Anything V2 `config.json`.
    pub model_type: String,
    /// The DINOv2 backbone; `out_indices` are 1-based (official `intermediate_layer_idx` + 1).
    pub backbone_config: BackboneConfig,
    /// The DPT's fusion width (official `features`).
    pub features: usize,
    /// The reassemble widths (official `out_channels`).
    pub out_channels: Vec<usize>,
    /// The length of the position table, the most frames one forward may take.
    pub num_frames: usize,
    /// `"ape"`, the sinusoidal table added before attention (the only one released).
    pub pos_embedding: String,
    /// A metric model: depth in metres, no scale and shift between windows.
    pub metric: bool,
}

impl Default for VideoDepthAnythingConfig {
    fn default() -> Self {
        Self::preset(Variant::Small, false)
    }
}

/// The `model_type` of the config file.
pub const MODEL_TYPE: &str = "video_depth_anything";

impl VideoDepthAnythingConfig {
    /// The released sizes (the official `model_configs`).
    pub fn preset(variant: Variant, metric: bool) -> Self {
        let (d, layers, heads, out, features, channels) = match variant {
            Variant::Small => (384, 12, 6, vec![3, 6, 9, 12], 64, vec![48, 96, 192, 384]),
            Variant::Base => (768, 12, 12, vec![3, 6, 9, 12], 128, vec![96, 192, 384, 768]),
            Variant::Large => (1024, 24, 16, vec![5, 12, 18, 24], 256, vec![256, 512, 1024, 1024]),
        };
        Self {
            model_type: MODEL_TYPE.into(),
            backbone_config: BackboneConfig {
                hidden_size: d,
                num_hidden_layers: layers,
                num_attention_heads: heads,
                image_size: 518,
                out_indices: Some(out),
                ..BackboneConfig::default()
            },
            features,
            out_channels: channels,
            num_frames: 32,
            pos_embedding: "ape".into(),
            metric,
        }
    }

    /// The configuration of an official checkpoint from its file name:
    /// `video_depth_anything_vit{s,b,l}.pth`, `metric_video_depth_anything_vit{s,b,l}.pth`.
    pub fn from_checkpoint_name(name: &str) -> Option<Self> {
        let n = name.to_ascii_lowercase();
        if !n.contains("video_depth_anything") {
            return None;
        }
        let variant = Variant::from_file_name(&n)?;
        Some(Self::preset(variant, n.contains("metric")))
    }

    /// Reads and validates a `config.json` of `model_type` `"video_depth_anything"`.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = crate::fsutil::read_json_text(path)?;
        Self::from_json(&text).map_err(|m| Error::config(path, m))
    }

    /// Parses and validates the text of `config.json`.
    pub fn from_json(text: &str) -> std::result::Result<Self, String> {
        crate::fsutil::parse_config(text, Self::validate)
    }

    /// True when the JSON text is a Video Depth Anything config (its `model_type`).
    pub fn is_video_config(text: &str) -> bool {
        serde_json::from_str::<serde_json::Value>(text)
            .ok()
            .and_then(|v| v.get("model_type").and_then(|t| t.as_str()).map(|t| t == MODEL_TYPE))
            .unwrap_or(false)
    }

    /// The Depth Anything V2 configuration of the same backbone, neck and head (relative
    /// head: a metric Video Depth Anything keeps the ReLU head, its output is in metres).
    pub fn depth_anything(&self) -> DepthAnythingConfig {
        DepthAnythingConfig {
            backbone_config: Some(self.backbone_config.clone()),
            patch_size: self.backbone_config.patch_size,
            reassemble_hidden_size: self.backbone_config.hidden_size,
            reassemble_factors: vec![4.0, 2.0, 1.0, 0.5],
            neck_hidden_sizes: self.out_channels.clone(),
            fusion_hidden_size: self.features,
            head_hidden_size: 32,
            head_in_index: -1,
            depth_estimation_type: None,
            max_depth: None,
        }
    }

    /// The widths of the four motion modules: layers 3 and 4, then the fusion width twice.
    pub fn motion_widths(&self) -> [usize; 4] {
        let c = |j: usize| self.out_channels.get(j).copied().unwrap_or(0);
        [c(2), c(3), self.features, self.features]
    }

    fn validate(&self) -> std::result::Result<(), String> {
        if self.model_type != MODEL_TYPE {
            return Err(format!("model_type {:?} is not {MODEL_TYPE:?}", self.model_type));
        }
        if self.pos_embedding != "ape" {
            return Err(format!(
                "pos_embedding {:?} is not supported (\"ape\", the released models')",
                self.pos_embedding
            ));
        }
        if self.out_channels.len() != 4 {
            return Err(format!("out_channels has {} entries, not 4", self.out_channels.len()));
        }
        if self.num_frames == 0 {
            return Err("num_frames must be positive".into());
        }
        for w in self.motion_widths() {
            if w == 0 || w % MOTION_GROUPS != 0 || w % MOTION_HEADS != 0 {
                return Err(format!(
                    "a motion module of width {w}: widths (out_channels[2], out_channels[3], \
                     features) must be multiples of {MOTION_GROUPS}"
                ));
            }
        }
        let da = self.depth_anything();
        let text = serde_json::to_string(&da).map_err(|e| e.to_string())?;
        DepthAnythingConfig::from_json(&text).map(|_| ())
    }
}

/// `nn.GroupNorm`: statistics per sample and group of channels, over the group's channels
/// and pixels (two passes: mean, then the centred variance), then a per-channel affine map.
#[derive(Debug, Clone)]
struct GroupNorm {
    weight: Tensor,
    bias: Tensor,
    groups: usize,
    eps: f64,
}

impl GroupNorm {
    fn new(channels: usize, groups: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get(channels, "weight")?,
            bias: vb.get(channels, "bias")?,
            groups,
            eps,
        })
    }

    /// # Shapes
    /// [N, C, H, W] → [N, C, H, W].
    fn forward(&self, x: &Tensor) -> candle::Result<Tensor> {
        let (n, c, h, w) = x.dims4()?;
        let g = x.reshape((n, self.groups, (c / self.groups) * h * w))?;
        let mean = g.mean_keepdim(D::Minus1)?;
        let centred = g.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = centred.broadcast_div(&(var + self.eps)?.sqrt()?)?.reshape((n, c, h, w))?;
        normed
            .broadcast_mul(&self.weight.reshape((1, c, 1, 1))?)?
            .broadcast_add(&self.bias.reshape((1, c, 1, 1))?)
    }
}

/// A checkpoint's linear layer on depthkit's kernels.
fn linear(c_in: usize, c_out: usize, bias: bool, vb: VarBuilder) -> Result<Linear> {
    let l = candle_nn::linear_b(c_in, c_out, bias, vb)?;
    Ok(Linear::new(l.weight().clone(), l.bias().cloned()))
}

/// Self-attention along time for every pixel, with the position table added to its input.
#[derive(Debug, Clone)]
struct TemporalAttention {
    to_q: Linear,
    to_k: Linear,
    to_v: Linear,
    to_out: Linear,
    /// The sinusoidal table `[1, num_frames, C]` (the checkpoint's `pos_encoder.pe` buffer).
    pe: Tensor,
    heads: usize,
}

impl TemporalAttention {
    fn new(c: usize, frames: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            to_q: linear(c, c, false, vb.pp("to_q"))?,
            to_k: linear(c, c, false, vb.pp("to_k"))?,
            to_v: linear(c, c, false, vb.pp("to_v"))?,
            to_out: linear(c, c, true, vb.pp("to_out.0"))?,
            pe: vb.get((1, frames, c), "pos_encoder.pe")?,
            heads: MOTION_HEADS,
        })
    }

    /// `x` is the normalised input of `t` frames per clip; `cached`, when streaming, the
    /// inputs of earlier frames (the queries are then `x`'s frame alone, keys and values all).
    /// Returns the output and `x` regrouped by pixel, the next call's cache.
    ///
    /// # Shapes
    /// x: [B·t, P, C] (P pixels), cached: [B·P, n, C] → ([B·t, P, C], [B·P, t, C]).
    fn forward(
        &self,
        x: &Tensor,
        t: usize,
        cached: Option<&Tensor>,
    ) -> candle::Result<(Tensor, Tensor)> {
        let (bt, p, c) = x.dims3()?;
        let b = bt / t;
        // "(b f) d c -> (b d) f c": every pixel's sequence of frames.
        let own = x.reshape((b, t, p, c))?.transpose(1, 2)?.contiguous()?.reshape((b * p, t, c))?;
        let seq = match cached {
            Some(h) => Tensor::cat(&[h, &own], 1)?,
            None => own.clone(),
        };
        let s = seq.dim(1)?;
        let table_len = self.pe.dim(1)?;
        if s > table_len {
            candle::bail!("{s} frames in one attention, the position table has {table_len}");
        }
        let seq = seq.broadcast_add(&self.pe.narrow(1, 0, s)?)?;
        let queries = seq.narrow(1, s - t, t)?.contiguous()?;
        let dh = c / self.heads;
        let split = |y: Tensor, len: usize| -> candle::Result<Tensor> {
            y.reshape((b * p, len, self.heads, dh))?.transpose(1, 2)?.contiguous()
        };
        let q = split(self.to_q.forward(&queries)?, t)?;
        let k = split(self.to_k.forward(&seq)?, s)?;
        let v = split(self.to_v.forward(&seq)?, s)?;
        let o = attention(&q, &k, &v, (dh as f64).powf(-0.5), Precision::F32)?; // [BP, h, t, dh]
        let o = o.transpose(1, 2)?.contiguous()?.reshape((b * p, t, c))?;
        let o = self.to_out.forward(&o)?;
        // "(b d) f c -> (b f) d c".
        let o = o.reshape((b, p, t, c))?.transpose(1, 2)?.contiguous()?.reshape((bt, p, c))?;
        Ok((o, own))
    }
}

/// Two temporal attentions and a GEGLU feed-forward, each pre-normalised with a residual.
#[derive(Debug, Clone)]
struct TemporalBlock {
    attention_blocks: Vec<TemporalAttention>,
    norms: Vec<LayerNorm>,
    /// `ff.net.0.proj`: C → 8·C, the value half and the gate half.
    ff_in: Linear,
    /// `ff.net.2`: 4·C → C.
    ff_out: Linear,
    ff_norm: LayerNorm,
}

impl TemporalBlock {
    fn new(c: usize, frames: usize, vb: VarBuilder) -> Result<Self> {
        let attention_blocks = (0..2)
            .map(|j| TemporalAttention::new(c, frames, vb.pp(format!("attention_blocks.{j}"))))
            .collect::<Result<Vec<_>>>()?;
        let norms = (0..2)
            .map(|j| LayerNorm::new(c, LAYER_NORM_EPS, vb.pp(format!("norms.{j}"))))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            attention_blocks,
            norms,
            ff_in: linear(c, 8 * c, true, vb.pp("ff.net.0.proj"))?,
            ff_out: linear(4 * c, c, true, vb.pp("ff.net.2"))?,
            ff_norm: LayerNorm::new(c, LAYER_NORM_EPS, vb.pp("ff_norm"))?,
        })
    }

    /// # Shapes
    /// x: [B·t, P, C] → [B·t, P, C], and each attention's cache entry.
    fn forward(
        &self,
        x: &Tensor,
        t: usize,
        cached: Option<&[Tensor]>,
    ) -> candle::Result<(Tensor, Vec<Tensor>)> {
        let mut x = x.clone();
        let mut caches = Vec::with_capacity(self.attention_blocks.len());
        for (j, (att, norm)) in self.attention_blocks.iter().zip(&self.norms).enumerate() {
            let (y, own) = att.forward(&norm.forward(&x)?, t, cached.map(|c| &c[j]))?;
            x = (y + x)?;
            caches.push(own);
        }
        let h = self.ff_in.forward(&self.ff_norm.forward(&x)?)?;
        let half = h.dim(D::Minus1)? / 2;
        let gated = (h.narrow(D::Minus1, 0, half)?
            * crate::ops::gelu_erf(&h.narrow(D::Minus1, half, half)?)?)?;
        Ok(((self.ff_out.forward(&gated)? + x)?, caches))
    }
}

/// One motion module (`TemporalModule` → `TemporalTransformer3DModel`).
#[derive(Debug, Clone)]
struct MotionModule {
    norm: GroupNorm,
    proj_in: Linear,
    blocks: Vec<TemporalBlock>,
    proj_out: Linear,
}

impl MotionModule {
    fn new(c: usize, frames: usize, vb: VarBuilder) -> Result<Self> {
        let vb = vb.pp("temporal_transformer");
        Ok(Self {
            norm: GroupNorm::new(c, MOTION_GROUPS, GROUP_NORM_EPS, vb.pp("norm"))?,
            proj_in: linear(c, c, true, vb.pp("proj_in"))?,
            blocks: vec![TemporalBlock::new(c, frames, vb.pp("transformer_blocks.0"))?],
            proj_out: linear(c, c, true, vb.pp("proj_out"))?,
        })
    }

    /// `cached`: the block's attentions' caches (2 per block) when streaming.
    ///
    /// # Shapes
    /// x: [B·t, C, h, w] (frames of a clip consecutive) → [B·t, C, h, w], and the caches.
    fn forward(
        &self,
        x: &Tensor,
        t: usize,
        cached: Option<&[Tensor]>,
    ) -> candle::Result<(Tensor, Vec<Tensor>)> {
        let (bt, c, h, w) = x.dims4()?;
        let y =
            self.norm.forward(x)?.permute((0, 2, 3, 1))?.contiguous()?.reshape((bt, h * w, c))?;
        let mut y = self.proj_in.forward(&y)?;
        let mut caches = Vec::new();
        for (i, block) in self.blocks.iter().enumerate() {
            let (out, cache) = block.forward(&y, t, cached.map(|c| &c[2 * i..2 * i + 2]))?;
            y = out;
            caches.extend(cache);
        }
        let y = self.proj_out.forward(&y)?.reshape((bt, h, w, c))?.permute((0, 3, 1, 2))?;
        Ok(((y + x)?, caches))
    }
}

/// The Video Depth Anything network.
#[derive(Debug, Clone)]
pub struct VideoDepthAnything {
    backbone: Dinov2,
    neck: Neck,
    motion_modules: Vec<MotionModule>,
    head: Head,
    config: VideoDepthAnythingConfig,
}

impl VideoDepthAnything {
    /// Builds the model from `config` with weights from `vb` (the canonical names of
    /// [`crate::weights::canonical_video_depth_anything_names`]).
    pub fn new(config: &VideoDepthAnythingConfig, vb: VarBuilder) -> Result<Self> {
        config
            .validate()
            .map_err(|m| Error::bad_input(format!("Video Depth Anything config: {m}")))?;
        let da = config.depth_anything();
        let mut backbone = Dinov2::new(&da.backbone(), vb.pp("backbone"))?;
        backbone.use_scale_factor_positions(POSITION_OFFSET);
        let neck = Neck::new(&da, vb.pp("neck"))?;
        let mvb = vb.pp("neck.motion_modules");
        let motion_modules = config
            .motion_widths()
            .iter()
            .enumerate()
            .map(|(i, &c)| MotionModule::new(c, config.num_frames, mvb.pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let head = Head::new(&da, vb.pp("head"))?;
        Ok(Self { backbone, neck, motion_modules, head, config: config.clone() })
    }

    /// The configuration the model was built from.
    pub fn config(&self) -> &VideoDepthAnythingConfig {
        &self.config
    }

    /// The dtype of the weights.
    pub fn dtype(&self) -> DType {
        self.backbone.dtype()
    }

    /// The official `forward`: depth for every frame of each clip, the frames seeing each
    /// other through the motion modules. Relative models give disparity-like values, metric
    /// ones metres; both are ≥ 0.
    ///
    /// # Shapes
    /// `clips` [B, T, 3, H, W] (H, W multiples of 14, T ≤ `num_frames`) → [B, T, H, W].
    pub fn forward(&self, clips: &Tensor) -> Result<Tensor> {
        let (b, t, _, h, w) = self.check(clips)?;
        let x = clips.reshape((b * t, 3, h, w))?;
        let (depth, _) = self.forward_frames(&x, t, None)?;
        Ok(depth.reshape((b, t, h, w))?)
    }

    /// One new frame of each stream after the `cached` inputs of earlier frames (the official
    /// streaming mode's `forward_depth` with `cached_hidden_state_list`): the attentions'
    /// queries are the new frame's, their keys and values the cached frames' and its own.
    /// Returns the depth and the frame's own cache entry ([`CACHE_TENSORS`] tensors, which
    /// the caller concatenates along dimension 1 over the frames it keeps).
    ///
    /// # Shapes
    /// `frame` [B, 1, 3, H, W], `cached` each [B·P_i, n, C_i] → ([B, 1, H, W], [B·P_i, 1, C_i]).
    pub fn forward_streaming(
        &self,
        frame: &Tensor,
        cached: Option<&[Tensor]>,
    ) -> Result<(Tensor, Vec<Tensor>)> {
        let (b, t, _, h, w) = self.check(frame)?;
        if t != 1 {
            return Err(Error::bad_input(format!("streaming takes one frame at a time, got {t}")));
        }
        if let Some(c) = cached {
            if c.len() != CACHE_TENSORS {
                return Err(Error::bad_input(format!(
                    "a streaming cache has {CACHE_TENSORS} tensors, got {}",
                    c.len()
                )));
            }
        }
        let x = frame.reshape((b, 3, h, w))?;
        let (depth, caches) = self.forward_frames(&x, 1, cached)?;
        Ok((depth.reshape((b, 1, h, w))?, caches))
    }

    fn check(&self, x: &Tensor) -> Result<(usize, usize, usize, usize, usize)> {
        let (b, t, c, h, w) = x.dims5()?;
        let p = self.config.backbone_config.patch_size;
        if c != 3 || h == 0 || w == 0 || h % p != 0 || w % p != 0 || b == 0 || t == 0 {
            return Err(Error::bad_input(format!(
                "Video Depth Anything takes [B, T, 3, H, W] with H and W positive multiples of \
                 {p}, got {:?}",
                x.dims()
            )));
        }
        if t > self.config.num_frames {
            return Err(Error::bad_input(format!(
                "{t} frames in one forward; the model's position table has {}",
                self.config.num_frames
            )));
        }
        Ok((b, t, c, h, w))
    }

    /// The network on `b·t` frames, clips of `t` consecutive frames.
    ///
    /// # Shapes
    /// x [B·t, 3, H, W] → ([B·t, H, W], caches).
    fn forward_frames(
        &self,
        x: &Tensor,
        t: usize,
        cached: Option<&[Tensor]>,
    ) -> Result<(Tensor, Vec<Tensor>)> {
        let (_, _, h, w) = x.dims4()?;
        let p = self.config.backbone_config.patch_size;
        let (gh, gw) = (h / p, w / p);
        let x = x.to_dtype(self.backbone.dtype())?;
        let stages = self.backbone.forward_features(&x)?;
        let r = self.neck.reassemble(&stages, gh, gw)?;
        let mut caches = Vec::with_capacity(CACHE_TENSORS);
        let mut motion = |i: usize, x: &Tensor| -> candle::Result<Tensor> {
            let (y, c) =
                self.motion_modules[i].forward(x, t, cached.map(|c| &c[2 * i..2 * i + 2]))?;
            caches.extend(c);
            Ok(y)
        };
        let layer_3 = motion(0, &r[2])?;
        let layer_4 = motion(1, &r[3])?;
        let rn = [
            self.neck.project(0, &r[0])?,
            self.neck.project(1, &r[1])?,
            self.neck.project(2, &layer_3)?,
            self.neck.project(3, &layer_4)?,
        ];
        let path_4 = self.neck.fuse(0, None, &rn[3], Some(&rn[2]))?;
        let path_4 = motion(2, &path_4)?;
        let path_3 = self.neck.fuse(1, Some(&path_4), &rn[2], Some(&rn[1]))?;
        let path_3 = motion(3, &path_3)?;
        let path_2 = self.neck.fuse(2, Some(&path_3), &rn[1], Some(&rn[0]))?;
        let path_1 = self.neck.fuse(3, Some(&path_2), &rn[0], None)?;
        // The head ends in a ReLU; the official forward's resize to (H, W) is the identity
        // (the head already gives 14·gh × 14·gw) and its second ReLU changes nothing.
        let depth = self.head.forward(&path_1, gh, gw)?;
        Ok((depth, caches))
    }
}

impl Module for VideoDepthAnything {
    fn forward(&self, xs: &Tensor) -> candle::Result<Tensor> {
        VideoDepthAnything::forward(self, xs).map_err(|e| candle::Error::msg(e.to_string()))
    }
}

/// The official `PositionalEncoding` table: `pe[0, t, 2i] = sin(t · exp(2i · −ln(10⁴)/C))`,
/// `pe[0, t, 2i+1] = cos(..)`, in f32 as torch computes it (for models built without a
/// checkpoint, e.g. from hashed weights; checkpoints carry it as `pos_encoder.pe`).
///
/// # Shapes
/// → [1, len, c].
pub fn sinusoid_table(len: usize, c: usize) -> candle::Result<Tensor> {
    // torch multiplies by the Python float `−ln(10⁴)/C` rounded to f32.
    let k = (-(10000f64.ln()) / c as f64) as f32;
    let mut v = vec![0f32; len * c];
    for t in 0..len {
        for i in (0..c).step_by(2) {
            let a = t as f32 * (i as f32 * k).exp();
            v[t * c + i] = a.sin();
            if i + 1 < c {
                v[t * c + i + 1] = a.cos();
            }
        }
    }
    Tensor::from_vec(v, (1, len, c), &candle::Device::Cpu)
}
