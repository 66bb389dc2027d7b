//! `depthkit predict --video`: each input folder is one video, its frames in natural order.
//!
//! Two passes over the frames, never holding more than one: the first predicts every frame,
//! stabilises it (unless `--independent-frames`) and writes the lossless outputs (`.npy`,
//! `_16bit.png`), tracking the sequence's colour range; the second reads each `.npy` back and
//! writes the 8-bit images (`.png`, `_color.png`, `_side.png`) with that one range. The
//! recipe: `docs/video.md`.

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::Instant;

use anyhow::Context;
use depthkit::fsutil::{self, shown};
use depthkit::image_io::{self, ImageLimits};
use depthkit::pipeline::DepthMap;
use depthkit::video::{self, FrameFit, RangeTracker, Stabilizer, StabilizerConfig};
use depthkit::viz::Colormap;
use depthkit::{output, viz, DepthKind, Predictor};
use image::GrayImage;
use indicatif::{ProgressBar, ProgressStyle};

use crate::cmd::common;
use crate::cmd::predict::{PredictArgs, TemporalArg};
use crate::Outcome;

/// The summary each video's folder gets.
const SUMMARY: &str = "video.json";

/// One input folder and where its outputs go.
struct Video {
    input: PathBuf,
    frames: Vec<PathBuf>,
    out: PathBuf,
}

impl Video {
    fn base(&self, frame: &Path) -> PathBuf {
        let stem = frame.file_stem().map_or_else(|| "frame".into(), |s| s.to_os_string());
        self.out.join(stem)
    }
}

/// Runs `depthkit predict --video`.
pub fn run(args: PredictArgs) -> anyhow::Result<Outcome> {
    refuse_other_modes(&args)?;
    let device = args.device.device()?;
    let precision = args.dtype.precision();
    common::check_out_dir(&args.out, "--out")?;
    let videos = plan(&args)?;
    for v in &videos {
        check_outputs(v, &args)?;
    }
    let limits = ImageLimits { max_pixels: args.max_image_pixels, ..ImageLimits::default() };
    let load_start = Instant::now();
    let opts = depthkit::pipeline::LoadOptions { device, precision, ..Default::default() };
    let model = Predictor::open(&args.model, &opts)
        .with_context(|| format!("loading model {}", args.model))?;
    let load_time = load_start.elapsed();
    let relative = model.kind() == DepthKind::Relative || args.as_relative;
    let stable = is_stable(&args, relative);
    let stop = common::interrupt_flag("finishing the current frame, then stopping");
    let total: usize = videos.iter().map(|v| v.frames.len()).sum();
    let bar = frame_bar(total as u64, args.quiet);
    let start = Instant::now();
    let mut forward = 0.0f64;
    for v in &videos {
        std::fs::create_dir_all(&v.out)
            .with_context(|| format!("cannot create {}", shown(&v.out)))?;
        let _ = fsutil::remove_stale_temporaries(&v.out);
        let mode = Mode { stable, relative };
        match run_video(&model, v, &args, mode, &limits, &bar, &stop, &mut forward)? {
            Some(()) => {}
            None => {
                bar.finish_and_clear();
                eprintln!(
                    "interrupted in {}: its colour images are not written; rerun the same \
                     command with --overwrite",
                    shown(&v.input)
                );
                return Ok(Outcome::Interrupted);
            }
        }
    }
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    eprintln!(
        "{total} frame(s) of {} video(s) written to {} in {secs:.2} s ({:.2} frames/s; the \
         model's predict alone {:.2} frames/s; model {} loaded in {:.2} s, {} frames)",
        videos.len(),
        shown(&args.out),
        total as f64 / secs.max(1e-9),
        total as f64 / forward.max(1e-9),
        model.source(),
        load_time.as_secs_f64(),
        if stable { "stable" } else { "independent" },
    );
    Ok(Outcome::Success)
}

