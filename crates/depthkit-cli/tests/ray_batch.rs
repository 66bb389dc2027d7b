//! `examples/ray_batch_predict.py` on a real local Ray cluster (a head and a second node, on
//! loopback only, in a network namespace of their own: `tests/python/ray_cluster.py`), with
//! the depthkit Python package this `cargo test --workspace` built; its outputs must be the
//! CLI's, byte for byte, and a broken image must fail alone.

#[macro_use]
mod common;

use common::package::installed_package;
use common::python::{python, scripts};
use common::{depthkit, files_under, stderr, tiny_model};

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Every file under `dir`, relative to it, with its bytes.
fn files(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    files_under(dir).into_iter().map(|p| (p.clone(), std::fs::read(dir.join(p)).unwrap())).collect()
}

#[test]
fn ray_data_batch_inference_writes_what_the_cli_writes() {
    let dir = tempfile::tempdir().unwrap();
    let site = installed_package(dir.path());
    let images = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../depthkit/tests/fixtures/depth_anything/images");
    let input = dir.path().join("in");
    for (i, name) in
        ["gray_300x200.png", "rgb_640x480.png", "portrait_300x450.png", "rgb_800x600.jpg"]
            .iter()
            .enumerate()
    {
        let sub = input.join(if i % 2 == 0 { "a" } else { "b" });
        std::fs::create_dir_all(&sub).unwrap();
        std::fs::copy(images.join(name), sub.join(name)).unwrap();
    }
    std::fs::copy(images.join("palette_256x192.png"), input.join("top.png")).unwrap();
    std::fs::write(input.join("a/broken.png"), b"\x89PNG\r\n\x1a\n not really").unwrap();

    let cli = dir.path().join("cli");
    let o = depthkit(args!["predict", "--model", tiny_model(), "--quiet", "--out", cli, input]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));

    let out = dir.path().join("ray");
    let report = dir.path().join("report.jsonl");
    let example = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/ray_batch_predict.py");
    let mut child = Command::new("unshare")
        .arg("--net")
        .arg(python())
        .arg(scripts().join("ray_cluster.py"))
        .arg(dir.path().join("r"))
        .arg("--")
        .arg(python())
        .arg(&example)
        .args(["--concurrency", "2", "--threads-per-actor", "1", "--batch-size", "2"])
        .arg("--model")
        .arg(tiny_model())
        .arg("--out")
        .arg(&out)
        .arg("--report")
        .arg(&report)
        .arg(&input)
        .env("PYTHONPATH", &site)
        .env("HF_HUB_OFFLINE", "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run unshare (util-linux); the Ray test needs it, as root, for a loopback-only network namespace");
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > Duration::from_secs(480) {
            let _ = child.kill();
            panic!("the Ray run did not finish in 480 s");
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let o = child.wait_with_output().unwrap();
    let err = stderr(&o);
    println!("{err}");
    assert_eq!(o.status.code(), Some(1), "one image is broken: {err}");
    assert!(err.contains("cluster: 2 node(s), 2 CPUs"), "{err}");
    assert!(err.contains("broken.png"), "{err}");
    assert!(err.contains("5 image(s) written"), "{err}");

    let (ours, theirs) = (files(&out), files(&cli));
    assert_eq!(ours.keys().collect::<Vec<_>>(), theirs.keys().collect::<Vec<_>>());
    for (name, bytes) in &ours {
        assert!(bytes == &theirs[name], "{} differs from the CLI's", name.display());
    }
    let lines = std::fs::read_to_string(&report).unwrap();
    assert_eq!(lines.lines().count(), 6, "{lines}");
    assert_eq!(lines.matches("\"status\": \"error\"").count(), 1, "{lines}");
}
