//! The `config.json` of a Depth Anything V2 model: serde types with transformers' defaults, the
//! published presets and validation.
//!
//! Its own module so that the backbone ([`super::dinov2`]) and the neck and head
//! ([`super::dpt`]) read their configuration without depending on the model that composes them.
//! The keys and their defaults are listed in `docs/reference/depth-anything-v2.md` §2.2.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The DINOv2 backbone part of `config.json` (`backbone_config`), with transformers' defaults.
///
/// Upstream: `transformers/models/dinov2/configuration_dinov2.py`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct BackboneConfig {
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub mlp_ratio: f64,
    pub hidden_act: String,
    pub layer_norm_eps: f64,
    pub qkv_bias: bool,
    pub use_swiglu_ffn: bool,
    pub image_size: usize,
    pub patch_size: usize,
    pub num_channels: usize,
    /// 1-based stage numbers (stage s = output of transformer layer s; stage 0 = embeddings).
    pub out_indices: Option<Vec<usize>>,
    /// `stageN` names, used when `out_indices` is absent.
    pub out_features: Option<Vec<String>>,
    pub apply_layernorm: bool,
    pub reshape_hidden_states: bool,
}

impl Default for BackboneConfig {
    fn default() -> Self {
        Self {
            hidden_size: 768,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            mlp_ratio: 4.0,
            hidden_act: "gelu".into(),
            layer_norm_eps: 1e-6,
            qkv_bias: true,
            use_swiglu_ffn: false,
            image_size: 224,
            patch_size: 14,
            num_channels: 3,
            out_indices: None,
            out_features: None,
            apply_layernorm: true,
            reshape_hidden_states: true,
        }
    }
}

impl BackboneConfig {
    /// The backbone transformers falls back to when `backbone_config` is absent
    /// (Depth Anything V1 small).
    fn v1_small() -> Self {
        Self {
            hidden_size: 384,
            num_attention_heads: 6,
            image_size: 518,
            out_indices: Some(vec![9, 10, 11, 12]),
            reshape_hidden_states: false,
            ..Self::default()
        }
    }

    /// The selected stages, from `out_indices` or else `out_features` (`"stageN"`).
    pub fn resolved_out_indices(&self) -> std::result::Result<Vec<usize>, String> {
        let idx = match (&self.out_indices, &self.out_features) {
            (Some(i), _) => i.clone(),
            (None, Some(f)) => f
                .iter()
                .map(|s| match s.as_str() {
                    "stem" => Ok(0),
                    s => s
                        .strip_prefix("stage")
                        .and_then(|n| n.parse().ok())
                        .ok_or_else(|| format!("backbone out_features entry {s:?} is not stageN")),
                })
                .collect::<std::result::Result<Vec<_>, _>>()?,
            (None, None) => vec![self.num_hidden_layers],
        };
        if let Some(bad) = idx.iter().find(|&&s| s > self.num_hidden_layers) {
            return Err(format!(
                "backbone out index {bad} exceeds num_hidden_layers {}",
                self.num_hidden_layers
            ));
        }
        Ok(idx)
    }
}

/// Relative (affine-invariant disparity, ReLU) or metric (metres, sigmoid × max_depth).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DepthKind {
    /// Larger = nearer; arbitrary scale and shift.
    Relative,
    /// Depth in metres, in (0, max_depth); larger = farther.
    Metric,
}

/// `config.json` of a `DepthAnythingForDepthEstimation` model.
///
/// Upstream: `transformers/models/depth_anything/configuration_depth_anything.py`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DepthAnythingConfig {
    /// Missing → transformers' V1-small fallback (V2 configs always carry their own).
    pub backbone_config: Option<BackboneConfig>,
    pub patch_size: usize,
    pub reassemble_hidden_size: usize,
    pub reassemble_factors: Vec<f64>,
    pub neck_hidden_sizes: Vec<usize>,
    pub fusion_hidden_size: usize,
    pub head_hidden_size: usize,
    pub head_in_index: i64,
    /// `"relative"` (default) or `"metric"`.
    pub depth_estimation_type: Option<String>,
    /// Multiplies the head's activation; `null` or absent means 1
    /// (`docs/reference/depth-anything-v2.md` §2.2, pitfalls).
    pub max_depth: Option<f64>,
}

impl Default for DepthAnythingConfig {
    fn default() -> Self {
        Self {
            backbone_config: None,
            patch_size: 14,
            reassemble_hidden_size: 384,
            reassemble_factors: vec![4.0, 2.0, 1.0, 0.5],
            neck_hidden_sizes: vec![48, 96, 192, 384],
            fusion_hidden_size: 64,
            head_hidden_size: 32,
            head_in_index: -1,
            depth_estimation_type: None,
            max_depth: None,
        }
    }
}

