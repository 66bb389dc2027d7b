//! Stereo: Middlebury metrics against numpy, PFM files, calibration, and semi-global
//! matching on a synthetic pair of known disparity and on a real Middlebury pair.
//!
//! Fixtures: `tests/fixtures/stereo/`, written by `scripts/reference/export_stereo_fixtures.py`.

use std::path::{Path, PathBuf};

use depthkit::stereo::{
    self, match_stereo, read_pfm, stereo_metrics, write_pfm, Calibration, DisparityMap, SgmParams,
    SgmPaths, StereoMetrics,
};
use image::{GrayImage, Luma};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/stereo")
}

fn close(got: f64, want: f64, what: &str) {
    assert!((got - want).abs() <= 1e-9 * want.abs().max(1.0), "{what}: {got} vs numpy {want}");
}

#[test]
fn metrics_match_numpy() {
    let dir = fixtures().join("metrics");
    let pred = read_pfm(&dir.join("pred.pfm")).unwrap();
    let gt = read_pfm(&dir.join("gt.pfm")).unwrap();
    let mask = stereo::read_mask(&dir.join("mask.png"), gt.width, gt.height).unwrap();
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).unwrap()).unwrap();
    // (fixture key, validity mask, disparity clip)
    type Case<'a> = (&'a str, Option<&'a [u8]>, Option<f32>);
    let cases: [Case; 4] = [
        ("all", None, None),
        ("mask", Some(&mask), None),
        ("mask_clip64", Some(&mask), Some(64.0)),
        ("clip64", None, Some(64.0)),
    ];
    for (name, mask, clip) in cases {
        let m = stereo_metrics(&pred, &gt, mask, clip).unwrap();
        let e = &expected[name];
        assert_eq!(m.evaluated as u64, e["evaluated"].as_u64().unwrap(), "{name}");
        let f = |k: &str| e[k].as_f64().unwrap();
        close(m.bad_1, f("bad_1"), &format!("{name} bad-1.0"));
        close(m.bad_2, f("bad_2"), &format!("{name} bad-2.0"));
        close(m.bad_4, f("bad_4"), &format!("{name} bad-4.0"));
        close(m.avg_err, f("avg_err"), &format!("{name} avgerr"));
        close(m.rms, f("rms"), &format!("{name} rms"));
        close(m.invalid_pct, f("invalid_pct"), &format!("{name} invalid"));
    }
}

#[test]
fn metrics_refuse_mismatched_sizes() {
    let a = DisparityMap { width: 2, height: 2, data: vec![1.0; 4] };
    let b = DisparityMap { width: 4, height: 1, data: vec![1.0; 4] };
    assert!(stereo_metrics(&a, &b, None, None).is_err());
    let unknown = DisparityMap { width: 2, height: 2, data: vec![f32::INFINITY; 4] };
    assert!(stereo_metrics(&a, &unknown, None, None).unwrap_err().to_string().contains("no pixel"));
}

#[test]
fn pfm_round_trips_through_a_file() {
    let dir = tempfile::tempdir().unwrap();
    let data: Vec<f32> =
        (0..35).map(|i| if i % 7 == 3 { f32::INFINITY } else { i as f32 * 0.37 }).collect();
    let map = DisparityMap { width: 7, height: 5, data };
    let path = dir.path().join("disp0x.pfm");
    write_pfm(&map, &path).unwrap();
    assert_eq!(std::fs::metadata(&path).unwrap().len(), 10 + 35 * 4);
    assert_eq!(read_pfm(&path).unwrap(), map);
    std::fs::write(&path, b"Pf\n7 5\n-1\nshort").unwrap();
    let e = read_pfm(&path).unwrap_err().to_string();
    assert!(e.contains("disp0x.pfm") && e.contains("needs 140 bytes"), "{e}");
}

#[test]
fn fixture_calibration_reads() {
    let c = Calibration::read_middlebury(&fixtures().join("motorcycle/calib.txt")).unwrap();
    assert_eq!(
        (c.focal_px, c.doffs, c.size, c.ndisp),
        (994.978, 31.086, Some((384, 224)), Some(70))
    );
    assert!((c.baseline_m - 0.193001).abs() < 1e-12);
    let e = Calibration::read_middlebury(Path::new("no/such/calib.txt")).unwrap_err().to_string();
    assert!(e.contains("no/such/calib.txt"), "{e}");
}

/// A texture of random grey levels (a seeded LCG), in blocks of 1 × 1.
fn texture(w: u32, h: u32, seed: u64) -> GrayImage {
    let mut s = seed;
    GrayImage::from_fn(w, h, |_, _| {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        Luma([(s >> 56) as u8])
    })
}

/// A background plane at disparity 8 and a rectangle in front of it at disparity 20,
/// each with its own texture; returns (left, right, left disparities).
fn synthetic_pair(w: u32, h: u32) -> (GrayImage, GrayImage, Vec<f32>) {
    let (back, front) = (texture(w + 40, h, 1), texture(w + 40, h, 2));
    let (x0, x1, y0, y1) = (w / 2 - 20, w / 2 + 30, h / 4, 3 * h / 4);
    let in_front = |x: u32, y: u32| (x0..x1).contains(&x) && (y0..y1).contains(&y);
    let left = GrayImage::from_fn(w, h, |x, y| {
        if in_front(x, y) {
            *front.get_pixel(x, y)
        } else {
            *back.get_pixel(x, y)
        }
    });
    // The right camera sees a left point x at x − d.
    let right = GrayImage::from_fn(w, h, |xr, y| {
        if in_front(xr + 20, y) {
            *front.get_pixel(xr + 20, y)
        } else {
            *back.get_pixel(xr + 8, y)
        }
    });
    let disp = (0..w * h).map(|i| if in_front(i % w, i / w) { 20.0 } else { 8.0 }).collect();
    (left, right, disp)
}

