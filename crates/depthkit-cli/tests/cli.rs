//! End-to-end tests of the `depthkit` binary on the committed tiny fixtures.

#[macro_use]
mod common;

use common::{depthkit, stderr};

use std::path::{Path, PathBuf};
use std::process::Command;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../depthkit/tests/fixtures/depth_anything")
}

fn tiny_model() -> PathBuf {
    fixtures().join("models/tiny-relative")
}

fn image(name: &str) -> PathBuf {
    fixtures().join("images").join(name)
}

/// Every file under `dir`, relative, sorted.
fn files(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    fn walk(base: &Path, d: &Path, out: &mut Vec<String>) {
        if let Ok(rd) = std::fs::read_dir(d) {
            for e in rd.flatten() {
                let p = e.path();
                if p.is_dir() {
                    walk(base, &p, out);
                } else {
                    out.push(p.strip_prefix(base).unwrap().to_string_lossy().into_owned());
                }
            }
        }
    }
    walk(dir, dir, &mut out);
    out.sort();
    out
}

#[test]
fn help_explains_every_flag() {
    let o = depthkit(args!["predict", "--help"]);
    assert!(o.status.success());
    let text = String::from_utf8_lossy(&o.stdout);
    for flag in
        ["--model", "--out", "--color", "--png16", "--side-by-side", "--threads", "--overwrite"]
    {
        assert!(text.contains(flag), "predict --help lacks {flag}");
    }
}

#[test]
fn predicts_all_outputs_with_distinct_names() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in");
    std::fs::create_dir_all(input.join("a")).unwrap();
    std::fs::create_dir_all(input.join("b")).unwrap();
    std::fs::copy(image("rgb_640x480.png"), input.join("a/x.png")).unwrap();
    std::fs::copy(image("gray_300x200.png"), input.join("b/x.png")).unwrap();
    let out = dir.path().join("out");
    let o = depthkit(args![
        "predict",
        "--model",
        tiny_model(),
        "--out",
        out,
        "--color",
        "turbo",
        "--png16",
        "--side-by-side",
        "--quiet",
        input
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let got = files(&out);
    for d in ["a", "b"] {
        for f in ["x.npy", "x.png", "x_color.png", "x_16bit.png", "x_side.png"] {
            assert!(got.contains(&format!("{d}/{f}")), "missing {d}/{f} in {got:?}");
        }
    }
    let npy = depthkit::npy::read_npy(&out.join("a/x.npy")).unwrap();
    assert_eq!(npy.shape, vec![480, 640]);
    let npy = depthkit::npy::read_npy(&out.join("b/x.npy")).unwrap();
    assert_eq!(npy.shape, vec![200, 300]);

    // Running again without --overwrite refuses, and changes nothing.
    let before = std::fs::read(out.join("a/x.npy")).unwrap();
    let o = depthkit(args!["predict", "--model", tiny_model(), "--out", out, "--quiet", input]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("already exists"), "{}", stderr(&o));
    assert_eq!(std::fs::read(out.join("a/x.npy")).unwrap(), before);
}

#[test]
fn bad_inputs_are_reported_and_the_rest_is_processed() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let good = d.join("good.png");
    std::fs::copy(image("rgb_640x480.png"), &good).unwrap();
    let not_image = d.join("notes.png");
    std::fs::write(&not_image, b"this is not a picture").unwrap();
    let truncated = d.join("truncated.png");
    let bytes = std::fs::read(image("rgb_640x480.png")).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 3]).unwrap();
    let elongated = d.join("elongated.png");
    image::RgbImage::new(10000, 1).save(&elongated).unwrap();
    let bomb = d.join("bomb.png");
    std::fs::write(&bomb, png_header(100_000, 100_000)).unwrap();
    let missing = d.join("missing.jpg");
    let out = d.join("out");
    let o = depthkit(args![
        "predict",
        "--model",
        tiny_model(),
        "--out",
        out,
        "--quiet",
        good,
        not_image,
        truncated,
        elongated,
        bomb,
        missing
    ]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    for name in ["notes.png", "truncated.png", "elongated.png", "bomb.png", "missing.jpg"] {
        assert!(err.contains(name), "no error naming {name}:\n{err}");
    }
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(files(&out), vec!["good.npy", "good.png"], "{err}");
}