/// `--video` takes whole folders: the per-image options of large runs and of geometry are
/// refused (exit status 2).
fn refuse_other_modes(args: &PredictArgs) -> anyhow::Result<()> {
    let refused = [
        (args.ply, "--ply"),
        (args.align_to.is_some(), "--align-to"),
        (args.shard.is_some(), "--shard"),
        (args.from_list.is_some(), "--from-list"),
        (args.log.is_some(), "--log"),
        (
            args.skip_existing,
            "--skip-existing (a stabilised frame depends on the frames before it)",
        ),
    ];
    if let Some((_, flag)) = refused.iter().find(|(on, _)| *on) {
        anyhow::bail!("{flag} cannot be used with --video");
    }
    Ok(())
}

/// The videos: every input is a folder of frames; one input writes into --out, several into
/// --out/<folder name>.
fn plan(args: &PredictArgs) -> anyhow::Result<Vec<Video>> {
    let mut videos = Vec::new();
    let mut names = std::collections::HashSet::new();
    for input in &args.inputs {
        anyhow::ensure!(
            input.is_dir(),
            "{}: --video takes folders of frames (video files are not supported yet: extract \
             the frames first, e.g. ffmpeg -i video.mp4 frames/%06d.png)",
            shown(input)
        );
        let frames = video::list_frames(input)?;
        let out = if args.inputs.len() == 1 {
            args.out.clone()
        } else {
            let name = std::fs::canonicalize(input)
                .ok()
                .and_then(|p| p.file_name().map(|n| n.to_os_string()))
                .unwrap_or_else(|| "video".into());
            anyhow::ensure!(
                names.insert(name.clone()),
                "two input folders are named {}; give them in separate runs",
                name.to_string_lossy()
            );
            args.out.join(name)
        };
        let out_canon = std::fs::canonicalize(&out).ok();
        let in_canon = std::fs::canonicalize(input).ok();
        anyhow::ensure!(
            out_canon.is_none() || out_canon != in_canon,
            "--out {} is the input folder; choose another",
            shown(&out)
        );
        videos.push(Video { input: input.clone(), frames, out });
    }
    anyhow::ensure!(!videos.is_empty(), "no input folder given");
    Ok(videos)
}

/// Every output of a frame, then the video's summary.
fn targets(v: &Video, args: &PredictArgs) -> Vec<PathBuf> {
    let mut suffixes = vec![".npy", ".png", "_color.png"];
    if args.png16 {
        suffixes.push("_16bit.png");
    }
    if args.side_by_side {
        suffixes.push("_side.png");
    }
    let mut out: Vec<PathBuf> = v
        .frames
        .iter()
        .flat_map(|f| {
            let base = v.base(f);
            suffixes.iter().map(move |s| with_suffix(&base, s)).collect::<Vec<_>>()
        })
        .collect();
    out.push(v.out.join(SUMMARY));
    out
}

fn with_suffix(base: &Path, suffix: &str) -> PathBuf {
    let name = base.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    base.with_file_name(format!("{name}{suffix}"))
}

/// Nothing is replaced without --overwrite, and only depthkit's own files with it; an output
/// is never an input frame.
fn check_outputs(v: &Video, args: &PredictArgs) -> anyhow::Result<()> {
    let inputs: std::collections::HashSet<PathBuf> =
        v.frames.iter().filter_map(|f| std::fs::canonicalize(f).ok()).collect();
    for t in targets(v, args) {
        if t.symlink_metadata().is_err() {
            continue;
        }
        if std::fs::canonicalize(&t).is_ok_and(|c| inputs.contains(&c)) {
            anyhow::bail!("{} would overwrite an input frame; choose another --out", shown(&t));
        }
        anyhow::ensure!(
            args.overwrite,
            "{} already exists (pass --overwrite to replace depthkit's outputs)",
            shown(&t)
        );
        let link = t.symlink_metadata().is_ok_and(|m| m.file_type().is_symlink());
        anyhow::ensure!(
            !link && output::is_own_output(&t),
            "{} exists and was not written by depthkit; it is not replaced (not even with \
             --overwrite)",
            shown(&t)
        );
    }
    Ok(())
}

fn frame_bar(len: u64, quiet: bool) -> ProgressBar {
    let bar = common::progress_bar(len, "video", quiet);
    if let Ok(style) = ProgressStyle::with_template(
        "video {bar:30} {pos}/{len} frames, {per_sec} [{elapsed_precise}<{eta_precise}] {msg}",
    ) {
        bar.set_style(style);
    }
    bar
}

