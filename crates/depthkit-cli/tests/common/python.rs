//! A Python environment for the tests that check depthkit with code depthkit did not write
//! (`plyfile` and numpy read its files, `tritonclient` calls its server): a virtual environment under the target folder, made once from the
//! committed `tests/python/requirements.txt` (pinned versions, from PyPI) and reused; a file
//! lock keeps parallel tests from making it twice.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The committed requirements; the venv's folder name carries their hash, so a change makes a
/// new environment.
const REQUIREMENTS: &str = include_str!("../python/requirements.txt");

/// The folder of the committed test scripts (`read_ply.py`, `align_reference.py`,
/// `triton_infer.py`).
pub fn scripts() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python")
}

/// FNV-1a, stable across Rust versions (unlike `DefaultHasher`).
fn fnv1a(text: &str) -> u64 {
    text.bytes()
        .fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3))
}

fn run(cmd: &mut Command, what: &str) {
    let out = cmd.output().unwrap_or_else(|e| panic!("{what}: cannot run {cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{what} failed ({cmd:?}, {}): {}{}\nThe CLI tests need python3 with the venv module and \
         PyPI access once, to install tests/python/requirements.txt.",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The environment's interpreter, making the environment first if needed
/// (`$DEPTHKIT_TEST_PYTHON`, else `python3`, makes the venv).
pub fn python() -> PathBuf {
    let root = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("python");
    std::fs::create_dir_all(&root).expect("create the test Python folder");
    let venv = root.join(format!("venv-{:016x}", fnv1a(REQUIREMENTS)));
    let bin = if cfg!(windows) { venv.join("Scripts/python.exe") } else { venv.join("bin/python") };
    let ready = venv.join(".depthkit-ready");
    let lock = std::fs::File::create(root.join(".lock")).expect("create the venv lock file");
    lock.lock().expect("lock the test Python folder");
    if !ready.exists() {
        // A folder without the marker is a venv whose making was interrupted.
        let _ = std::fs::remove_dir_all(&venv);
        let base = std::env::var_os("DEPTHKIT_TEST_PYTHON").unwrap_or_else(|| "python3".into());
        run(Command::new(&base).arg("-m").arg("venv").arg(&venv), "making the test venv");
        run(
            Command::new(&bin)
                .args(["-m", "pip", "install", "--disable-pip-version-check", "--no-input", "-q"])
                .arg("-r")
                .arg(scripts().join("requirements.txt")),
            "installing tests/python/requirements.txt",
        );
        std::fs::write(&ready, REQUIREMENTS).expect("mark the venv ready");
    }
    drop(lock);
    bin
}

/// Runs a committed script with the environment's interpreter; panics with its output unless
/// it succeeds.
pub fn run_script(script: &str, args: &[&std::ffi::OsStr]) -> Output {
    let out = Command::new(python())
        .arg(scripts().join(script))
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("run {script}: {e}"));
    assert!(
        out.status.success(),
        "{script} failed: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// A PLY file as `plyfile` (a reader depthkit did not write) reads it: its header (JSON) and its vertices, `[x, y, z, r, g, b]`.
pub struct Ply {
    pub header: serde_json::Value,
    pub vertices: Vec<[f64; 6]>,
}

pub fn read_ply(path: &Path, scratch: &Path) -> Ply {
    let dump = scratch.join("vertices.npy");
    let out = run_script("read_ply.py", &[path.as_os_str(), dump.as_os_str()]);
    let header: serde_json::Value = serde_json::from_slice(&out.stdout).expect("header JSON");
    let arr = depthkit::npy::read_npy(&dump).expect("vertices .npy");
    assert_eq!(arr.dtype, "<f8");
    let vertices =
        arr.data.chunks_exact(6).map(|c| std::array::from_fn(|k| f64::from(c[k]))).collect();
    Ply { header, vertices }
}
