//! JPEG decoding is bit-identical to Pillow's (libjpeg-turbo), as transformers' `load_image`
//! decodes: `Image.open` + `ImageOps.exif_transpose` + `convert("RGB")`.
//!
//! Fixtures: `tests/fixtures/jpeg/`, made by `scripts/reference/export_jpeg_fixtures.py`
//! (Pillow 13.0.0 with libjpeg-turbo 3.2.0; versions and seed in its `manifest.json`). The
//! manifest holds the sha256 of Pillow's RGB bytes and a few pixels per file, not the images.

mod common;

use std::path::Path;

use depthkit::image_io::{load_rgb, load_rgb_from_memory, ImageLimits};
use image::RgbImage;
use serde_json::Value;

fn pixel(img: &RgbImage, y: u32, x: u32) -> Vec<u64> {
    img.get_pixel(x, y).0.iter().map(|&v| u64::from(v)).collect()
}

fn as_rgb(v: &Value) -> Vec<u64> {
    v.as_array().unwrap().iter().map(|c| c.as_u64().unwrap()).collect()
}

/// On a hash mismatch: how the recorded pixels differ (the manifest has no whole images).
fn describe_mismatch(img: &RgbImage, case: &Value) -> String {
    let mut probes: Vec<(u32, u32, Vec<u64>)> = Vec::new();
    for (x, want) in case["row0"].as_array().unwrap().iter().enumerate() {
        probes.push((0, x as u32, as_rgb(want)));
    }
    let (h, w) = (img.height(), img.width());
    for (key, (y, x)) in [("0,0", (0, 0)), ("mid", (h / 2, w / 2)), ("last", (h - 1, w - 1))] {
        probes.push((y, x, as_rgb(&case["pixels"][key])));
    }
    let mut differing = 0;
    let mut max = 0;
    for (y, x, want) in &probes {
        let got = pixel(img, *y, *x);
        let d = got.iter().zip(want).map(|(a, b)| a.abs_diff(*b)).max().unwrap();
        differing += usize::from(d > 0);
        max = max.max(d);
    }
    format!("{differing} of {} recorded pixels differ, by up to {max}", probes.len())
}

#[test]
fn every_fixture_decodes_bit_identically_to_pillow() {
    let m = common::manifest("jpeg");
    assert_eq!(m["versions"]["pillow"], "13.0.0");
    let files = m["files"].as_array().unwrap();
    assert!(files.len() >= 30, "{} fixture files", files.len());
    let mut failures = Vec::new();
    let mut simd_dependent = 0;
    for case in files {
        let name = case["file"].as_str().unwrap();
        let img = load_rgb(&common::fixtures("jpeg").join(name), &ImageLimits::default())
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        let want = (case["width"].as_u64().unwrap(), case["height"].as_u64().unwrap());
        assert_eq!(
            (u64::from(img.width()), u64::from(img.height())),
            want,
            "{name}: size after EXIF orientation"
        );
        let got = common::sha256_hex(img.as_raw());
        let pillow = case["sha256"].as_str().unwrap();
        let pillow_c = case["sha256_without_simd"].as_str().unwrap();
        if pillow != pillow_c {
            // Only corrupt data (out-of-range coefficients), where libjpeg-turbo's SIMD IDCT
            // saturates and its C IDCT wraps: Pillow's pixels depend on the CPU there. We are
            // the C path; any valid file must agree with both.
            assert!(name.starts_with("corrupt"), "{name}: Pillow's SIMD and C decodes differ");
            if got != pillow_c {
                failures.push(format!("{name}: not the C-path decode"));
            }
            simd_dependent += 1;
            continue;
        }
        if got != pillow {
            failures.push(format!("{name} ({}): {}", case["mode"], describe_mismatch(&img, case)));
        }
    }
    assert!(failures.is_empty(), "not bit-identical to Pillow:\n{}", failures.join("\n"));
    println!(
        "{} JPEG fixtures bit-identical to Pillow, {simd_dependent} corrupt one to its C path",
        files.len() - simd_dependent
    );
}

#[test]
fn corrupt_jpegs_are_errors_not_aborts() {
    let good = std::fs::read(common::fixtures("jpeg").join("s420_64x48.jpg")).unwrap();
    let sof = good.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
    let dqt = good.windows(2).position(|w| w == [0xFF, 0xDB]).unwrap();
    let sos = good.windows(2).position(|w| w == [0xFF, 0xDA]).unwrap();
    let mut cases: Vec<(&str, Vec<u8>)> = Vec::new();
    // 12-bit precision: libjpeg's fatal "Unsupported JPEG data precision".
    let mut b = good.clone();
    b[sof + 4] = 12;
    cases.push(("precision12.jpg", b));
    // A quantisation table with an invalid table number.
    let mut b = good.clone();
    b[dqt + 4] = 0x07;
    cases.push(("bad_dqt.jpg", b));
    // The scan names a component the frame does not have.
    let mut b = good.clone();
    b[sos + 5] = 9;
    cases.push(("bad_sos.jpg", b));
    // Two components: Pillow refuses such images ("cannot handle 2-layer images").
    let mut b = good.clone();
    b[sof + 9] = 2;
    cases.push(("two_components.jpg", b));
    // Truncated: Pillow raises "image file is truncated".
    cases.push(("truncated.jpg", good[..good.len() / 2].to_vec()));
    for (name, bytes) in cases {
        let err = load_rgb_from_memory(&bytes, Path::new(name), &ImageLimits::default())
            .expect_err(name)
            .to_string();
        assert!(err.starts_with(&format!("{name}: ")), "{err}");
        println!("{err}");
    }
    // The decoder is still usable after an error.
    load_rgb_from_memory(&good, Path::new("good.jpg"), &ImageLimits::default()).unwrap();
}

#[test]
fn jpeg_limits_are_checked_before_decoding() {
    let good = std::fs::read(common::fixtures("jpeg").join("s420_64x48.jpg")).unwrap();
    let limits = ImageLimits { max_pixels: 64 * 48 - 1, ..ImageLimits::default() };
    let err = load_rgb_from_memory(&good, Path::new("x.jpg"), &limits).unwrap_err().to_string();
    assert!(err.contains("decompression bomb"), "{err}");
}
