//! Checkpoint loading: reading tensors, the one rename table, and the key audit.
//!
//! **Invariant:** every model is built through [`build_audited`], so a checkpoint that does not
//! match its configuration is an error that names the tensor: a tensor the model needs and the
//! file lacks, a tensor of the wrong shape, or a tensor in the file that nothing used.
//! (candle's `VarBuilder` alone silently ignores extra tensors.)
//!
//! Depth Anything V2's canonical names are the `*-hf` on-disk names (`backbone.*`, `neck.*`,
//! `head.*`, with `attention.attention.{query,key,value}` and `attention.output.dense`).
//! [`canonical_depth_anything_names`] maps the two other layouts onto them:
//! - transformers 5's in-memory spelling (`q_proj`, `k_proj`, `v_proj`, `o_proj`);
//! - the original Depth-Anything-V2 checkpoints (`pretrained.*`, fused `attn.qkv`,
//!   `depth_head.*` with the refinenet order reversed).
//!
//! All three layouts are described in `docs/reference/depth-anything-v2.md` §7.

use std::collections::{BTreeSet, HashMap};
use std::path::Path;
use std::sync::{Arc, Mutex};

use candle::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;

use crate::{Error, Result};

/// Reads every tensor of a `.safetensors` or PyTorch (`.pth`, `.pt`, `.bin`, `.ckpt`) file onto the CPU.
pub fn read_tensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    if !path.is_file() {
        return Err(Error::checkpoint(path, "no such checkpoint file"));
    }
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let result = match ext.as_str() {
        "safetensors" => candle::safetensors::load(path, &Device::Cpu),
        "pth" | "pt" | "bin" | "ckpt" => read_pth(path),
        _ => {
            return Err(Error::checkpoint(
                path,
                "unknown checkpoint format (expected .safetensors, .pth, .pt, .bin or .ckpt)",
            ))
        }
    };
    result.map_err(|e| Error::checkpoint(path, format!("cannot read checkpoint: {e}")))
}

/// A PyTorch pickle checkpoint: a plain state dict, or one nested under `model`/`state_dict`.
fn read_pth(path: &Path) -> candle::Result<HashMap<String, Tensor>> {
    let mut tensors = candle::pickle::read_all(path)?;
    if tensors.is_empty() {
        for key in ["model", "state_dict"] {
            if let Ok(t) = candle::pickle::read_all_with_key(path, Some(key)) {
                if !t.is_empty() {
                    tensors = t;
                    break;
                }
            }
        }
    }
    Ok(tensors.into_iter().collect())
}

/// Which naming scheme a Depth Anything checkpoint uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// `*-hf` on-disk names (canonical).
    Hf,
    /// transformers 5 in-memory names (`q_proj`, ...).
    HfNewNames,
    /// The original Depth-Anything-V2 repository (`pretrained.*`, `depth_head.*`).
    Original,
}

/// Detects the layout of a Depth Anything checkpoint from its keys.
pub fn detect_layout<'a>(mut keys: impl Iterator<Item = &'a String>) -> Layout {
    let mut layout = Layout::Hf;
    for k in keys.by_ref() {
        if k.starts_with("pretrained.") || k.starts_with("depth_head.") {
            return Layout::Original;
        }
        if k.contains(".q_proj.") || k.contains(".o_proj.") {
            layout = Layout::HfNewNames;
        }
    }
    layout
}

/// Renames a Depth Anything checkpoint to the canonical `*-hf` on-disk names; the one rename
/// table of the project. Keys it does not know are kept, so the audit reports them.
pub fn canonical_depth_anything_names(
    tensors: HashMap<String, Tensor>,
) -> candle::Result<HashMap<String, Tensor>> {
    match detect_layout(tensors.keys()) {
        Layout::Hf => Ok(tensors),
        Layout::HfNewNames => {
            Ok(tensors.into_iter().map(|(k, v)| (rename_new_attention(&k), v)).collect())
        }
        Layout::Original => {
            let fusion_layers = tensors
                .keys()
                .filter_map(|k| k.strip_prefix("depth_head.scratch.refinenet"))
                .filter_map(|rest| rest.split('.').next()?.parse::<usize>().ok())
                .max()
                .unwrap_or(4);
            let mut out = HashMap::with_capacity(tensors.len() + 64);
            for (k, v) in tensors {
                if let Some((block, kind)) = qkv_key(&k) {
                    let d = v.dim(0)? / 3;
                    for (j, name) in ["query", "key", "value"].iter().enumerate() {
                        let part = v.narrow(0, j * d, d)?.contiguous()?;
                        out.insert(
                            format!(
                                "backbone.encoder.layer.{block}.attention.attention.{name}.{kind}"
                            ),
                            part,
                        );
                    }
                } else {
                    out.insert(rename_original(&k, fusion_layers), v);
                }
            }
            Ok(out)
        }
    }
}

