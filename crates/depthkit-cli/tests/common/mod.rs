//! Helpers shared by the CLI test binaries: run the real `depthkit` binary offline.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub mod http;
pub mod hub;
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

/// A four-image synthetic training set `<dir>/data` (64 × 48), for minuscule runs.
pub fn tiny_dataset(dir: &Path) -> PathBuf {
    synth_train(
        dir,
        &["--scenes", "1", "--scans-per-scene", "1", "--images-per-scan", "4", "--size", "64x48"],
    )
}

/// A synthetic training split `<dir>/data` made by `depthkit synth --split train FLAGS`.
pub fn synth_train(dir: &Path, flags: &[&str]) -> PathBuf {
    let data = dir.join("data");
    let mut a: Vec<&std::ffi::OsStr> = args!["synth", "--out", data, "--split", "train"].to_vec();
    a.extend(flags.iter().map(std::ffi::OsStr::new));
    let o = depthkit(&a);
    assert!(o.status.success(), "{}", stderr(&o));
    data
}

/// The flags of a minuscule run: the tiny preset at 32², widths / 32, batch 3, one worker.
pub const TINY: [&str; 11] = [
    "--preset",
    "tiny",
    "--img-size",
    "32",
    "--batch-size",
    "3",
    "--width-scale",
    "32",
    "--workers",
    "1",
    "--quiet",
];

/// A minuscule `depthkit train` run `<dir>/run` (one epoch of [`TINY`] on [`tiny_dataset`]).
pub fn tiny_run(dir: &Path) -> PathBuf {
    let data = tiny_dataset(dir);
    let run = dir.join("run");
    let mut a: Vec<&std::ffi::OsStr> =
        args!["train", "--out", run, "--data", data, "--epochs", "1"].to_vec();
    a.extend(TINY.iter().map(std::ffi::OsStr::new));
    let o = depthkit(&a);
    assert!(o.status.success(), "{}", stderr(&o));
    run
}

/// The files under `dir`, relative to it, sorted.
pub fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p.strip_prefix(dir).unwrap().to_path_buf());
            }
        }
    }
    out.sort();
    out
}

/// A run folder's `run.json`.
pub fn run_json(run: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(run.join("run.json")).unwrap()).unwrap()
}

/// The files every finished training run holds; returns its `run.json`.
pub fn assert_run_files(run: &Path) -> serde_json::Value {
    for f in ["run.json", "metrics.csv", "loss.png", "last/weights.safetensors", "best/state.json"]
    {
        assert!(run.join(f).is_file(), "missing {f}");
    }
    run_json(run)
}
