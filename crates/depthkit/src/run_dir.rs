//! A depthkit run folder (`depthkit train --out RUN_DIR`): the names of what it holds, and
//! what tells a run from another folder. Both training (which writes runs) and prediction and
//! evaluation (which read them) build on this module. Its record, `run.json`, holds a
//! [`TrainConfig`](crate::train::TrainConfig) and so lives with training
//! ([`RunInfo`](crate::train::RunInfo)).

use std::path::Path;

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

/// Whether `dir` is missing or an empty folder.
///
/// # Errors
/// [`Error::Config`] when `dir` is a file; [`Error::Io`] when it cannot be read.
pub(crate) fn is_empty_dir(dir: &Path) -> Result<bool> {
    if dir.metadata().is_ok_and(|m| !m.is_dir()) {
        return Err(Error::config(dir, "the run folder is a file, not a folder"));
    }
    match std::fs::read_dir(dir) {
        Ok(mut rd) => Ok(rd.next().is_none()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(true),
        Err(e) => Err(Error::io(dir, e)),
    }
}
