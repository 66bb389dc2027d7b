//! `depthkit stereo` end to end: the real binary on a small synthetic Middlebury scene, its
//! output files, and one clear error (exit status 2, nothing written) for each bad input.

#[macro_use]
mod common;

use std::path::{Path, PathBuf};

use common::python::read_ply;
use common::{depthkit, stderr, stdout};
use image::{GrayImage, Luma};

/// A 96 × 48 pair: random texture on a plane at disparity 6, a rectangle at disparity 14.
fn pair() -> (GrayImage, GrayImage, Vec<f32>) {
    let (w, h) = (96u32, 48u32);
    let tex = |x: u32, y: u32, s: u32| {
        let v = (x.wrapping_mul(2654435761) ^ y.wrapping_mul(40503) ^ s).wrapping_mul(2246822519);
        Luma([(v >> 24) as u8])
    };
    let front = |x: u32, y: u32| (40..70).contains(&x) && (12..36).contains(&y);
    let left =
        GrayImage::from_fn(w, h, |x, y| if front(x, y) { tex(x, y, 7) } else { tex(x, y, 1) });
    let right = GrayImage::from_fn(w, h, |x, y| {
        if front(x + 14, y) {
            tex(x + 14, y, 7)
        } else {
            tex(x + 6, y, 1)
        }
    });
    let gt = (0..w * h).map(|i| if front(i % w, i / w) { 14.0 } else { 6.0 }).collect();
    (left, right, gt)
}

