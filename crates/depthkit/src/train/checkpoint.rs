//! Checkpoints: weights, optimiser state and progress, replaced as a whole.
//!
//! A checkpoint is a folder (e.g. `RUN_DIR/last`) with four files:
//! - `weights.safetensors`: every variable of the model's `VarMap` (parameters and BatchNorm
//!   running statistics) under its model name, loadable by `ResNetUNet::new` for prediction;
//! - `optimizer.safetensors`: the Adam moments (`adam.m.<name>`, `adam.v.<name>`);
//! - `state.json`: [`CheckpointState`] (epoch, step, metrics, …);
//! - `manifest.json`: the size and FNV-1a 64 hash of the other three, written last: a folder
//!   without it, or whose files do not match it, is incomplete or corrupt.
//!
//! **A kill at any instant leaves a complete checkpoint.** [`save`] writes a new folder next to
//! the old one (`last.tmp-<pid>/`, every file synced), then renames `last/` → `last.old/`,
//! `last.tmp-<pid>/` → `last/`, and removes `last.old/`. Whatever instant a crash hits, one of
//! the three is complete; [`recover`] (run by the training loop before it reads a checkpoint)
//! puts the newest complete one back in place and removes the rest, and [`locate`] finds it
//! without changing anything (for prediction, which may run beside a training). All files of
//! one checkpoint also carry the same `checkpoint_id` (safetensors metadata and `state.json`),
//! which is how checkpoints written before the manifest existed are still verified.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle::{Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use super::optim::Optimizer;
use crate::fsutil::write_bytes_atomic;
use crate::{Error, Result};

/// Weights file name inside a checkpoint folder.
pub const WEIGHTS_FILE: &str = "weights.safetensors";
/// Optimiser file name inside a checkpoint folder.
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
/// Progress file name inside a checkpoint folder.
pub const STATE_FILE: &str = "state.json";
/// The completeness record, written last.
pub const MANIFEST_FILE: &str = "manifest.json";
/// The `format` value of `manifest.json`.
pub const MANIFEST_FORMAT: &str = "depthkit-checkpoint";

const ID_KEY: &str = "depthkit.checkpoint_id";
/// The files a manifest must list.
const CHECKPOINT_FILES: [&str; 3] = [WEIGHTS_FILE, OPTIMIZER_FILE, STATE_FILE];

/// Progress saved with a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointState {
    /// Ties the files together; set by [`save`].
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

/// `manifest.json`: what a complete checkpoint folder holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Always [`MANIFEST_FORMAT`].
    pub format: String,
    /// Format version (1).
    pub version: u32,
    /// The `checkpoint_id` of `state.json` and of both safetensors files.
    pub checkpoint_id: String,
    /// Every other file of the folder, by name.
    pub files: BTreeMap<String, FileEntry>,
}

/// One file of a [`Manifest`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileEntry {
    /// Size in bytes.
    pub size: u64,
    /// [`fnv1a64`] of the contents, 16 hexadecimal digits.
    pub fnv1a64: String,
}

impl FileEntry {
    fn of(bytes: &[u8]) -> FileEntry {
        FileEntry { size: bytes.len() as u64, fnv1a64: format!("{:016x}", fnv1a64(bytes)) }
    }
}

/// 64-bit FNV-1a: enough to tell a truncated or damaged file from the one that was written
/// (not a defence against deliberate tampering), and needs no dependency.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

fn tensors_to_bytes(path: &Path, tensors: &HashMap<String, Tensor>, id: &str) -> Result<Vec<u8>> {
    let mut sorted: Vec<(&String, &Tensor)> = tensors.iter().collect();
    sorted.sort_by(|a, b| a.0.cmp(b.0));
    let mut contiguous = Vec::with_capacity(sorted.len());
    for (k, t) in sorted {
        contiguous.push((k.clone(), t.to_device(&Device::Cpu)?.contiguous()?));
    }
    // "format": "pt" is what transformers requires of a model.safetensors' metadata.
    let metadata = HashMap::from([
        (ID_KEY.to_string(), id.to_string()),
        ("format".to_string(), "pt".to_string()),
    ]);
    safetensors::tensor::serialize(contiguous.iter().map(|(k, t)| (k.as_str(), t)), Some(metadata))
        .map_err(|e| Error::checkpoint(path, format!("cannot serialise: {e}")))
}

