//! `depthkit predict --ply` and `--align-to` end to end: the real binary on the committed tiny
//! models, its PLY files read back with `plyfile` and its fits checked against a numpy
//! implementation (`tests/python/`, in a venv that `common::python` makes once).

#[macro_use]
mod common;

use std::path::{Path, PathBuf};

use common::python::{self, read_ply, Ply};
use common::{depthkit, stderr};
use depthkit::npy;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../depthkit/tests/fixtures/depth_anything")
}

fn model(name: &str) -> PathBuf {
    fixtures().join("models").join(name)
}

/// Runs `depthkit predict --model <fixture model> --out OUT REST`.
fn predict(name: &str, out: &Path, rest: &[&std::ffi::OsStr]) -> std::process::Output {
    let model = model(name);
    let mut all: Vec<&std::ffi::OsStr> = args!["predict", "--model", model, "--out", out].to_vec();
    all.extend_from_slice(rest);
    depthkit(&all)
}

fn image(name: &str) -> PathBuf {
    fixtures().join("images").join(name)
}

fn comments(ply: &Ply) -> Vec<String> {
    let c = ply.header["comments"].as_array().expect("comments");
    c.iter().map(|v| v.as_str().unwrap_or_default().to_string()).collect()
}

/// Checks the header plyfile reads: binary little-endian, one vertex element with float
/// positions and byte colours, depthkit's comments.
fn check_header(ply: &Ply, count: usize) {
    let h = &ply.header;
    assert_eq!(h["text"], false, "{h}");
    assert_eq!(h["byte_order"], "<", "{h}");
    assert_eq!(h["elements"], serde_json::json!(["vertex"]), "{h}");
    assert_eq!(h["count"], count, "{h}");
    let props = serde_json::json!([
        ["x", "f4"],
        ["y", "f4"],
        ["z", "f4"],
        ["red", "u1"],
        ["green", "u1"],
        ["blue", "u1"]
    ]);
    assert_eq!(h["properties"], props, "{h}");
    let c = comments(ply);
    assert!(c.iter().any(|l| l == "Software: depthkit"), "{c:?}");
    assert!(c.iter().any(|l| l.contains("x right, y down, z forward") && l.contains("metres")));
}

/// The pixels `(u, v)` on the stride grid whose depth `z` gives a point, in file order.
fn kept(depth: &[f32], w: usize, h: usize, stride: usize, far: f32) -> Vec<(usize, usize, f32)> {
    let mut out = Vec::new();
    for v in (0..h).step_by(stride) {
        for u in (0..w).step_by(stride) {
            let z = depth[v * w + u];
            if z.is_finite() && z > 0.0 && z <= far {
                out.push((u, v, z));
            }
        }
    }
    out
}

/// Every point against the pinhole formula `x = (u − cx) / fx · z`, `y = (v − cy) / fy · z`,
/// and its colour against the image's pixel.
fn check_points(ply: &Ply, kept: &[(usize, usize, f32)], cam: [f64; 4], rgb: &image::RgbImage) {
    let [fx, fy, cx, cy] = cam;
    assert_eq!(ply.vertices.len(), kept.len());
    for (p, &(u, v, z)) in ply.vertices.iter().zip(kept) {
        let z = f64::from(z);
        let want = [(u as f64 - cx) / fx * z, (v as f64 - cy) / fy * z, z];
        for k in 0..3 {
            assert!(
                (p[k] - want[k]).abs() <= 1e-5 * z.max(1.0),
                "pixel ({u}, {v}): {p:?} vs {want:?}"
            );
        }
        let c = rgb.get_pixel(u as u32, v as u32).0;
        assert_eq!([p[3], p[4], p[5]], [f64::from(c[0]), f64::from(c[1]), f64::from(c[2])]);
    }
}