fn write_pfm(path: &Path, w: usize, h: usize, data: &[f32]) {
    let mut bytes = format!("Pf\n{w} {h}\n-1\n").into_bytes();
    for row in data.chunks(w).rev() {
        for v in row {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    std::fs::write(path, bytes).unwrap();
}

const CALIB: &str = "cam0=[500 0 40; 0 500 24; 0 0 1]\ncam1=[500 0 42; 0 500 24; 0 0 1]\n\
doffs=2\nbaseline=100\nwidth=96\nheight=48\nndisp=32\n";

/// A Middlebury scene folder: im0.png, im1.png, calib.txt, disp0.pfm.
fn scene(dir: &Path) -> PathBuf {
    let s = dir.join("scene");
    std::fs::create_dir_all(&s).unwrap();
    let (l, r, gt) = pair();
    l.save(s.join("im0.png")).unwrap();
    r.save(s.join("im1.png")).unwrap();
    std::fs::write(s.join("calib.txt"), CALIB).unwrap();
    write_pfm(&s.join("disp0.pfm"), 96, 48, &gt);
    s
}

#[test]
fn help_explains_every_flag() {
    let o = depthkit(args!["stereo", "--help"]);
    assert!(o.status.success());
    let text = stdout(&o);
    for flag in [
        "--left",
        "--right",
        "--calib",
        "--focal-px",
        "--baseline-m",
        "--doffs",
        "--max-disp",
        "--out",
        "--name",
        "--color",
        "--eval",
        "--mask",
        "--ply",
        "--ply-stride",
        "--max-depth",
        "--paths",
        "--p1",
        "--p2",
        "--uniqueness",
        "--lr-max-diff",
        "--speckle-size",
        "--speckle-range",
        "--threads",
        "--overwrite",
        "--quiet",
    ] {
        assert!(text.contains(flag), "stereo --help lacks {flag}");
    }
}

#[test]
fn scene_folder_gives_every_output_and_scores() {
    let dir = tempfile::tempdir().unwrap();
    let s = scene(dir.path());
    let out = dir.path().join("out");
    let o = depthkit(args!["stereo", s, "--out", out, "--name", "test", "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let mut files: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    files.sort();
    let want = [
        "depth.npy",
        "depth_16bit.png",
        "disp0test.pfm",
        "disparity.npy",
        "disparity_16bit.png",
        "disparity_color.png",
        "metrics.json",
        "stereo.png",
        "timetest.txt",
    ];
    assert_eq!(files, want);
    // The foreground is found: bad-2.0 is small on this easy pair.
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert!(metrics["bad_2"].as_f64().unwrap() < 25.0, "{metrics}");
    assert!(stdout(&o).contains("bad-2.0"), "{}", stdout(&o));
    std::fs::read_to_string(out.join("timetest.txt")).unwrap().trim().parse::<f64>().unwrap();
    // Depth: Z = f·B / (d + doffs) = 500 · 0.1 / (14 + 2) in the rectangle.
    let npy = std::fs::read(out.join("depth.npy")).unwrap();
    let at = npy.len() - 4 * (96 * 48 - (24 * 96 + 55));
    let z = f32::from_le_bytes(npy[at..at + 4].try_into().unwrap());
    assert!((z - 50.0 / 16.0).abs() < 0.1, "depth {z}");

    // A second run refuses to replace them without --overwrite, and replaces them with it.
    let again = depthkit(args!["stereo", s, "--out", out, "--name", "test", "--quiet"]);
    assert_eq!(again.status.code(), Some(2));
    assert!(stderr(&again).contains("already exists"), "{}", stderr(&again));
    let over =
        depthkit(args!["stereo", s, "--out", out, "--name", "test", "--quiet", "--overwrite"]);
    assert!(over.status.success(), "{}", stderr(&over));
}

#[test]
fn left_right_flags_with_focal_length_and_baseline() {
    let dir = tempfile::tempdir().unwrap();
    let s = scene(dir.path());
    let out = dir.path().join("out");
    let o = depthkit(args![
        "stereo",
        "--left",
        s.join("im0.png"),
        "--right",
        s.join("im1.png"),
        "--focal-px",
        "500",
        "--baseline-m",
        "0.1",
        "--max-disp",
        "32",
        "--paths",
        "5",
        "--out",
        out,
        "--quiet"
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(out.join("depth.npy").is_file() && out.join("disp0depthkit.pfm").is_file());
    assert!(!out.join("metrics.json").exists());
}

/// Runs `depthkit stereo ARGS --out <fresh folder>` and checks the one-line refusal.
fn refused(extra: &[&std::ffi::OsStr], dir: &Path, want: &[&str]) {
    let out = dir.join("refused-out");
    let mut a: Vec<&std::ffi::OsStr> = vec!["stereo".as_ref()];
    a.extend_from_slice(extra);
    a.extend([std::ffi::OsStr::new("--out"), out.as_os_str(), "--quiet".as_ref()]);
    let o = depthkit(&a);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    for w in want {
        assert!(err.contains(w), "wanted {w:?} in: {err}");
    }
    assert!(!out.exists(), "{} was created by a refused run", out.display());
}

#[test]
fn bad_inputs_are_one_clear_error_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let s = scene(dir.path());
    let (l, r) = (s.join("im0.png"), s.join("im1.png"));
    // Images of different sizes.
    let small = dir.path().join("small.png");
    GrayImage::new(90, 48).save(&small).unwrap();
    refused(
        args!["--left", l, "--right", small, "--max-disp", "16"],
        dir.path(),
        &["small.png", "90×48", "im0.png"],
    );
    // A missing calibration.
    let missing = dir.path().join("nope/calib.txt");
    refused(args!["--left", l, "--right", r, "--calib", missing], dir.path(), &["nope/calib.txt"]);
    // A malformed one.
    let bad = dir.path().join("bad_calib.txt");
    std::fs::write(&bad, CALIB.replace("baseline=100", "baseline=ten")).unwrap();
    refused(
        args!["--left", l, "--right", r, "--calib", bad],
        dir.path(),
        &["bad_calib.txt", "line 4", "baseline"],
    );
    // A calibration for other images.
    let other = dir.path().join("other_calib.txt");
    std::fs::write(&other, CALIB.replace("width=96", "width=640")).unwrap();
    refused(
        args!["--left", l, "--right", r, "--calib", other],
        dir.path(),
        &["other_calib.txt", "640×48"],
    );
    // A disparity range wider than the image.
    refused(
        args!["--left", l, "--right", r, "--max-disp", "100"],
        dir.path(),
        &["--max-disp 100", "96-pixel-wide"],
    );
    // A missing image, a scene folder without its files, --ply without a calibration.
    refused(args!["--left", l, "--right", dir.path().join("gone.png")], dir.path(), &["gone.png"]);
    refused(args![dir.path().join("empty")], dir.path(), &["empty", "im0.png"]);
    refused(args!["--left", l, "--right", r, "--ply"], dir.path(), &["--ply", "calibration"]);
    // A ground truth of another size.
    let gt = dir.path().join("gt.pfm");
    write_pfm(&gt, 10, 2, &[1.0; 20]);
    refused(args!["--left", l, "--right", r, "--eval", gt], dir.path(), &["gt.pfm", "10×2"]);
}

/// `--ply`: the points `plyfile` reads are the pinhole back-projection of depth.npy through
/// cam0 (f 500, principal point (40, 24)), every second pixel, holes left out.
#[test]
fn point_cloud_of_the_depth_through_cam0() {
    let dir = tempfile::tempdir().unwrap();
    let s = scene(dir.path());
    let out = dir.path().join("out");
    let o = depthkit(args!["stereo", s, "--out", out, "--quiet", "--ply", "--ply-stride", "2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let depth = depthkit::npy::read_npy(&out.join("depth.npy")).unwrap().data;
    let ply = read_ply(&out.join("points.ply"), dir.path());
    let (w, h, f, cx, cy) = (96usize, 48usize, 500.0, 40.0, 24.0);
    let mut want = Vec::new();
    for v in (0..h).step_by(2) {
        for u in (0..w).step_by(2) {
            let z = f64::from(depth[v * w + u]);
            if z.is_finite() && z > 0.0 {
                want.push([(u as f64 - cx) / f * z, (v as f64 - cy) / f * z, z]);
            }
        }
    }
    assert!(want.len() > w * h / 8, "only {} points", want.len());
    assert_eq!(ply.header["count"], want.len());
    let comments = ply.header["comments"].to_string();
    assert!(comments.contains("Software: depthkit") && comments.contains("cx 40"), "{comments}");
    for (got, want) in ply.vertices.iter().zip(&want) {
        for k in 0..3 {
            assert!((got[k] - want[k]).abs() <= 1e-5 * want[2], "{got:?} vs {want:?}");
        }
        // The left image is grey: the three channels agree.
        assert!(got[3] == got[4] && got[4] == got[5], "{got:?}");
    }
}

/// `depthkit eval --stereo` scores a saved disparity map exactly as `stereo --eval` did, and
/// refuses a ground truth of another size and an existing report.
#[test]
fn eval_stereo_scores_a_saved_disparity_map() {
    let dir = tempfile::tempdir().unwrap();
    let s = scene(dir.path());
    let out = dir.path().join("out");
    let o = depthkit(args!["stereo", s, "--out", out, "--name", "t", "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report = dir.path().join("eval.json");
    let (disp, gt) = (out.join("disp0t.pfm"), s.join("disp0.pfm"));
    let e = depthkit(args![
        "eval",
        "--stereo",
        disp,
        "--gt",
        gt,
        "--max-disp",
        "32",
        "--report",
        report,
        "--quiet"
    ]);
    assert!(e.status.success(), "{}", stderr(&e));
    assert!(stdout(&e).contains("bad-2.0"), "{}", stdout(&e));
    let read = |p: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    assert_eq!(read(&report)["metrics"], read(&out.join("metrics.json")));
    // An existing report is kept; a ground truth of another size is one clear error.
    let again = depthkit(args!["eval", "--stereo", disp, "--gt", gt, "--report", report]);
    assert_eq!(again.status.code(), Some(2), "{}", stderr(&again));
    assert!(stderr(&again).contains("already exists"), "{}", stderr(&again));
    let small = dir.path().join("small.pfm");
    write_pfm(&small, 10, 2, &[1.0; 20]);
    let other = dir.path().join("other.json");
    let bad = depthkit(args!["eval", "--stereo", disp, "--gt", small, "--report", other]);
    assert_eq!(bad.status.code(), Some(2), "{}", stderr(&bad));
    assert!(stderr(&bad).contains("10×2") && !other.exists(), "{}", stderr(&bad));
}