/// True for the keys of an official Video Depth Anything checkpoint (`pretrained.*` and a
/// `head.*` with `head.motion_modules.*`).
pub fn is_video_depth_anything<'a>(mut keys: impl Iterator<Item = &'a String>) -> bool {
    keys.any(|k| k.starts_with("head.motion_modules."))
}

/// Renames an official Video Depth Anything checkpoint to the names
/// [`crate::models::VideoDepthAnything`] reads: the backbone and the DPT as Depth Anything V2's
/// original layout maps them (its `head.*` is V2's `depth_head.*`), the motion modules
/// `head.motion_modules.*` as `neck.motion_modules.*`. Other keys are kept, for the audit.
pub fn canonical_video_depth_anything_names(
    tensors: HashMap<String, Tensor>,
) -> candle::Result<HashMap<String, Tensor>> {
    let mut motion = HashMap::new();
    let mut rest = HashMap::with_capacity(tensors.len());
    for (k, v) in tensors {
        if let Some(m) = k.strip_prefix("head.motion_modules.") {
            motion.insert(format!("neck.motion_modules.{m}"), v);
        } else if let Some(h) = k.strip_prefix("head.") {
            rest.insert(format!("depth_head.{h}"), v);
        } else {
            rest.insert(k, v);
        }
    }
    let mut out = if rest.keys().any(|k| k.starts_with("pretrained.")) {
        canonical_depth_anything_names(rest)?
    } else {
        rest
    };
    out.extend(motion);
    Ok(out)
}

fn rename_new_attention(k: &str) -> String {
    // `...attention.q_proj.weight` (and the double `attention.attention.q_proj` spelling).
    let k = k.replace("attention.attention.q_proj.", "attention.q_proj.");
    let k = k.replace("attention.attention.k_proj.", "attention.k_proj.");
    let k = k.replace("attention.attention.v_proj.", "attention.v_proj.");
    let k = k.replace("attention.output.o_proj.", "attention.o_proj.");
    k.replace("attention.q_proj.", "attention.attention.query.")
        .replace("attention.k_proj.", "attention.attention.key.")
        .replace("attention.v_proj.", "attention.attention.value.")
        .replace("attention.o_proj.", "attention.output.dense.")
}

/// `pretrained.blocks.{i}.attn.qkv.{weight,bias}` → (i, weight|bias).
fn qkv_key(k: &str) -> Option<(usize, &str)> {
    let rest = k.strip_prefix("pretrained.blocks.")?;
    let (block, rest) = rest.split_once('.')?;
    let kind = rest.strip_prefix("attn.qkv.")?;
    Some((block.parse().ok()?, kind))
}

