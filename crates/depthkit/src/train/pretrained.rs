//! ImageNet weights for the U-Net's encoder: a local file or folder, or a hub repository
//! (through [`crate::hub`]'s one door to the hub), read as a torchvision/timm ResNet state dict.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle::Tensor;

use crate::{weights, Error, Result};

/// Weight file names tried inside a pretrained-weights folder or hub repository, in order.
const PRETRAINED_NAMES: &[&str] = &["model.safetensors", "pytorch_model.bin"];

/// Finds the weights file of `spec`: a `.safetensors`/`.pth` file, a folder holding one, or a
/// hub id (`timm/resnet50.tv_in1k`, optionally `@revision`) whose `model.safetensors` (else
/// `pytorch_model.bin`) is fetched into the standard cache (only the cache with
/// `HF_HUB_OFFLINE`).
pub fn resolve_pretrained(spec: &str) -> Result<PathBuf> {
    let path = Path::new(spec);
    if path.is_file() {
        return Ok(path.to_path_buf());
    }
    if path.is_dir() {
        if let Some(p) = PRETRAINED_NAMES.iter().map(|n| path.join(n)).find(|p| p.is_file()) {
            return Ok(p);
        }
        let mut found: Vec<PathBuf> = std::fs::read_dir(path)
            .map_err(|e| Error::io(path, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                matches!(p.extension().and_then(|e| e.to_str()), Some("safetensors" | "pth" | "pt"))
            })
            .collect();
        found.sort();
        return match found.len() {
            1 => Ok(found.remove(0)),
            0 => Err(Error::config(path, "folder has no .safetensors or .pth weights")),
            _ => Err(Error::config(path, "folder has several weight files; name one")),
        };
    }
    let looks_like_id = spec.matches('/').count() == 1
        && !spec.starts_with(['.', '/', '~'])
        && !spec.ends_with(".safetensors")
        && !spec.ends_with(".pth");
    if !looks_like_id {
        return Err(Error::config(path, "no such pretrained weights file or folder"));
    }
    fetch_hub_weights(spec)
}

#[cfg(feature = "hub")]
fn fetch_hub_weights(spec: &str) -> Result<PathBuf> {
    let repo = crate::hub::HubRepo::open(spec)?;
    let id = repo.id();
    let mut last = String::new();
    for name in PRETRAINED_NAMES {
        match repo.get(name) {
            Ok(Some(p)) => return Ok(p),
            Ok(None) => last = format!("{name}: not found"),
            Err(e) => last = format!("{name}: {e}"),
        }
    }
    if repo.is_offline() {
        return Err(Error::Hub(format!(
            "pretrained weights {id:?} are not in the local cache {} and HF_HUB_OFFLINE is \
             set; download them once online, pass a local file, or use --pretrained none",
            repo.cache_path().display()
        )));
    }
    Err(Error::Hub(format!(
        "cannot download the pretrained weights {id:?} ({last}); no network? pass a local \
         file, or use --pretrained none"
    )))
}

#[cfg(not(feature = "hub"))]
fn fetch_hub_weights(spec: &str) -> Result<PathBuf> {
    Err(Error::Hub(format!(
        "{spec:?} is not a local file or folder, and depthkit was built without the `hub` feature"
    )))
}

/// Whether a tensor of a torchvision/timm ResNet checkpoint is one the encoder does not use
/// (the classifier `fc.*`, BatchNorm step counters).
fn unused_by_encoder(name: &str) -> bool {
    name.starts_with("fc.") || name.ends_with(".num_batches_tracked")
}

/// Reads a torchvision/timm ResNet state dict (safetensors or `.pth`) for the U-Net encoder:
/// names get the `encoder.` prefix; the classifier and BatchNorm step counters are dropped.
/// Returns the tensors and the file they came from.
pub fn load_pretrained(spec: &str) -> Result<(HashMap<String, Tensor>, PathBuf)> {
    let path = resolve_pretrained(spec)?;
    let tensors = weights::read_tensors(&path)?;
    let kept: HashMap<String, Tensor> = tensors
        .into_iter()
        .filter(|(k, _)| !unused_by_encoder(k))
        .map(|(k, v)| (format!("encoder.{k}"), v))
        .collect();
    if kept.is_empty() {
        return Err(Error::checkpoint(&path, "no ResNet encoder tensor in the checkpoint"));
    }
    Ok((kept, path))
}
