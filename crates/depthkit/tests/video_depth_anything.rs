//! Video Depth Anything against the official implementation on random weights: the network's
//! forward (the tiny model from its official-layout `.pth`, and the Small geometry from hashed
//! weights), the windowed inference and the streaming mode. Fixtures:
//! `scripts/reference/export_video_depth_anything.py` (official code at 4f5ae23).

mod common;

use std::collections::HashMap;
use std::path::PathBuf;

use candle::{DType, Device, Tensor};
use common::{f32_le_bytes, input_pattern, mix32, sha256_hex, usizes, Sampled};
use depthkit::models::video_depth_anything::sinusoid_table;
use depthkit::models::{VideoDepthAnything, VideoDepthAnythingConfig};
use depthkit::pipeline::LoadOptions;
use depthkit::video::vda::{network_size, VideoDepth};
use image::RgbImage;
use serde_json::Value;

/// Relative error allowed against the official float32 outputs (see `docs/video.md`).
const TOL: f32 = 2e-5;

fn dir() -> PathBuf {
    common::fixtures("video_depth_anything")
}

fn manifest() -> Value {
    common::manifest("video_depth_anything")
}

/// The tiny model, loaded as a user would: a folder with `config.json` and the official `.pth`.
fn tiny() -> VideoDepth {
    let spec = dir().join("models/tiny");
    VideoDepth::open(spec.to_str().unwrap(), &LoadOptions::default())
        .unwrap()
        .expect("a Video Depth Anything folder")
}

/// The script's `video_pattern`: uint8 frames, element i = mix32(i ^ mix32(seed)) & 0xFF.
fn video_pattern(entry: &Value) -> Vec<RgbImage> {
    let n = entry["n"].as_u64().unwrap() as usize;
    let (h, w) =
        (entry["height"].as_u64().unwrap() as u32, entry["width"].as_u64().unwrap() as u32);
    let key = mix32(entry["seed"].as_u64().unwrap() as u32);
    let bytes: Vec<u8> = (0..n * (h * w * 3) as usize)
        .map(|i| (mix32(u32::try_from(i).unwrap() ^ key) & 0xFF) as u8)
        .collect();
    assert_eq!(sha256_hex(&bytes), entry["sha256"].as_str().unwrap(), "video pattern");
    bytes
        .chunks((h * w * 3) as usize)
        .map(|c| RgbImage::from_raw(w, h, c.to_vec()).unwrap())
        .collect()
}

fn clip_input(case: &Value) -> Tensor {
    let shape = usizes(&case["input"]["shape"]);
    let seed = u32::try_from(case["input"]["seed"].as_u64().unwrap()).unwrap();
    let values = input_pattern(shape.iter().product(), seed);
    assert_eq!(sha256_hex(&f32_le_bytes(&values)), case["input"]["pixel_values_sha256"]);
    Tensor::from_vec(values, shape, &Device::Cpu).unwrap()
}

fn check_forward(model: &VideoDepthAnything, geometry: &str) {
    let m = manifest();
    for (name, case) in m["models"][geometry]["forward"].as_object().unwrap() {
        let depth = model.forward(&clip_input(case)).unwrap();
        let got = depth.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let want = Sampled::read(&dir().join(geometry).join(name), &case["depth"]);
        assert_eq!(depth.dims(), want.shape.as_slice(), "{geometry} {name}");
        let err = want.rel_err(&got);
        println!("{geometry} {name}: relative error {err:.3e}");
        assert!(err < TOL, "{geometry} {name}: relative error {err:.3e}");
    }
}

#[test]
fn tiny_forward_matches_the_official_model() {
    let vd = tiny();
    let m = manifest();
    let cfg: VideoDepthAnythingConfig =
        serde_json::from_value(m["models"]["tiny"]["config"].clone()).unwrap();
    assert_eq!(vd.model().config(), &cfg);
    check_forward(vd.model(), "tiny");
}

#[test]
fn small_geometry_forward_matches_the_official_model() {
    // The official Small geometry from its hashed weights under the official names.
    let m = manifest();
    let spec = serde_json::json!({
        "init": m["init"],
        "init_spec": m["models"]["vits"]["init_spec"],
    });
    let mut tensors: HashMap<String, Tensor> = common::hashed_init(&spec, DType::F32);
    for (name, shape) in m["models"]["vits"]["buffers"].as_object().unwrap() {
        let s = usizes(shape);
        tensors.insert(name.clone(), sinusoid_table(s[1], s[2]).unwrap());
    }
    let tensors = depthkit::weights::canonical_video_depth_anything_names(tensors).unwrap();
    let cfg =
        VideoDepthAnythingConfig::from_checkpoint_name("video_depth_anything_vits.pth").unwrap();
    let want: VideoDepthAnythingConfig =
        serde_json::from_value(m["models"]["vits"]["config"].clone()).unwrap();
    assert_eq!(cfg, want);
    let model = depthkit::weights::build_audited(
        std::path::Path::new("hashed vits"),
        tensors,
        DType::F32,
        &Device::Cpu,
        |vb| VideoDepthAnything::new(&cfg, vb),
    )
    .unwrap();
    check_forward(&model, "vits");
}

#[test]
fn the_checkpoint_tables_are_the_sinusoid() {
    // The .pth carries `pos_encoder.pe`; the hashed model computes it.
    let path = dir().join("models/tiny/video_depth_anything_tiny.pth");
    let tensors = depthkit::weights::read_tensors(&path).unwrap();
    let mut n = 0;
    for (name, t) in &tensors {
        if name.ends_with("pos_encoder.pe") {
            let (_, len, c) = t.dims3().unwrap();
            let ours = sinusoid_table(len, c).unwrap();
            let err = common::tensor_rel_err(&ours, t);
            assert!(err < 1e-6, "{name}: {err}");
            n += 1;
        }
    }
    assert_eq!(n, 8);
}