/// The three published sizes of Depth Anything V2.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    /// ViT-S, 24.8 M parameters.
    Small,
    /// ViT-B, 97.5 M parameters.
    Base,
    /// ViT-L, 335.3 M parameters.
    Large,
}

impl Variant {
    /// The size an official checkpoint's file name gives (`vits`, `vitb`, `vitl`, any case).
    pub fn from_file_name(name: &str) -> Option<Self> {
        let n = name.to_ascii_lowercase();
        if n.contains("vits") {
            Some(Variant::Small)
        } else if n.contains("vitb") {
            Some(Variant::Base)
        } else if n.contains("vitl") {
            Some(Variant::Large)
        } else {
            None
        }
    }
}

impl DepthAnythingConfig {
    /// The configuration of a published variant (`docs/reference/depth-anything-v2.md` §2.1):
    /// relative when `max_depth` is `None`, metric with that maximum otherwise (20 for
    /// Hypersim/indoor, 80 for VKITTI/outdoor).
    pub fn preset(variant: Variant, max_depth: Option<f64>) -> Self {
        let (d, layers, heads, out, neck, f) = match variant {
            Variant::Small => (384, 12, 6, vec![3, 6, 9, 12], vec![48, 96, 192, 384], 64),
            Variant::Base => (768, 12, 12, vec![3, 6, 9, 12], vec![96, 192, 384, 768], 128),
            Variant::Large => (1024, 24, 16, vec![5, 12, 18, 24], vec![256, 512, 1024, 1024], 256),
        };
        Self {
            backbone_config: Some(BackboneConfig {
                hidden_size: d,
                num_hidden_layers: layers,
                num_attention_heads: heads,
                image_size: 518,
                out_indices: Some(out),
                reshape_hidden_states: false,
                ..BackboneConfig::default()
            }),
            reassemble_hidden_size: d,
            neck_hidden_sizes: neck,
            fusion_hidden_size: f,
            depth_estimation_type: max_depth.map(|_| "metric".to_string()),
            max_depth,
            ..Self::default()
        }
    }

    /// Guesses the configuration of an original Depth-Anything-V2 checkpoint from its file
    /// name, e.g. `depth_anything_v2_vits.pth` or `depth_anything_v2_metric_hypersim_vitl.pth`.
    pub fn from_original_file_name(name: &str) -> Option<Self> {
        let n = name.to_ascii_lowercase();
        let variant = Variant::from_file_name(&n)?;
        let max_depth = if n.contains("hypersim") || n.contains("indoor") {
            Some(20.0)
        } else if n.contains("vkitti") || n.contains("outdoor") {
            Some(80.0)
        } else {
            None
        };
        Some(Self::preset(variant, max_depth))
    }