fn rename_original(k: &str, fusion_layers: usize) -> String {
    if let Some(rest) = k.strip_prefix("pretrained.") {
        let direct = match rest {
            "cls_token" => Some("backbone.embeddings.cls_token".to_string()),
            "mask_token" => Some("backbone.embeddings.mask_token".to_string()),
            "pos_embed" => Some("backbone.embeddings.position_embeddings".to_string()),
            _ => None,
        };
        if let Some(d) = direct {
            return d;
        }
        if let Some(p) = rest.strip_prefix("patch_embed.proj.") {
            return format!("backbone.embeddings.patch_embeddings.projection.{p}");
        }
        if let Some(p) = rest.strip_prefix("norm.") {
            return format!("backbone.layernorm.{p}");
        }
        if let Some(b) = rest.strip_prefix("blocks.") {
            if let Some((i, p)) = b.split_once('.') {
                let p = match p {
                    "ls1.gamma" => "layer_scale1.lambda1".to_string(),
                    "ls2.gamma" => "layer_scale2.lambda1".to_string(),
                    p => match p.strip_prefix("attn.proj.") {
                        Some(s) => format!("attention.output.dense.{s}"),
                        None => p.to_string(),
                    },
                };
                return format!("backbone.encoder.layer.{i}.{p}");
            }
        }
        return k.to_string();
    }
    if let Some(rest) = k.strip_prefix("depth_head.") {
        if let Some(p) = rest.strip_prefix("projects.") {
            return format!("neck.reassemble_stage.layers.{}", insert_after_index(p, "projection"));
        }
        if let Some(p) = rest.strip_prefix("resize_layers.") {
            return format!("neck.reassemble_stage.layers.{}", insert_after_index(p, "resize"));
        }
        if let Some(s) = rest.strip_prefix("scratch.") {
            if let Some(p) = s.strip_prefix("output_conv1.") {
                return format!("head.conv1.{p}");
            }
            if let Some(p) = s.strip_prefix("output_conv2.0.") {
                return format!("head.conv2.{p}");
            }
            if let Some(p) = s.strip_prefix("output_conv2.2.") {
                return format!("head.conv3.{p}");
            }
            if let Some(l) = s.strip_prefix("layer") {
                if let Some((n, p)) = l.split_once("_rn.") {
                    if let Ok(n) = n.parse::<usize>() {
                        if n >= 1 {
                            return format!("neck.convs.{}.{p}", n - 1);
                        }
                    }
                }
            }
            if let Some(r) = s.strip_prefix("refinenet") {
                if let Some((n, p)) = r.split_once('.') {
                    if let Ok(n) = n.parse::<usize>() {
                        if (1..=fusion_layers).contains(&n) {
                            let p = p
                                .replace("out_conv.", "projection.")
                                .replace("resConfUnit1.conv", "residual_layer1.convolution")
                                .replace("resConfUnit2.conv", "residual_layer2.convolution");
                            return format!("neck.fusion_stage.layers.{}.{p}", fusion_layers - n);
                        }
                    }
                }
            }
        }
    }
    k.to_string()
}

/// `"{j}.weight"` → `"{j}.{name}.weight"`.
fn insert_after_index(p: &str, name: &str) -> String {
    match p.split_once('.') {
        Some((j, rest)) => format!("{j}.{name}.{rest}"),
        None => p.to_string(),
    }
}

/// A `VarBuilder` backend over a map of tensors that records which tensors were used.
struct AuditBackend {
    tensors: HashMap<String, Tensor>,
    used: Mutex<BTreeSet<String>>,
}

struct AuditHandle(Arc<AuditBackend>);

