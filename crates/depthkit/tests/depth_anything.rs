//! Parity of the Depth Anything V2 port with transformers' `depth-estimation` pipeline.
//!
//! Fixtures: `tests/fixtures/depth_anything/`, made by `scripts/reference/export_depth_anything.py`
//! (transformers 5.27.1, torch 2.15.0, torchvision 0.29.2, Pillow 13.0.0; seeds and versions in
//! its `manifest.json`): random-weight tiny models in the `-hf` layout, their outputs on images
//! through the real pipeline, and model-only outputs on computed `pixel_values`.
//!
//! The fixture stores model outputs as a sample (full border and middle rows and columns, and a
//! strided grid) with the whole output's statistics (`common::Sampled`), and exact results
//! (decoded and resized images, `pixel_values`) as sha256 hashes.

mod common;

use std::path::{Path, PathBuf};

use candle::{DType, Device};
use common::{depth_anything as root, f32_le_bytes, forward_input, sha256_hex, usizes, Sampled};
use depthkit::image_io::{load_rgb, ImageLimits};
use depthkit::models::DepthKind;
use depthkit::pipeline::{DepthAnything, LoadOptions};
use depthkit::transform::{resize_antialias_u8, Filter};
use image::RgbImage;
use serde_json::Value;

fn load(model: &str) -> DepthAnything {
    let dir = common::tiny_model(model);
    DepthAnything::from_pretrained(dir.to_str().unwrap(), &LoadOptions::default())
        .unwrap_or_else(|e| panic!("loading {model}: {e}"))
}

/// The output of `model` (loaded from fixture model `model_name`, or from another layout of
/// its weights) on the computed input of `case`, and the recorded one.
fn forward_case(
    model: &DepthAnything,
    model_name: &str,
    m: &Value,
    case: &str,
) -> (Vec<f32>, Sampled) {
    let x = forward_input(m, case);
    let y = model.model().forward(&x).unwrap();
    let got = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let want = Sampled::read(
        &root().join("expected").join(model_name).join(case),
        &m["cases"][model_name][case]["raw_depth"],
    );
    assert_eq!(y.dims(), want.shape.as_slice(), "{case}: output shape");
    (got, want)
}

#[test]
fn model_forward_matches_transformers() {
    let m = common::manifest("depth_anything");
    let relative = load("tiny-relative");
    for case in ["forward_b2_364x518", "forward_518x518", "forward_532x518"] {
        let (got, want) = forward_case(&relative, "tiny-relative", &m, case);
        let e = want.rel_err(&got);
        println!("tiny-relative {case}: max rel err {e:.2e}");
        assert!(e <= 1e-5, "tiny-relative {case}: relative error {e:e}");
    }
    let metric = load("tiny-metric");
    assert_eq!(metric.kind(), DepthKind::Metric);
    let (got, want) = forward_case(&metric, "tiny-metric", &m, "forward_b2_364x518");
    let e = want.rel_err(&got);
    println!("tiny-metric forward_b2_364x518: max rel err {e:.2e}");
    assert!(e <= 1e-5, "tiny-metric: relative error {e:e}");
    // The model whose weights the other checkpoint layouts hold.
    let micro = load("micro-relative");
    let (got, want) = forward_case(&micro, "micro-relative", &m, "forward_532x518");
    let e = want.rel_err(&got);
    println!("micro-relative forward_532x518: max rel err {e:.2e}");
    assert!(e <= 1e-5, "micro-relative: relative error {e:e}");
}

#[test]
fn every_checkpoint_layout_gives_the_same_model() {
    let m = common::manifest("depth_anything");
    // `micro-relative` (-hf layout, legacy attention names) matches transformers
    // (`model_forward_matches_transformers`); the script wrote the same weights in the others.
    let reference = load("micro-relative");
    let (want, _) = forward_case(&reference, "micro-relative", &m, "forward_532x518");
    let dir = common::tiny_model("micro-relative");
    let variants = [
        root().join("models/micro-relative-newnames"),
        root().join("original/micro-relative.safetensors"),
        root().join("original/micro-relative.pth"),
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
        let (got, _) = forward_case(&model, "micro-relative", &m, "forward_532x518");
        assert_eq!(got, want, "{} differs from the -hf layout", v.display());
    }
}

