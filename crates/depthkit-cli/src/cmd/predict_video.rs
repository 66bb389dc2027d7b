//! `depthkit predict --video` and `depthkit predict video.mp4`: a folder of frames (natural
//! order) or a video file (H.264 in MP4, decoded frame by frame) as one video.
//!
//! Frames are streamed, never more than one held: with a fixed colour range (stable mode) in
//! two passes, the first predicting every frame, stabilising it and writing the lossless
//! outputs (`.npy`, `_16bit.png`) while tracking the video's colour range, the second reading
//! each `.npy` back and writing the 8-bit images (`.png`, `_color.png`, `_side.png`) and the
//! depth video with that one range; in one pass with `--streaming` (a smoothed running range)
//! or in independent mode (each frame's own min-max). The recipe: `docs/video.md`.

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::time::Instant;

use anyhow::Context;
use depthkit::fsutil::{self, shown};
use depthkit::image_io::{self, ImageLimits};
use depthkit::pipeline::DepthMap;
use depthkit::video::vda::{Streaming, WindowFit, Windows};
use depthkit::video::{
    self, FrameFit, RangeTracker, Stabilizer, StabilizerConfig, VideoInfo, VideoReader, VideoWriter,
};
use depthkit::viz::Colormap;
use depthkit::{output, viz, DepthKind, Predictor};
use image::{GrayImage, RgbImage};
use indicatif::{ProgressBar, ProgressStyle};

use crate::cmd::common;
use crate::cmd::predict::{PredictArgs, TemporalArg};
use crate::Outcome;

/// The summary each video's folder gets.
const SUMMARY: &str = "video.json";

/// `--streaming`: the weight of each new frame's range in the moving average of the colour
/// range (a time constant of about 10 frames, a third of a second at 30 frames per second).
pub const STREAMING_RANGE_WEIGHT: f32 = 0.1;

/// Pixels between the input and the depth in side-by-side images and videos.
const SIDE_GAP: u32 = 50;

/// True when `predict` runs as video: `--video`, or an input that is a video file.
pub fn wanted(args: &PredictArgs) -> bool {
    args.video || args.inputs.iter().any(|p| p.is_file() && video::is_video_file(p))
}

/// Where a video's frames come from.
enum Source {
    /// A folder's image files, in natural order.
    Folder(Vec<PathBuf>),
    /// A video file, as [`VideoReader::probe`] found it.
    File(VideoInfo),
}

/// One input video and where its outputs go.
struct Video {
    input: PathBuf,
    source: Source,
    /// Each frame's output stem: a frame file's own, or the frame's number in a video file.
    stems: Vec<String>,
    out: PathBuf,
    /// The depth video's file name: `<name>_depth.mp4` (a file's stem, a folder's name).
    depth_video: Option<String>,
    /// A folder's frame rate (`--fps`), for its depth video.
    fps: f64,
}

impl Video {
    fn base(&self, i: usize) -> PathBuf {
        self.out.join(&self.stems[i])
    }

    /// The colourised depth video, `<file stem or folder name>_depth.mp4`.
    fn depth_video(&self) -> Option<PathBuf> {
        self.depth_video.as_ref().map(|n| self.out.join(n))
    }

    /// The frames, decoded (a file) or loaded (a folder) one at a time, from the first.
    fn frames(&self, limits: &ImageLimits) -> anyhow::Result<Frames<'_>> {
        Ok(match &self.source {
            Source::Folder(paths) => Frames::Folder(paths.iter(), *limits),
            Source::File(_) => Frames::File(Box::new(VideoReader::open(&self.input)?)),
        })
    }
}

/// An iterator over a video's frames that can fail.
enum Frames<'a> {
    Folder(std::slice::Iter<'a, PathBuf>, ImageLimits),
    File(Box<VideoReader>),
}

impl Frames<'_> {
    fn next(&mut self) -> anyhow::Result<Option<RgbImage>> {
        Ok(match self {
            Frames::Folder(paths, limits) => match paths.next() {
                Some(p) => Some(image_io::load_rgb(p, limits)?),
                None => None,
            },
            Frames::File(reader) => reader.next_frame()?,
        })
    }
}

