//! Parity of the Depth Anything V2 port with transformers' `depth-estimation` pipeline.
//!
//! Fixtures: `tests/fixtures/depth_anything/`, made by `scripts/reference/export_depth_anything.py`
//! (transformers 5.27.1, torch 2.15.0, torchvision 0.29.2, Pillow 13.0.0; seeds and versions in
//! its `manifest.json`): random-weight tiny models in the `-hf` layout, their outputs on images
//! through the real pipeline, and model-only outputs on fixed `pixel_values`.

use std::path::{Path, PathBuf};

use candle::{DType, Device, Tensor};
use depthkit::image_io::{load_rgb, ImageLimits};
use depthkit::models::DepthKind;
use depthkit::npy::read_npy;
use depthkit::pipeline::{DepthAnything, LoadOptions};
use depthkit::transform::{resize_antialias_u8, Filter};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/depth_anything")
}

fn load(model: &str) -> DepthAnything {
    let dir = root().join("models").join(model);
    DepthAnything::from_pretrained(dir.to_str().unwrap(), &LoadOptions::default())
        .unwrap_or_else(|e| panic!("loading {model}: {e}"))
}

/// max |a − b| / max |b|.
fn rel_err(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    let num = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    let den = b.iter().map(|y| y.abs()).fold(0f32, f32::max);
    num / den
}

fn forward_case(model: &DepthAnything, case: &str) -> (Vec<f32>, Vec<f32>, Vec<usize>) {
    let input =
        read_npy(&root().join("expected/forward_inputs").join(case).join("pixel_values.npy"))
            .unwrap();
    let x = Tensor::from_vec(input.data, input.shape.clone(), &Device::Cpu).unwrap();
    let y = model.model().forward(&x).unwrap();
    let got = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let model_name =
        if model.kind() == DepthKind::Metric { "tiny-metric" } else { "tiny-relative" };
    let want = read_npy(&root().join("expected").join(model_name).join(case).join("raw_depth.npy"))
        .unwrap();
    assert_eq!(y.dims(), want.shape.as_slice(), "{case}: output shape");
    (got, want.data, want.shape)
}

#[test]
fn model_forward_matches_transformers() {
    let relative = load("tiny-relative");
    for case in ["forward_b2_364x518", "forward_518x518", "forward_532x518"] {
        let (got, want, _) = forward_case(&relative, case);
        let e = rel_err(&got, &want);
        println!("tiny-relative {case}: max rel err {e:.2e}");
        assert!(e <= 1e-5, "tiny-relative {case}: relative error {e:e}");
    }
    let metric = load("tiny-metric");
    assert_eq!(metric.kind(), DepthKind::Metric);
    let (got, want, _) = forward_case(&metric, "forward_b2_364x518");
    let e = rel_err(&got, &want);
    println!("tiny-metric forward_b2_364x518: max rel err {e:.2e}");
    assert!(e <= 1e-5, "tiny-metric: relative error {e:e}");
}

#[test]
fn every_checkpoint_layout_gives_the_same_model() {
    let reference = load("tiny-relative");
    let (want, _, _) = forward_case(&reference, "forward_532x518");
    let dir = root().join("models/tiny-relative");
    let variants = [
        root().join("models/tiny-relative-newnames"),
        root().join("original/tiny-relative.safetensors"),
        root().join("original/tiny-relative.pth"),
    ];
    for v in variants {
        let model = if v.is_dir() {
            DepthAnything::from_pretrained(v.to_str().unwrap(), &LoadOptions::default())
        } else {
            // An original checkpoint with the fixture's config beside it.
            let files = depthkit::hub::ModelFiles {
                source: v.display().to_string(),
                config: Some(dir.join("config.json")),
                weights: v.clone(),
                preprocessor: Some(dir.join("preprocessor_config.json")),
            };
            DepthAnything::from_files(&files, &LoadOptions::default())
        }
        .unwrap_or_else(|e| panic!("{}: {e}", v.display()));
        let (got, _, _) = forward_case(&model, "forward_532x518");
        assert_eq!(got, want, "{} differs from the -hf layout", v.display());
    }
}

#[test]
fn key_audit_names_the_tensor() {
    let dir = root().join("models/tiny-relative");
    let mut tensors = depthkit::weights::read_tensors(&dir.join("model.safetensors")).unwrap();
    let cfg = depthkit::models::DepthAnythingConfig::from_file(&dir.join("config.json")).unwrap();
    let build = |t| {
        depthkit::weights::build_audited(
            Path::new("m.safetensors"),
            t,
            DType::F32,
            &Device::Cpu,
            |vb| depthkit::models::DepthAnythingV2::new(&cfg, vb),
        )
    };
    let extra = tensors.get("head.conv3.bias").unwrap().clone();
    tensors.insert("head.conv4.bias".into(), extra);
    let err = build(tensors.clone()).unwrap_err().to_string();
    assert!(err.contains("head.conv4.bias") && err.contains("not used"), "{err}");
    tensors.remove("head.conv4.bias");
    tensors.remove("neck.convs.2.weight");
    let err = build(tensors).unwrap_err().to_string();
    assert!(err.contains("missing tensor neck.convs.2.weight"), "{err}");
}

