//! The `depthkit` Python package (crates/depthkit-py): its pytest suite, run on the extension
//! module that this same `cargo test --workspace` built (a dev-dependency of this crate), so
//! nothing is compiled a second time. The module and the package's Python files are put
//! together in a scratch folder on PYTHONPATH, as `pip install` would lay them out.

#[macro_use]
mod common;

use common::package::{installed_package, package_dir};
use common::python::python;
use common::{depthkit, stderr, tiny_run};

use std::path::Path;
use std::process::Command;

#[test]
fn the_python_package_passes_its_pytest_suite() {
    let dir = tempfile::tempdir().unwrap();
    let site = installed_package(dir.path());
    let fixtures =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../depthkit/tests/fixtures/depth_anything");

    // A minuscule training run, and what `depthkit predict` makes of an image with it.
    let run = tiny_run(dir.path());
    let image = fixtures.join("images/rgb_640x480.png");
    let cli = dir.path().join("cli");
    let o = depthkit(args!["predict", "--model", run, "--quiet", "--out", cli, image]);
    assert!(o.status.success(), "{}", stderr(&o));

    let out = Command::new(python())
        .args(["-m", "pytest", "-q", "-p", "no:cacheprovider", "--color=no"])
        .arg(package_dir().join("tests"))
        .current_dir(dir.path())
        .env("PYTHONPATH", &site)
        .env("PYTHONDONTWRITEBYTECODE", "1")
        .env("HF_HUB_OFFLINE", "1")
        .env("DEPTHKIT_FIXTURES", &fixtures)
        .env("DEPTHKIT_TEST_RUN", &run)
        .env("DEPTHKIT_TEST_CLI", &cli)
        .env("DEPTHKIT_TEST_IMAGE", &image)
        .output()
        .expect("run pytest");
    let text =
        format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    println!("{text}");
    assert!(out.status.success(), "pytest failed:\n{text}");
    assert!(text.contains(" passed"), "{text}");
}