/// Runs `depthkit predict` on videos.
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
        .and_then(|m| match args.input_size {
            Some(n) => m.with_input_size(n),
            None => Ok(m),
        })
        .with_context(|| format!("loading model {}", args.model))?;
    let load_time = load_start.elapsed();
    let relative = model.kind() == DepthKind::Relative || args.as_relative;
    // Video Depth Anything is temporal by itself: by default whatever its kind, and without
    // the frame-to-frame alignment.
    let temporal_model = model.video().is_some();
    let stable = is_stable(&args, relative || temporal_model);
    let stop = common::interrupt_flag("finishing the current frame, then stopping");
    let total: usize = videos.iter().map(|v| v.stems.len()).sum();
    let bar = frame_bar(total as u64, args.quiet);
    let start = Instant::now();
    let mut forward = 0.0f64;
    for v in &videos {
        std::fs::create_dir_all(&v.out)
            .with_context(|| format!("cannot create {}", shown(&v.out)))?;
        let _ = fsutil::remove_stale_temporaries(&v.out);
        let mode =
            Mode { stable, align: stable && !temporal_model, relative, streaming: args.streaming };
        let run = Run { model: &model, args: &args, mode, limits: &limits, bar: &bar, stop: &stop };
        if run.video(v, &mut forward)?.is_none() {
            bar.finish_and_clear();
            eprintln!(
                "interrupted in {}: its colour images and depth video are not all written; \
                 rerun the same command with --overwrite",
                shown(&v.input)
            );
            return Ok(Outcome::Interrupted);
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

/// Video takes whole videos: the per-image options of large runs and of geometry are refused
/// (exit status 2).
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
        anyhow::bail!("{flag} cannot be used with --video or video files");
    }
    Ok(())
}

/// The videos: every input is a folder of frames or a video file (opened and checked here,
/// before the model loads); one input writes into --out, several into --out/<name> (a
/// folder's name, a file's stem).
fn plan(args: &PredictArgs) -> anyhow::Result<Vec<Video>> {
    let fps = args.fps.unwrap_or(DEFAULT_FOLDER_FPS);
    anyhow::ensure!(
        fps.is_finite() && (0.01..=1000.0).contains(&fps),
        "--fps must be from 0.01 to 1000 frames per second, got {fps}"
    );
    let mut videos = Vec::new();
    let mut names = std::collections::HashSet::new();
    for input in &args.inputs {
        let (source, stems, name) = if input.is_dir() {
            let frames = video::list_frames(input)?;
            let stems = frames
                .iter()
                .map(|f| f.file_stem().map_or("frame".into(), |s| s.to_string_lossy().into()))
                .collect();
            let name = std::fs::canonicalize(input)
                .ok()
                .and_then(|p| p.file_name().map(|n| n.to_os_string()))
                .unwrap_or_else(|| "video".into());
            (Source::Folder(frames), stems, name)
        } else {
            anyhow::ensure!(
                (input.is_file() && video::is_video_file(input)) || !input.exists(),
                "{}: not a video file or a folder of frames (video files: H.264 in MP4 or MOV)",
                shown(input)
            );
            anyhow::ensure!(
                args.fps.is_none(),
                "{}: --fps sets a folder of frames' rate; a video file keeps its own",
                shown(input)
            );
            let info = VideoReader::probe(input)?;
            let n = info.frames();
            let digits = (n.saturating_sub(1).max(1).ilog10() as usize + 1).max(6);
            let stems = (0..n).map(|i| format!("{i:0digits$}")).collect();
            let name = input.file_stem().map_or_else(|| "video".into(), |s| s.to_os_string());
            (Source::File(info), stems, name)
        };
        let out = if args.inputs.len() == 1 {
            args.out.clone()
        } else {
            anyhow::ensure!(
                names.insert(name.clone()),
                "two inputs are named {}; give them in separate runs",
                name.to_string_lossy()
            );
            args.out.join(&name)
        };
        let out_canon = std::fs::canonicalize(&out).ok();
        let in_canon = std::fs::canonicalize(input).ok();
        anyhow::ensure!(
            out_canon.is_none() || out_canon != in_canon,
            "--out {} is the input folder; choose another",
            shown(&out)
        );
        if let Source::Folder(frames) = &source {
            // Stabilising and the depth video both need one size: refused before any output.
            one_frame_size(frames).map_err(|why| anyhow::anyhow!("{}: {why}", shown(input)))?;
        }
        let depth_video = Some(format!("{}_depth.mp4", name.to_string_lossy()));
        videos.push(Video { input: input.clone(), source, stems, out, depth_video, fps });
    }
    anyhow::ensure!(!videos.is_empty(), "no input given");
    Ok(videos)
}