/// The image cases of the fixture, with the models that were run on them.
fn image_cases() -> Vec<(String, PathBuf)> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(root().join("images")).unwrap() {
        let path = entry.unwrap().path();
        let stem = path.file_stem().unwrap().to_string_lossy().into_owned();
        out.push((stem, path));
    }
    out.sort();
    out
}

#[test]
fn pipeline_matches_transformers_on_images() {
    for model_name in ["tiny-relative", "tiny-metric"] {
        let model = load(model_name);
        for (stem, path) in image_cases() {
            let expected = root().join("expected").join(model_name).join(&stem);
            if !expected.is_dir() {
                continue;
            }
            // From the file, JPEGs included: the decode is Pillow's to the bit
            // (`decoding_and_resizing_are_bit_identical`).
            let image = load_rgb(&path, &ImageLimits::default()).unwrap();
            let want = read_npy(&expected.join("predicted_depth.npy")).unwrap();
            assert_eq!(want.shape, vec![image.height() as usize, image.width() as usize], "{stem}");

            // The raw model output on our pixel_values.
            let x = model.pixel_values(&image).unwrap();
            let raw =
                model.model().forward(&x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let raw_want = read_npy(&expected.join("raw_depth.npy")).unwrap();
            let e_raw = rel_err(&raw, &raw_want.data);

            let depth = model.predict(&image).unwrap();
            let e = rel_err(&depth.data, &want.data);
            let gray = depth.to_gray().unwrap();
            let gray_want = image::open(expected.join("depth.png")).unwrap().to_luma8();
            let mut off = 0usize;
            for (a, b) in gray.as_raw().iter().zip(gray_want.as_raw()) {
                let d = (*a as i32 - *b as i32).abs();
                assert!(d <= 1, "{model_name}/{stem}: depth image differs by {d}");
                off += (d > 0) as usize;
            }
            let frac = off as f64 / gray.as_raw().len() as f64;
            println!(
                "{model_name}/{stem}: raw rel err {e_raw:.2e}, predicted_depth rel err {e:.2e}, depth png ±1 on {:.4}%",
                frac * 100.0
            );
            assert!(e_raw <= 1e-5, "{model_name}/{stem}: raw output relative error {e_raw:e}");
            assert!(e <= 1e-5, "{model_name}/{stem}: predicted_depth relative error {e:e}");
            assert!(frac <= 1e-3, "{model_name}/{stem}: {off} depth pixels off by one");
        }
    }
}

#[test]
fn decoding_and_resizing_are_bit_identical() {
    // Every image, JPEG or PNG: our decode is Pillow's where the fixture holds Pillow's decoded
    // pixels (the JPEGs), and our uint8 resize of our decode is the processor's resized image,
    // so `pixel_values` (a per-value normalisation of it) is bit-identical.
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root().join("manifest.json")).unwrap())
            .unwrap();
    let mut jpegs = 0;
    for (stem, path) in image_cases() {
        let case = &manifest["cases"]["preprocess"][&stem];
        let Some(shape) = case["pixel_values_shape"].as_array() else {
            continue;
        };
        let ours = load_rgb(&path, &ImageLimits::default()).unwrap();
        let dir = root().join("expected/preprocess").join(&stem);
        let pillow = dir.join("oriented_rgb.png");
        if pillow.is_file() {
            let theirs = image::open(&pillow).unwrap().to_rgb8();
            assert_eq!(ours.dimensions(), theirs.dimensions(), "{stem}: EXIF orientation");
            let diffs: Vec<u8> =
                ours.as_raw().iter().zip(theirs.as_raw()).map(|(a, b)| a.abs_diff(*b)).collect();
            let n = diffs.iter().filter(|&&d| d > 0).count();
            let max = diffs.iter().copied().max().unwrap_or(0);
            assert_eq!(n, 0, "{stem}: {n} decoded values differ from Pillow's, by up to {max}");
            jpegs += 1;
        }
        let (h, w) = (shape[2].as_u64().unwrap() as usize, shape[3].as_u64().unwrap() as usize);
        let resized = resize_antialias_u8(&ours, h, w, Filter::Bicubic);
        let want = image::open(dir.join(case["resized_rgb"].as_str().unwrap())).unwrap().to_rgb8();
        assert_eq!(resized.dimensions(), want.dimensions(), "{stem}: resized size");
        let n = resized.as_raw().iter().zip(want.as_raw()).filter(|(a, b)| a != b).count();
        assert_eq!(n, 0, "{stem}: {n} resized values differ from the processor's");
    }
    assert!(jpegs >= 2, "{jpegs} JPEG cases");
}