    /// Reads and validates `config.json`.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = crate::fsutil::read_json_text(path)?;
        Self::from_json(&text).map_err(|m| Error::config(path, m))
    }

    /// Parses and validates the text of `config.json`; the error is a message without a path.
    pub fn from_json(text: &str) -> std::result::Result<Self, String> {
        crate::fsutil::parse_config(text, Self::validate)
    }

    /// The backbone configuration (with the fallback applied).
    pub fn backbone(&self) -> BackboneConfig {
        self.backbone_config.clone().unwrap_or_else(BackboneConfig::v1_small)
    }

    /// Relative or metric head.
    pub fn kind(&self) -> DepthKind {
        match self.depth_estimation_type.as_deref() {
            Some("metric") => DepthKind::Metric,
            _ => DepthKind::Relative,
        }
    }

    /// `max_depth`, with null/absent meaning 1.
    pub fn resolved_max_depth(&self) -> f64 {
        self.max_depth.unwrap_or(1.0)
    }

    fn validate(&self) -> std::result::Result<(), String> {
        let b = self.backbone();
        match self.depth_estimation_type.as_deref() {
            None | Some("relative") | Some("metric") => {}
            Some(other) => {
                return Err(format!(
                    "depth_estimation_type {other:?} is not supported (relative or metric)"
                ))
            }
        }
        if b.hidden_act != "gelu" {
            return Err(format!("backbone hidden_act {:?} is not supported (gelu)", b.hidden_act));
        }
        if b.use_swiglu_ffn {
            return Err("backbone use_swiglu_ffn = true is not supported".into());
        }
        if self.head_in_index != -1 {
            return Err(format!("head_in_index {} is not supported (-1)", self.head_in_index));
        }
        if b.patch_size != self.patch_size || b.patch_size == 0 {
            return Err(format!(
                "patch_size {} differs from the backbone's {}",
                self.patch_size, b.patch_size
            ));
        }
        if self.reassemble_hidden_size != b.hidden_size {
            return Err(format!(
                "reassemble_hidden_size {} differs from the backbone hidden_size {}",
                self.reassemble_hidden_size, b.hidden_size
            ));
        }
        let stages = b.resolved_out_indices()?;
        if stages.len() != self.neck_hidden_sizes.len() {
            return Err(format!(
                "the backbone yields {} stages but neck_hidden_sizes has {}",
                stages.len(),
                self.neck_hidden_sizes.len()
            ));
        }
        if let Some(m) = self.max_depth {
            if !(m.is_finite() && m > 0.0) {
                return Err(format!("max_depth {m} must be a positive number"));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The Small-hf `config.json`, as published (a "diff against defaults").
    const SMALL_HF: &str = r#"{
      "architectures": ["DepthAnythingForDepthEstimation"],
      "backbone": null,
      "backbone_config": {
        "architectures": ["Dinov2Model"], "hidden_size": 384, "image_size": 518,
        "model_type": "dinov2", "num_attention_heads": 6,
        "out_features": ["stage3", "stage6", "stage9", "stage12"], "out_indices": [3, 6, 9, 12],
        "patch_size": 14, "reshape_hidden_states": false, "torch_dtype": "float32"
      },
      "fusion_hidden_size": 64, "head_hidden_size": 32, "head_in_index": -1,
      "initializer_range": 0.02, "model_type": "depth_anything",
      "neck_hidden_sizes": [48, 96, 192, 384], "patch_size": 14,
      "reassemble_factors": [4, 2, 1, 0.5], "reassemble_hidden_size": 384,
      "torch_dtype": "float32", "transformers_version": "4.42.0.dev0",
      "use_pretrained_backbone": false
    }"#;

    #[test]
    fn parses_the_small_config() {
        let cfg = DepthAnythingConfig::from_json(SMALL_HF).unwrap();
        let b = cfg.backbone();
        assert_eq!(b.hidden_size, 384);
        assert_eq!(b.num_hidden_layers, 12);
        assert_eq!(b.layer_norm_eps, 1e-6);
        assert_eq!(b.resolved_out_indices().unwrap(), vec![3, 6, 9, 12]);
        assert_eq!(cfg.kind(), DepthKind::Relative);
        assert_eq!(cfg.resolved_max_depth(), 1.0);
    }

    #[test]
    fn null_max_depth_means_one_and_metric_is_recognised() {
        let text = SMALL_HF.replace(
            "\"patch_size\": 14,\n      \"reassemble",
            "\"patch_size\": 14, \"max_depth\": null, \"depth_estimation_type\": \"metric\",\n      \"reassemble",
        );
        let cfg = DepthAnythingConfig::from_json(&text).unwrap();
        assert_eq!(cfg.kind(), DepthKind::Metric);
        assert_eq!(cfg.resolved_max_depth(), 1.0);
    }

    #[test]
    fn presets_validate_and_names_are_recognised() {
        for v in [Variant::Small, Variant::Base, Variant::Large] {
            let cfg = DepthAnythingConfig::preset(v, None);
            cfg.validate().unwrap();
        }
        let c = DepthAnythingConfig::from_original_file_name(
            "depth_anything_v2_metric_vkitti_vitb.pth",
        )
        .unwrap();
        assert_eq!(c.kind(), DepthKind::Metric);
        assert_eq!(c.resolved_max_depth(), 80.0);
        assert_eq!(c.backbone().hidden_size, 768);
        assert!(DepthAnythingConfig::from_original_file_name("model.pth").is_none());
    }

    #[test]
    fn rejects_inconsistent_configs() {
        let bad =
            SMALL_HF.replace("\"reassemble_hidden_size\": 384", "\"reassemble_hidden_size\": 768");
        assert!(DepthAnythingConfig::from_json(&bad)
            .unwrap_err()
            .contains("reassemble_hidden_size"));
        let bad = SMALL_HF.replace("[48, 96, 192, 384]", "[48, 96, 192]");
        assert!(DepthAnythingConfig::from_json(&bad).unwrap_err().contains("stages"));
        assert!(DepthAnythingConfig::from_json("{nope").unwrap_err().contains("JSON"));
    }
}
