//! Golden tests for `image_io` and `transform` against the reference pipeline.
//!
//! The fixtures in `tests/fixtures/transform/` come from
//! `scripts/reference/export_transform_fixtures.py` (seeded; versions in `manifest.json`):
//! torchvision's uint8 antialiased resize, `DPTImageProcessor(**config)(load_image(path))`,
//! `F.interpolate(mode="bicubic")`, the processor's size rule and the pipeline's `depth` formula.

mod common;

use std::path::Path;

use depthkit::image_io::{is_image_path, load_rgb, load_rgb_from_memory, ImageLimits};
use depthkit::npy::read_npy;
use depthkit::transform::{
    depth_to_u8, preprocess, resize_antialias_u8, resize_bicubic, target_size, Filter, ImageSize,
    ProcessorConfig,
};
use depthkit::Error;
use image::RgbImage;
use serde_json::Value;

fn entries<'a>(m: &'a Value, key: &str) -> &'a Vec<Value> {
    m[key].as_array().unwrap_or_else(|| panic!("manifest has no {key}"))
}

fn s(v: &Value) -> &str {
    v.as_str().unwrap()
}

fn u(v: &Value) -> usize {
    v.as_u64().unwrap() as usize
}

/// Reads an HWC uint8 `.npy` or a PNG as an RGB image.
fn read_rgb(rel: &str) -> RgbImage {
    let path = common::fixtures("transform").join(rel);
    if rel.ends_with(".npy") {
        let a = read_npy(&path).unwrap();
        assert_eq!(a.shape.len(), 3, "{rel}");
        assert_eq!(a.shape[2], 3, "{rel}");
        let bytes = a.data.iter().map(|&v| v as u8).collect();
        RgbImage::from_raw(a.shape[1] as u32, a.shape[0] as u32, bytes).unwrap()
    } else {
        // Guess from the content: one fixture is a PNG named `.jpg`.
        image::ImageReader::open(&path)
            .unwrap()
            .with_guessed_format()
            .unwrap()
            .decode()
            .unwrap()
            .into_rgb8()
    }
}

fn count_diff(a: &RgbImage, b: &RgbImage) -> (usize, u8) {
    assert_eq!(a.dimensions(), b.dimensions());
    let mut n = 0;
    let mut worst = 0u8;
    for (x, y) in a.as_raw().iter().zip(b.as_raw()) {
        if x != y {
            n += 1;
            worst = worst.max(x.abs_diff(*y));
        }
    }
    (n, worst)
}

#[test]
fn resize_is_bit_identical_to_torchvision() {
    let m = common::manifest("transform");
    let cases = entries(&m, "resize");
    assert!(cases.len() >= 15);
    for c in cases {
        let input = read_rgb(s(&c["input"]));
        let want = read_rgb(s(&c["output"]));
        let filter = match s(&c["filter"]) {
            "bicubic" => Filter::Bicubic,
            "bilinear" => Filter::Bilinear,
            f => panic!("unknown filter {f}"),
        };
        let got = resize_antialias_u8(&input, u(&c["out_h"]), u(&c["out_w"]), filter);
        let (n, worst) = count_diff(&got, &want);
        assert_eq!(n, 0, "{}: {n} values differ, by up to {worst}", s(&c["output"]));
    }
}

#[test]
fn decoding_matches_pil_load_image() {
    let m = common::manifest("transform");
    for c in entries(&m, "images") {
        let file = common::fixtures("transform").join(s(&c["file"]));
        let got = load_rgb(&file, &ImageLimits::default()).unwrap();
        let want = read_rgb(s(&c["decoded"]));
        assert_eq!(
            (got.height() as usize, got.width() as usize),
            (u(&c["height"]), u(&c["width"])),
            "{}: size (after EXIF orientation)",
            file.display()
        );
        // JPEGs included: the decoder is libjpeg-turbo's, as Pillow's.
        let (n, worst) = count_diff(&got, &want);
        assert_eq!(n, 0, "{}: {n} values differ from PIL, by up to {worst}", file.display());
    }
}

