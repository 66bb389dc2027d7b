//! End-to-end tests of `depthkit eval` (the real binary) on synthetic DIODE trees written by
//! `depthkit synth` (16 × 12 pixels) in temporary folders.

#[macro_use]
mod common;

use common::{depthkit_in, stderr, stdout, tiny_model};

use std::path::{Path, PathBuf};

use serde_json::Value;

/// `depthkit synth` into `<dir>/data`: 2 images per scan, one scan and one scene per domain.
fn synth(dir: &Path, domains: &str, images: usize) -> PathBuf {
    let data = dir.join("data");
    let o = depthkit_in(
        dir,
        args![
            "synth",
            "--out",
            data,
            "--domains",
            domains,
            "--scenes",
            "1",
            "--scans-per-scene",
            "1",
            "--images-per-scan",
            images.to_string(),
            "--size",
            "16x12"
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    data
}

/// Writes the ground truth of every image as `<preds>/<stem>.npy`, `[H, W]`; returns the stems.
fn gt_predictions(data: &Path, preds: &Path) -> Vec<String> {
    let (index, _) = depthkit::data::DiodeIndex::scan(data).unwrap();
    std::fs::create_dir_all(preds).unwrap();
    let mut stems = Vec::new();
    for s in index.samples() {
        let raw = depthkit::data::load_raw(s).unwrap();
        let path = preds.join(format!("{}.npy", s.stem));
        depthkit::npy::write_npy_f32(&path, &[raw.height, raw.width], &raw.depth).unwrap();
        stems.push(s.stem.clone());
    }
    stems
}

fn read_report(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn help_lists_every_flag() {
    let o = depthkit_in(Path::new("."), args!["eval", "--help"]);
    assert!(o.status.success());
    let text = stdout(&o);
    for flag in [
        "--data",
        "--model",
        "--pred-dir",
        "--pred-kind",
        "--subset",
        "--val-split",
        "--seed",
        "--domains",
        "--align",
        "--min-depth",
        "--max-depth",
        "--report",
        "--worst",
        "--overwrite",
        "--device",
        "lsq-disparity",
        "docs/evaluation.md",
    ] {
        assert!(text.contains(flag), "eval --help lacks {flag}:\n{text}");
    }
}

#[test]
fn saved_predictions_report_table_and_overwrite() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), "indoors,outdoor", 2);
    let preds = dir.path().join("preds");
    gt_predictions(&data, &preds);
    let report = dir.path().join("out/report.json");
    let run = |extra: &[&str]| {
        let mut a: Vec<std::ffi::OsString> =
            vec!["eval".into(), "--data".into(), data.clone().into(), "--pred-dir".into()];
        a.push(preds.clone().into());
        a.push("--report".into());
        a.push(report.clone().into());
        a.extend(extra.iter().map(Into::into));
        let a: Vec<&std::ffi::OsStr> = a.iter().map(|s| s.as_os_str()).collect();
        depthkit_in(dir.path(), &a)
    };
    let o = run(&["--worst", "2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let table = stdout(&o);
    assert!(
        table.contains("overall") && table.contains("  indoors") && table.contains("  outdoor")
    );
    assert!(table.contains("alignment: none (requested auto), depth predictions"), "{table}");
    let v = read_report(&report);
    assert_eq!(v["overall"]["abs_rel"], 0.0);
    assert_eq!(v["overall"]["d1"], 1.0);
    assert_eq!(v["overall"]["n_images"], 4);
    assert_eq!(v["overall"]["alignment"], "none");
    assert_eq!(v["per_domain"]["outdoor"]["rmse"], 0.0);
    assert_eq!(v["per_domain"]["indoors"]["n_images"], 2);
    assert_eq!(v["model"], Value::Null);
    assert_eq!(v["options"]["pred_dir"], preds.display().to_string());
    assert_eq!(v["options"]["subset"], "all");
    assert!(dir.path().join("out/worst.png").is_file());

    // An existing report is never replaced without --overwrite.
    let o = run(&[]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("already exists (pass --overwrite"), "{}", stderr(&o));

    // The options reach the report: median alignment, the val subset, one domain, a range.
    let o = run(&[
        "--overwrite",
        "--align",
        "median",
        "--subset",
        "val",
        "--val-split",
        "0.5",
        "--seed",
        "3",
        "--domains",
        "indoors,outdoor",
        "--max-depth",
        "80",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v = read_report(&report);
    assert_eq!(v["alignment"], "median");
    assert_eq!(v["requested_alignment"], "median");
    assert_eq!(v["overall"]["n_images"], 2);
    assert_eq!(v["range"]["max"], 80.0);
    assert_eq!(v["options"]["subset"], "val");
    assert_eq!(v["options"]["val_split"], 0.5);
    assert_eq!(v["options"]["seed"], 3);
    assert!(v["overall"]["abs_rel"].as_f64().unwrap() < 1e-6);
}

#[test]
fn missing_predictions_are_all_listed() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), "indoors", 3);
    let preds = dir.path().join("preds");
    let stems = gt_predictions(&data, &preds);
    for s in &stems[..2] {
        std::fs::remove_file(preds.join(format!("{s}.npy"))).unwrap();
    }
    let o = depthkit_in(dir.path(), args!["eval", "--data", data, "--pred-dir", preds]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(err.contains("2 of 3 image(s) have no prediction"), "{err}");
    assert!(
        err.contains(&stems[0]) && err.contains(&stems[1]) && !err.contains(&stems[2]),
        "{err}"
    );
    assert!(!dir.path().join("report.json").exists());
}

#[test]
fn shape_mismatch_and_empty_dataset_fail_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), "indoors", 1);
    let preds = dir.path().join("preds");
    let stems = gt_predictions(&data, &preds);
    let path = preds.join(format!("{}.npy", stems[0]));
    depthkit::npy::write_npy_f32(&path, &[16, 12], &[1.0; 192]).unwrap();
    let o = depthkit_in(dir.path(), args!["eval", "--data", data, "--pred-dir", preds]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(err.contains(&path.display().to_string()) && err.contains("transposed"), "{err}");

    let empty = dir.path().join("empty/val/outdoor");
    std::fs::create_dir_all(&empty).unwrap();
    let o = depthkit_in(dir.path(), args!["eval", "--data", empty, "--pred-dir", preds]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("empty DIODE dataset"), "{}", stderr(&o));

    let o = depthkit_in(
        dir.path(),
        args!["eval", "--data", data, "--pred-dir", preds, "--domains", "outdoor"],
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("nothing to evaluate"), "{}", stderr(&o));

    let o = depthkit_in(dir.path(), args!["eval", "--data", data, "--pred-kind", "disparity"]);
    assert_eq!(o.status.code(), Some(2), "--pred-kind needs --pred-dir");
    let o = depthkit_in(
        dir.path(),
        args!["eval", "--data", data, "--pred-dir", preds, "--min-depth", "0"],
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("invalid depth range"), "{}", stderr(&o));
}