#[test]
fn metric_model_point_cloud_read_by_plyfile() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let (fx, fy, cx, cy) = (500.0, 510.0, 300.25, 250.5);
    let o = predict(
        "tiny-metric",
        &out,
        args![
            "--quiet",
            "--ply",
            "--ply-stride",
            "2",
            "--fx",
            fx.to_string(),
            "--fy",
            fy.to_string(),
            "--cx",
            cx.to_string(),
            "--cy",
            cy.to_string(),
            image("rgb_640x480.png")
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("rgb_640x480.ply:"), "{}", stderr(&o));
    let depth = npy::read_npy(&out.join("rgb_640x480.npy")).unwrap();
    // The tiny metric model's max_depth is 20: pixels above 99 % of it would be sky.
    let kept = kept(&depth.data, 640, 480, 2, 0.99 * 20.0);
    assert!(kept.len() > 70_000, "{}", kept.len());
    let ply = read_ply(&out.join("rgb_640x480.ply"), dir.path());
    check_header(&ply, kept.len());
    let rgb = image::open(image("rgb_640x480.png")).unwrap().to_rgb8();
    check_points(&ply, &kept, [fx, fy, cx, cy], &rgb);
    // Chosen pixels by name: the top-left one and the one nearest the principal point.
    let first = ply.vertices[0];
    let z0 = f64::from(depth.data[0]);
    assert!((first[0] - (0.0 - cx) / fx * z0).abs() < 1e-5 * z0);
    let centre = kept.iter().position(|&(u, v, _)| (u, v) == (300, 250)).unwrap();
    let zc = f64::from(depth.data[250 * 640 + 300]);
    let p = ply.vertices[centre];
    assert!((p[0] - (-0.25 / fx * zc)).abs() < 1e-6 && (p[1] - (-0.5 / fy * zc)).abs() < 1e-6);
}