/// The tensors of a safetensors file held in memory, and its checkpoint id.
fn parse_tensors(
    path: &Path,
    bytes: &[u8],
    device: &Device,
) -> Result<(HashMap<String, Tensor>, Option<String>)> {
    let id = safetensors_id(path, bytes)?;
    let tensors = candle::safetensors::load_buffer(bytes, device)
        .map_err(|e| Error::checkpoint(path, e.to_string()))?;
    Ok((tensors, id))
}

fn safetensors_id(path: &Path, bytes: &[u8]) -> Result<Option<String>> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| Error::checkpoint(path, format!("not a safetensors file: {e}")))?;
    Ok(meta.metadata().as_ref().and_then(|m| m.get(ID_KEY).cloned()))
}

/// The variables of `varmap` by name.
pub fn varmap_tensors(varmap: &VarMap) -> Result<HashMap<String, Tensor>> {
    let data =
        varmap.data().lock().map_err(|_| Error::bad_input("parameter store lock poisoned"))?;
    Ok(data.iter().map(|(k, v)| (k.clone(), v.as_detached_tensor())).collect())
}

/// The folder holding `dir` and `dir`'s name.
fn parent_and_name(dir: &Path) -> Result<(PathBuf, String)> {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .ok_or_else(|| Error::checkpoint(dir, "a checkpoint folder needs a name"))?;
    let parent = match dir.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    Ok((parent, name))
}

/// Where [`save`] builds the next checkpoint of `dir` (`<dir>.tmp-<pid>`).
pub fn temporary_dir(dir: &Path) -> Result<PathBuf> {
    let (parent, name) = parent_and_name(dir)?;
    Ok(parent.join(format!("{name}.tmp-{}", std::process::id())))
}

/// Where [`save`] keeps the previous checkpoint of `dir` while the new one moves in
/// (`<dir>.old`).
pub fn previous_dir(dir: &Path) -> Result<PathBuf> {
    let (parent, name) = parent_and_name(dir)?;
    Ok(parent.join(format!("{name}.old")))
}

/// The `<dir>.tmp-*` folders next to `dir` (left by interrupted saves), sorted.
fn temporary_dirs(dir: &Path) -> Result<Vec<PathBuf>> {
    let (parent, name) = parent_and_name(dir)?;
    let prefix = format!("{name}.tmp-");
    let entries = match std::fs::read_dir(&parent) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(Error::io(&parent, e)),
    };
    let mut found: Vec<PathBuf> = entries
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .map(|e| e.path())
        .collect();
    found.sort();
    Ok(found)
}

fn remove_dir_if_exists(dir: &Path) -> Result<()> {
    match std::fs::remove_dir_all(dir) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(Error::io(dir, e)),
    }
}

/// Makes a folder's entries (new files, renames) durable.
fn sync_dir(dir: &Path) -> Result<()> {
    #[cfg(unix)]
    {
        std::fs::File::open(dir).and_then(|f| f.sync_all()).map_err(|e| Error::io(dir, e))?;
    }
    #[cfg(not(unix))]
    let _ = dir;
    Ok(())
}

/// Writes a checkpoint of `varmap` and the optimiser `adam` as `dir`, replacing any previous
/// one there as a whole (see the [module docs](self)): a crash at any point leaves either the
/// previous or the new checkpoint complete. `state.checkpoint_id` is overwritten.
pub fn save(
    dir: &Path,
    varmap: &VarMap,
    adam: &dyn Optimizer,
    state: &CheckpointState,
) -> Result<()> {
    save_with(dir, varmap, adam, state, &Extras::default())
}