/// How the frames of a video are made.
#[derive(Clone, Copy)]
struct Mode {
    /// Aligned to the running reference.
    stable: bool,
    /// Relative values (a relative model, or `--as-relative`): a scale and a shift per frame.
    relative: bool,
}

/// One video, both passes; `None` when interrupted.
#[allow(clippy::too_many_arguments)]
fn run_video(
    model: &Predictor,
    v: &Video,
    args: &PredictArgs,
    mode: Mode,
    limits: &ImageLimits,
    bar: &ProgressBar,
    stop: &std::sync::atomic::AtomicBool,
    forward: &mut f64,
) -> anyhow::Result<Option<()>> {
    let stable = mode.stable;
    let cfg = StabilizerConfig { shift: mode.relative, ..StabilizerConfig::default() };
    let mut stabilizer = Stabilizer::new(cfg);
    let mut range = RangeTracker::fixed();
    let mut fits: Vec<FrameFit> = Vec::with_capacity(v.frames.len());
    let mut size = None;
    let mut kind = DepthKind::Relative;
    let began = Instant::now();
    for frame in &v.frames {
        if stop.load(Ordering::SeqCst) {
            return Ok(None);
        }
        bar.set_message(shown(frame));
        let image = image_io::load_rgb(frame, limits)?;
        let t = Instant::now();
        let mut depth = model
            .predict(&image)
            .with_context(|| format!("{}: prediction failed", shown(frame)))?;
        *forward += t.elapsed().as_secs_f64();
        let this = (depth.width, depth.height);
        anyhow::ensure!(
            size.is_none_or(|s| s == this),
            "{}: frame is {}x{}, the first frame of {} is {}x{}",
            shown(frame),
            this.0,
            this.1,
            shown(&v.input),
            size.map_or(0, |s: (usize, usize)| s.0),
            size.map_or(0, |s: (usize, usize)| s.1)
        );
        size = Some(this);
        if args.as_relative {
            to_relative(&mut depth);
        }
        kind = depth.kind;
        if stable {
            let fit = stabilize(&mut stabilizer, &mut depth)
                .with_context(|| format!("stabilising {}", shown(frame)))?;
            fits.push(fit);
            range.add(&depth.data);
        }
        let base = v.base(frame);
        output::write_npy(&depth, &with_suffix(&base, ".npy"))?;
        if args.png16 {
            output::write_png16(&depth, &with_suffix(&base, "_16bit.png"))?;
        }
        bar.inc(1);
    }
    let predicted = began.elapsed().as_secs_f64();
    // Second pass: the 8-bit images, with the sequence's range in stable mode.
    let cmap = args.color.unwrap_or(Colormap::Spectral);
    for frame in &v.frames {
        if stop.load(Ordering::SeqCst) {
            return Ok(None);
        }
        let base = v.base(frame);
        let npy = depthkit::npy::read_npy(&with_suffix(&base, ".npy"))?;
        let (h, w) = match npy.shape.as_slice() {
            [h, w] => (*h, *w),
            other => anyhow::bail!("{}: unexpected shape {other:?}", shown(&base)),
        };
        let depth = DepthMap { width: w, height: h, data: npy.data, kind };
        let r = if stable { range.range } else { depth.range() };
        let (lo, hi) = r.unwrap_or((0.0, 0.0));
        let gray = gray_in_range(&depth, lo, hi)?;
        let colored = viz::colorize(&depth.data, w, h, cmap, Some((lo, hi.max(lo))), None)?;
        output::write_gray_png(&gray, &with_suffix(&base, ".png"))?;
        viz::save_rgb(&colored, &with_suffix(&base, "_color.png"))?;
        if args.side_by_side {
            let image = image_io::load_rgb(frame, limits)?;
            let side = viz::side_by_side(&[&image, &colored], 50);
            viz::save_rgb(&side, &with_suffix(&base, "_side.png"))?;
        }
    }
    write_summary(v, args, model, stable.then_some(cfg), &fits, range.range, predicted)?;
    Ok(Some(()))
}