/// The first bytes of a PNG whose header claims `w × h` pixels.
fn png_header(w: u32, h: u32) -> Vec<u8> {
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    let mut chunk = b"IHDR".to_vec();
    chunk.extend_from_slice(&ihdr);
    let crc = crc32(&chunk);
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    out.extend_from_slice(&13u32.to_be_bytes());
    out.extend_from_slice(&chunk);
    out.extend_from_slice(&crc.to_be_bytes());
    out
}

fn crc32(data: &[u8]) -> u32 {
    let mut crc = 0xffff_ffffu32;
    for &b in data {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xedb8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

#[test]
fn bad_models_fail_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let img = image("rgb_640x480.png");

    // A folder that is not a model.
    let empty = dir.path().join("empty-model");
    std::fs::create_dir_all(&empty).unwrap();
    let o = depthkit(args!["predict", "--model", empty, "--out", out, img]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("config.json"), "{}", stderr(&o));

    // A config that does not match the weights.
    let bad = dir.path().join("mismatch");
    std::fs::create_dir_all(&bad).unwrap();
    for f in ["model.safetensors", "preprocessor_config.json"] {
        std::fs::copy(tiny_model().join(f), bad.join(f)).unwrap();
    }
    let cfg = std::fs::read_to_string(tiny_model().join("config.json")).unwrap();
    let mut cfg: serde_json::Value = serde_json::from_str(&cfg).unwrap();
    cfg["fusion_hidden_size"] = serde_json::json!(48);
    std::fs::write(bad.join("config.json"), cfg.to_string()).unwrap();
    let o = depthkit(args!["predict", "--model", bad, "--out", out, img]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(err.contains("model.safetensors") && err.contains("shape"), "{err}");

    // A hub id while offline with an empty cache.
    let home = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_depthkit"))
        .args(args!["predict", "--out", out, img])
        .env("HF_HUB_OFFLINE", "1")
        .env("HF_HOME", home.path())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("HF_HUB_OFFLINE"), "{}", stderr(&o));
    assert!(!out.exists());
}

/// `synth --stereo`: the left tree, the right tree with the same names, the rig; a baseline
/// beyond the renderer's clearance is refused (exit 2) before anything is written.
#[test]
fn synth_stereo_writes_both_views_and_the_rig() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("pairs");
    let o = depthkit(args![
        "synth",
        "--out",
        data,
        "--domains",
        "outdoor",
        "--scenes",
        "1",
        "--scans-per-scene",
        "1",
        "--images-per-scan",
        "2",
        "--size",
        "16x12",
        "--stereo",
        "0.25"
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let all = files(&data);
    let left: Vec<&String> = all.iter().filter(|f| f.starts_with("val/")).collect();
    let right: Vec<String> =
        all.iter().filter_map(|f| f.strip_prefix("right/").map(str::to_string)).collect();
    assert_eq!(left.len(), 6, "{all:?}");
    assert_eq!(left.iter().map(|s| s.as_str()).collect::<Vec<_>>(), right, "{all:?}");
    let rig: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("stereo.json")).unwrap()).unwrap();
    assert_eq!(rig["baseline_m"], 0.25);
    assert_eq!((rig["width"].as_u64(), rig["right"].as_str()), (Some(16), Some("right/val")));
    let far = dir.path().join("far");
    let o = depthkit(args!["synth", "--out", far, "--size", "16x12", "--stereo", "0.5"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("0.35"), "{}", stderr(&o));
    assert!(!far.exists());
    let o = depthkit(args!["synth", "--out", far, "--stereo", "0.2", "--sequence", "3"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(!far.exists());
}

#[test]
fn synth_then_show_draws_the_tutorial_figure() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("diode");
    let o = depthkit(args![
        "synth",
        "--out",
        data,
        "--scenes",
        "1",
        "--scans-per-scene",
        "1",
        "--images-per-scan",
        "2",
        "--size",
        "128x96"
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = dir.path().join("figs");
    let o = depthkit(args!["show", "--data", data, "--n", "2", "--out", out]);
    assert!(o.status.success(), "{}", stderr(&o));
    let figs = files(&out);
    assert_eq!(figs.len(), 2, "{figs:?}");
    let img = image::open(out.join(&figs[0])).unwrap();
    assert!(img.width() > 3 * 128, "three panels side by side");
    // A second run refuses to overwrite.
    let o = depthkit(args!["show", "--data", data, "--n", "2", "--out", out]);
    assert_eq!(o.status.code(), Some(1));
}
