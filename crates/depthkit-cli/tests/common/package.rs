//! The `depthkit` Python package (crates/depthkit-py) as the Python tests import it: the
//! extension module that this `cargo test --workspace` built (depthkit-py is a dev-dependency
//! of the CLI crate, so nothing is compiled twice) beside the package's Python files, laid out
//! as `pip install` lays them out.

use std::path::{Path, PathBuf};

/// The crate of the Python package.
pub fn package_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../depthkit-py")
}

/// The extension module cargo built for this test run: `lib<name>.so` beside the binary under
/// test (the newest one, if a `deps/` copy is newer).
fn native_module() -> PathBuf {
    let bin = PathBuf::from(env!("CARGO_BIN_EXE_depthkit"));
    let dir = bin.parent().expect("the binary's folder");
    let name = if cfg!(target_os = "macos") {
        "libdepthkit_native.dylib"
    } else if cfg!(windows) {
        "depthkit_native.dll"
    } else {
        "libdepthkit_native.so"
    };
    [dir.join(name), dir.join("deps").join(name)]
        .into_iter()
        .filter(|p| p.is_file())
        .max_by_key(|p| p.metadata().and_then(|m| m.modified()).ok())
        .unwrap_or_else(|| {
            panic!("{name} not found beside {}: is depthkit-py built?", bin.display())
        })
}

/// A folder holding the importable `depthkit` package: the Python sources and the module.
pub fn installed_package(scratch: &Path) -> PathBuf {
    let site = scratch.join("site");
    let pkg = site.join("depthkit");
    std::fs::create_dir_all(&pkg).unwrap();
    for entry in std::fs::read_dir(package_dir().join("python/depthkit")).unwrap() {
        let p = entry.unwrap().path();
        std::fs::copy(&p, pkg.join(p.file_name().unwrap())).unwrap();
    }
    let ext = if cfg!(windows) { "_native.pyd" } else { "_native.abi3.so" };
    std::fs::copy(native_module(), pkg.join(ext)).unwrap();
    site
}
