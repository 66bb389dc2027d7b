//! End-to-end tests of `depthkit predict --video` (the real binary) on frames written by
//! `depthkit synth --sequence` (28 × 21 pixels) with the bundled tiny relative model.

#[macro_use]
mod common;

use common::{depthkit_in, stderr, tiny_model};

use std::path::{Path, PathBuf};

use serde_json::Value;

/// `frames` frames of one indoor sequence of `size` (WxH) under `<dir>/seqs`; returns their
/// folder.
fn sequence(dir: &Path, frames: usize, size: &str) -> PathBuf {
    let data = dir.join("seqs");
    let frames = frames.to_string();
    let o = depthkit_in(
        dir,
        args![
            "synth",
            "--sequence",
            frames,
            "--out",
            data,
            "--domains",
            "indoors",
            "--scenes",
            "1",
            "--scans-per-scene",
            "1",
            "--size",
            size
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    data.join("val/indoors/scene_00000/seq_00000")
}

/// Four frames of one indoor sequence; returns their folder.
fn frames(dir: &Path) -> PathBuf {
    sequence(dir, 4, "28x21")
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
    assert!(stderr(&o).contains("not a video file or a folder of frames"), "{}", stderr(&o));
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
    // The video flags need a video.
    let o = depthkit_in(
        tmp.path(),
        args!["predict", "--streaming", "--model", tiny_model(), "--out", out, one],
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--streaming is for videos"), "{}", stderr(&o));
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

/// Six frames of a synthetic sequence (32 × 24) encoded into `<dir>/clip.mp4` at 29.97 frames
/// per second (timescale 30000, 1001 per frame) with depthkit's own writer; returns its path.
fn clip(dir: &Path) -> PathBuf {
    let seq = sequence(dir, 6, "32x24");
    let path = dir.join("clip.mp4");
    let mut w =
        depthkit::video::VideoWriter::create(&path, 32, 24, 30000, 30000.0 / 1001.0).unwrap();
    for f in depthkit::video::list_frames(&seq).unwrap() {
        w.push(&image::open(f).unwrap().to_rgb8(), 1001).unwrap();
    }
    w.finish().unwrap();
    path
}

/// Every frame of a video file, decoded by depthkit's reader.
fn decode_all(path: &Path) -> (depthkit::video::VideoInfo, Vec<image::RgbImage>) {
    let mut r = depthkit::video::VideoReader::open(path).unwrap();
    let mut frames = Vec::new();
    while let Some(f) = r.next_frame().unwrap() {
        frames.push(f);
    }
    (r.info().clone(), frames)
}

fn mean_abs_diff(a: &image::RgbImage, b: &image::RgbImage) -> f64 {
    assert_eq!(a.dimensions(), b.dimensions());
    let s: f64 = a.as_raw().iter().zip(b.as_raw()).map(|(x, y)| f64::from(x.abs_diff(*y))).sum();
    s / a.as_raw().len() as f64
}

#[test]
fn a_video_file_gives_the_frames_folder_outputs_and_a_depth_video() {
    let tmp = tempfile::tempdir().unwrap();
    let video = clip(tmp.path());
    // The same decoded frames as a folder, for the frames-folder mode (the codec is lossy, so
    // the comparison is with the decoded frames, not the originals).
    let (info, decoded) = decode_all(&video);
    assert_eq!((decoded.len(), info.width, info.height), (6, 32, 24));
    let folder = tmp.path().join("decoded");
    std::fs::create_dir_all(&folder).unwrap();
    for (i, f) in decoded.iter().enumerate() {
        f.save(folder.join(format!("{i:06}.png"))).unwrap();
    }
    // A video file is a video without --video.
    let a = tmp.path().join("a");
    let o = depthkit_in(tmp.path(), args!["predict", "--model", tiny_model(), "--out", a, video]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("6 frame(s) of 1 video(s)"), "{}", stderr(&o));
    let b = tmp.path().join("b");
    let o = depthkit_in(
        tmp.path(),
        args!["predict", "--video", "--model", tiny_model(), "--out", b, folder],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    for i in 0..6 {
        for suffix in [".npy", ".png", "_color.png"] {
            let name = format!("{i:06}{suffix}");
            let (x, y) = (std::fs::read(a.join(&name)).unwrap(), std::fs::read(b.join(&name)));
            assert!(x == y.unwrap(), "{name} differs between the file and the folder");
        }
    }
    let s = summary(&a);
    assert_eq!(s["source"]["kind"], "file");
    assert_eq!(s["source"]["frames"], 6);
    assert!((s["source"]["frame_rate"].as_f64().unwrap() - 29.97).abs() < 0.01);
    assert_eq!(s["depth_video"], "clip_depth.mp4");
    assert_eq!(s["passes"], 2);
    // The depth video: H.264 at the input's rate, one frame per input frame, showing the
    // colour images.
    let depth_video = a.join("clip_depth.mp4");
    let (dinfo, dframes) = decode_all(&depth_video);
    assert_eq!(dinfo.durations, info.durations);
    assert_eq!((dframes.len(), dinfo.width, dinfo.height), (6, 32, 24));
    // H.264 halves the colour resolution and the random-weight model's depth is noise at
    // 32 × 24, so a frame is checked against its own colour image and its neighbours'.
    let colors: Vec<image::RgbImage> = (0..6)
        .map(|i| image::open(a.join(format!("{i:06}_color.png"))).unwrap().to_rgb8())
        .collect();
    for (i, f) in dframes.iter().enumerate() {
        let d: Vec<f64> = colors.iter().map(|c| mean_abs_diff(f, c)).collect();
        assert!(d[i] < 25.0 && d.iter().all(|&x| x >= d[i]), "depth video frame {i}: {d:?}");
    }
    ffprobe_check(&depth_video, 6, "30000/1001", (32, 24));
    // Nothing is replaced without --overwrite; with it, depthkit's own video is.
    let o = depthkit_in(tmp.path(), args!["predict", "--model", tiny_model(), "--out", a, video]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("--overwrite"), "{}", stderr(&o));
    // One pass, side by side: the input and the depth, a smoothed range per frame.
    let o = depthkit_in(
        tmp.path(),
        args![
            "predict",
            "--overwrite",
            "--streaming",
            "--side-by-side",
            "--model",
            tiny_model(),
            "--out",
            a,
            video
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let s = summary(&a);
    assert_eq!(s["passes"], 1);
    assert!(s["frames"][5]["color_range"][0].as_f64().is_some());
    let (sinfo, sframes) = decode_all(&depth_video);
    assert_eq!((sframes.len(), sinfo.width, sinfo.height), (6, 32 + 50 + 32, 24));
    let side = image::open(a.join("000003_side.png")).unwrap().to_rgb8();
    assert!(mean_abs_diff(&sframes[3], &side) < 10.0);
    // The lossless outputs do not depend on the colour range's passes.
    let x = std::fs::read(a.join("000004.npy")).unwrap();
    assert!(x == std::fs::read(b.join("000004.npy")).unwrap());
}

/// Checks a video with FFmpeg's `ffprobe` when it is installed (it is not needed otherwise:
/// the test is skipped with a note).
fn ffprobe_check(path: &Path, frames: u64, rate: &str, size: (u64, u64)) {
    let probe = std::process::Command::new("ffprobe")
        .args(["-v", "error", "-count_frames", "-select_streams", "v:0", "-of", "json"])
        .args(["-show_entries", "stream=codec_name,nb_read_frames,r_frame_rate,width,height"])
        .arg(path)
        .output();
    let Ok(out) = probe else {
        eprintln!("note: ffprobe is not installed; the depth video is checked by depthkit only");
        return;
    };
    assert!(out.status.success(), "ffprobe: {}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let s = &v["streams"][0];
    assert_eq!(s["codec_name"], "h264");
    assert_eq!(s["nb_read_frames"].as_str().and_then(|n| n.parse().ok()), Some(frames));
    assert_eq!(s["r_frame_rate"], rate);
    assert_eq!((s["width"].as_u64().unwrap(), s["height"].as_u64().unwrap()), size);
}

#[test]
fn bad_video_files_fail_with_one_clear_line() {
    let tmp = tempfile::tempdir().unwrap();
    let video = clip(tmp.path());
    let bytes = std::fs::read(&video).unwrap();
    let truncated = tmp.path().join("truncated.mp4");
    std::fs::write(&truncated, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let text = tmp.path().join("notes.mp4");
    std::fs::write(&text, "not a video\n").unwrap();
    // The same file with its sample entry renamed to H.265's.
    let at = bytes.windows(4).position(|w| w == b"stsd").unwrap();
    let entry = at + bytes[at..].windows(4).position(|w| w == b"avc1").unwrap();
    let mut hevc = bytes.clone();
    hevc[entry..entry + 4].copy_from_slice(b"hvc1");
    let hevc_path = tmp.path().join("hevc.mp4");
    std::fs::write(&hevc_path, hevc).unwrap();
    let mkv = tmp.path().join("clip.mkv");
    std::fs::write(&mkv, [0x1a, 0x45, 0xdf, 0xa3, 0x9f, 0x42, 0x86, 0x81, 1, 0, 0, 0]).unwrap();
    let image = tmp.path().join("still.png");
    image::RgbImage::new(4, 4).save(&image).unwrap();
    let cases: [(&Path, &[&str], &str); 5] = [
        (&truncated, &[], "truncated MP4"),
        (&text, &[], "not a video file"),
        (&hevc_path, &[], "H.265/HEVC (`hvc1`), which depthkit does not decode"),
        (&mkv, &[], "Matroska/WebM files are not supported"),
        (&image, &["--video"], "not a video file or a folder of frames"),
    ];
    let out = tmp.path().join("o");
    let model = tiny_model();
    for (input, flags, want) in cases {
        let mut args: Vec<&std::ffi::OsStr> = vec!["predict".as_ref()];
        args.extend(flags.iter().map(std::ffi::OsStr::new));
        args.extend(args!["--model", model, "--out", out, input].iter().copied());
        // Without ffmpeg (as on a machine that has none): the built-in reader's refusals.
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_depthkit"))
            .current_dir(tmp.path())
            .args(&args)
            .env("HF_HUB_OFFLINE", "1")
            .env(depthkit::video::FFMPEG_ENV, "none")
            .output()
            .unwrap();
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{}: {err}", input.display());
        assert!(err.contains(want) && err.contains(&*input.to_string_lossy()), "{err}");
        assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
        assert!(!err.contains("  "), "a message without runs of spaces: {err}");
        assert!(!out.exists(), "nothing is written for {}", input.display());
    }
}

/// A clip from another encoder: x264's High profile with B-frames (CABAC, frames stored out of
/// presentation order), made and decoded by FFmpeg when it is installed (skipped otherwise).
/// depthkit's frames must be FFmpeg's, in the same order.
#[test]
fn x264_b_frames_decode_in_presentation_order_like_ffmpeg() {
    let tmp = tempfile::tempdir().unwrap();
    let clip = tmp.path().join("x264.mp4");
    let made = std::process::Command::new("ffmpeg")
        .args(["-v", "error", "-f", "lavfi", "-i", "testsrc=size=64x48:rate=25"])
        .args(["-frames:v", "12", "-c:v", "libx264", "-profile:v", "high", "-bf", "2"])
        .args(["-pix_fmt", "yuv420p", "-g", "12"])
        .arg(&clip)
        .output();
    let Ok(made) = made else {
        eprintln!("note: ffmpeg is not installed; the x264 clip is not tested");
        return;
    };
    if !made.status.success() {
        eprintln!("note: this ffmpeg cannot encode with libx264: {}", stderr(&made));
        return;
    }
    let raw = std::process::Command::new("ffmpeg")
        .args(["-v", "error", "-i"])
        .arg(&clip)
        .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
        .output()
        .unwrap();
    assert!(raw.status.success(), "{}", stderr(&raw));
    let theirs: Vec<image::RgbImage> = raw
        .stdout
        .chunks(64 * 48 * 3)
        .map(|c| image::RgbImage::from_raw(64, 48, c.to_vec()).unwrap())
        .collect();
    let (info, ours) = decode_all(&clip);
    assert_eq!((ours.len(), theirs.len()), (12, 12));
    assert!((info.frame_rate() - 25.0).abs() < 1e-9, "{}", info.frame_rate());
    for (i, f) in ours.iter().enumerate() {
        let d: Vec<f64> = theirs.iter().map(|t| mean_abs_diff(f, t)).collect();
        // The RGB conversions differ by rounding only.
        assert!(d[i] < 2.0 && d.iter().all(|&x| x >= d[i]), "frame {i}: {d:?}");
    }
    // And through the CLI, the file's frames in order.
    let out = tmp.path().join("o");
    let o = depthkit_in(tmp.path(), args!["predict", "--model", tiny_model(), "--out", out, clip]);
    assert!(o.status.success(), "{}", stderr(&o));
    ffprobe_check(&out.join("x264_depth.mp4"), 12, "25/1", (64, 48));
}

/// Runs ffmpeg with `args`; `None` (and a note) when it is not installed or fails (e.g. an
/// encoder this build lacks).
fn ffmpeg(args: &[&str]) -> Option<()> {
    let o = std::process::Command::new("ffmpeg").args(["-v", "error", "-y"]).args(args).output();
    match o {
        Ok(o) if o.status.success() => Some(()),
        Ok(o) => {
            eprintln!("note: ffmpeg {args:?} failed: {}", stderr(&o));
            None
        }
        Err(_) => {
            eprintln!("note: ffmpeg is not installed; the ffmpeg fallback is not tested");
            None
        }
    }
}

/// Formats the built-in reader does not take go through ffmpeg when it is installed (skipped
/// otherwise): MPEG-4 Part 2 in AVI (ffmpeg's own encoder) gives ffmpeg's frames, its frame
/// rate and, through the CLI, a depth video; a rotated H.265 clip comes out upright; a file
/// ffmpeg cannot read either is one clear line.
#[test]
fn other_formats_decode_through_ffmpeg_when_installed() {
    let tmp = tempfile::tempdir().unwrap();
    let avi = tmp.path().join("clip.avi");
    let src = ["-f", "lavfi", "-i", "testsrc=size=64x48:rate=25", "-frames:v", "10"];
    let avi_s = avi.to_str().unwrap();
    if ffmpeg(&[&src[..], &["-c:v", "mpeg4", "-q:v", "3", avi_s]].concat()).is_none() {
        return;
    }
    let raw = tmp.path().join("clip.rgb");
    ffmpeg(&["-i", avi_s, "-f", "rawvideo", "-pix_fmt", "rgb24", raw.to_str().unwrap()]).unwrap();
    let theirs = std::fs::read(&raw).unwrap();
    let (info, ours) = decode_all(&avi);
    assert_eq!(ours.len(), 10);
    assert_eq!((info.width, info.height), (64, 48));
    assert!(info.container.contains("avi") && info.codec.contains("MPEG-4"), "{info:?}");
    assert!((info.frame_rate() - 25.0).abs() < 1e-9, "{}", info.frame_rate());
    let all: Vec<u8> = ours.iter().flat_map(|f| f.as_raw().iter().copied()).collect();
    assert!(all == theirs, "the frames are ffmpeg's own");

    let out = tmp.path().join("o");
    let o = depthkit_in(tmp.path(), args!["predict", "--model", tiny_model(), "--out", out, avi]);
    assert!(o.status.success(), "{}", stderr(&o));
    ffprobe_check(&out.join("clip_depth.mp4"), 10, "25/1", (64, 48));

    // A portrait phone clip: H.265 stored 64 × 48 with a 90° rotation, read as 48 × 64.
    let hevc = tmp.path().join("portrait.mov");
    let hevc_args = ["-c:v", "libx265", "-x265-params", "log-level=error", "-pix_fmt", "yuv420p"];
    let rot = ["-display_rotation:v:0", "90"];
    let made = ffmpeg(&[&rot[..], &src, &hevc_args, &[hevc.to_str().unwrap()]].concat());
    if made.is_some() {
        let (info, frames) = decode_all(&hevc);
        assert_eq!((info.width, info.height, frames.len()), (48, 64, 10), "{info:?}");
        assert_eq!(frames[0].dimensions(), (48, 64));
    }

    // Matroska's signature and nothing else: ffprobe's complaint, in one line.
    let mkv = tmp.path().join("broken.mkv");
    std::fs::write(&mkv, [0x1a, 0x45, 0xdf, 0xa3, 0x9f, 0x42, 0x86, 0x81, 1, 0, 0, 0]).unwrap();
    let out = tmp.path().join("o2");
    let o = depthkit_in(tmp.path(), args!["predict", "--model", tiny_model(), "--out", out, mkv]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("ffprobe cannot read it") && err.contains("broken.mkv"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    assert!(!out.exists());
}

/// A folder of frames gets a depth video too, at `--fps` (30 by default); a folder whose
/// frames differ in size is refused before any output; `--fps` is refused for a video file and
/// out of range.
#[test]
fn a_frames_folder_gets_a_depth_video_at_its_fps() {
    let tmp = tempfile::tempdir().unwrap();
    let seq = sequence(tmp.path(), 5, "32x24");
    let out = tmp.path().join("o");
    let o = depthkit_in(
        tmp.path(),
        args!["predict", "--video", "--fps", "12.5", "--model", tiny_model(), "--out", out, seq],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let (info, frames) = decode_all(&out.join("seq_00000_depth.mp4"));
    assert_eq!(frames.len(), 5);
    assert!((info.frame_rate() - 12.5).abs() < 1e-9, "{}", info.frame_rate());
    assert_eq!(summary(&out)["depth_video"], "seq_00000_depth.mp4");
    assert_eq!(summary(&out)["source"]["frame_rate"], 12.5);
    // Each video frame is nearest its own colour image (H.264 is lossy).
    let colored: Vec<image::RgbImage> = depthkit::video::list_frames(&seq)
        .unwrap()
        .iter()
        .map(|f| {
            let stem = f.file_stem().unwrap().to_string_lossy().into_owned();
            image::open(out.join(format!("{stem}_color.png"))).unwrap().to_rgb8()
        })
        .collect();
    for (i, f) in frames.iter().enumerate() {
        let d: Vec<f64> = colored.iter().map(|c| mean_abs_diff(f, c)).collect();
        assert!(d.iter().all(|&x| x >= d[i]), "frame {i}: {d:?}");
    }

    // One frame of another size: refused before anything is written.
    let mixed = tmp.path().join("mixed");
    std::fs::create_dir(&mixed).unwrap();
    for (i, f) in depthkit::video::list_frames(&seq).unwrap().iter().enumerate().take(3) {
        let img = image::open(f).unwrap();
        let img = if i == 2 { img.resize_exact(30, 24, image::imageops::Nearest) } else { img };
        img.save(mixed.join(format!("f{i}.png"))).unwrap();
    }
    let out2 = tmp.path().join("o2");
    let o = depthkit_in(
        tmp.path(),
        args!["predict", "--video", "--model", tiny_model(), "--out", out2, mixed],
    );
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("the frames differ in size") && err.contains("f2.png is 30×24"), "{err}");
    assert!(!out2.exists());

    // --fps for a video file, and out of range.
    let elsewhere = tmp.path().join("c");
    std::fs::create_dir(&elsewhere).unwrap();
    let clip = clip(&elsewhere);
    for (input, fps, want) in [
        (&clip, "24", "--fps sets a folder of frames' rate"),
        (&seq, "0", "--fps must be from 0.01 to 1000"),
    ] {
        let out3 = tmp.path().join("o3");
        let o = depthkit_in(
            tmp.path(),
            args![
                "predict",
                "--video",
                "--fps",
                fps,
                "--model",
                tiny_model(),
                "--out",
                out3,
                input
            ],
        );
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        assert!(stderr(&o).contains(want), "{}", stderr(&o));
        assert!(!out3.exists());
    }
}