#[test]
fn pixel_values_are_bit_identical_to_the_processor() {
    let m = common::manifest("transform");
    let cases = entries(&m, "pipeline");
    let images = entries(&m, "images");
    for c in cases {
        let cfg = ProcessorConfig::from_file(&common::fixtures("transform").join(s(&c["config"])))
            .unwrap();
        let image = s(&c["image"]);
        let decoded = images.iter().find(|i| s(&i["file"]) == image).unwrap();
        // Start from PIL's decoded pixels: preprocessing alone (`pixel_values_from_files` adds
        // the decode).
        let img = read_rgb(s(&decoded["decoded"]));
        let pv = preprocess(&img, &cfg).unwrap();
        let what = format!("{} with {}", image, s(&c["config"]));
        assert_eq!((pv.height, pv.width), (u(&c["height"]), u(&c["width"])), "{what}: size");
        assert_eq!(pv.data.len(), 3 * pv.height * pv.width);
        if let Some(rel) = c["pixel_values"].as_str() {
            let want = read_npy(&common::fixtures("transform").join(rel)).unwrap();
            assert_eq!(want.shape, vec![3, pv.height, pv.width], "{what}");
            let diff =
                pv.data.iter().zip(&want.data).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
            assert_eq!(diff, 0, "{what}: {diff} values are not bit-identical");
        } else {
            // Default (518) config: compare the resized uint8 image, then the hash of all values.
            let resized = read_rgb(s(&c["resized"]));
            let mine = resize_antialias_u8(&img, pv.height, pv.width, cfg.filter().unwrap());
            let (n, worst) = count_diff(&mine, &resized);
            assert_eq!(n, 0, "{what}: resized image differs in {n} values, by up to {worst}");
        }
        assert_eq!(
            common::fnv1a64_f32_hex(&pv.data),
            s(&c["fnv1a64"]),
            "{what}: pixel_values hash"
        );
    }
}

#[test]
fn pixel_values_from_files() {
    // End to end from the file, PNG and JPEG inputs alike: load_rgb + preprocess.
    let m = common::manifest("transform");
    let mut checked = 0;
    for c in entries(&m, "pipeline") {
        let image = s(&c["image"]);
        let cfg = ProcessorConfig::from_file(&common::fixtures("transform").join(s(&c["config"])))
            .unwrap();
        let img =
            load_rgb(&common::fixtures("transform").join(image), &ImageLimits::default()).unwrap();
        let pv = preprocess(&img, &cfg).unwrap();
        assert_eq!(
            common::fnv1a64_f32_hex(&pv.data),
            s(&c["fnv1a64"]),
            "{image} with {}",
            s(&c["config"])
        );
        checked += 1;
    }
    assert!(checked >= 10, "{checked}");
}

#[test]
fn bicubic_matches_f_interpolate() {
    let m = common::manifest("transform");
    let mut worst_rel = 0f64;
    let mut worst_abs = 0f64;
    let mut exact = 0usize;
    let mut total = 0usize;
    for c in entries(&m, "bicubic") {
        let x = read_npy(&common::fixtures("transform").join(s(&c["input"]))).unwrap();
        let want = read_npy(&common::fixtures("transform").join(s(&c["output"]))).unwrap();
        let (p, ih, iw) = (x.shape[0], x.shape[1], x.shape[2]);
        let (oh, ow) = (u(&c["out_h"]), u(&c["out_w"]));
        assert_eq!(want.shape, vec![p, oh, ow]);
        let got = resize_bicubic(&x.data, p, ih, iw, oh, ow).unwrap();
        let scale = want.data.iter().fold(0f64, |a, &v| a.max(f64::from(v).abs()));
        let mut case_abs = 0f64;
        for (a, b) in got.iter().zip(&want.data) {
            let d = (f64::from(*a) - f64::from(*b)).abs();
            case_abs = case_abs.max(d);
            exact += usize::from(a.to_bits() == b.to_bits());
        }
        total += got.len();
        worst_abs = worst_abs.max(case_abs);
        worst_rel = worst_rel.max(case_abs / scale);
        if (ih, iw) == (oh, ow) {
            assert_eq!(got, x.data, "identity must be a copy");
        }
    }
    eprintln!(
        "bicubic: max |diff| {worst_abs:.3e}, max |diff|/max|y| {worst_rel:.3e}, \
         {exact}/{total} values bit-identical"
    );
    assert!(worst_rel <= 1e-6, "max relative error {worst_rel:e}");
}

