//! Helpers shared by the CLI test binaries: run the real `depthkit` binary offline.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub mod http;
pub mod package;
pub mod python;
pub mod server;

/// `&[&OsStr]` from anything that is `AsRef<OsStr>` (strings, paths).
macro_rules! args {
    ($($a:expr),* $(,)?) => { &[$(std::ffi::OsStr::new(&$a)),*] };
}

/// The committed tiny random-weight Depth Anything model.
pub fn tiny_model() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../depthkit/tests/fixtures/depth_anything/models/tiny-relative")
}

/// Runs `depthkit ARGS` with the hub offline.
pub fn depthkit(args: &[&std::ffi::OsStr]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_depthkit"))
        .args(args)
        .env("HF_HUB_OFFLINE", "1")
        .output()
        .expect("run depthkit")
}

/// Runs `depthkit ARGS` in `cwd` with the hub offline.
pub fn depthkit_in(cwd: &Path, args: &[&std::ffi::OsStr]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_depthkit"))
        .current_dir(cwd)
        .args(args)
        .env("HF_HUB_OFFLINE", "1")
        .output()
        .expect("run depthkit")
}

/// The process's stdout as text.
pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The process's stderr as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}
