//! End-to-end tests of `depthkit train`, `depthkit predict --model RUN_DIR` and `depthkit demo`
//! on minuscule synthetic data.

#[macro_use]
mod common;

use common::{depthkit, stderr};

use std::path::Path;
use std::process::Command;

fn synth(dir: &Path) -> std::path::PathBuf {
    let data = dir.join("data");
    let o = depthkit(args![
        "synth",
        "--out",
        data,
        "--split",
        "train",
        "--scenes",
        "1",
        "--scans-per-scene",
        "1",
        "--images-per-scan",
        "4",
        "--size",
        "64x48"
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    data
}

#[test]
fn train_resume_refuse_and_predict_with_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path());
    let run = dir.path().join("run");
    let train = |extra: &[&str]| {
        let mut a: Vec<std::ffi::OsString> =
            vec!["train".into(), "--out".into(), run.clone().into()];
        a.extend(extra.iter().map(|s| s.into()));
        Command::new(env!("CARGO_BIN_EXE_depthkit"))
            .args(&a)
            .env("HF_HUB_OFFLINE", "1")
            .output()
            .unwrap()
    };
    let data_s = data.to_str().unwrap();
    let flags = [
        "--data",
        data_s,
        "--preset",
        "tiny",
        "--epochs",
        "1",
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
    let o = train(&flags);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("epoch   1: train loss"), "{}", stderr(&o));
    for f in ["run.json", "metrics.csv", "loss.png", "last/weights.safetensors", "best/state.json"]
    {
        assert!(run.join(f).is_file(), "missing {f}");
    }
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("run.json")).unwrap()).unwrap();
    assert_eq!(cfg["config"]["img_size"], 32);
    assert_eq!(cfg["config"]["model"]["encoder"], "resnet18");
    assert_eq!(cfg["config"]["pretrained"], "none");

    // An existing run is never overwritten.
    let o = train(&flags);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--resume"), "{}", stderr(&o));
    // --resume takes the configuration from run.json; only --epochs may change.
    let o = train(&["--resume", "--lr", "0.1"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--lr"), "{}", stderr(&o));
    let o = train(&["--resume", "--epochs", "2", "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let csv = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");

    // predict --model RUN_DIR: metric depth at the image's size, the tutorial's figure.
    let image = dir.path().join("photo.png");
    image::RgbImage::from_fn(70, 45, |x, y| image::Rgb([(x * 3) as u8, (y * 5) as u8, 128]))
        .save(&image)
        .unwrap();
    let out = dir.path().join("pred");
    let o = depthkit(args![
        "predict",
        "--model",
        run,
        "--out",
        out,
        "--side-by-side",
        "--quiet",
        image
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let npy = depthkit::npy::read_npy(&out.join("photo.npy")).unwrap();
    assert_eq!(npy.shape, vec![45, 70]);
    assert!(npy.data.iter().all(|v| v.is_finite() && *v > 0.0));
    let side = image::open(out.join("photo_side.png")).unwrap();
    assert!(side.width() > 2 * 192, "two panels: {}", side.width());
    assert!(out.join("photo.png").is_file());

    // eval --model RUN_DIR scores the run's own validation split, metric, no alignment.
    let report = dir.path().join("report.json");
    let o = depthkit(args![
        "eval", "--data", data, "--model", run, "--subset", "val", "--report", report, "--quiet"
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(v["alignment"], "none", "{v}");
    assert!(v["overall"]["n_images"].as_u64().unwrap() >= 1, "{v}");
    assert!(v["overall"]["abs_rel"].as_f64().unwrap().is_finite(), "{v}");
}

#[test]
fn demo_runs_end_to_end_on_a_minimal_set() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let o = depthkit(args!["demo", "--out", out, "--scenes", "1", "--epochs", "1", "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    for f in [
        "summary.md",
        "evaluation.json",
        "prediction.png",
        "prediction.npy",
        "run/metrics.csv",
        "run/loss.png",
        "run/best/weights.safetensors",
    ] {
        assert!(out.join(f).is_file(), "missing {f}");
    }
    let samples = std::fs::read_dir(out.join("samples")).unwrap().count();
    assert_eq!(samples, 3);
    let summary = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(summary.contains("baseline") && summary.contains("AbsRel"), "{summary}");
    // A second demo into the same folder is refused.
    let o = depthkit(args!["demo", "--out", out, "--quiet"]);
    assert_eq!(o.status.code(), Some(2));
}
