//! Checkpoints: weights, optimiser state and progress, written atomically.
//!
//! A checkpoint is a folder (e.g. `RUN_DIR/last`) with three files:
//! - `weights.safetensors`: every variable of the model's `VarMap` (parameters and BatchNorm
//!   running statistics) under its model name, loadable by `ResNetUNet::new` for prediction;
//! - `optimizer.safetensors`: the Adam moments (`adam.m.<name>`, `adam.v.<name>`);
//! - `state.json`: [`CheckpointState`] (epoch, step, metrics, …).
//!
//! Each file is written through [`crate::fsutil::write_atomic`], `state.json` last. All three
//! carry the same `checkpoint_id` (in the safetensors metadata and the JSON), so [`load`]
//! detects a checkpoint torn by a crash between two writes instead of resuming from mixed files.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle::{Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use super::optim::Adam;
use crate::fsutil::{write_atomic, write_bytes_atomic};
use crate::{Error, Result};

/// Weights file name inside a checkpoint folder.
pub const WEIGHTS_FILE: &str = "weights.safetensors";
/// Optimiser file name inside a checkpoint folder.
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
/// Progress file name inside a checkpoint folder.
pub const STATE_FILE: &str = "state.json";

const ID_KEY: &str = "depthkit.checkpoint_id";

/// Progress saved with a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointState {
    /// Ties the three files together; set by [`save`].
    #[serde(default)]
    pub checkpoint_id: String,
    /// Completed epochs.
    pub epoch: u64,
    /// Completed optimiser steps (Adam's `iterations`).
    pub step: u64,
    /// Learning rate of the next step.
    pub lr: f64,
    /// Metrics of the last epoch (e.g. `val_loss`, `val_abs_rel`).
    #[serde(default)]
    pub metrics: BTreeMap<String, f64>,
    /// Anything else the training loop needs to resume exactly (RNG state, best metric, …).
    #[serde(default)]
    pub extra: serde_json::Value,
}

fn tensors_to_bytes(path: &Path, tensors: &HashMap<String, Tensor>, id: &str) -> Result<Vec<u8>> {
    let mut sorted: Vec<(&String, &Tensor)> = tensors.iter().collect();
    sorted.sort_by(|a, b| a.0.cmp(b.0));
    let mut contiguous = Vec::with_capacity(sorted.len());
    for (k, t) in sorted {
        contiguous.push((k.clone(), t.to_device(&Device::Cpu)?.contiguous()?));
    }
    let metadata = HashMap::from([(ID_KEY.to_string(), id.to_string())]);
    safetensors::tensor::serialize(contiguous.iter().map(|(k, t)| (k.as_str(), t)), Some(metadata))
        .map_err(|e| Error::checkpoint(path, format!("cannot serialise: {e}")))
}

fn read_tensors(path: &Path, device: &Device) -> Result<(HashMap<String, Tensor>, Option<String>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| Error::checkpoint(path, format!("not a safetensors file: {e}")))?;
    let id = meta.metadata().as_ref().and_then(|m| m.get(ID_KEY).cloned());
    let tensors = candle::safetensors::load_buffer(&bytes, device)
        .map_err(|e| Error::checkpoint(path, e.to_string()))?;
    Ok((tensors, id))
}

/// The variables of `varmap` by name.
pub fn varmap_tensors(varmap: &VarMap) -> Result<HashMap<String, Tensor>> {
    let data =
        varmap.data().lock().map_err(|_| Error::bad_input("parameter store lock poisoned"))?;
    Ok(data.iter().map(|(k, v)| (k.clone(), v.as_detached_tensor())).collect())
}

/// Writes a checkpoint of `varmap` and `adam` into `dir` (created if needed), replacing any
/// previous one there file by file. `state.checkpoint_id` is overwritten.
pub fn save(dir: &Path, varmap: &VarMap, adam: &Adam, state: &CheckpointState) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let id = format!("e{}-s{}-{nanos}", state.epoch, state.step);
    let weights = dir.join(WEIGHTS_FILE);
    write_bytes_atomic(&weights, &tensors_to_bytes(&weights, &varmap_tensors(varmap)?, &id)?)?;
    let optimizer = dir.join(OPTIMIZER_FILE);
    write_bytes_atomic(&optimizer, &tensors_to_bytes(&optimizer, &adam.state_tensors(), &id)?)?;
    let state = CheckpointState { checkpoint_id: id, ..state.clone() };
    let json_path = dir.join(STATE_FILE);
    write_atomic(&json_path, |w| {
        serde_json::to_writer_pretty(&mut *w, &state)
            .map_err(|e| Error::checkpoint(&json_path, e.to_string()))?;
        w.write_all(b"\n").map_err(|e| Error::io(&json_path, e))
    })
}

/// Reads only the progress of a checkpoint.
pub fn read_state(dir: &Path) -> Result<CheckpointState> {
    let path = dir.join(STATE_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::checkpoint(&path, e.to_string()))
}

/// Restores a checkpoint into an existing model (`varmap`, built with the same config) and
/// optimiser (built over the same variables). Every variable must be present with its shape;
/// tensors of the file that the model lacks are an error too.
pub fn load(dir: &Path, varmap: &VarMap, adam: &mut Adam) -> Result<CheckpointState> {
    let state = read_state(dir)?;
    let device = {
        let data =
            varmap.data().lock().map_err(|_| Error::bad_input("parameter store lock poisoned"))?;
        data.values().next().map(|v| v.device().clone()).unwrap_or(Device::Cpu)
    };
    let weights_path = dir.join(WEIGHTS_FILE);
    let (weights, wid) = read_tensors(&weights_path, &device)?;
    let opt_path = dir.join(OPTIMIZER_FILE);
    let (opt, oid) = read_tensors(&opt_path, &device)?;
    for (path, id) in [(&weights_path, wid), (&opt_path, oid)] {
        if id.as_deref() != Some(state.checkpoint_id.as_str()) {
            return Err(Error::checkpoint(
                path,
                format!(
                    "belongs to another checkpoint than {STATE_FILE} ({id:?} vs {:?}): torn write?",
                    state.checkpoint_id
                ),
            ));
        }
    }
    {
        let data =
            varmap.data().lock().map_err(|_| Error::bad_input("parameter store lock poisoned"))?;
        let mut missing: Vec<&str> =
            data.keys().filter(|k| !weights.contains_key(*k)).map(String::as_str).collect();
        let mut unused: Vec<&str> =
            weights.keys().filter(|k| !data.contains_key(*k)).map(String::as_str).collect();
        if !missing.is_empty() || !unused.is_empty() {
            missing.sort_unstable();
            unused.sort_unstable();
            return Err(Error::checkpoint(
                &weights_path,
                format!("does not match the model: missing {missing:?}, unexpected {unused:?}"),
            ));
        }
        for (k, var) in data.iter() {
            let t = &weights[k];
            if t.shape() != var.shape() {
                return Err(Error::checkpoint(
                    &weights_path,
                    format!("{k} has shape {:?}, the model {:?}", t.shape(), var.shape()),
                ));
            }
        }
        for (k, var) in data.iter() {
            var.set(&weights[k].to_dtype(var.dtype())?)?;
        }
    }
    adam.load_state(&opt, state.step).map_err(|e| Error::checkpoint(&opt_path, e.to_string()))?;
    adam.set_learning_rate(state.lr);
    Ok(state)
}