#[test]
fn tiny_model_runs_with_lsq_disparity_and_draws_the_worst_image() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), "indoors", 1);
    let o = depthkit_in(
        dir.path(),
        args!["eval", "--data", data, "--model", tiny_model(), "--worst", "1", "--device", "cpu"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("alignment: lsq-disparity (requested auto)"), "{}", stdout(&o));
    // Default report and figure: in the current folder.
    let v = read_report(&dir.path().join("report.json"));
    assert_eq!(v["alignment"], "lsq-disparity");
    assert_eq!(v["overall"]["alignment"], "lsq-disparity");
    assert_eq!(v["pred_kind"], "disparity");
    assert_eq!(v["model"], tiny_model().display().to_string());
    assert_eq!(v["overall"]["n_images"], 1);
    assert!(v["overall"]["abs_rel"].as_f64().unwrap().is_finite());
    assert!(dir.path().join("worst.png").is_file());

    // `predict` then `--pred-dir --pred-kind disparity` scores exactly the same numbers.
    let preds = dir.path().join("preds");
    let o = depthkit_in(
        dir.path(),
        args!["predict", "-q", "--model", tiny_model(), "--out", preds, data],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let o = depthkit_in(
        dir.path(),
        args![
            "eval",
            "--data",
            data,
            "--pred-dir",
            preds,
            "--pred-kind",
            "disparity",
            "--report",
            "saved.json"
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let saved = read_report(&dir.path().join("saved.json"));
    assert_eq!(saved["overall"], v["overall"]);
    assert_eq!(saved["images"][0]["scale"], v["images"][0]["scale"]);
}

#[test]
fn a_broken_training_run_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), "indoors", 1);
    let run = dir.path().join("run");
    std::fs::create_dir_all(&run).unwrap();
    std::fs::write(run.join("run.json"), "{}").unwrap();
    let o = depthkit_in(dir.path(), args!["eval", "--data", data, "--model", run]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("run.json"), "{}", stderr(&o));
}