#[test]
fn synthetic_pair_gives_its_disparities() {
    let (w, h) = (128u32, 64u32);
    let (left, right, truth) = synthetic_pair(w, h);
    for paths in [SgmPaths::Eight, SgmPaths::Five] {
        let params = SgmParams { num_disp: 32, paths, ..SgmParams::default() };
        let disp = match_stereo(&left, &right, &params).unwrap();
        assert_eq!((disp.width, disp.height), (w as usize, h as usize));
        // Scored away from the left border (x < 32 cannot see every disparity), the
        // background the rectangle hides from the right camera (the 12 columns left of it)
        // and the rectangle's edges.
        let mut gt = DisparityMap { width: w as usize, height: h as usize, data: truth.clone() };
        let (x0, x1, y0, y1) =
            (w as i64 / 2 - 20, w as i64 / 2 + 30, h as i64 / 4, 3 * h as i64 / 4);
        for (i, g) in gt.data.iter_mut().enumerate() {
            let (x, y) = ((i % w as usize) as i64, (i / w as usize) as i64);
            let hidden = (x0 - 15..=x0 + 3).contains(&x) || (x - x1).abs() <= 3;
            if x < 32 || hidden || (y - y0).abs() <= 3 || (y - y1).abs() <= 3 {
                *g = f32::INFINITY;
            }
        }
        let m = stereo_metrics(&disp, &gt, None, None).unwrap();
        assert!(m.bad_1 < 1.0 && m.avg_err < 0.2, "{paths:?}: {}", m.summary());
    }
}

/// The Motorcycle crop's ground truth: `disp0.png` holds `round(d · 256)`, 0 where unknown.
fn motorcycle_gt() -> DisparityMap {
    let img = image::open(fixtures().join("motorcycle/disp0.png")).unwrap();
    let q = img.as_luma16().expect("a 16-bit grey PNG");
    let data = q
        .pixels()
        .map(|p| if p.0[0] == 0 { f32::INFINITY } else { f32::from(p.0[0]) / 256.0 })
        .collect();
    DisparityMap { width: q.width() as usize, height: q.height() as usize, data }
}

fn motorcycle(params: &SgmParams) -> StereoMetrics {
    let dir = fixtures().join("motorcycle");
    let limits = depthkit::ImageLimits::default();
    let (l, r) = stereo::load_pair(&dir.join("im0.png"), &dir.join("im1.png"), &limits).unwrap();
    let disp = match_stereo(&l, &r, params).unwrap();
    stereo_metrics(&disp, &motorcycle_gt(), None, Some(params.disparities() as f32)).unwrap()
}

/// OpenCV's StereoSGBM's bad-2.0 on the crop, as the fixture script measured it.
fn opencv_bad2(mode: &str) -> f64 {
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures().join("manifest.json")).unwrap())
            .unwrap();
    manifest["motorcycle"]["opencv_stereo_sgbm"][mode]["bad_2"].as_f64().unwrap()
}

/// The real pair, with the default parameters and the scene's ndisp (70, so 80 disparities).
/// The bounds are what `depthkit stereo` measured on this crop (8 paths 18.87 %, 5 paths
/// 20.02 %; docs/stereo.md) with a margin; both are below OpenCV's MODE_SGBM (23.78 %).
#[test]
fn motorcycle_crop_bad2_is_within_its_measured_bound() {
    let eight = motorcycle(&SgmParams { num_disp: 70, ..SgmParams::default() });
    assert!(eight.bad_2 < 19.5, "8 paths: {}", eight.summary());
    assert!(eight.bad_2 < opencv_bad2("HH_bs3") && eight.bad_2 < opencv_bad2("SGBM_bs3"));
    assert!(eight.evaluated > 60_000);
    let five =
        motorcycle(&SgmParams { num_disp: 70, paths: SgmPaths::Five, ..SgmParams::default() });
    assert!(five.bad_2 < 20.5, "5 paths: {}", five.summary());
    assert!(five.bad_2 < opencv_bad2("SGBM_bs3"));
}

#[test]
fn bad_inputs_are_errors() {
    let (l, r, _) = synthetic_pair(64, 32);
    let small = GrayImage::new(60, 32);
    let e = match_stereo(&l, &small, &SgmParams { num_disp: 16, ..SgmParams::default() });
    assert!(e.unwrap_err().to_string().contains("64×32"));
    let wide = match_stereo(&l, &r, &SgmParams { num_disp: 70, ..SgmParams::default() });
    let e = wide.unwrap_err().to_string();
    assert!(e.contains("80") && e.contains("wider than the 64-pixel-wide"), "{e}");
    let bad = SgmParams { num_disp: 16, p1: 50, p2: 10, ..SgmParams::default() };
    assert!(match_stereo(&l, &r, &bad).unwrap_err().to_string().contains("P1 = 50"));

    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.png"), dir.path().join("b.png"));
    l.save(&a).unwrap();
    small.save(&b).unwrap();
    let e = stereo::load_pair(&a, &b, &depthkit::ImageLimits::default()).unwrap_err().to_string();
    assert!(e.starts_with(&b.display().to_string()) && e.contains("a.png is 64×32"), "{e}");
}

#[test]
fn depth_follows_the_calibration() {
    let c = Calibration::new(1000.0, 0.1, 10.0).unwrap();
    let map = DisparityMap { width: 3, height: 1, data: vec![90.0, f32::INFINITY, -10.0] };
    let z = map.depth(&c);
    assert!((z[0] - 1.0).abs() < 1e-6 && z[1].is_nan() && z[2].is_nan(), "{z:?}");
}