/// What a checkpoint folder holds besides its own files: e.g. a Hugging Face model's
/// `config.json` and `preprocessor_config.json`, and `model.safetensors` as a second name of
/// the weights (a hard link, else a copy), so that the folder is also a model transformers
/// and `depthkit predict` load. The manifest lists them too.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Extras {
    /// Files by name and contents.
    pub files: Vec<(String, Vec<u8>)>,
    /// Another name of [`WEIGHTS_FILE`].
    pub weights_alias: Option<String>,
}

/// [`save`], with `extras` in the folder.
pub fn save_with(
    dir: &Path,
    varmap: &VarMap,
    adam: &dyn Optimizer,
    state: &CheckpointState,
    extras: &Extras,
) -> Result<()> {
    let (parent, _) = parent_and_name(dir)?;
    std::fs::create_dir_all(&parent).map_err(|e| Error::io(&parent, e))?;
    let tmp = temporary_dir(dir)?;
    // Left by an earlier failed save of this process.
    remove_dir_if_exists(&tmp)?;
    std::fs::create_dir(&tmp).map_err(|e| Error::io(&tmp, e))?;
    let result =
        write_folder(&tmp, varmap, adam, state, extras).and_then(|()| replace_dir(&tmp, dir));
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}

/// Fills a fresh folder with a complete checkpoint, `manifest.json` last.
fn write_folder(
    tmp: &Path,
    varmap: &VarMap,
    adam: &dyn Optimizer,
    state: &CheckpointState,
    extras: &Extras,
) -> Result<()> {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let id = format!("e{}-s{}-{nanos}", state.epoch, state.step);
    let weights = tensors_to_bytes(&tmp.join(WEIGHTS_FILE), &varmap_tensors(varmap)?, &id)?;
    let optimizer = tensors_to_bytes(&tmp.join(OPTIMIZER_FILE), &adam.state_tensors(), &id)?;
    let state = CheckpointState { checkpoint_id: id.clone(), ..state.clone() };
    let state_bytes = pretty_json(&tmp.join(STATE_FILE), &state)?;
    let mut files = BTreeMap::new();
    for (name, bytes) in
        [(WEIGHTS_FILE, &weights), (OPTIMIZER_FILE, &optimizer), (STATE_FILE, &state_bytes)]
    {
        // `write_bytes_atomic` syncs each file before the manifest can claim it.
        write_bytes_atomic(&tmp.join(name), bytes)?;
        files.insert(name.to_string(), FileEntry::of(bytes));
    }
    for (name, bytes) in &extras.files {
        write_bytes_atomic(&tmp.join(name), bytes)?;
        files.insert(name.clone(), FileEntry::of(bytes));
    }
    if let Some(alias) = &extras.weights_alias {
        let path = tmp.join(alias);
        if std::fs::hard_link(tmp.join(WEIGHTS_FILE), &path).is_err() {
            write_bytes_atomic(&path, &weights)?;
        }
        files.insert(alias.clone(), FileEntry::of(&weights));
    }
    let manifest =
        Manifest { format: MANIFEST_FORMAT.into(), version: 1, checkpoint_id: id, files };
    let path = tmp.join(MANIFEST_FILE);
    write_bytes_atomic(&path, &pretty_json(&path, &manifest)?)?;
    sync_dir(tmp)
}

/// Pretty JSON with a final newline.
fn pretty_json<T: Serialize>(path: &Path, value: &T) -> Result<Vec<u8>> {
    let mut bytes =
        serde_json::to_vec_pretty(value).map_err(|e| Error::checkpoint(path, e.to_string()))?;
    bytes.push(b'\n');
    Ok(bytes)
}