/// Whether frames are stabilised: `--temporal`, or by default for relative models.
fn is_stable(args: &PredictArgs, relative: bool) -> bool {
    match (args.independent_frames, args.temporal) {
        (true, _) | (_, TemporalArg::Independent) => false,
        (_, TemporalArg::Stable) => true,
        (_, TemporalArg::Auto) => relative,
    }
}

/// `--as-relative`: a metric frame as a relative model would give it, its disparity min-max
/// normalised to [0, 1] (no depth: 0).
fn to_relative(depth: &mut DepthMap) {
    if depth.kind == DepthKind::Relative {
        return;
    }
    for v in &mut depth.data {
        *v = if *v > 0.0 && v.is_finite() { 1.0 / *v } else { 0.0 };
    }
    let (lo, hi) = depth.range().unwrap_or((0.0, 0.0));
    let span = hi - lo;
    for v in &mut depth.data {
        *v = if span > 0.0 { (*v - lo) / span } else { 0.0 };
    }
    depth.kind = DepthKind::Relative;
}

/// Stabilises a frame in disparity: a relative model's values as they are, a metric model's
/// depth inverted and back (non-positive disparity becomes +∞, "no depth").
fn stabilize(st: &mut Stabilizer, depth: &mut DepthMap) -> depthkit::Result<FrameFit> {
    let metric = depth.kind == DepthKind::Metric;
    if metric {
        for v in &mut depth.data {
            *v = if *v > 0.0 { 1.0 / *v } else { 0.0 };
        }
    }
    let fit = st.push(&mut depth.data, depth.width, depth.height)?;
    if metric {
        for v in &mut depth.data {
            *v = if *v > 0.0 { 1.0 / *v } else { f32::INFINITY };
        }
    }
    Ok(fit)
}

/// The pipeline's 8-bit image, with a given range instead of the frame's min-max.
fn gray_in_range(depth: &DepthMap, lo: f32, hi: f32) -> anyhow::Result<GrayImage> {
    let span = hi - lo;
    let bytes = depth
        .data
        .iter()
        .map(|&v| {
            if span > 0.0 && v.is_finite() {
                ((v - lo) / span * 255.0).clamp(0.0, 255.0) as u8
            } else {
                0
            }
        })
        .collect();
    GrayImage::from_raw(depth.width as u32, depth.height as u32, bytes)
        .context("depth map size does not match its data")
}

#[allow(clippy::too_many_arguments)]
fn write_summary(
    v: &Video,
    args: &PredictArgs,
    model: &Predictor,
    stabilizer: Option<StabilizerConfig>,
    fits: &[FrameFit],
    range: Option<(f32, f32)>,
    seconds: f64,
) -> anyhow::Result<()> {
    let stable = stabilizer.is_some();
    let frames: Vec<serde_json::Value> = v
        .frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let name = f.file_name().map(|n| n.to_string_lossy().into_owned());
            let fit = fits.get(i);
            serde_json::json!({
                "frame": name,
                "scale": fit.map(|f| f.scale),
                "shift": fit.map(|f| f.shift),
                "inliers": fit.map(|f| f.inliers),
            })
        })
        .collect();
    let json = serde_json::json!({
        "software": "depthkit",
        "input": v.input.display().to_string(),
        "model": model.source(),
        "mode": if stable { "stable" } else { "independent" },
        "stabilizer": stabilizer.map(|c| serde_json::json!({
            "reference_weight": c.reference_weight,
            "trim": c.trim,
            "refits": c.refits,
            "max_fit_pixels": c.max_fit_pixels,
            "shift": c.shift,
        })),
        "color_range": if stable { range.map(|r| [r.0, r.1]) } else { None },
        "color_range_rule": if stable { "union of the frames' 1st-99th percentiles (stabilised values)" } else { "each frame's min-max" },
        "colormap": args.color.unwrap_or(Colormap::Spectral).name(),
        "frames_per_second": v.frames.len() as f64 / seconds.max(1e-9),
        "frames": frames,
    });
    let text = serde_json::to_string_pretty(&json)? + "\n";
    fsutil::write_bytes_atomic(&v.out.join(SUMMARY), text.as_bytes())?;
    Ok(())
}
