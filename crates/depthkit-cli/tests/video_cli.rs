//! End-to-end tests of `depthkit predict --video` (the real binary) on frames written by
//! `depthkit synth --sequence` (28 × 21 pixels) with the bundled tiny relative model.

#[macro_use]
mod common;

use common::{depthkit_in, stderr, tiny_model};

use std::path::{Path, PathBuf};

use serde_json::Value;

/// Four frames of one indoor sequence; returns their folder.
fn frames(dir: &Path) -> PathBuf {
    let data = dir.join("seqs");
    let o = depthkit_in(
        dir,
        args![
            "synth",
            "--sequence",
            "4",
            "--out",
            data,
            "--domains",
            "indoors",
            "--scenes",
            "1",
            "--scans-per-scene",
            "1",
            "--size",
            "28x21"
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    data.join("val/indoors/scene_00000/seq_00000")
}

fn summary(out: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("video.json")).unwrap()).unwrap()
}

#[test]
fn frames_are_stable_by_default_and_independent_on_request() {
    let tmp = tempfile::tempdir().unwrap();
    let input = frames(tmp.path());
    let out = tmp.path().join("stable");
    let o = depthkit_in(
        tmp.path(),
        args!["predict", "--video", "--model", tiny_model(), "--out", out, input],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("4 frame(s) of 1 video(s)") && stderr(&o).contains("frames/s"));
    let stem = "00000_00000_indoors_0003";
    for suffix in [".npy", ".png", "_color.png"] {
        assert!(out.join(format!("{stem}{suffix}")).is_file(), "{stem}{suffix}");
    }
    let s = summary(&out);
    assert_eq!(s["mode"], "stable");
    assert_eq!(s["frames"].as_array().unwrap().len(), 4);
    assert_eq!(s["frames"][0]["scale"], 1.0);
    assert!(s["frames"][3]["inliers"].as_u64().unwrap() > 16);
    assert!(s["color_range"][0].as_f64().unwrap() < s["color_range"][1].as_f64().unwrap());
    // The depth of a frame is its stabilised prediction: scale · raw + shift.
    let raw_out = tmp.path().join("independent");
    let o = depthkit_in(
        tmp.path(),
        args![
            "predict",
            "--video",
            "--independent-frames",
            "--model",
            tiny_model(),
            "--out",
            raw_out,
            input
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(summary(&raw_out)["mode"], "independent");
    let read = |p: PathBuf| depthkit::npy::read_npy(&p).unwrap().data;
    let (a, b) = (read(out.join(format!("{stem}.npy"))), read(raw_out.join(format!("{stem}.npy"))));
    let (sc, sh) =
        (s["frames"][3]["scale"].as_f64().unwrap(), s["frames"][3]["shift"].as_f64().unwrap());
    // Pixels without a value (disparity ≤ 0) are left as they are.
    for (x, y) in a.iter().zip(&b).filter(|(_, y)| **y > 0.0) {
        assert!(
            (f64::from(*x) - (sc * f64::from(*y) + sh)).abs() < 1e-4 * f64::from(x.abs()).max(1.0)
        );
    }
    // A second run refuses to replace the outputs without --overwrite; with it, it does.
    let o = depthkit_in(
        tmp.path(),
        args!["predict", "--video", "--model", tiny_model(), "--out", out, input],
    );
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("--overwrite"), "{}", stderr(&o));
    let o = depthkit_in(
        tmp.path(),
        args!["predict", "--video", "--overwrite", "--model", tiny_model(), "--out", out, input],
    );
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn video_refusals_are_clear() {
    let tmp = tempfile::tempdir().unwrap();
    let input = frames(tmp.path());
    let one = input.join("00000_00000_indoors_0000.png");
    let out = tmp.path().join("o");
    let o = depthkit_in(
        tmp.path(),
        args!["predict", "--video", "--model", tiny_model(), "--out", out, one],
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("folders of frames"), "{}", stderr(&o));
    let o = depthkit_in(
        tmp.path(),
        args![
            "predict",
            "--video",
            "--ply",
            "--fov-x",
            "60",
            "--model",
            tiny_model(),
            "--out",
            out,
            input
        ],
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--ply cannot be used with --video"), "{}", stderr(&o));
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let o = depthkit_in(
        tmp.path(),
        args!["predict", "--video", "--model", tiny_model(), "--out", out, empty],
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("no image frames"), "{}", stderr(&o));
    assert!(!out.exists(), "nothing is written when nothing can run");
}