/// A folder's frame rate when `--fps` is not given.
const DEFAULT_FOLDER_FPS: f64 = 30.0;

/// `Ok` when every frame has the first one's size (read from the files' headers), else what
/// differs; a frame whose header cannot be read is skipped here (its load fails later with
/// its own error).
fn one_frame_size(frames: &[PathBuf]) -> Result<(), String> {
    let mut first: Option<(&PathBuf, (u32, u32))> = None;
    for f in frames {
        let Ok(size) = image::image_dimensions(f) else { continue };
        match first {
            None => first = Some((f, size)),
            Some((f0, s0)) if s0 != size => {
                return Err(format!(
                    "the frames differ in size ({} is {}×{}, {} is {}×{}); a video needs one",
                    shown(f0),
                    s0.0,
                    s0.1,
                    shown(f),
                    size.0,
                    size.1
                ))
            }
            Some(_) => {}
        }
    }
    Ok(())
}

/// Every output of a frame, then the video's summary and depth video.
fn targets(v: &Video, args: &PredictArgs) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = (0..v.stems.len())
        .flat_map(|i| {
            let base = v.base(i);
            frame_suffixes(args).into_iter().map(move |s| with_suffix(&base, s))
        })
        .collect();
    out.push(v.out.join(SUMMARY));
    out.extend(v.depth_video());
    out
}

fn frame_suffixes(args: &PredictArgs) -> Vec<&'static str> {
    let mut suffixes = vec![".npy", ".png", "_color.png"];
    if args.png16 {
        suffixes.push("_16bit.png");
    }
    if args.side_by_side {
        suffixes.push("_side.png");
    }
    suffixes
}

fn with_suffix(base: &Path, suffix: &str) -> PathBuf {
    let name = base.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    base.with_file_name(format!("{name}{suffix}"))
}