impl SimpleBackend for AuditHandle {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle::Result<Tensor> {
        let t = self.get_unchecked(name, dtype, dev)?;
        if t.shape() != &s {
            candle::bail!(
                "tensor {name} has shape {:?} in the checkpoint, the configuration needs {:?}",
                t.dims(),
                s.dims()
            );
        }
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle::Result<Tensor> {
        let t = self
            .0
            .tensors
            .get(name)
            .ok_or_else(|| candle::Error::Msg(format!("missing tensor {name}")))?;
        if let Ok(mut used) = self.0.used.lock() {
            used.insert(name.to_string());
        }
        t.to_dtype(dtype)?.to_device(dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.0.tensors.contains_key(name)
    }
}

/// Builds a model from `tensors` and checks that the checkpoint and the model agree exactly.
///
/// `path` names the checkpoint in error messages. Errors: a missing tensor, a shape mismatch
/// (both reported by `build` through the backend), or tensors that nothing used.
pub fn build_audited<M>(
    path: &Path,
    tensors: HashMap<String, Tensor>,
    dtype: DType,
    device: &Device,
    build: impl FnOnce(VarBuilder) -> Result<M>,
) -> Result<M> {
    let backend = Arc::new(AuditBackend { tensors, used: Mutex::new(BTreeSet::new()) });
    let vb =
        VarBuilder::from_backend(Box::new(AuditHandle(backend.clone())), dtype, device.clone());
    // A tensor the builder cannot get (missing, mis-shaped) is the checkpoint's fault.
    let model = build(vb).map_err(|e| match e {
        Error::Candle(e) => Error::checkpoint(path, e.to_string()),
        other => other,
    })?;
    let used = backend.used.lock().map(|u| u.clone()).unwrap_or_default();
    let mut unused: Vec<&String> = backend.tensors.keys().filter(|k| !used.contains(*k)).collect();
    if !unused.is_empty() {
        unused.sort();
        let n = unused.len();
        let shown: Vec<&str> = unused.iter().take(8).map(|s| s.as_str()).collect();
        let more =
            if n > shown.len() { format!(" and {} more", n - shown.len()) } else { String::new() };
        return Err(Error::checkpoint(
            path,
            format!(
                "{n} tensor(s) in the checkpoint are not used by the model configuration: {}{more} \
                 (does config.json match the weights?)",
                shown.join(", ")
            ),
        ));
    }
    Ok(model)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn original_names_map_to_hf_names() {
        let cases = [
            ("pretrained.pos_embed", "backbone.embeddings.position_embeddings"),
            (
                "pretrained.patch_embed.proj.weight",
                "backbone.embeddings.patch_embeddings.projection.weight",
            ),
            ("pretrained.blocks.3.ls2.gamma", "backbone.encoder.layer.3.layer_scale2.lambda1"),
            (
                "pretrained.blocks.3.attn.proj.bias",
                "backbone.encoder.layer.3.attention.output.dense.bias",
            ),
            ("pretrained.blocks.0.mlp.fc1.weight", "backbone.encoder.layer.0.mlp.fc1.weight"),
            ("pretrained.norm.weight", "backbone.layernorm.weight"),
            ("depth_head.projects.2.bias", "neck.reassemble_stage.layers.2.projection.bias"),
            ("depth_head.resize_layers.3.weight", "neck.reassemble_stage.layers.3.resize.weight"),
            ("depth_head.scratch.layer1_rn.weight", "neck.convs.0.weight"),
            (
                "depth_head.scratch.refinenet4.out_conv.weight",
                "neck.fusion_stage.layers.0.projection.weight",
            ),
            (
                "depth_head.scratch.refinenet1.resConfUnit2.conv1.bias",
                "neck.fusion_stage.layers.3.residual_layer2.convolution1.bias",
            ),
            ("depth_head.scratch.output_conv2.2.weight", "head.conv3.weight"),
            ("depth_head.unknown", "depth_head.unknown"),
        ];
        for (from, to) in cases {
            assert_eq!(rename_original(from, 4), to, "{from}");
        }
        assert_eq!(
            rename_new_attention("backbone.encoder.layer.1.attention.q_proj.weight"),
            "backbone.encoder.layer.1.attention.attention.query.weight"
        );
        assert_eq!(
            rename_new_attention("backbone.encoder.layer.1.attention.o_proj.bias"),
            "backbone.encoder.layer.1.attention.output.dense.bias"
        );
    }

    #[test]
    fn audit_reports_missing_unused_and_mis_shaped() {
        let dev = Device::Cpu;
        let t = |n: usize| Tensor::zeros(n, DType::F32, &dev).unwrap();
        let p = Path::new("ckpt.safetensors");
        let map: HashMap<String, Tensor> =
            [("a".to_string(), t(2)), ("b".to_string(), t(3))].into_iter().collect();
        let ok = build_audited(p, map.clone(), DType::F32, &dev, |vb| {
            Ok((vb.get(2, "a")?, vb.get(3, "b")?))
        });
        assert!(ok.is_ok());
        let err = build_audited(p, map.clone(), DType::F32, &dev, |vb| Ok(vb.get(2, "a")?))
            .unwrap_err()
            .to_string();
        assert!(err.contains("ckpt.safetensors") && err.contains(": b"), "{err}");
        let err = build_audited(p, map.clone(), DType::F32, &dev, |vb| Ok(vb.get(2, "c")?))
            .unwrap_err()
            .to_string();
        assert!(err.contains("missing tensor c"), "{err}");
        let err = build_audited(p, map, DType::F32, &dev, |vb| Ok(vb.get(5, "b")?))
            .unwrap_err()
            .to_string();
        assert!(err.contains("tensor b has shape [3]"), "{err}");
    }
}