#[test]
fn field_of_view_and_max_depth() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let first = predict("tiny-metric", &out, args!["--quiet", image("gray_300x200.png")]);
    assert!(first.status.success(), "{}", stderr(&first));
    let depth = npy::read_npy(&out.join("gray_300x200.npy")).unwrap();
    let mut sorted = depth.data.clone();
    sorted.sort_by(f32::total_cmp);
    let median = sorted[sorted.len() / 2];
    let out2 = dir.path().join("out2");
    let o = predict(
        "tiny-metric",
        &out2,
        args![
            "--quiet",
            "--ply",
            "--fov-x",
            "60",
            "--max-depth",
            median.to_string(),
            image("gray_300x200.png")
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let kept = kept(&depth.data, 300, 200, 1, median);
    assert!(kept.len() >= 30_000 && kept.len() < 60_000, "{}", kept.len());
    let ply = read_ply(&out2.join("gray_300x200.ply"), dir.path());
    check_header(&ply, kept.len());
    let f = 150.0 / (30f64).to_radians().tan();
    let rgb = image::open(image("gray_300x200.png")).unwrap().to_rgb8();
    check_points(&ply, &kept, [f, f, 149.5, 99.5], &rgb);
}

/// A JPEG fixture with an EXIF APP1 segment holding only FocalLengthIn35mmFilm.
fn jpeg_with_35mm(focal_35mm: u16) -> Vec<u8> {
    let jpeg = std::fs::read(image("rgb_800x600.jpg")).unwrap();
    // TIFF, little-endian: IFD0 = { ExifIFDPointer → 26 }, Exif IFD = { 0xA405 SHORT f35 }.
    let mut tiff = vec![b'I', b'I', 42, 0, 8, 0, 0, 0, 1, 0];
    tiff.extend_from_slice(&[0x69, 0x87, 4, 0, 1, 0, 0, 0, 26, 0, 0, 0, 0, 0, 0, 0]);
    tiff.extend_from_slice(&[1, 0, 0x05, 0xA4, 3, 0, 1, 0, 0, 0]);
    tiff.extend_from_slice(&u32::from(focal_35mm).to_le_bytes());
    tiff.extend_from_slice(&[0, 0, 0, 0]);
    let mut app1 = b"Exif\0\0".to_vec();
    app1.extend_from_slice(&tiff);
    let mut out = vec![0xFF, 0xD8, 0xFF, 0xE1];
    out.extend_from_slice(&((app1.len() + 2) as u16).to_be_bytes());
    out.extend_from_slice(&app1);
    out.extend_from_slice(&jpeg[2..]);
    out
}

#[test]
fn camera_from_exif_or_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let photo = dir.path().join("photo.jpg");
    std::fs::write(&photo, jpeg_with_35mm(28)).unwrap();
    let out = dir.path().join("out");
    let o = predict("tiny-metric", &out, args!["--quiet", "--ply", "--ply-stride", "8", photo]);
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("EXIF FocalLengthIn35mmFilm 28 mm"), "{err}");
    let ply = read_ply(&out.join("photo.ply"), dir.path());
    let f = 28.0 * 1000.0 / 43.266_615_305_567_87; // √(800² + 600²) = 1000 px
    let want = format!("intrinsics: fx {f} fy {f} cx 399.5 cy 299.5 for 800x600");
    let c = comments(&ply);
    assert!(c.iter().any(|l| l.starts_with(&want)), "{c:?} lacks {want}");

    // No EXIF and no camera flag: refused before any work, saying what to pass.
    let out = dir.path().join("out-none");
    let o = predict("tiny-metric", &out, args!["--ply", image("rgb_640x480.png")]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("no camera intrinsics") && err.contains("--fov-x"), "{err}");
    assert!(err.contains("--intrinsics FILE"), "{err}");
    assert!(!out.exists());

    // Invalid camera flags: one line naming the flag.
    for (flags, want) in [
        (&["--fx", "0"][..], "--fx 0: a focal length is > 0 pixels"),
        (&["--fov-x", "180"][..], "field of view 180° is outside (0°, 180°)"),
        (&["--fx", "5", "--fov-x", "60"][..], "cannot be used with"),
    ] {
        let mut a: Vec<&std::ffi::OsStr> = args!["predict", "--ply", "--out", out].to_vec();
        a.extend(flags.iter().map(std::ffi::OsStr::new));
        a.push(photo.as_os_str());
        let o = depthkit(&a);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{flags:?}: {err}");
        assert!(err.contains(want), "{flags:?}: {err}");
        assert!(!out.exists());
    }
}

#[test]
fn relative_model_needs_an_alignment() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let o =
        predict("tiny-relative", &out, args!["--ply", "--fov-x", "60", image("gray_300x200.png")]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("relative model") && err.contains("--align-to FILE"), "{err}");
    assert!(!out.exists(), "nothing may be written");
}

#[test]
fn colmap_cameras_scaled_and_unsupported_models() {
    let dir = tempfile::tempdir().unwrap();
    let cams = dir.path().join("cameras.txt");
    // Calibrated at twice the image's size; COLMAP's pixel centres are at +0.5.
    std::fs::write(
        &cams,
        "# CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]\n3 PINHOLE 600 400 700 720 300 200\n",
    )
    .unwrap();
    let out = dir.path().join("out");
    let o = predict(
        "tiny-metric",
        &out,
        args![
            "--quiet",
            "--ply",
            "--ply-stride",
            "4",
            "--intrinsics",
            cams,
            image("gray_300x200.png")
        ],
    );
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("COLMAP camera 3 (PINHOLE)") && err.contains("scaled from 600×400"),
        "{err}"
    );
    let ply = read_ply(&out.join("gray_300x200.ply"), dir.path());
    let c = comments(&ply);
    let want = "intrinsics: fx 350 fy 360 cx 149.5 cy 99.5 for 300x200";
    assert!(c.iter().any(|l| l.starts_with(want)), "{c:?}");

    std::fs::write(&cams, "1 OPENCV_FISHEYE 300 200 100 100 150 100 0 0 0 0\n").unwrap();
    let out = dir.path().join("out2");
    let o = predict(
        "tiny-metric",
        &out,
        args!["--ply", "--intrinsics", cams, image("gray_300x200.png")],
    );
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("line 1: unsupported COLMAP camera model OPENCV_FISHEYE"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    assert!(!out.exists());
}