#[test]
fn key_audit_names_the_tensor() {
    let dir = common::tiny_model("tiny-relative");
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
    let m = common::manifest("depth_anything");
    for model_name in ["tiny-relative", "tiny-metric"] {
        let model = load(model_name);
        for (stem, path) in image_cases() {
            let Some(case) = m["cases"][model_name].get(&stem) else {
                continue;
            };
            let expected = root().join("expected").join(model_name).join(&stem);
            // From the file, JPEGs included: the decode is Pillow's to the bit
            // (`decoding_and_resizing_are_bit_identical`).
            let image = load_rgb(&path, &ImageLimits::default()).unwrap();
            let want = Sampled::read(&expected, &case["predicted_depth"]);
            assert_eq!(want.shape, vec![image.height() as usize, image.width() as usize], "{stem}");

            // Our pixel_values are the processor's, bit for bit.
            let x = model.pixel_values(&image).unwrap();
            let pre = &m["cases"]["preprocess"][&stem];
            assert_eq!(x.dims(), usizes(&pre["pixel_values_shape"]).as_slice(), "{stem}");
            let pv = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(
                sha256_hex(&f32_le_bytes(&pv)),
                pre["pixel_values_sha256"].as_str().unwrap(),
                "{stem}: pixel_values differ from the processor's"
            );

            // The raw model output on our pixel_values.
            let y = model.model().forward(&x).unwrap();
            let raw_want = Sampled::read(&expected, &case["raw_depth"]);
            assert_eq!(y.dims(), raw_want.shape.as_slice(), "{model_name}/{stem}: raw shape");
            let raw = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let e_raw = raw_want.rel_err(&raw);

            let depth = model.predict(&image).unwrap();
            let e = want.rel_err(&depth.data);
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
    let manifest = common::manifest("depth_anything");
    let mut jpegs = 0;
    for (stem, path) in image_cases() {
        let case = &manifest["cases"]["preprocess"][&stem];
        let Some(shape) = case["pixel_values_shape"].as_array() else {
            continue;
        };
        let ours = load_rgb(&path, &ImageLimits::default()).unwrap();
        if let Some(hash) = case["oriented_rgb_sha256"].as_str() {
            let what = format!("{stem}: decoded image vs Pillow's");
            assert_same_image(
                &ours,
                &case["oriented_rgb_shape"],
                hash,
                &case["oriented_rgb_probes"],
                &what,
            );
            jpegs += 1;
        }
        let (h, w) = (shape[2].as_u64().unwrap() as usize, shape[3].as_u64().unwrap() as usize);
        let resized = resize_antialias_u8(&ours, h, w, Filter::Bicubic);
        let what = format!("{stem}: resized image vs the processor's");
        let hash = case["resized_rgb_sha256"].as_str().unwrap();
        assert_same_image(
            &resized,
            &case["resized_rgb_shape"],
            hash,
            &case["resized_rgb_probes"],
            &what,
        );
    }
    assert!(jpegs >= 2, "{jpegs} JPEG cases");
}

/// `img` has the H x W x 3 `shape` and the sha256 `hash` of its bytes; on a mismatch, the
/// message names the recorded pixels (`probes`: `[y, x, r, g, b]` and `row0`) that differ.
fn assert_same_image(img: &RgbImage, shape: &Value, hash: &str, probes: &Value, what: &str) {
    let dims = [img.height() as usize, img.width() as usize, 3];
    assert_eq!(dims.as_slice(), usizes(shape).as_slice(), "{what}: size");
    let mut differ = Vec::new();
    for (key, p) in probes.as_object().unwrap() {
        let at: Vec<[usize; 5]> = if key == "row0" {
            let row = p.as_array().unwrap().iter().map(usizes);
            row.enumerate().map(|(x, c)| [0, x, c[0], c[1], c[2]]).collect()
        } else {
            let want = usizes(p);
            vec![[want[0], want[1], want[2], want[3], want[4]]]
        };
        for [y, x, r, g, b] in at {
            let got = img.get_pixel(x as u32, y as u32).0.map(usize::from);
            if got != [r, g, b] {
                differ.push(format!("({y},{x}): {got:?} vs {:?}", [r, g, b]));
            }
        }
    }
    assert_eq!(
        sha256_hex(img.as_raw()),
        hash,
        "{what}: bytes differ; recorded pixels that differ: {differ:?}"
    );
}