/// `dir` → `<dir>.old`, `new` → `dir`, then `<dir>.old` removed.
fn replace_dir(new: &Path, dir: &Path) -> Result<()> {
    let (parent, _) = parent_and_name(dir)?;
    let old = previous_dir(dir)?;
    remove_dir_if_exists(&old)?;
    let had_old = match std::fs::rename(dir, &old) {
        Ok(()) => true,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => false,
        Err(e) => return Err(Error::io(dir, e)),
    };
    if let Err(e) = std::fs::rename(new, dir) {
        if had_old {
            let _ = std::fs::rename(&old, dir);
        }
        return Err(Error::io(dir, e));
    }
    sync_dir(&parent)?;
    if had_old {
        std::fs::remove_dir_all(&old).map_err(|e| Error::io(&old, e))?;
    }
    Ok(())
}

/// A checkpoint folder whose files were checked, with the files asked for in memory.
#[derive(Debug, Clone)]
pub struct Verified {
    /// The folder.
    pub dir: PathBuf,
    /// Its `state.json`.
    pub state: CheckpointState,
    /// The contents of the files asked for, by name.
    pub files: HashMap<String, Vec<u8>>,
}

fn incomplete(dir: &Path, what: impl std::fmt::Display) -> Error {
    Error::checkpoint(
        dir,
        format!("incomplete or corrupt checkpoint: {what} (interrupted while saving, or damaged)"),
    )
}

/// Reads `state.json` and the files `names` of the checkpoint in `dir` and checks them: every
/// file the manifest lists must have its size, and those read their hash. A checkpoint written
/// before manifests existed (no `manifest.json`, but the three files) is checked by the
/// `checkpoint_id` that all its files carry.
///
/// # Errors
/// [`Error::Checkpoint`] naming `dir` and the problem when the folder is missing, incomplete
/// or corrupt.
pub fn read_verified(dir: &Path, names: &[&str]) -> Result<Verified> {
    read_verified_with(dir, names, true)
}

fn read_verified_with(dir: &Path, names: &[&str], legacy: bool) -> Result<Verified> {
    if !dir.is_dir() {
        return Err(Error::checkpoint(dir, "no such checkpoint folder"));
    }
    let read = |name: &str| -> Result<Vec<u8>> {
        let path = dir.join(name);
        std::fs::read(&path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => incomplete(dir, format_args!("{name} is missing")),
            _ => Error::io(&path, e),
        })
    };
    let manifest_path = dir.join(MANIFEST_FILE);
    // Bounded and refusing FIFOs and devices: a manifest is a small JSON file.
    let manifest = match std::fs::symlink_metadata(&manifest_path) {
        Ok(_) => {
            let text = crate::fsutil::read_json_text(&manifest_path)?;
            Some(serde_json::from_str::<Manifest>(&text).map_err(|e| {
                incomplete(dir, format_args!("{MANIFEST_FILE} cannot be read ({e})"))
            })?)
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(e) => return Err(Error::io(&manifest_path, e)),
    };
    let mut wanted: Vec<&str> = names.to_vec();
    if !wanted.contains(&STATE_FILE) {
        wanted.push(STATE_FILE);
    }
    let mut files = HashMap::new();
    match &manifest {
        Some(m) => {
            if m.format != MANIFEST_FORMAT || m.version != 1 {
                return Err(incomplete(
                    dir,
                    format_args!("{MANIFEST_FILE} has format {:?} v{}", m.format, m.version),
                ));
            }
            for name in CHECKPOINT_FILES {
                let Some(entry) = m.files.get(name) else {
                    return Err(incomplete(dir, format_args!("{MANIFEST_FILE} lacks {name}")));
                };
                let size = match std::fs::metadata(dir.join(name)) {
                    Ok(md) => md.len(),
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                        return Err(incomplete(dir, format_args!("{name} is missing")))
                    }
                    Err(e) => return Err(Error::io(dir.join(name), e)),
                };
                if size != entry.size {
                    return Err(incomplete(
                        dir,
                        format_args!("{name} has {size} bytes, the manifest says {}", entry.size),
                    ));
                }
            }
            for name in &wanted {
                let bytes = read(name)?;
                let Some(entry) = m.files.get(*name) else {
                    return Err(incomplete(dir, format_args!("{MANIFEST_FILE} lacks {name}")));
                };
                if FileEntry::of(&bytes) != *entry {
                    return Err(incomplete(
                        dir,
                        format_args!("{name} does not match its hash in {MANIFEST_FILE}"),
                    ));
                }
                files.insert(name.to_string(), bytes);
            }
        }
        None if legacy && CHECKPOINT_FILES.iter().all(|n| dir.join(n).is_file()) => {
            for name in &wanted {
                files.insert(name.to_string(), read(name)?);
            }
        }
        None => return Err(incomplete(dir, format_args!("{MANIFEST_FILE} is missing"))),
    }
    let state_path = dir.join(STATE_FILE);
    let state: CheckpointState = serde_json::from_slice(&files[STATE_FILE])
        .map_err(|e| Error::checkpoint(&state_path, e.to_string()))?;
    if let Some(m) = &manifest {
        if m.checkpoint_id != state.checkpoint_id {
            return Err(incomplete(
                dir,
                format_args!("{STATE_FILE} belongs to another checkpoint than {MANIFEST_FILE}"),
            ));
        }
    }
    for name in [WEIGHTS_FILE, OPTIMIZER_FILE] {
        if let Some(bytes) = files.get(name) {
            let id = safetensors_id(&dir.join(name), bytes)?;
            if id.as_deref() != Some(state.checkpoint_id.as_str()) {
                return Err(incomplete(
                    dir,
                    format_args!(
                        "{name} belongs to another checkpoint than {STATE_FILE} ({id:?} vs {:?})",
                        state.checkpoint_id
                    ),
                ));
            }
        }
    }
    Ok(Verified { dir: dir.to_path_buf(), state, files })
}