/// Nothing is replaced without --overwrite, and only depthkit's own files with it; an output
/// is never an input.
fn check_outputs(v: &Video, args: &PredictArgs) -> anyhow::Result<()> {
    let mut inputs: std::collections::HashSet<PathBuf> = std::collections::HashSet::new();
    match &v.source {
        Source::Folder(frames) => {
            inputs.extend(frames.iter().filter_map(|f| std::fs::canonicalize(f).ok()));
        }
        Source::File(_) => inputs.extend(std::fs::canonicalize(&v.input).ok()),
    }
    for t in targets(v, args) {
        if t.symlink_metadata().is_err() {
            continue;
        }
        if std::fs::canonicalize(&t).is_ok_and(|c| inputs.contains(&c)) {
            anyhow::bail!("{} would overwrite an input; choose another --out", shown(&t));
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
    /// Temporally consistent: through Video Depth Anything's temporal model, or aligned to the
    /// running reference; one colour range.
    stable: bool,
    /// Aligned to the running reference (stable, and not a temporal model).
    align: bool,
    /// Relative values (a relative model, or `--as-relative`): a scale and a shift per frame.
    relative: bool,
    /// `--streaming`: one pass, the colour range a moving average.
    streaming: bool,
}

impl Mode {
    /// A fixed colour range for the whole video needs a second pass.
    fn two_passes(self) -> bool {
        self.stable && !self.streaming
    }
}

/// What every video of a run shares.
struct Run<'a> {
    model: &'a Predictor,
    args: &'a PredictArgs,
    mode: Mode,
    limits: &'a ImageLimits,
    bar: &'a ProgressBar,
    stop: &'a std::sync::atomic::AtomicBool,
}

/// Frames that may wait between the reader, the model and the writer: a bound on memory.
const QUEUE: usize = 2;

/// What the writer thread does with one frame.
struct FrameJob {
    i: usize,
    depth: DepthMap,
    /// Write the lossless files (`.npy`, `_16bit.png`): the first pass.
    lossless: bool,
    /// Write the 8-bit images and the video frame with this range (the input frame is needed
    /// side by side only).
    paint: Option<((f32, f32), Option<RgbImage>)>,
    /// Or those images already made (the second pass makes them on its own thread, so that
    /// making and encoding overlap).
    painted: Option<Painted>,
}

/// A frame's 8-bit images: gray, colour-mapped, and side by side with the input.
struct Painted {
    gray: GrayImage,
    colored: RgbImage,
    side: Option<RgbImage>,
}

impl Painted {
    fn new(
        depth: &DepthMap,
        (lo, hi): (f32, f32),
        image: Option<&RgbImage>,
        cmap: Colormap,
    ) -> anyhow::Result<Self> {
        let (w, h) = (depth.width, depth.height);
        let gray = gray_in_range(depth, lo, hi)?;
        let colored = viz::colorize(&depth.data, w, h, cmap, Some((lo, hi.max(lo))), None)?;
        let side = image.map(|image| viz::side_by_side(&[image, &colored], SIDE_GAP));
        Ok(Painted { gray, colored, side })
    }
}

enum Job {
    Frame(Box<FrameJob>),
    /// Answer once every job before this one is done.
    Barrier(SyncSender<()>),
    /// Every frame was sent: finish the depth video. (Without it, as when interrupted, the
    /// unfinished video is dropped and its temporary file removed.)
    Finish,
}

/// Writes a video's outputs from the jobs it receives, in order, on its own thread, so that
/// encoding and writing overlap the model's next frame.
fn write_jobs(v: &Video, args: &PredictArgs, jobs: Receiver<Job>) -> anyhow::Result<()> {
    let mut painter = Painter::new(v, args);
    let result = (|| -> anyhow::Result<()> {
        for job in jobs {
            match job {
                Job::Finish => {
                    painter.drain()?;
                    if let Some(w) = painter.writer.take() {
                        w.finish()?;
                    }
                }
                Job::Barrier(done) => {
                    painter.drain()?;
                    let _ = done.send(());
                }
                Job::Frame(f) => painter.write(v, args, *f)?,
            }
        }
        Ok(())
    })();
    // Files being written are completed (or fail) before the run ends, whatever happened.
    let drained = painter.drain();
    result.and(drained)
}

/// Files that may be in the writing at once, each on its own thread: the time goes to the
/// sync that makes each one durable, and those wait for the disk together.
const IN_FLIGHT: usize = 12;

/// One file to write.
type FileWrite = Box<dyn FnOnce() -> depthkit::Result<()> + Send>;

/// The 8-bit side of a video: its colour map, the depth video being written, and the frames
/// whose files are being written.
struct Painter {
    cmap: Colormap,
    side_by_side: bool,
    writer: Option<VideoWriter>,
    durations: Vec<u32>,
    in_flight: std::collections::VecDeque<std::thread::JoinHandle<depthkit::Result<()>>>,
}

impl Painter {
    fn new(v: &Video, args: &PredictArgs) -> Self {
        let durations = match &v.source {
            Source::File(info) => info.durations.clone(),
            Source::Folder(_) => Vec::new(),
        };
        Painter {
            cmap: args.color.unwrap_or(Colormap::Spectral),
            side_by_side: args.side_by_side,
            writer: None,
            durations,
            in_flight: std::collections::VecDeque::new(),
        }
    }

    /// One frame: its images made and its video frame encoded here, its files written on a
    /// thread each (at most [`IN_FLIGHT`] files at once).
    fn write(&mut self, v: &Video, args: &PredictArgs, job: FrameJob) -> anyhow::Result<()> {
        let base = v.base(job.i);
        let depth = std::sync::Arc::new(job.depth);
        let mut files: Vec<FileWrite> = Vec::new();
        if job.lossless {
            let (d, npy) = (depth.clone(), with_suffix(&base, ".npy"));
            files.push(Box::new(move || output::write_npy(&d, &npy)));
            if args.png16 {
                let (d, png16) = (depth.clone(), with_suffix(&base, "_16bit.png"));
                files.push(Box::new(move || output::write_png16(&d, &png16)));
            }
        }
        let painted = match (job.painted, job.paint) {
            (Some(p), _) => Some(p),
            (None, Some((range, image))) => {
                let image = image.as_ref().filter(|_| self.side_by_side);
                Some(Painted::new(&depth, range, image, self.cmap)?)
            }
            (None, None) => None,
        };
        if let Some(Painted { gray, colored, side }) = painted {
            self.push_video_frame(v, job.i, side.as_ref().unwrap_or(&colored))?;
            let png = with_suffix(&base, ".png");
            files.push(Box::new(move || output::write_gray_png(&gray, &png)));
            if let Some(side) = side {
                let path = with_suffix(&base, "_side.png");
                files.push(Box::new(move || viz::save_rgb(&side, &path)));
            }
            let color = with_suffix(&base, "_color.png");
            files.push(Box::new(move || viz::save_rgb(&colored, &color)));
        }
        for f in files {
            let h = std::thread::Builder::new()
                .spawn(f)
                .context("cannot start a thread to write a file")?;
            self.in_flight.push_back(h);
        }
        while self.in_flight.len() > IN_FLIGHT {
            self.wait_oldest()?;
        }
        Ok(())
    }

    fn wait_oldest(&mut self) -> anyhow::Result<()> {
        match self.in_flight.pop_front() {
            Some(h) => {
                Ok(h.join().map_err(|_| anyhow::anyhow!("a file-writing thread panicked"))??)
            }
            None => Ok(()),
        }
    }

    /// Waits for every file being written; the first error, after all have ended.
    fn drain(&mut self) -> anyhow::Result<()> {
        let mut first = Ok(());
        while !self.in_flight.is_empty() {
            let r = self.wait_oldest();
            if first.is_ok() {
                first = r;
            }
        }
        first
    }

    /// Appends frame `i` to a video file's depth video (started at the first frame).
    fn push_video_frame(&mut self, v: &Video, i: usize, frame: &RgbImage) -> anyhow::Result<()> {
        let Some(path) = v.depth_video() else { return Ok(()) };
        // A folder: 1000 units per frame at `fps · 1000` units per second (29.97 is exact).
        let (timescale, rate, duration) = match &v.source {
            Source::File(info) => {
                (info.timescale, info.frame_rate(), self.durations.get(i).copied().unwrap_or(1))
            }
            Source::Folder(_) => ((v.fps * 1000.0).round().max(1.0) as u32, v.fps, 1000),
        };
        if self.writer.is_none() {
            let (fw, fh) = frame.dimensions();
            self.writer = Some(VideoWriter::create(&path, fw, fh, timescale, rate)?);
        }
        if let Some(writer) = self.writer.as_mut() {
            writer.push(frame, duration)?;
        }
        Ok(())
    }
}

/// Decodes or loads a video's frames on their own thread, ahead of the model.
fn read_frames(v: &Video, limits: &ImageLimits, out: SyncSender<RgbImage>) -> anyhow::Result<()> {
    let mut frames = v.frames(limits)?;
    while let Some(image) = frames.next()? {
        if out.send(image).is_err() {
            break; // the model stopped (an error, or Ctrl-C)
        }
    }
    Ok(())
}

/// The writer thread stopped (its own error says why).
#[derive(Debug)]
struct Hangup;

impl std::fmt::Display for Hangup {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("the output thread stopped")
    }
}

