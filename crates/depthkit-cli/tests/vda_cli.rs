//! `depthkit predict` with Video Depth Anything (the real binary): the random-weight tiny
//! model of `scripts/reference/export_video_depth_anything.py`, served under the official
//! Small repository's id by a local stand-in for the hub, on a folder of frames.

#[macro_use]
mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::{depthkit_in, stderr};
use depthkit::pipeline::LoadOptions;
use depthkit::video::VideoDepth;
use image::RgbImage;
use serde_json::Value;

const SMALL: &str = "depth-anything/Video-Depth-Anything-Small";

fn tiny_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../depthkit/tests/fixtures/video_depth_anything/models/tiny")
}

/// The tiny model as the official Small repository would hold it: the checkpoint under the
/// official name, and a config.json giving its (tiny) geometry.
fn small_repo(dir: &Path) -> PathBuf {
    let repo = dir.join("repo");
    std::fs::create_dir_all(&repo).unwrap();
    std::fs::copy(
        tiny_dir().join("video_depth_anything_tiny.pth"),
        repo.join("video_depth_anything_vits.pth"),
    )
    .unwrap();
    std::fs::copy(tiny_dir().join("config.json"), repo.join("config.json")).unwrap();
    repo
}

/// `n` frames of 42 × 28 pixels (a moving gradient) in `<dir>/frames`.
fn frames(dir: &Path, n: usize) -> (PathBuf, Vec<RgbImage>) {
    let out = dir.join("frames");
    std::fs::create_dir_all(&out).unwrap();
    let images: Vec<RgbImage> = (0..n)
        .map(|t| {
            RgbImage::from_fn(42, 28, |x, y| {
                let v = (x * 6 + y * 3 + t as u32 * 5) as u8;
                image::Rgb([v, v.wrapping_mul(3), 255 - v])
            })
        })
        .collect();
    for (t, im) in images.iter().enumerate() {
        im.save(out.join(format!("f{t}.png"))).unwrap();
    }
    (out, images)
}

/// `depthkit ARGS` in `cwd` against the hub stand-in at `endpoint`, with its cache in `cwd`.
fn online(cwd: &Path, endpoint: &str, args: &[&std::ffi::OsStr]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_depthkit"))
        .current_dir(cwd)
        .args(args)
        .env("HF_HOME", cwd.join("hf"))
        .env("HF_ENDPOINT", endpoint)
        .env_remove("HF_HUB_OFFLINE")
        .output()
        .expect("run depthkit")
}

fn npy(path: &Path) -> Vec<f32> {
    depthkit::npy::read_npy(path).unwrap().data
}

#[test]
fn a_video_through_the_official_small_id_uses_the_temporal_model() {
    let tmp = tempfile::tempdir().unwrap();
    let endpoint = common::hub::serve(vec![(SMALL.to_string(), small_repo(tmp.path()))]);
    let (input, images) = frames(tmp.path(), 5);
    let input = &input;
    let out = tmp.path().join("out");
    let o = online(
        tmp.path(),
        &endpoint,
        args!["predict", "--video", "--model", SMALL, "--input-size", "28", "--out", out, input],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("video.json")).unwrap()).unwrap();
    assert_eq!(summary["temporal_model"]["inference"], "windows", "{summary}");
    assert_eq!(summary["temporal_model"]["window_fits"].as_array().unwrap().len(), 1);
    assert!(summary["stabilizer"].is_null());
    assert_eq!(summary["passes"], 2);
    // The same depth as the library's windows on the same frames (downloaded checkpoint).
    let vd = VideoDepth::open(tiny_dir().to_str().unwrap(), &LoadOptions::default())
        .unwrap()
        .unwrap()
        .with_input_size(28);
    let mut windows = vd.windows();
    let mut want = Vec::new();
    for im in &images {
        want.extend(windows.push(im).unwrap());
    }
    want.extend(windows.finish().unwrap().0);
    for (t, d) in want.iter().enumerate() {
        assert_eq!(npy(&out.join(format!("f{t}.npy"))), d.data, "frame {t}");
        assert!(out.join(format!("f{t}_color.png")).is_file());
    }
    let cached = tmp.path().join("hf/hub/models--depth-anything--Video-Depth-Anything-Small");
    assert!(cached.is_dir(), "downloaded into the standard cache");

    // Streaming: one pass, the model's streaming mode.
    let out = tmp.path().join("stream");
    let o = online(
        tmp.path(),
        &endpoint,
        args![
            "predict",
            "--video",
            "--streaming",
            "--model",
            SMALL,
            "--input-size",
            "28",
            "--out",
            out,
            tmp.path().join("frames")
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("video.json")).unwrap()).unwrap();
    assert_eq!(summary["temporal_model"]["inference"], "streaming");
    assert_eq!(summary["passes"], 1);
    let mut stream = vd.streaming();
    for (t, im) in images.iter().enumerate() {
        assert_eq!(npy(&out.join(format!("f{t}.npy"))), stream.push(im).unwrap().data);
    }

    // A size the stand-in does not serve: the error names the checkpoint and the server.
    let base = "depth-anything/Video-Depth-Anything-Base";
    let o = online(tmp.path(), &endpoint, args!["predict", "--video", "--model", base, input]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("video_depth_anything_vitb.pth"), "{}", stderr(&o));
    assert!(stderr(&o).contains(&endpoint), "{}", stderr(&o));
    // Offline with an empty cache: the checkpoint, the cache and what to do instead.
    let o = Command::new(env!("CARGO_BIN_EXE_depthkit"))
        .current_dir(tmp.path())
        .args(args!["predict", "--video", "--model", SMALL, tmp.path().join("frames")])
        .env("HF_HOME", tmp.path().join("empty"))
        .env("HF_HUB_OFFLINE", "1")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(
        err.contains("video_depth_anything_vits.pth") && err.contains("HF_HUB_OFFLINE"),
        "{err}"
    );
}

#[test]
fn an_image_is_one_frame_and_input_size_needs_the_video_model() {
    let tmp = tempfile::tempdir().unwrap();
    let (input, images) = frames(tmp.path(), 1);
    let image = input.join("f0.png");
    let out = tmp.path().join("img");
    let o = depthkit_in(
        tmp.path(),
        args!["predict", "--model", tiny_dir(), "--input-size", "28", "--out", out, image],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let vd = VideoDepth::open(tiny_dir().to_str().unwrap(), &LoadOptions::default())
        .unwrap()
        .unwrap()
        .with_input_size(28);
    assert_eq!(npy(&out.join("f0.npy")), vd.predict(&images[0]).unwrap().data);

    let o = depthkit_in(
        tmp.path(),
        args![
            "predict",
            "--model",
            common::tiny_model(),
            "--input-size",
            "28",
            "--out",
            tmp.path().join("x"),
            image
        ],
    );
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("Video Depth Anything models only"), "{}", stderr(&o));
}