/// Whether `dir` holds a complete checkpoint (manifest, sizes and hashes).
fn is_complete(dir: &Path) -> bool {
    read_verified_with(dir, &CHECKPOINT_FILES, false).is_ok()
}

/// The complete checkpoint an interrupted save left instead of `dir`: the newest complete
/// `<dir>.tmp-*` (by step), else a complete `<dir>.old`.
fn leftover(dir: &Path) -> Result<Option<PathBuf>> {
    let mut best: Option<(u64, PathBuf)> = None;
    for tmp in temporary_dirs(dir)? {
        if let Ok(v) = read_verified_with(&tmp, &CHECKPOINT_FILES, false) {
            if best.as_ref().is_none_or(|(step, _)| v.state.step > *step) {
                best = Some((v.state.step, tmp));
            }
        }
    }
    if let Some((_, p)) = best {
        return Ok(Some(p));
    }
    let old = previous_dir(dir)?;
    Ok(is_complete(&old).then_some(old))
}

/// The folder to read the checkpoint `dir` from, changing nothing: `dir` itself when it
/// exists (checked when read), else what an interrupted save left complete; `None` when there
/// is no checkpoint.
pub fn locate(dir: &Path) -> Result<Option<PathBuf>> {
    if dir.exists() {
        return Ok(Some(dir.to_path_buf()));
    }
    leftover(dir)
}

/// Repairs what an interrupted [`save`] of `dir` left behind: when `dir` is missing, the
/// newest complete leftover is renamed into place; every other `<dir>.tmp-*` and `<dir>.old`
/// is removed, and so are the temporary files an interrupted file write left inside `dir`.
/// Returns whether `dir` now exists. Only for a run no other process is writing.
pub fn recover(dir: &Path) -> Result<bool> {
    let (parent, _) = parent_and_name(dir)?;
    if !dir.exists() {
        if let Some(found) = leftover(dir)? {
            std::fs::rename(&found, dir).map_err(|e| Error::io(dir, e))?;
            sync_dir(&parent)?;
        }
    }
    for tmp in temporary_dirs(dir)? {
        remove_dir_if_exists(&tmp)?;
    }
    remove_dir_if_exists(&previous_dir(dir)?)?;
    if !dir.is_dir() {
        return Ok(false);
    }
    // `fsutil::write_atomic`'s temporaries of the file-by-file checkpoints older versions
    // wrote in place (the 100 MB `.weights.safetensors.tmp-…` a kill left).
    crate::fsutil::remove_stale_temporaries(dir)?;
    Ok(true)
}