impl std::error::Error for Hangup {}

/// Waits until the writer has done every job sent so far.
fn barrier(jobs: &SyncSender<Job>) -> anyhow::Result<()> {
    let (done, wait) = sync_channel(1);
    jobs.send(Job::Barrier(done)).map_err(|_| anyhow::Error::new(Hangup))?;
    wait.recv().map_err(|_| anyhow::Error::new(Hangup))
}

/// The first error of a video's threads: a thread's own before the channel errors it causes.
fn joined(h: std::thread::ScopedJoinHandle<'_, anyhow::Result<()>>) -> anyhow::Result<()> {
    h.join().map_err(|_| anyhow::anyhow!("a video thread panicked"))?
}

impl Run<'_> {
    /// One video: frames read on one thread, predicted on this one, written on a third;
    /// `None` when interrupted.
    fn video(&self, v: &Video, forward: &mut f64) -> anyhow::Result<Option<()>> {
        std::thread::scope(|s| {
            let (frame_tx, frames) = sync_channel::<RgbImage>(QUEUE);
            let (job_tx, jobs) = sync_channel::<Job>(QUEUE);
            let limits = self.limits;
            let thread = || std::thread::Builder::new();
            let reader = thread()
                .spawn_scoped(s, move || read_frames(v, limits, frame_tx))
                .context("cannot start the thread that reads the frames")?;
            let args = self.args;
            let writer = thread()
                .spawn_scoped(s, move || write_jobs(v, args, jobs))
                .context("cannot start the thread that writes the outputs")?;
            let result = self.passes(v, forward, &frames, &job_tx);
            drop(frames);
            drop(job_tx);
            // A thread's own error explains what this side saw (a closed channel, fewer
            // frames), so it comes first.
            let (r, w) = (joined(reader), joined(writer));
            r?;
            w?;
            result
        })
    }

    /// Both passes (or the one), with the frames from the reader thread and the outputs sent
    /// to the writer thread.
    fn passes(
        &self,
        v: &Video,
        forward: &mut f64,
        frames: &Receiver<RgbImage>,
        jobs: &SyncSender<Job>,
    ) -> anyhow::Result<Option<()>> {
        let (args, mode) = (self.args, self.mode);
        let send = |job: Job| jobs.send(job).map_err(|_| anyhow::Error::new(Hangup));
        let cfg = StabilizerConfig { shift: mode.relative, ..StabilizerConfig::default() };
        let mut stabilizer = Stabilizer::new(cfg);
        let mut range = if mode.streaming {
            RangeTracker::smoothed(STREAMING_RANGE_WEIGHT)
        } else {
            RangeTracker::fixed()
        };
        let mut fits: Vec<FrameFit> = Vec::with_capacity(v.stems.len());
        let mut ranges: Vec<Option<(f32, f32)>> = Vec::new();
        let mut size = None;
        let mut kind = DepthKind::Relative;
        let began = Instant::now();
        // Video Depth Anything's own inference, which may hand out depth maps later than their
        // frames (its windows); the input frames wait for them only where they are drawn.
        let mut temporal = match self.model.video() {
            Some(vd) if mode.stable && mode.streaming => Some(Temporal::Streaming(vd.streaming())),
            Some(vd) if mode.stable => Some(Temporal::Windows(vd.windows())),
            _ => None,
        };
        let keep_images = args.side_by_side && !mode.two_passes();
        let mut waiting: std::collections::VecDeque<RgbImage> = std::collections::VecDeque::new();
        let mut window_fits: Vec<WindowFit> = Vec::new();
        let mut done = 0;
        let mut emit = |depth: DepthMap, image: Option<RgbImage>| -> anyhow::Result<()> {
            let i = done;
            let name = self.frame_name(v, i);
            let mut depth = depth;
            let this = (depth.width, depth.height);
            anyhow::ensure!(
                size.is_none_or(|s| s == this),
                "{name}: frame is {}x{}, the first frame of {} is {}x{}",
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
            if mode.align {
                let fit = stabilize(&mut stabilizer, &mut depth)
                    .with_context(|| format!("stabilising {name}"))?;
                fits.push(fit);
            }
            if mode.stable {
                range.add(&depth.data);
            }
            let paint = if mode.two_passes() {
                None
            } else {
                let r = if mode.stable { range.range } else { depth.range() };
                ranges.push(r);
                Some((r.unwrap_or((0.0, 0.0)), image))
            };
            let job = FrameJob { i, depth, lossless: true, paint, painted: None };
            send(Job::Frame(Box::new(job)))?;
            self.bar.inc(1);
            done += 1;
            Ok(())
        };
        let mut i = 0;
        for image in frames.iter() {
            if self.stop.load(Ordering::SeqCst) {
                return Ok(None);
            }
            anyhow::ensure!(
                i < v.stems.len(),
                "{}: more frames decoded than the file lists ({})",
                shown(&v.input),
                v.stems.len()
            );
            let name = self.frame_name(v, i);
            self.bar.set_message(name.clone());
            let t = Instant::now();
            let depths = match temporal.as_mut() {
                Some(run) => run.push(&image),
                None => self.model.predict(&image).map(|d| vec![d]),
            }
            .with_context(|| format!("{name}: prediction failed"))?;
            *forward += t.elapsed().as_secs_f64();
            if keep_images {
                waiting.push_back(image);
            }
            for depth in depths {
                let image = if keep_images { waiting.pop_front() } else { None };
                emit(depth, image)?;
            }
            i += 1;
        }
        if let Some(run) = temporal {
            let t = Instant::now();
            let (depths, fits) =
                run.finish().with_context(|| format!("{}: prediction failed", shown(&v.input)))?;
            *forward += t.elapsed().as_secs_f64();
            window_fits = fits;
            for depth in depths {
                let image = if keep_images { waiting.pop_front() } else { None };
                emit(depth, image)?;
            }
        }
        anyhow::ensure!(
            i == v.stems.len() && done == i,
            "{}: {i} frame(s) decoded, the file lists {}",
            shown(&v.input),
            v.stems.len()
        );
        if mode.two_passes() {
            // The first pass's files are complete once the writer has answered.
            barrier(jobs)?;
            self.bar.set_message(format!("{}: colour images", shown(&v.input)));
            if self.second_pass(v, kind, range.range.unwrap_or((0.0, 0.0)), jobs)? {
                return Ok(None);
            }
        }
        send(Job::Finish)?;
        barrier(jobs)?;
        let summary = Summary {
            stabilizer: mode.align.then_some(cfg),
            temporal_model: self.model.video().filter(|_| mode.stable).map(|_| {
                if mode.streaming {
                    "streaming"
                } else {
                    "windows"
                }
            }),
            window_fits: &window_fits,
            fits: &fits,
            range: range.range,
            ranges: &ranges,
            seconds: began.elapsed().as_secs_f64(),
        };
        write_summary(v, args, self.model, mode, &summary)?;
        Ok(Some(()))
    }

    /// The second pass: every `.npy` read back and sent to be painted with the video's range
    /// (side by side with the input decoded again on its own thread); true when interrupted.
    fn second_pass(
        &self,
        v: &Video,
        kind: DepthKind,
        range: (f32, f32),
        jobs: &SyncSender<Job>,
    ) -> anyhow::Result<bool> {
        std::thread::scope(|s| {
            let (tx, second) = sync_channel::<RgbImage>(QUEUE);
            let limits = self.limits;
            let reader = self
                .args
                .side_by_side
                .then(|| {
                    std::thread::Builder::new()
                        .spawn_scoped(s, move || read_frames(v, limits, tx))
                        .context("cannot start the thread that reads the frames")
                })
                .transpose()?;
            let result = (|| -> anyhow::Result<bool> {
                for i in 0..v.stems.len() {
                    if self.stop.load(Ordering::SeqCst) {
                        return Ok(true);
                    }
                    let base = v.base(i);
                    let npy = depthkit::npy::read_npy(&with_suffix(&base, ".npy"))?;
                    let (h, w) = match npy.shape.as_slice() {
                        [h, w] => (*h, *w),
                        other => anyhow::bail!("{}: unexpected shape {other:?}", shown(&base)),
                    };
                    let depth = DepthMap { width: w, height: h, data: npy.data, kind };
                    let image = match reader {
                        Some(_) => Some(second.recv().map_err(|_| {
                            anyhow::anyhow!(
                                "{}: frame {i} is gone on the second pass",
                                shown(&v.input)
                            )
                        })?),
                        None => None,
                    };
                    let cmap = self.args.color.unwrap_or(Colormap::Spectral);
                    let painted = Some(Painted::new(&depth, range, image.as_ref(), cmap)?);
                    let job = FrameJob { i, depth, lossless: false, paint: None, painted };
                    jobs.send(Job::Frame(Box::new(job))).map_err(|_| anyhow::Error::new(Hangup))?;
                }
                Ok(false)
            })();
            drop(second);
            if let Some(r) = reader {
                joined(r)?;
            }
            result
        })
    }

    /// How messages name frame `i`: a frame file's path, or the video file and the number.
    fn frame_name(&self, v: &Video, i: usize) -> String {
        match &v.source {
            Source::Folder(frames) => shown(&frames[i]),
            Source::File(_) => format!("{} frame {i}", shown(&v.input)),
        }
    }
}

