//! `depthkit train --supervision stereo` end to end on minuscule synthetic stereo pairs: the
//! run's files and rig, resume, `predict`/`eval --model RUN_DIR` in metres, and the dataset
//! errors that must come before any work.

#[macro_use]
mod common;

use std::path::{Path, PathBuf};

use common::{depthkit, stderr, TINY};

/// `<dir>/data`: a stereo training split of four 64 × 48 indoor pairs, baseline 0.1 m.
fn stereo_dataset(dir: &Path, stereo: bool) -> PathBuf {
    let data = dir.join("data");
    let mut a: Vec<&std::ffi::OsStr> = args![
        "synth",
        "--out",
        data,
        "--split",
        "train",
        "--domains",
        "indoors",
        "--scenes",
        "1",
        "--scans-per-scene",
        "1",
        "--images-per-scan",
        "4",
        "--size",
        "64x48"
    ]
    .to_vec();
    if stereo {
        a.extend(args!["--stereo", "0.1"]);
    }
    let o = depthkit(&a);
    assert!(o.status.success(), "{}", stderr(&o));
    data
}

fn train(data: &Path, run: &Path, extra: &[&str]) -> std::process::Output {
    let mut a: Vec<&std::ffi::OsStr> =
        args!["train", "--supervision", "stereo", "--data", data, "--out", run].to_vec();
    a.extend(TINY.iter().map(std::ffi::OsStr::new));
    a.extend(extra.iter().map(std::ffi::OsStr::new));
    depthkit(&a)
}

#[test]
fn stereo_run_trains_resumes_predicts_and_evaluates_in_metres() {
    let dir = tempfile::tempdir().unwrap();
    let data = stereo_dataset(dir.path(), true);
    let run = dir.path().join("run");
    // Monodepth2's full-resolution scoring of every scale (the resume below reads it back).
    let o = train(&data, &run, &["--epochs", "1", "--full-res-scales"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("from stereo pairs"), "{}", stderr(&o));
    assert!(stderr(&o).contains("scored at full resolution"), "{}", stderr(&o));
    let info = common::assert_run_files(&run);
    let st = &info["config"]["stereo"];
    assert_eq!(st["full_res_scales"], true, "{st}");
    assert_eq!(st["baseline_m"], 0.1, "{st}");
    assert_eq!(st["rig_width"], 64, "{st}");
    assert!(st["fx"].as_f64().unwrap() > 50.0, "{st}");
    let o = train(&data, &run, &["--epochs", "1"]);
    assert_eq!(o.status.code(), Some(2), "an existing run is refused: {}", stderr(&o));
    let o = depthkit(args!["train", "--out", run, "--resume", "--epochs", "2", "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let csv = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");
    let o = depthkit(args!["train", "--out", run, "--resume", "--supervision", "depth"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--supervision"), "{}", stderr(&o));

    // One image in, metres out (finite and positive; the rig fixes the scale).
    let image = std::fs::read_dir(data.join("train/indoors/scene_00000/scan_00000"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "png"))
        .unwrap();
    let out = dir.path().join("pred");
    let o = depthkit(args!["predict", "--model", run, "--out", out, "--quiet", image]);
    assert!(o.status.success(), "{}", stderr(&o));
    let npy = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "npy"))
        .unwrap();
    let depth = depthkit::npy::read_npy(&npy).unwrap();
    assert_eq!(depth.shape, vec![48, 64]);
    assert!(depth.data.iter().all(|v| v.is_finite() && *v > 0.0));
    let out = dir.path().join("pred-pp");
    let o = depthkit(args![
        "predict",
        "--model",
        run,
        "--out",
        out,
        "--post-process",
        "--quiet",
        image
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = depthkit(args![
        "eval",
        "--model",
        run,
        "--data",
        data,
        "--align",
        "none",
        "--report",
        dir.path().join("report.json")
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn bad_stereo_datasets_are_refused_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let refused = |data: &Path, name: &str, needle: &str| {
        let run = dir.path().join(name);
        let o = train(data, &run, &["--epochs", "1"]);
        assert_eq!(o.status.code(), Some(2), "{name}: {}", stderr(&o));
        assert!(stderr(&o).contains(needle), "{name}: {}", stderr(&o));
        assert!(!run.exists(), "{name}: the run folder was written");
    };
    let mono = tempfile::tempdir().unwrap();
    let plain = stereo_dataset(mono.path(), false);
    refused(&plain, "no-rig", "stereo.json");

    let data = stereo_dataset(dir.path(), true);
    let right = data.join("right");
    let hidden = dir.path().join("right-hidden");
    std::fs::rename(&right, &hidden).unwrap();
    refused(&data, "no-right", "right views");
    std::fs::rename(&hidden, &right).unwrap();

    let pngs: Vec<PathBuf> =
        walk(&right).into_iter().filter(|p| p.extension().is_some_and(|x| x == "png")).collect();
    assert_eq!(pngs.len(), 4);
    let keep = std::fs::read(&pngs[0]).unwrap();
    image::RgbImage::new(60, 48).save(&pngs[0]).unwrap();
    refused(&data, "sizes", "the right view is 60×48");
    std::fs::remove_file(&pngs[0]).unwrap();
    refused(&data, "missing", "no right view");
    std::fs::write(&pngs[0], keep).unwrap();

    // The stereo loss's flags without --supervision stereo: refused, naming the flag.
    for flag in [&["--max-disp", "0.1"][..], &["--full-res-scales"]] {
        let out = dir.path().join("x");
        let mut a = args!["train", "--data", data, "--out", out].to_vec();
        a.extend(flag.iter().map(std::ffi::OsStr::new));
        let o = depthkit(&a);
        assert_eq!(o.status.code(), Some(2));
        assert!(stderr(&o).contains(flag[0]), "{}", stderr(&o));
    }
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out.sort();
    out
}