/// A deterministic pseudo-random number in [0, 1).
fn lcg(seed: &mut u64) -> f64 {
    *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    (*seed >> 11) as f64 / (1u64 << 53) as f64
}

#[test]
fn align_to_sparse_lidar_matches_numpy() {
    let dir = tempfile::tempdir().unwrap();
    let input = image("gray_300x200.png");
    let (w, h) = (300usize, 200usize);
    let raw = dir.path().join("raw");
    let o = predict("tiny-relative", &raw, args!["--quiet", input]);
    assert!(o.status.success(), "{}", stderr(&o));
    let pred_path = raw.join("gray_300x200.npy");
    let pred = npy::read_npy(&pred_path).unwrap().data;
    let top = pred.iter().copied().fold(f32::MIN, f32::max);
    assert!(top > 0.0);
    // True metric depth: 1/z = s0·pred + t0, z within about 1.7–10 m. A LiDAR-like map: every
    // 4th row, every 3rd column known, 0.5 % noise, 8 % gross outliers, the rest 0 or NaN.
    let (s0, t0) = (0.5 / f64::from(top), 0.1);
    let mut seed = 21;
    let mut lidar = vec![0f32; w * h];
    for v in (0..h).step_by(4) {
        for u in (0..w).step_by(3) {
            let i = v * w + u;
            let z = 1.0 / (s0 * f64::from(pred[i]) + t0);
            let r = lcg(&mut seed);
            lidar[i] = if r < 0.08 {
                (z * (0.3 + 2.7 * lcg(&mut seed))) as f32
            } else {
                (z * (1.0 + 0.01 * (lcg(&mut seed) - 0.5))) as f32
            };
        }
    }
    for v in lidar.iter_mut().skip(1).step_by(2).filter(|v| **v == 0.0) {
        *v = f32::NAN;
    }
    let map = dir.path().join("lidar.npy");
    npy::write_npy_f32(&map, &[h, w], &lidar).unwrap();

    let out = dir.path().join("out");
    let o = predict(
        "tiny-relative",
        &out,
        args!["--quiet", "--align-to", map, "--ply", "--fov-x", "70", "--ply-stride", "2", input],
    );
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("aligned to") && err.contains("inliers"), "{err}");
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("gray_300x200_align.json")).unwrap())
            .unwrap();
    assert_eq!(report["software"], "depthkit");

    // The same fit, written again in numpy.
    let reference = python::run_script("align_reference.py", args![pred_path, map, "relative"]);
    let numpy: serde_json::Value = serde_json::from_slice(&reference.stdout).unwrap();
    for key in ["known", "inliers", "iterations", "converged"] {
        let ours = if key == "known" { &report["known_pixels"] } else { &report[key] };
        assert_eq!(ours, &numpy[key], "{key}: depthkit {report} numpy {numpy}");
    }
    let (s, t) = (report["scale"].as_f64().unwrap(), report["shift"].as_f64().unwrap());
    let (ns, nt) = (numpy["scale"].as_f64().unwrap(), numpy["shift"].as_f64().unwrap());
    assert!(
        (s / ns - 1.0).abs() < 1e-9 && (t - nt).abs() < 1e-9 * nt.abs().max(1.0),
        "{s} {t} vs {ns} {nt}"
    );
    // And near the truth despite the outliers.
    assert!((s / s0 - 1.0).abs() < 0.01 && (t - t0).abs() < 0.002, "{s} {t} vs {s0} {t0}");
    let known = report["known_pixels"].as_u64().unwrap();
    assert_eq!(known, 50 * 100);

    // Metric depth 1/(s·x + t), and the point cloud from it.
    let metric = npy::read_npy(&out.join("gray_300x200_metric.npy")).unwrap().data;
    for (m, &x) in metric.iter().zip(&pred) {
        let want = 1.0 / (s * f64::from(x) + t);
        assert!((f64::from(*m) / want - 1.0).abs() < 1e-6, "{m} vs {want}");
    }
    let kept = kept(&metric, w, h, 2, f32::INFINITY);
    let ply = read_ply(&out.join("gray_300x200.ply"), dir.path());
    check_header(&ply, kept.len());
    let f = 150.0 / (35f64).to_radians().tan();
    let rgb = image::open(input).unwrap().to_rgb8();
    check_points(&ply, &kept, [f, f, 149.5, 99.5], &rgb);
    assert!(comments(&ply).iter().any(|c| c.starts_with("aligned: 1/depth = ")));
}