/// Video Depth Anything's inference over one video.
enum Temporal<'a> {
    Windows(Windows<'a>),
    Streaming(Streaming<'a>),
}

impl Temporal<'_> {
    /// The depth maps that became final with this frame.
    fn push(&mut self, frame: &RgbImage) -> depthkit::Result<Vec<DepthMap>> {
        match self {
            Temporal::Windows(w) => w.push(frame),
            Temporal::Streaming(s) => s.push(frame).map(|d| vec![d]),
        }
    }

    /// The rest, once every frame was pushed, and the windows' fits.
    fn finish(self) -> depthkit::Result<(Vec<DepthMap>, Vec<WindowFit>)> {
        match self {
            Temporal::Windows(w) => w.finish(),
            Temporal::Streaming(_) => Ok((Vec::new(), Vec::new())),
        }
    }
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

/// What a video's `video.json` reports beyond its inputs.
struct Summary<'a> {
    stabilizer: Option<StabilizerConfig>,
    /// Video Depth Anything's inference: `"windows"` or `"streaming"`.
    temporal_model: Option<&'static str>,
    /// Its windows' scale and shift (the first window's is (1, 0)).
    window_fits: &'a [WindowFit],
    fits: &'a [FrameFit],
    /// The fixed range (two passes) or the last smoothed one.
    range: Option<(f32, f32)>,
    /// Each frame's range, in one pass.
    ranges: &'a [Option<(f32, f32)>],
    seconds: f64,
}