#[test]
fn size_rule_matches_the_processor() {
    let text = std::fs::read_to_string(common::fixtures("transform").join("sizes.json")).unwrap();
    let cases: Vec<Value> = serde_json::from_str(&text).unwrap();
    assert!(cases.len() > 200);
    let mut zero = 0;
    for c in &cases {
        let cfg = ProcessorConfig {
            size: ImageSize { height: u(&c["size"][0]), width: u(&c["size"][1]) },
            keep_aspect_ratio: c["keep_aspect_ratio"].as_bool().unwrap(),
            ensure_multiple_of: u(&c["multiple"]),
            ..ProcessorConfig::default()
        };
        let (h, w) = (u(&c["in"][0]), u(&c["in"][1]));
        let want = (u(&c["out"][0]), u(&c["out"][1]));
        match target_size(h, w, &cfg) {
            Ok(got) => assert_eq!(got, want, "{c}"),
            Err(e) => {
                assert!(want.0 == 0 || want.1 == 0, "{c}: unexpected error {e}");
                zero += 1;
            }
        }
    }
    assert!(zero >= 2, "the 0-side cases must be errors");
    assert_eq!(common::manifest("transform")["sizes"]["zero_side_raises"], Value::Bool(true));
}

#[test]
fn depth_image_matches_the_pipeline_formula() {
    let m = common::manifest("transform");
    for c in entries(&m, "depth") {
        let x = read_npy(&common::fixtures("transform").join(s(&c["input"]))).unwrap();
        let want = read_npy(&common::fixtures("transform").join(s(&c["output"]))).unwrap();
        let want: Vec<u8> = want.data.iter().map(|&v| v as u8).collect();
        assert_eq!(depth_to_u8(&x.data), want, "{}", s(&c["input"]));
    }
}

// ---- bad inputs ----------------------------------------------------------------------------

fn image_err(bytes: &[u8], name: &str) -> String {
    match load_rgb_from_memory(bytes, Path::new(name), &ImageLimits::default()) {
        Err(e @ Error::Image { .. }) => e.to_string(),
        Err(e) => panic!("{name}: wrong error kind {e:?}"),
        Ok(img) => panic!("{name}: decoded a bad input as {}x{}", img.width(), img.height()),
    }
}

#[test]
fn truncated_random_and_empty_inputs_are_errors() {
    let png = std::fs::read(common::fixtures("transform").join("images/rgb.png")).unwrap();
    let jpg = std::fs::read(common::fixtures("transform").join("images/photo.jpg")).unwrap();
    for cut in [8, 40, png.len() / 2, png.len() - 20] {
        let msg = image_err(&png[..cut], "cut.png");
        assert!(msg.starts_with("cut.png: "), "{msg}");
    }
    for cut in [2, 100, jpg.len() / 2] {
        let msg = image_err(&jpg[..cut], "cut.jpg");
        assert!(msg.starts_with("cut.jpg: "), "{msg}");
    }
    let prog = std::fs::read(common::fixtures("transform").join("images/progressive.jpg")).unwrap();
    let msg = image_err(&prog[..prog.len() * 2 / 3], "cut-progressive.jpg");
    assert!(msg.contains("truncated"), "{msg}");
    let noise: Vec<u8> =
        (0..4096u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8).collect();
    assert!(image_err(&noise, "noise.bin").contains("not an image"));
    image_err(&noise, "noise.png");
    image_err(&noise, "noise.jpg");
    assert!(image_err(&[], "empty.png").contains("empty"));
    image_err(b"hello, I am a text file\n", "notes.txt");
}

fn png_chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let start = out.len();
    out.extend_from_slice(kind);
    out.extend_from_slice(data);
    // CRC-32 (IEEE) over type and data.
    let mut crc = !0u32;
    for &b in &out[start..] {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    out.extend_from_slice(&(!crc).to_be_bytes());
}

#[test]
fn decompression_bomb_is_rejected_before_allocating() {
    // A PNG whose IHDR claims 100000 x 100000 RGB (30 GB), followed by a few bytes of IDAT.
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&100_000u32.to_be_bytes());
    ihdr.extend_from_slice(&100_000u32.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    let mut bytes = b"\x89PNG\r\n\x1a\n".to_vec();
    png_chunk(&mut bytes, b"IHDR", &ihdr);
    png_chunk(&mut bytes, b"IDAT", &[0x78, 0x9c, 0x63, 0x60, 0x00, 0x00]);
    let msg = image_err(&bytes, "bomb.png");
    assert!(msg.contains("100000x100000") && msg.contains("limit"), "{msg}");
    // A stricter limit rejects a normal image too.
    let png = std::fs::read(common::fixtures("transform").join("images/rgb.png")).unwrap();
    let tight = ImageLimits { max_pixels: 1000, ..ImageLimits::default() };
    let err = load_rgb_from_memory(&png, Path::new("rgb.png"), &tight).unwrap_err();
    assert!(err.to_string().contains("limit"), "{err}");
    let tight = ImageLimits { max_alloc_bytes: 10_000, ..ImageLimits::default() };
    assert!(load_rgb_from_memory(&png, Path::new("rgb.png"), &tight).is_err());
}

