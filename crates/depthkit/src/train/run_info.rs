//! `RUN_DIR/run.json` ([`RunInfo`]): what marks a folder as a depthkit run, the configuration
//! it trains with and the split it trained on; and the checks `--resume` makes on it.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::config::TrainConfig;
use crate::fsutil::write_atomic;
use crate::run_dir::{is_empty_dir, RUN_FILE, RUN_FORMAT};
use crate::{Error, Result};

/// `RUN_DIR/run.json`: what marks a folder as a depthkit run, and its configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    /// Always [`RUN_FORMAT`].
    pub format: String,
    /// Format version (1).
    pub version: u32,
    /// The depthkit version that started the run.
    pub depthkit: String,
    /// The resolved configuration.
    pub config: TrainConfig,
    /// Training samples after the split.
    pub train_samples: usize,
    /// Validation samples.
    pub val_samples: usize,
    /// The pretrained weights file used, if any.
    pub pretrained_file: Option<PathBuf>,
    /// A hash of the sorted train and validation sample names (`fnv1a64:…`), which a resume
    /// checks the dataset still gives (absent in runs of older versions).
    #[serde(default)]
    pub split_hash: Option<String>,
}

impl RunInfo {
    /// Reads `run_dir/run.json`.
    pub fn read(run_dir: &Path) -> Result<RunInfo> {
        let path = run_dir.join(RUN_FILE);
        let text = crate::fsutil::read_json_text(&path)?;
        let info: RunInfo =
            serde_json::from_str(&text).map_err(|e| Error::config(&path, e.to_string()))?;
        if info.format != RUN_FORMAT {
            return Err(Error::config(
                &path,
                format!("not a depthkit run (format {:?})", info.format),
            ));
        }
        Ok(info)
    }

    pub(crate) fn write(&self, run_dir: &Path) -> Result<()> {
        let path = run_dir.join(RUN_FILE);
        write_atomic(&path, |w| {
            serde_json::to_writer_pretty(&mut *w, self)
                .map_err(|e| Error::config(&path, e.to_string()))?;
            w.write_all(b"\n").map_err(|e| Error::io(&path, e))
        })
    }
}

/// Whether `run_dir` is a run that can be resumed (a folder with `run.json`).
///
/// # Errors
/// [`Error::Config`] naming the folder: it does not exist, is empty (the run never started),
/// or has no `run.json`.
pub fn check_resumable(run_dir: &Path) -> Result<()> {
    if run_dir.join(RUN_FILE).is_file() {
        return Ok(());
    }
    let why = if !run_dir.exists() {
        "cannot resume: no such run folder"
    } else if is_empty_dir(run_dir)? {
        "cannot resume: the folder is empty (the run never started; start it without --resume)"
    } else {
        "cannot resume: the folder has no run.json (not a depthkit run)"
    };
    Err(Error::config(run_dir, why))
}

/// The configuration of the run in `run_dir` (for `--resume`).
pub fn run_config(run_dir: &Path) -> Result<TrainConfig> {
    Ok(RunInfo::read(run_dir)?.config)
}

/// The fields of `a` and `b` that differ (by their JSON names), except those a resume may
/// change: `epochs`, `workers` (the batches do not depend on it) and `data` (a moved dataset,
/// checked by the split hash instead).
pub(crate) fn differing_fields(a: &TrainConfig, b: &TrainConfig) -> Vec<String> {
    let (Ok(serde_json::Value::Object(a)), Ok(serde_json::Value::Object(b))) =
        (serde_json::to_value(a), serde_json::to_value(b))
    else {
        return vec!["(unserialisable configuration)".into()];
    };
    a.iter()
        .filter(|(k, v)| {
            !matches!(k.as_str(), "epochs" | "workers" | "data") && b.get(k.as_str()) != Some(v)
        })
        .map(|(k, v)| {
            format!(
                "{k}: run has {}, asked {v}",
                b.get(k.as_str()).unwrap_or(&serde_json::Value::Null)
            )
        })
        .collect()
}