fn write_summary(
    v: &Video,
    args: &PredictArgs,
    model: &Predictor,
    mode: Mode,
    s: &Summary<'_>,
) -> anyhow::Result<()> {
    let stable = mode.stable;
    let frames: Vec<serde_json::Value> = v
        .stems
        .iter()
        .enumerate()
        .map(|(i, stem)| {
            let name = match &v.source {
                Source::Folder(f) => f[i].file_name().map(|n| n.to_string_lossy().into_owned()),
                Source::File(_) => Some(stem.clone()),
            };
            let fit = s.fits.get(i);
            let range = s.ranges.get(i).copied().flatten();
            serde_json::json!({
                "frame": name,
                "scale": fit.map(|f| f.scale),
                "shift": fit.map(|f| f.shift),
                "inliers": fit.map(|f| f.inliers),
                "color_range": if mode.two_passes() { None } else { range.map(|r| [r.0, r.1]) },
            })
        })
        .collect();
    let rule = match (stable, mode.streaming) {
        (true, false) => "union of the frames' 1st-99th percentiles (stabilised values)".into(),
        (true, true) => format!(
            "moving average (weight {STREAMING_RANGE_WEIGHT} per new frame) of the frames' \
             1st-99th percentiles (stabilised values)"
        ),
        (false, _) => "each frame's min-max".to_string(),
    };
    let source = match &v.source {
        Source::Folder(_) => serde_json::json!({ "kind": "frames", "frame_rate": v.fps }),
        Source::File(info) => serde_json::json!({
            "kind": "file",
            "container": info.container,
            "codec": info.codec,
            "width": info.width,
            "height": info.height,
            "frames": info.frames(),
            "frame_rate": info.frame_rate(),
            "timescale": info.timescale,
        }),
    };
    let depth_video =
        v.depth_video().and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()));
    let json = serde_json::json!({
        "software": "depthkit",
        "input": v.input.display().to_string(),
        "source": source,
        "model": model.source(),
        "mode": if stable { "stable" } else { "independent" },
        "passes": if mode.two_passes() { 2 } else { 1 },
        "temporal_model": s.temporal_model.map(|m| serde_json::json!({
            "model": "video_depth_anything",
            "inference": m,
            "window_fits": s.window_fits.iter().map(|f| [f.scale, f.shift]).collect::<Vec<_>>(),
        })),
        "stabilizer": s.stabilizer.map(|c| serde_json::json!({
            "reference_weight": c.reference_weight,
            "trim": c.trim,
            "refits": c.refits,
            "max_fit_pixels": c.max_fit_pixels,
            "shift": c.shift,
        })),
        "color_range": if mode.two_passes() { s.range.map(|r| [r.0, r.1]) } else { None },
        "color_range_rule": rule,
        "colormap": args.color.unwrap_or(Colormap::Spectral).name(),
        "depth_video": depth_video,
        "side_by_side": args.side_by_side,
        "frames_per_second": v.stems.len() as f64 / s.seconds.max(1e-9),
        "frames": frames,
    });
    let text = serde_json::to_string_pretty(&json)? + "\n";
    fsutil::write_bytes_atomic(&v.out.join(SUMMARY), text.as_bytes())?;
    Ok(())
}
