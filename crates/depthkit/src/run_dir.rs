//! A depthkit run folder (`depthkit train --out RUN_DIR`): the names of what it holds and its
//! record, `run.json`. Both training (which writes runs) and prediction and evaluation (which
//! read them) build on this module, so neither reaches into the other for it.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::fsutil::write_atomic;
use crate::train::TrainConfig;
use crate::{Error, Result};

/// Whether `path` is a depthkit training run (a folder with `run.json`).
pub fn is_run_dir(path: &Path) -> bool {
    path.join(RUN_FILE).is_file()
}

/// The configuration file of a run.
pub const RUN_FILE: &str = "run.json";
/// The latest checkpoint's folder.
pub const LAST_DIR: &str = "last";
/// The best checkpoint's folder.
pub const BEST_DIR: &str = "best";
/// The lock a training holds on its run folder.
pub const LOCK_FILE: &str = ".lock";
/// The metrics file.
pub const METRICS_FILE: &str = "metrics.csv";
/// The curves.
pub const PLOT_FILE: &str = "loss.png";
/// The `format` value of `run.json`.
pub const RUN_FORMAT: &str = "depthkit-run";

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
    /// [`split_hash`](crate::train::run::split_hash) of the train and validation samples
    /// (absent in runs of older versions).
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