#[test]
fn missing_files_and_directories_are_errors() {
    let limits = ImageLimits::default();
    let missing = common::fixtures("transform").join("images/does-not-exist.png");
    match load_rgb(&missing, &limits) {
        Err(e @ Error::Io { .. }) => assert!(e.to_string().contains("does-not-exist.png")),
        other => panic!("{other:?}"),
    }
    assert!(matches!(load_rgb(&common::fixtures("transform"), &limits), Err(Error::Image { .. })));
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty.jpg");
    std::fs::write(&empty, b"").unwrap();
    let err = load_rgb(&empty, &limits).unwrap_err();
    assert!(err.to_string().contains("empty.jpg"), "{err}");
}

#[test]
fn content_decides_the_format() {
    // A PNG named .jpg loads; the extension only helps when the content is unknown.
    let img = load_rgb(
        &common::fixtures("transform").join("images/png_named.jpg"),
        &ImageLimits::default(),
    )
    .unwrap();
    assert_eq!(img.dimensions(), (50, 40));
    assert!(is_image_path(Path::new("x/y.JPEG")));
    assert!(!is_image_path(Path::new("x/y.npy")));
}

#[test]
fn config_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("preprocessor_config.json");
    std::fs::write(&path, r#"{"resample": 0}"#).unwrap();
    match ProcessorConfig::from_file(&path) {
        Err(e @ Error::Config { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains("preprocessor_config.json") && msg.contains("resample"), "{msg}");
        }
        other => panic!("{other:?}"),
    }
    std::fs::write(&path, "{\"image_mean\": [1, 2]}").unwrap();
    assert!(ProcessorConfig::from_file(&path).unwrap_err().to_string().contains("image_mean"));
    assert!(matches!(
        ProcessorConfig::from_file(&dir.path().join("nope.json")),
        Err(Error::Io { .. })
    ));
    // The committed Depth Anything V2 config is the default.
    let dav2 = ProcessorConfig::from_file(&common::fixtures("transform").join("configs/dav2.json"))
        .unwrap();
    assert_eq!(dav2, ProcessorConfig::default());
}

#[test]
fn preprocess_rejects_degenerate_images() {
    let cfg = ProcessorConfig::default();
    assert!(preprocess(&RgbImage::new(0, 0), &cfg).is_err());
    // W x H = 10000 x 1: the height rounds to 0.
    let err = preprocess(&RgbImage::new(10_000, 1), &cfg).unwrap_err();
    assert!(matches!(err, Error::BadInput(_)), "{err}");
}

/// Timing of the two hot paths (run with `--ignored --nocapture`).
#[test]
#[ignore]
fn timing() {
    let img = RgbImage::from_fn(1024, 768, |x, y| {
        image::Rgb([(x % 251) as u8, (y % 241) as u8, ((x ^ y) & 255) as u8])
    });
    let t = std::time::Instant::now();
    let n = 20;
    for _ in 0..n {
        std::hint::black_box(resize_antialias_u8(&img, 518, 686, Filter::Bicubic));
    }
    eprintln!("resize 1024x768 -> 686x518: {:.2} ms", t.elapsed().as_secs_f64() * 1e3 / n as f64);
    let cfg = ProcessorConfig::default();
    let t = std::time::Instant::now();
    for _ in 0..n {
        std::hint::black_box(preprocess(&img, &cfg).unwrap());
    }
    eprintln!("preprocess 1024x768: {:.2} ms", t.elapsed().as_secs_f64() * 1e3 / n as f64);
    let d: Vec<f32> = (0..518 * 686).map(|i| (i as f32 * 1e-3).sin()).collect();
    let t = std::time::Instant::now();
    for _ in 0..n {
        std::hint::black_box(resize_bicubic(&d, 1, 518, 686, 768, 1024).unwrap());
    }
    eprintln!("bicubic 518x686 -> 768x1024: {:.2} ms", t.elapsed().as_secs_f64() * 1e3 / n as f64);
    let p: Vec<f32> = (0..384 * 37 * 37).map(|i| (i as f32 * 1e-3).sin()).collect();
    let t = std::time::Instant::now();
    for _ in 0..n {
        std::hint::black_box(resize_bicubic(&p, 384, 37, 37, 37, 49).unwrap());
    }
    eprintln!(
        "bicubic pos-embed 384x37x37 -> 37x49: {:.2} ms",
        t.elapsed().as_secs_f64() * 1e3 / n as f64
    );
}
