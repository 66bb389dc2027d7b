//! `depthkit train --model`: fine-tuning the committed tiny random-weight Depth Anything models
//! on a minuscule synthetic set: the run folder, the Hugging Face model folders, exact resume,
//! prediction through the run, the relative recipe, and bad inputs refused before anything is
//! written.

#[macro_use]
mod common;

use std::path::{Path, PathBuf};

use common::{depthkit, stderr};

fn model(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../depthkit/tests/fixtures/depth_anything/models")
        .join(name)
}

/// Six indoor images of 70 × 56 (depths of a few metres), enough for 56² crops.
fn dataset(dir: &Path) -> PathBuf {
    common::synth_train(
        dir,
        &[
            "--domains",
            "indoors",
            "--scenes",
            "1",
            "--scans-per-scene",
            "2",
            "--images-per-scan",
            "3",
            "--size",
            "70x56",
        ],
    )
}

const SMALL: [&str; 5] = ["--batch-size", "2", "--workers", "1", "--quiet"];

/// `depthkit train --model MODEL` on `data` into `out` with [`SMALL`] and 56² crops (unless
/// `extra` names another size).
fn fine_tune(model: &Path, data: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut a: Vec<&std::ffi::OsStr> =
        args!["train", "--model", model, "--data", data, "--out", out].to_vec();
    a.extend(SMALL.iter().map(std::ffi::OsStr::new));
    if !extra.contains(&"--img-size") {
        a.extend(args!["--img-size", "56"]);
    }
    if !extra.contains(&"--lr") {
        a.extend(args!["--lr", "1e-4"]);
    }
    a.extend(extra.iter().map(std::ffi::OsStr::new));
    depthkit(&a)
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn first_image(data: &Path) -> PathBuf {
    common::files_under(data)
        .into_iter()
        .find(|p| p.extension().is_some_and(|e| e == "png"))
        .map(|p| data.join(p))
        .unwrap()
}

fn predict(model: &Path, image: &Path, out: &Path) -> Vec<u8> {
    let o = depthkit(args!["predict", "--model", model, image, "--out", out]);
    assert!(o.status.success(), "{}", stderr(&o));
    let stem = image.file_stem().unwrap().to_string_lossy().into_owned();
    std::fs::read(out.join(format!("{stem}.npy"))).unwrap()
}

#[test]
fn metric_fine_tuning_writes_model_folders_resumes_exactly_and_predicts() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path());
    let tiny = model("tiny-metric");
    let whole = dir.path().join("whole");
    let o = fine_tune(&tiny, &data, &whole, &["--epochs", "2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(err.contains("fine-tuning") && err.contains("metric, max depth 20 m"), "{err}");
    assert!(err.contains("loaded 179 tensors") && err.contains("initialised 0"), "{err}");
    let run = json(&whole.join("run.json"));
    let ft = &run["config"]["finetune"];
    assert_eq!((ft["target"].as_str(), ft["head_lr_mult"].as_f64()), (Some("metric"), Some(10.0)));
    assert_eq!(run["config"]["schedule"]["kind"], "poly");
    // Every checkpoint folder is a Hugging Face model folder too, listed in its manifest.
    for ckpt in ["best", "last"] {
        let d = whole.join(ckpt);
        let cfg = json(&d.join("config.json"));
        assert_eq!(cfg["depth_estimation_type"], "metric");
        assert_eq!(cfg["max_depth"], serde_json::json!(20), "an integer, as transformers wants");
        assert_eq!(cfg["model_type"], "depth_anything");
        let manifest = json(&d.join("manifest.json"));
        for f in ["model.safetensors", "config.json", "preprocessor_config.json"] {
            assert!(manifest["files"][f].is_object(), "{ckpt}/manifest.json lacks {f}");
        }
        assert_eq!(
            std::fs::read(d.join("model.safetensors")).unwrap(),
            std::fs::read(d.join("weights.safetensors")).unwrap()
        );
    }
    let csv = std::fs::read_to_string(whole.join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");

    // At the recipe's rate, the first epoch does not make the checkpoint's own validation
    // score worse by more than noise.
    let gentle = dir.path().join("gentle");
    let o = fine_tune(&tiny, &data, &gentle, &["--epochs", "1", "--lr", "5e-6"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let err = stderr(&o);
    let before: f64 = err
        .lines()
        .find_map(|l| l.strip_prefix("before fine-tuning: "))
        .and_then(|l| l.split("AbsRel").nth(1))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no starting score in {err}"));
    let csv = std::fs::read_to_string(gentle.join("metrics.csv")).unwrap();
    let after: f64 = csv.lines().nth(1).unwrap().split(',').nth(4).unwrap().parse().unwrap();
    assert!(after <= before * 1.02, "AbsRel {before} before, {after} after the first epoch");

    // From a configuration file with a fixed schedule length (the default decays over the
    // epochs asked for, which a resume may change): two epochs in a go, and one epoch, then a
    // resume to two, give the same weights, so the same predictions.
    let cfg = dir.path().join("ft.json");
    let text = serde_json::json!({
        "finetune": {"model": tiny, "target": "metric"},
        "schedule": {"kind": "poly", "total_steps": 6, "power": 0.9},
        "img_size": 56,
    });
    std::fs::write(&cfg, text.to_string()).unwrap();
    let run = |out: &Path, epochs: &str| {
        let mut a: Vec<&std::ffi::OsStr> = args![
            "train", "--config", cfg, "--data", data, "--out", out, "--epochs", epochs, "--lr",
            "1e-4"
        ]
        .to_vec();
        a.extend(SMALL.iter().map(std::ffi::OsStr::new));
        let o = depthkit(&a);
        assert!(o.status.success(), "{}", stderr(&o));
    };
    let (go, split) = (dir.path().join("go"), dir.path().join("split"));
    run(&go, "2");
    run(&split, "1");
    let o = depthkit(args!["train", "--out", split, "--resume", "--epochs", "2", "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(json(&go.join("run.json"))["config"]["adam"]["lr"], 1e-4);
    let image = first_image(&data);
    let a = predict(&go.join("last"), &image, &dir.path().join("pa"));
    let b = predict(&split.join("last"), &image, &dir.path().join("pb"));
    assert!(a == b, "a resumed fine-tuning differs from one in a go");
    // The run folder predicts with its best checkpoint, as the folder itself does.
    let c = predict(&whole, &image, &dir.path().join("pc"));
    let d = predict(&whole.join("best"), &image, &dir.path().join("pd"));
    assert!(c == d, "the run and its best/ folder predict differently");
    // --resume takes everything from run.json.
    let o = depthkit(args!["train", "--out", split, "--resume", "--model", tiny]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
}

#[test]
fn relative_fine_tuning_from_the_encoder_only() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path());
    let out = dir.path().join("rel");
    let o = fine_tune(
        &model("tiny-relative"),
        &data,
        &out,
        &["--epochs", "1", "--target", "relative", "--init-from", "encoder"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(err.contains("as PyTorch does: head.conv1, head.conv2, head.conv3, neck."), "{err}");
    let cfg = json(&out.join("best/config.json"));
    assert_eq!(cfg["depth_estimation_type"], "relative");
    let csv = std::fs::read_to_string(out.join("metrics.csv")).unwrap();
    let row: Vec<f64> =
        csv.lines().nth(1).unwrap().split(',').map(|v| v.parse().unwrap()).collect();
    assert!(row[1..6].iter().all(|v| v.is_finite()), "{csv}");
}

#[test]
fn recomputed_activations_train_the_same_network() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path());
    let tiny = model("tiny-metric");
    let rows = |name: &str, extra: &[&str]| -> (Vec<f64>, serde_json::Value) {
        let out = dir.path().join(name);
        let o = fine_tune(&tiny, &data, &out, &[&["--epochs", "1"], extra].concat());
        assert!(o.status.success(), "{}", stderr(&o));
        let csv = std::fs::read_to_string(out.join("metrics.csv")).unwrap();
        let row = csv.lines().nth(1).unwrap().split(',').map(|v| v.parse().unwrap()).collect();
        (row, json(&out.join("run.json")))
    };
    let (plain, _) = rows("plain", &[]);
    let (again, run) = rows("recomputed", &["--recompute"]);
    assert_eq!(run["config"]["finetune"]["recompute"], true, "{run}");
    // The recomputed layers' first forward takes the fused inference kernels, so the two runs
    // agree to f32 rounding, not bit for bit.
    // Columns 1..=6: the losses, the validation scores and the learning rate (not the times).
    for (i, (a, b)) in plain.iter().zip(&again).enumerate().take(7).skip(1) {
        assert!((a - b).abs() <= 1e-4 * a.abs().max(1e-3), "column {i}: {a} against {b}");
    }
}

#[test]
fn a_frozen_encoder_stays_as_loaded() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path());
    let tiny = model("tiny-metric");
    let out = dir.path().join("frozen");
    let o = fine_tune(&tiny, &data, &out, &["--epochs", "1", "--freeze-encoder"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let dev = candle::Device::Cpu;
    let before = candle::safetensors::load(tiny.join("model.safetensors"), &dev).unwrap();
    let after = candle::safetensors::load(out.join("last/model.safetensors"), &dev).unwrap();
    let same = |k: &str| {
        let (a, b) = (before[k].flatten_all().unwrap(), after[k].flatten_all().unwrap());
        a.to_vec1::<f32>().unwrap() == b.to_vec1::<f32>().unwrap()
    };
    for k in before.keys() {
        if k.starts_with("backbone.") {
            assert!(same(k), "{k} moved although the encoder is frozen");
        }
    }
    assert!(!same("head.conv3.weight"), "the head did not train");
}

#[test]
fn bad_inputs_are_refused_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path());
    let tiny = model("tiny-metric");
    // A config.json that does not describe the weights.
    let mismatched = dir.path().join("mismatched");
    std::fs::create_dir(&mismatched).unwrap();
    std::fs::copy(tiny.join("config.json"), mismatched.join("config.json")).unwrap();
    std::fs::copy(
        model("micro-relative").join("model.safetensors"),
        mismatched.join("model.safetensors"),
    )
    .unwrap();
    let cases: [(&Path, &[&str], &str); 7] = [
        (&mismatched, &[], "shape"),
        (&tiny, &["--min-depth", "50", "--max-depth", "60"], "no valid depth in [50, 60] m"),
        (&tiny, &["--max-depth", "1"], "beyond the max depth 1 m"),
        (&tiny, &["--img-size", "70"], "smaller than the 70×70 training crop"),
        (&tiny, &["--img-size", "64"], "multiple of 14"),
        (&tiny, &["--encoder", "resnet18"], "--model fine-tunes Depth Anything"),
        (Path::new("/nonexistent/model"), &[], "no such model"),
    ];
    for (i, (m, extra, want)) in cases.iter().enumerate() {
        let out = dir.path().join(format!("run{i}"));
        let o = fine_tune(m, &data, &out, extra);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{extra:?}: {err}");
        assert!(err.contains(want), "{extra:?}: wanted {want:?} in {err}");
        assert_eq!(err.trim().lines().filter(|l| l.starts_with("error")).count(), 1, "{err}");
        assert!(!out.exists(), "{extra:?}: {} was created", out.display());
    }
}

/// The fine-tuned folder gives the same `predicted_depth` in depthkit and in transformers'
/// pipeline (≤ 1e-4 relative). Needs the reference environment (torch, transformers): set
/// DEPTHKIT_REFERENCE_PYTHON to its Python; without it the test says so and passes.
#[test]
fn the_fine_tuned_folder_predicts_the_same_in_transformers() {
    let Some(python) = std::env::var_os("DEPTHKIT_REFERENCE_PYTHON") else {
        eprintln!("skipped: set DEPTHKIT_REFERENCE_PYTHON to a Python with torch and transformers");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path());
    let out = dir.path().join("run");
    let o = fine_tune(&model("tiny-metric"), &data, &out, &["--epochs", "1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let image = first_image(&data);
    let _ = predict(&out, &image, &dir.path().join("p"));
    let stem = image.file_stem().unwrap().to_string_lossy().into_owned();
    let script = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../scripts/reference/check_finetuned_pipeline.py");
    let o = std::process::Command::new(python)
        .arg(script)
        .arg(out.join("best"))
        .arg(&image)
        .arg(dir.path().join("p").join(format!("{stem}.npy")))
        .env("HF_HUB_OFFLINE", "1")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{text}{}", stderr(&o));
    let report: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    println!("transformers pipeline against depthkit: {report}");
    assert!(report["max_rel"].as_f64().unwrap() <= 1e-4, "{report}");
}