#[test]
fn non_finite_predictions_are_an_error_or_masked_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let data = synth(d, "indoors", 2);
    let preds = d.join("preds");
    let stems = gt_predictions(&data, &preds);
    // One prediction with a NaN and an infinity, on pixels the mask scores.
    let (index, _) = depthkit::data::DiodeIndex::scan(&data).unwrap();
    let sample = index.samples().iter().find(|s| s.stem == stems[0]).unwrap();
    let raw = depthkit::data::load_raw(sample).unwrap();
    let valid: Vec<usize> = (0..raw.mask.len())
        .filter(|&i| raw.mask[i] && (0.6..=350.0).contains(&raw.depth[i]))
        .take(2)
        .collect();
    assert_eq!(valid.len(), 2);
    let path = preds.join(format!("{}.npy", stems[0]));
    let mut arr = depthkit::npy::read_npy(&path).unwrap();
    arr.data[valid[0]] = f32::NAN;
    arr.data[valid[1]] = f32::INFINITY;
    depthkit::npy::write_npy_f32(&path, &arr.shape, &arr.data).unwrap();

    let o = depthkit_in(d, args!["eval", "--data", data, "--pred-dir", preds, "--quiet"]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("2 non-finite value(s)") && err.contains(&stems[0]), "{err}");
    assert!(!d.join("report.json").exists());

    let o = depthkit_in(
        d,
        args!["eval", "--data", data, "--pred-dir", preds, "--quiet", "--nonfinite", "mask"],
    );
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("2 valid pixel(s) in 1 image(s)"), "{err}");
    let report = read_report(&d.join("report.json"));
    let masked: Vec<u64> = report["images"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|i| i["nonfinite_pixels"].as_u64())
        .collect();
    assert_eq!(masked, [2], "{report}");
    assert!(report["overall"]["abs_rel"].as_f64().unwrap().is_finite(), "{report}");
}

#[test]
fn sequences_are_scored_by_the_video_protocol() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("seqs");
    let o = depthkit_in(
        tmp.path(),
        args![
            "synth",
            "--sequence",
            "4",
            "--out",
            data,
            "--scenes",
            "1",
            "--scans-per-scene",
            "1",
            "--size",
            "28x21"
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("2 sequence(s) of 4 frames"), "{}", stderr(&o));
    let report = tmp.path().join("r.json");
    let o = depthkit_in(
        tmp.path(),
        args!["eval", "--data", data, "--model", tiny_model(), "--report", report],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("video protocol: 2 sequence(s), 8 frame(s)"), "{}", stderr(&o));
    assert!(stdout(&o).contains("TAE"), "{}", stdout(&o));
    let r = read_report(&report);
    let seqs = r["video"]["sequences"].as_array().unwrap();
    assert_eq!(seqs.len(), 2);
    assert!(r["video"]["tae"].as_f64().unwrap() > 0.0);
    // One fit per sequence: every frame of the first carries its scale.
    let s0 = seqs[0]["scale"].as_f64().unwrap();
    let frames: Vec<&Value> = r["images"].as_array().unwrap().iter().take(4).collect();
    assert!(frames.iter().all(|f| f["scale"].as_f64() == Some(s0)));

    // --protocol image scores the same frames one by one; --subset is refused for video.
    let o = depthkit_in(
        tmp.path(),
        args![
            "eval",
            "--data",
            data,
            "--model",
            tiny_model(),
            "--report",
            report,
            "--overwrite",
            "--protocol",
            "image",
            "--quiet"
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(read_report(&report).get("video").is_none());
    let o = depthkit_in(
        tmp.path(),
        args![
            "eval",
            "--data",
            data,
            "--model",
            tiny_model(),
            "--report",
            report,
            "--overwrite",
            "--subset",
            "val"
        ],
    );
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("--protocol image"), "{}", stderr(&o));
    // --sequence with --images-per-scan is a flag error.
    let o = depthkit_in(
        tmp.path(),
        args!["synth", "--sequence", "4", "--images-per-scan", "2", "--out", tmp.path().join("x")],
    );
    assert_eq!(o.status.code(), Some(2));
}