#[test]
fn windowed_inference_matches_infer_video_depth() {
    let m = manifest();
    let vd = tiny();
    for (name, case) in m["windowed"].as_object().unwrap() {
        let frames = video_pattern(&case["frames"]);
        let metric = case["metric"].as_bool().unwrap();
        let vd = if metric {
            let mut cfg = vd.model().config().clone();
            cfg.metric = true;
            let files = depthkit::hub::resolve_dir("tiny", &dir().join("models/tiny")).unwrap();
            let tensors = depthkit::weights::read_tensors(&files.weights).unwrap();
            let tensors = depthkit::weights::canonical_video_depth_anything_names(tensors).unwrap();
            let model = depthkit::weights::build_audited(
                &files.weights,
                tensors,
                DType::F32,
                &Device::Cpu,
                |vb| VideoDepthAnything::new(&cfg, vb),
            )
            .unwrap();
            VideoDepth::new(model, Device::Cpu, "tiny metric")
        } else {
            vd.clone()
        };
        let input_size = case["input_size"].as_u64().unwrap() as usize;
        let vd = vd.with_input_size(input_size);
        // The network input of the first frame (the official transform).
        let (h, w) = (frames[0].height() as usize, frames[0].width() as usize);
        let (nh, nw) = network_size(h, w, input_size).unwrap();
        assert_eq!(vec![3, nh, nw], usizes(&case["network_input_shape"]), "{name}");
        let x0 = depthkit::transform::official::resize_normalize(&frames[0], nh, nw);
        let err = Sampled::read(&dir().join("tiny").join(name), &case["first_input"]).rel_err(&x0);
        println!("{name}: first input relative error {err:.3e}");
        assert!(err < 2e-5, "{name}: first input {err:.3e}");

        let mut windows = vd.windows();
        let mut out = Vec::new();
        for (t, f) in frames.iter().enumerate() {
            let ready = windows.push(f).unwrap();
            // A clip of real frames runs as soon as its last frame arrives, and hands out all
            // but the 8 frames the next clip blends.
            let want = if t + 1 == 32 { 24 } else { 0 };
            assert_eq!(ready.len(), want, "{name}: frame {t}");
            out.extend(ready);
        }
        let (rest, fits) = windows.finish().unwrap();
        out.extend(rest);
        assert_eq!(out.len(), frames.len(), "{name}");
        let n_windows = case["windows"].as_u64().unwrap() as usize;
        assert_eq!(fits.len(), n_windows, "{name}");
        let want_fits = case["fits"].as_array().unwrap();
        if metric {
            assert!(want_fits.is_empty());
            assert!(fits.iter().all(|f| (f.scale, f.shift) == (1.0, 0.0)));
        } else {
            assert_eq!(want_fits.len(), n_windows - 1, "{name}");
            for (ours, theirs) in fits[1..].iter().zip(want_fits) {
                let (s, t) = (theirs[0].as_f64().unwrap(), theirs[1].as_f64().unwrap());
                println!("{name}: fit ({}, {}) against ({s}, {t})", ours.scale, ours.shift);
                assert!((f64::from(ours.scale) - s).abs() < 1e-5 * s.abs().max(1.0), "{name}");
                assert!((f64::from(ours.shift) - t).abs() < 1e-5 * t.abs().max(1.0), "{name}");
            }
        }
        let got: Vec<f32> = out.iter().flat_map(|d| d.data.iter().copied()).collect();
        let want = Sampled::read(&dir().join("tiny").join(name), &case["depth"]);
        let err = want.rel_err(&got);
        println!("{name}: relative error {err:.3e}");
        assert!(err < TOL, "{name}: relative error {err:.3e}");
    }
}

#[test]
fn streaming_matches_infer_video_depth_one() {
    let m = manifest();
    for (name, case) in m["streaming"].as_object().unwrap() {
        let frames = video_pattern(&case["frames"]);
        let vd = tiny().with_input_size(case["input_size"].as_u64().unwrap() as usize);
        let mut stream = vd.streaming();
        let got: Vec<f32> = frames.iter().flat_map(|f| stream.push(f).unwrap().data).collect();
        let want = Sampled::read(&dir().join("tiny").join(name), &case["depth"]);
        let err = want.rel_err(&got);
        println!("{name}: relative error {err:.3e}");
        assert!(err < TOL, "{name}: relative error {err:.3e}");
    }
}

#[test]
fn an_image_is_a_clip_of_one_frame() {
    let vd = tiny().with_input_size(70);
    let frames = video_pattern(&manifest()["streaming"]["streaming_14"]["frames"]);
    let single = vd.predict(&frames[0]).unwrap();
    // The streaming mode's first frame is the same computation.
    let first = vd.streaming().push(&frames[0]).unwrap();
    assert_eq!((single.width, single.height), (100, 72));
    assert_eq!(single.data, first.data);
}

#[test]
fn frames_of_another_size_are_refused() {
    let vd = tiny().with_input_size(70);
    let mut windows = vd.windows();
    windows.push(&RgbImage::new(100, 72)).unwrap();
    let err = windows.push(&RgbImage::new(98, 72)).unwrap_err().to_string();
    assert!(err.contains("98x72") && err.contains("100x72"), "{err}");
}