#[test]
fn bad_alignment_inputs_and_existing_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let input = image("gray_300x200.png");
    let (relative, metric) = (model("tiny-relative"), model("tiny-metric"));
    let run = |extra: &[&std::ffi::OsStr], out: &Path| {
        let mut a: Vec<&std::ffi::OsStr> =
            args!["predict", "--model", relative, "--out", out].to_vec();
        a.extend_from_slice(extra);
        depthkit(&a)
    };
    let small = dir.path().join("small.npy");
    npy::write_npy_f32(&small, &[10, 10], &[1.0; 100]).unwrap();
    let nan = dir.path().join("nan.npy");
    npy::write_npy_f32(&nan, &[200, 300], &vec![f32::NAN; 60_000]).unwrap();
    let out = dir.path().join("out");
    for (map, want) in [(&small, "is 10×10, the image is 300×200"), (&nan, "0 pixels with a depth")]
    {
        let o = run(args!["--align-to", map, input], &out);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains(want), "{want}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        assert!(!out.exists(), "nothing may be written");
    }
    let o = run(args!["--align-to", small, input, image("rgb_640x480.png")], &out);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("run one image at a time"), "{}", stderr(&o));
    let png8 = dir.path().join("map.png");
    image::GrayImage::new(300, 200).save(&png8).unwrap();
    let o = run(args!["--align-to", png8, input], &out);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("16-bit grayscale PNG"), "{}", stderr(&o));

    // An existing point cloud is kept unless --overwrite, and a foreign one even then.
    std::fs::create_dir_all(&out).unwrap();
    let ply = out.join("gray_300x200.ply");
    std::fs::write(&ply, b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n").unwrap();
    let run_metric = |extra: &[&str]| {
        let mut a: Vec<&std::ffi::OsStr> =
            args!["predict", "--model", metric, "--out", out, "--quiet", "--ply", "--fov-x", "50"]
                .to_vec();
        a.extend(extra.iter().map(std::ffi::OsStr::new));
        a.push(input.as_os_str());
        depthkit(&a)
    };
    let o = run_metric(&[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("already exists"), "{}", stderr(&o));
    let o = run_metric(&["--overwrite"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("was not written by depthkit"), "{}", stderr(&o));
    std::fs::remove_file(&ply).unwrap();
    let o = run_metric(&[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let before = std::fs::read(&ply).unwrap();
    let o = run_metric(&["--overwrite"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(std::fs::read(&ply).unwrap(), before, "the same cloud again");
    let leftovers: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp-"))
        .collect();
    assert!(leftovers.is_empty());
}

#[test]
fn help_explains_the_new_flags() {
    let o = depthkit(args!["predict", "--help"]);
    let text = String::from_utf8_lossy(&o.stdout);
    for flag in [
        "--ply",
        "--ply-stride",
        "--max-depth",
        "--fx",
        "--fy",
        "--cx",
        "--cy",
        "--fov-x",
        "--fov-y",
        "--intrinsics",
        "--camera-id",
        "--align-to",
        "--align-scale",
    ] {
        assert!(text.contains(flag), "predict --help lacks {flag}");
    }
    assert!(text.contains("x right, y down, z forward"));
}