/// Reads only the progress of a checkpoint.
pub fn read_state(dir: &Path) -> Result<CheckpointState> {
    let path = dir.join(STATE_FILE);
    let text = crate::fsutil::read_json_text(&path)?;
    serde_json::from_str(&text).map_err(|e| Error::checkpoint(&path, e.to_string()))
}

/// Restores a checkpoint into an existing model (`varmap`, built with the same config) and
/// optimiser (built over the same variables), after [`read_verified`]. Every variable must be
/// present with its shape; tensors of the file that the model lacks are an error too.
pub fn load(dir: &Path, varmap: &VarMap, adam: &mut dyn Optimizer) -> Result<CheckpointState> {
    let verified = read_verified(dir, &[WEIGHTS_FILE, OPTIMIZER_FILE])?;
    let state = verified.state;
    let device = {
        let data =
            varmap.data().lock().map_err(|_| Error::bad_input("parameter store lock poisoned"))?;
        data.values().next().map(|v| v.device().clone()).unwrap_or(Device::Cpu)
    };
    let weights_path = dir.join(WEIGHTS_FILE);
    let (weights, _) = parse_tensors(&weights_path, &verified.files[WEIGHTS_FILE], &device)?;
    let opt_path = dir.join(OPTIMIZER_FILE);
    let (opt, _) = parse_tensors(&opt_path, &verified.files[OPTIMIZER_FILE], &device)?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::optim::{Adam, AdamConfig};
    use candle::DType;

    fn model(value: f64) -> (VarMap, Adam) {
        let varmap = VarMap::new();
        varmap
            .get((2, 3), "layer.weight", candle_nn::Init::Const(value), DType::F32, &Device::Cpu)
            .unwrap();
        let adam = Adam::new(crate::train::trainable_vars(&varmap).unwrap(), AdamConfig::default())
            .unwrap();
        (varmap, adam)
    }

    fn state(step: u64) -> CheckpointState {
        CheckpointState {
            checkpoint_id: String::new(),
            epoch: step,
            step,
            lr: 1e-3,
            metrics: BTreeMap::new(),
            extra: serde_json::Value::Null,
        }
    }

    /// The names in `dir`, sorted.
    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    /// Saves a checkpoint of `step` as `parent/name` and returns its path.
    fn saved(parent: &Path, name: &str, step: u64) -> PathBuf {
        let (varmap, adam) = model(step as f64);
        let dir = parent.join(name);
        save(&dir, &varmap, &adam, &state(step)).unwrap();
        dir
    }

    #[test]
    fn a_save_replaces_the_folder_as_a_whole_and_leaves_nothing_else() {
        let tmp = tempfile::tempdir().unwrap();
        let last = saved(tmp.path(), "last", 1);
        saved(tmp.path(), "last", 2);
        assert_eq!(names(tmp.path()), ["last"]);
        assert_eq!(
            names(&last),
            [MANIFEST_FILE, OPTIMIZER_FILE, STATE_FILE, WEIGHTS_FILE].map(String::from)
        );
        let v = read_verified(&last, &CHECKPOINT_FILES).unwrap();
        assert_eq!(v.state.step, 2);
        let (varmap, mut adam) = model(0.0);
        assert_eq!(load(&last, &varmap, &mut adam).unwrap().step, 2);
    }

    #[test]
    fn recovery_takes_the_newest_complete_checkpoint_whatever_instant_the_save_was_killed() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path();
        let last = p.join("last");
        // Killed between `last` → `last.old` and `last.tmp` → `last`: both complete.
        saved(p, "last.old", 1);
        saved(p, "last.tmp-999", 2);
        assert_eq!(locate(&last).unwrap(), Some(p.join("last.tmp-999")));
        assert!(recover(&last).unwrap());
        assert_eq!(names(p), ["last"]);
        assert_eq!(read_verified(&last, &CHECKPOINT_FILES).unwrap().state.step, 2);

        // Killed while writing the new folder (no manifest yet): the previous one.
        std::fs::rename(&last, p.join("last.old")).unwrap();
        let partial = saved(p, "last.tmp-998", 3);
        std::fs::remove_file(partial.join(MANIFEST_FILE)).unwrap();
        assert_eq!(locate(&last).unwrap(), Some(p.join("last.old")));
        assert!(recover(&last).unwrap());
        assert_eq!(names(p), ["last"]);
        assert_eq!(read_verified(&last, &CHECKPOINT_FILES).unwrap().state.step, 2);

        // Killed before the first save finished: nothing to resume from, nothing left.
        let fresh = p.join("fresh");
        let partial = saved(p, "fresh.tmp-1", 1);
        std::fs::write(partial.join(WEIGHTS_FILE), b"torn").unwrap();
        assert_eq!(locate(&fresh).unwrap(), None);
        assert!(!recover(&fresh).unwrap());
        assert_eq!(names(p), ["last"]);

        // Killed while removing `last.old`, or with a stale temporary file inside: cleaned.
        saved(p, "last.old", 1);
        saved(p, "last.tmp-5", 9);
        std::fs::write(last.join(".weights.safetensors.tmp-4294967294-0"), b"100 MB").unwrap();
        assert!(recover(&last).unwrap());
        assert_eq!(names(p), ["last"]);
        assert!(!names(&last).iter().any(|n| n.contains(".tmp-")));
        assert_eq!(read_verified(&last, &CHECKPOINT_FILES).unwrap().state.step, 2);
    }

    #[test]
    fn a_damaged_checkpoint_is_refused_naming_its_folder() {
        let tmp = tempfile::tempdir().unwrap();
        let last = saved(tmp.path(), "last", 1);
        let weights = last.join(WEIGHTS_FILE);
        let good = std::fs::read(&weights).unwrap();
        let mut flipped = good.clone();
        *flipped.last_mut().unwrap() ^= 1;
        std::fs::write(&weights, &flipped).unwrap();
        let e = read_verified(&last, &[WEIGHTS_FILE]).unwrap_err().to_string();
        assert!(
            e.contains("last") && e.contains("incomplete or corrupt") && e.contains("hash"),
            "{e}"
        );
        std::fs::write(&weights, &good[..good.len() / 2]).unwrap();
        let e = read_verified(&last, &[]).unwrap_err().to_string();
        assert!(e.contains(WEIGHTS_FILE) && e.contains("bytes"), "{e}");
        std::fs::write(&weights, &good).unwrap();
        read_verified(&last, &CHECKPOINT_FILES).unwrap();
        std::fs::remove_file(last.join(STATE_FILE)).unwrap();
        let e = read_verified(&last, &[]).unwrap_err().to_string();
        assert!(e.contains("last") && e.contains("state.json is missing"), "{e}");
        let (varmap, mut adam) = model(0.0);
        let e = load(&last, &varmap, &mut adam).unwrap_err().to_string();
        assert!(e.contains("incomplete or corrupt"), "{e}");
    }

    #[test]
    fn checkpoints_from_before_the_manifest_are_still_verified_by_their_ids() {
        let tmp = tempfile::tempdir().unwrap();
        let last = saved(tmp.path(), "last", 1);
        std::fs::remove_file(last.join(MANIFEST_FILE)).unwrap();
        read_verified(&last, &CHECKPOINT_FILES).unwrap();
        // A torn legacy checkpoint: weights of another save.
        let other = saved(tmp.path(), "other", 2);
        std::fs::copy(other.join(WEIGHTS_FILE), last.join(WEIGHTS_FILE)).unwrap();
        let e = read_verified(&last, &[WEIGHTS_FILE]).unwrap_err().to_string();
        assert!(e.contains("another checkpoint"), "{e}");
    }
}
