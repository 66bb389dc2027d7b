//! `depthkit predict`: depth maps for images and folders of images.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use depthkit::fsutil::{self, shown};
use depthkit::geometry::{
    self, Camera, CameraSpec, CloudOptions, DisparityFit, Intrinsics, MetricMap, PixelCamera,
    PointCloud,
};
use depthkit::image_io::{self, ImageLimits};
use depthkit::pipeline::DepthMap;
use depthkit::viz::Colormap;
use depthkit::DepthKind;
use depthkit::{output, viz, Predictor};
use image::RgbImage;

use crate::cmd::common::{self, DeviceArgs};
use crate::cmd::runlist::{self, RunLog, Status};
use crate::Outcome;

/// Predict depth with Depth Anything V2 (the transformers `depth-estimation` pipeline, in Rust).
///
/// For each input image <stem>, writes into --out: <stem>.npy (float32 [H, W] at the image's
/// size: the pipeline's `predicted_depth`) and <stem>.png (the pipeline's 8-bit `depth` image).
/// Relative models give disparity-like values (larger = nearer); metric models give metres.
///
/// Point clouds (--ply) and metric depth from a relative model (--align-to): see
/// docs/point-clouds.md for the camera convention, units and the alignment recipe.
#[derive(Debug, Args)]
pub struct PredictArgs {
    /// Image files, or folders searched recursively for images (png, jpg, jpeg, bmp, tif, tiff,
    /// webp, gif); video files (mp4, mov) are taken as videos (see --video).
    #[arg(required_unless_present = "from_list", value_name = "INPUT")]
    pub inputs: Vec<PathBuf>,

    /// Also take the inputs listed in FILE, one path per line (`-`: read them from stdin), for
    /// lists too long for a command line. Paths are taken as given (relative ones from the
    /// current folder); blank lines are skipped.
    #[arg(long, value_name = "FILE", help_heading = "Large runs")]
    pub from_list: Option<PathBuf>,

    /// Take only this process's share of the inputs: shard I of N (I from 0), for N copies of
    /// the same command (Slurm: --shard $SLURM_ARRAY_TASK_ID/N; Kubernetes Indexed Jobs:
    /// --shard $JOB_COMPLETION_INDEX/N). An input's shard depends only on its own path under
    /// --out, never on the other inputs, so adding or removing files moves no other file.
    #[arg(long, value_name = "I/N", help_heading = "Large runs")]
    pub shard: Option<runlist::Shard>,

    /// Append one JSON line per input to FILE: {"input", "status": ok|skipped|error,
    /// "seconds", "outputs" or "message", "pid"}. Appended, so resumed runs and the shards of
    /// one job can share it.
    #[arg(long, value_name = "FILE", help_heading = "Large runs")]
    pub log: Option<PathBuf>,

    /// With a stereo-trained run (depthkit train --supervision stereo): Monodepth's
    /// post-processing, the disparity of the image and of its mirror image averaged, each
    /// taken alone at the border it sees best (the outer 5% of the width, ramping over the next
    /// 5%). Two forward passes per image.
    #[arg(long)]
    pub post_process: bool,

    /// Model: a Hugging Face hub id (optionally `@revision`), a local directory with
    /// config.json + model.safetensors (+ preprocessor_config.json), an original
    /// Depth-Anything-V2 checkpoint (depth_anything_v2_vits.pth), or a `depthkit train` run
    /// folder (its best checkpoint; metric depth in metres). Video Depth Anything:
    /// depth-anything/Video-Depth-Anything-{Small,Base,Large} (or Metric-Video-...), an
    /// official checkpoint (video_depth_anything_vits.pth) or a folder with one; videos then
    /// go through its temporal model (see --video), an image alone is a clip of one frame.
    #[arg(long, short, default_value = common::DEFAULT_MODEL)]
    pub model: String,

    /// Output folder (created if missing).
    #[arg(long, short, default_value = "depth-out")]
    pub out: PathBuf,

    /// Also write <stem>_color.png, the depth map through this colour map.
    #[arg(long, value_name = "CMAP")]
    pub color: Option<Colormap>,

    /// Also write <stem>_16bit.png: 16-bit grayscale, lossless to 1/65535 of the value range,
    /// with the range stored in PNG text chunks (depthkit:min, depthkit:max).
    #[arg(long)]
    pub png16: bool,

    /// Also write <stem>_side.png: the input and the colour map (--color, default spectral) side by side.
    #[arg(long)]
    pub side_by_side: bool,

    /// Replace output files that already exist (otherwise such an input fails). Only files
    /// that depthkit wrote are replaced; any other file in the way fails its input.
    #[arg(long, conflicts_with = "skip_existing")]
    pub overwrite: bool,

    /// Skip inputs whose outputs all exist already, to continue an interrupted run: each
    /// output is written whole or not at all, so an existing one is complete. An input with
    /// only some of its outputs (a run killed between two files) is done again, replacing
    /// those that depthkit wrote.
    #[arg(long)]
    pub skip_existing: bool,

    /// Refuse images with more pixels than this (decompression-bomb guard).
    #[arg(long, default_value_t = ImageLimits::default().max_pixels, value_name = "N")]
    pub max_image_pixels: u64,

    /// Also write <stem>.ply: a point cloud (binary little-endian PLY) of x, y, z in metres in
    /// the camera frame (x right, y down, z forward along the optical axis: OpenCV's and
    /// COLMAP's frame) with red, green, blue from the image. Needs metric depth: a metric
    /// model, or --align-to with a relative one. The camera: --fx/--fy/--cx/--cy,
    /// --fov-x/--fov-y or --intrinsics, else the photo's EXIF (a line says which was used).
    #[arg(long, help_heading = "Point clouds")]
    pub ply: bool,

    /// Keep every N-th pixel along each axis in the point cloud (1 = every pixel).
    #[arg(long, value_name = "N", default_value_t = 1, requires = "ply",
          value_parser = clap::value_parser!(u32).range(1..), help_heading = "Point clouds")]
    pub ply_stride: u32,

    /// Leave out points farther than this (metres, along z). Always left out: pixels without a
    /// valid depth (not finite or ≤ 0; with --align-to, those the fit puts beyond the far
    /// plane, where a relative model puts the sky) and, for a metric Depth Anything model,
    /// pixels above 99 % of its max_depth (its output saturates there: the sky).
    #[arg(long, value_name = "METRES", requires = "ply", help_heading = "Point clouds")]
    pub max_depth: Option<f64>,

    /// Focal length along x (image columns) in pixels of the input image (as shown, EXIF
    /// orientation applied). --fy defaults to it, --cx/--cy to the image centre.
    #[arg(long, value_name = "PX", requires = "ply", conflicts_with_all = ["fov_x", "fov_y", "intrinsics"],
          help_heading = "Point clouds")]
    pub fx: Option<f64>,

    /// Focal length along y (image rows) in pixels; default --fx (square pixels).
    #[arg(long, value_name = "PX", requires = "fx", help_heading = "Point clouds")]
    pub fy: Option<f64>,

    /// Principal point x in pixels, with the centre of the top-left pixel at (0, 0) as in
    /// OpenCV (COLMAP's cx is this + 0.5); default (width − 1) / 2.
    #[arg(long, value_name = "PX", requires = "fx", help_heading = "Point clouds")]
    pub cx: Option<f64>,

    /// Principal point y in pixels (same convention as --cx); default (height − 1) / 2.
    #[arg(long, value_name = "PX", requires = "fx", help_heading = "Point clouds")]
    pub cy: Option<f64>,

    /// Horizontal field of view in degrees, edge to edge of the image:
    /// fx = (width / 2) / tan(fov_x / 2); alone it also gives fy (square pixels).
    #[arg(
        long,
        value_name = "DEG",
        requires = "ply",
        conflicts_with = "intrinsics",
        help_heading = "Point clouds"
    )]
    pub fov_x: Option<f64>,

    /// Vertical field of view in degrees: fy = (height / 2) / tan(fov_y / 2); alone it also
    /// gives fx.
    #[arg(
        long,
        value_name = "DEG",
        requires = "ply",
        conflicts_with = "intrinsics",
        help_heading = "Point clouds"
    )]
    pub fov_y: Option<f64>,

    /// Camera file: JSON {"fx", "fy", "cx", "cy" (pixels, OpenCV's convention), "width",
    /// "height" (the image size they are for), optional "k1", "k2", "p1", "p2"} or a COLMAP
    /// cameras.txt (SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV; lens distortion is
    /// undone). Scaled to the image when it was resized (same aspect ratio).
    #[arg(long, value_name = "FILE", requires = "ply", help_heading = "Point clouds")]
    pub intrinsics: Option<PathBuf>,

    /// Which camera of an --intrinsics cameras.txt holding several.
    #[arg(long, value_name = "ID", requires = "intrinsics", help_heading = "Point clouds")]
    pub camera_id: Option<u32>,

    /// Metric depth of the (one) input image to align the prediction to: a .npy of metres, or
    /// a 16-bit PNG (depthkit's --png16 of a metric model, or any with --align-scale). Sparse
    /// is fine: 0 or NaN = unknown (e.g. projected LiDAR). Fits 1/depth = s · prediction + t
    /// in disparity (least squares, outliers trimmed), reports the fit, and writes
    /// <stem>_metric.npy (metres; +inf where the fit puts no depth) and <stem>_align.json, and
    /// the --ply point cloud from that metric depth.
    #[arg(long, value_name = "FILE", help_heading = "Metric depth")]
    pub align_to: Option<PathBuf>,

    /// Metres per unit of a 16-bit --align-to PNG that depthkit did not write (0.001 for
    /// millimetres, as most depth cameras store; 0.00390625 = 1/256 for KITTI).
    #[arg(long, value_name = "M", requires = "align_to", help_heading = "Metric depth")]
    pub align_scale: Option<f64>,

    /// Each INPUT is one video: a folder of frames (images, in natural order of their names:
    /// frame2 before frame10) or a video file (H.264 in MP4 or MOV; other codecs and
    /// containers through the ffmpeg program when installed; a video file is taken as a video
    /// without --video). Per frame: <stem>.npy, <stem>.png and <stem>_color.png
    /// (--color, default spectral), with --png16 and --side-by-side as for images (a video
    /// file's frames are numbered 000000, 000001, ...); per video, video.json (the per-frame
    /// fits, the colour range) and <name>_depth.mp4 (the file's stem or the folder's name):
    /// the colourised depth as H.264 at the input's frame rate or --fps (side by side with the
    /// input with --side-by-side). A folder's frames must all have one size.
    /// For a relative model the depth is stable by default: each frame's prediction is aligned
    /// in disparity to a running reference (one robust scale and shift per frame) and all
    /// 8-bit images share the video's colour range; see docs/video.md. With a Video Depth
    /// Anything model the frames go through its temporal model instead (32-frame windows with
    /// keyframes and a scale and shift between windows, as the official code), relative or
    /// metric, with the same colour range. One input writes into --out, several into
    /// --out/<folder name or file stem>.
    #[arg(long, help_heading = "Video")]
    pub video: bool,

    /// Video: the frame rate of a folder of frames, for its depth video (default 30; a video
    /// file keeps its own).
    #[arg(long, value_name = "FPS", help_heading = "Video")]
    pub fps: Option<f64>,

    /// Video: stable (align every frame to the running reference; metric models by a scale
    /// alone), independent (every frame on its own, coloured by its own min-max: the
    /// flickering behaviour of per-image tools), or auto: stable for relative models,
    /// independent for metric ones (their metres are the model's own). A Video Depth Anything
    /// model is temporal in auto and stable (no frame alignment: the model's own), each frame
    /// alone in independent.
    #[arg(long, value_enum, default_value = "auto", help_heading = "Video")]
    pub temporal: TemporalArg,

    /// Video: the same as --temporal independent.
    #[arg(long, conflicts_with = "temporal", help_heading = "Video")]
    pub independent_frames: bool,

    /// Video, stable mode: one pass over the frames instead of two, every output written as
    /// its frame is predicted, with the colour range a moving average of the frames' 1st-99th
    /// percentiles (weight 0.1 for each new frame) instead of one range for the whole video
    /// (which needs all frames predicted before the first 8-bit image). For pipes and very
    /// long videos; the lossless outputs (.npy, _16bit.png) are the same either way, except
    /// with a Video Depth Anything model, which then runs its streaming mode (each frame
    /// attends to cached features of earlier ones; no windows, no waiting for later frames).
    #[arg(long, help_heading = "Video")]
    pub streaming: bool,

    /// Video Depth Anything: the size of the network input (the official --input_size,
    /// default 518): frames are resized so that both sides are at least this, in multiples of
    /// 14 (a smaller size for frames more elongated than 16:9, as upstream). Smaller is faster
    /// and coarser. Refused with other models.
    #[arg(long, value_name = "PX", help_heading = "Video")]
    pub input_size: Option<usize>,

    /// Video, for measurements: use a metric model as a relative one, each frame's
    /// disparity (1 / depth) min-max normalised to [0, 1], as a relative model's output is
    /// known only up to a scale and shift of its own per frame (docs/video.md).
    #[arg(long, help_heading = "Video")]
    pub as_relative: bool,

    #[command(flatten)]
    pub device: DeviceArgs,

    #[command(flatten)]
    pub dtype: common::DtypeArgs,

    /// Do not show a progress bar.
    #[arg(long, short)]
    pub quiet: bool,
}

/// `--temporal`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum TemporalArg {
    /// stable for relative models, independent for metric ones.
    Auto,
    /// Align every frame to the running reference.
    Stable,
    /// Every frame on its own.
    Independent,
}

/// One input image and where its outputs go.
struct Job {
    input: PathBuf,
    /// The folder of its outputs, relative to `--out`.
    rel_dir: PathBuf,
    /// The input's file name, and its stem: outputs are named `<stem><suffix>`, or
    /// `<file name><suffix>` when the stem alone would collide (see [`name_outputs`]).
    file_name: String,
    stem: String,
    full_name: bool,
}

impl Job {
    fn base(&self, out: &Path) -> PathBuf {
        out.join(&self.rel_dir).join(if self.full_name { &self.file_name } else { &self.stem })
    }
}

/// What the input scan found besides images: lines to report as failures and as warnings.
#[derive(Default)]
struct Scan {
    jobs: Vec<Job>,
    problems: Vec<String>,
    warnings: Vec<String>,
    own_outputs_skipped: usize,
}

/// Expands folders into their images.
///
/// Images found under a folder keep their relative sub-folders inside `out`, so `a/x.png` and
/// `b/x.png` never collide. The `--out` folder is never scanned when it lies inside an input
/// folder, files depthkit wrote are skipped, every folder is read once (symbolic-link loops),
/// and FIFOs, sockets and devices are skipped with a warning (reading one could block forever).
fn scan_inputs(inputs: &[PathBuf], out_canon: &Path) -> Scan {
    let mut scan = Scan::default();
    let mut visited = HashSet::new();
    for input in inputs {
        match std::fs::metadata(input) {
            Ok(m) if m.is_dir() => {
                let before = scan.jobs.len();
                let is_out = std::fs::canonicalize(input).is_ok_and(|c| c == out_canon);
                walk(input, Path::new(""), !is_out, out_canon, &mut visited, &mut scan);
                if scan.jobs.len() == before {
                    scan.problems.push(format!("{}: no images found in this folder", shown(input)));
                }
            }
            Ok(m) if !m.is_file() => scan.problems.push(format!(
                "{}: not a regular file (a FIFO, socket or device), skipped",
                shown(input)
            )),
            // Missing or unreadable files are reported when they are loaded, one line each.
            _ => scan.jobs.push(job(input.clone(), PathBuf::new())),
        }
    }
    scan
}

fn job(input: PathBuf, rel_dir: PathBuf) -> Job {
    let file_name =
        input.file_name().map_or_else(|| "image".into(), |n| n.to_string_lossy().into_owned());
    let stem =
        input.file_stem().map_or_else(|| "image".into(), |n| n.to_string_lossy().into_owned());
    Job { input, rel_dir, file_name, stem, full_name: false }
}

fn walk(
    dir: &Path,
    rel: &Path,
    skip_out: bool,
    out_canon: &Path,
    visited: &mut HashSet<PathBuf>,
    scan: &mut Scan,
) {
    let canonical = match std::fs::canonicalize(dir) {
        Ok(c) => c,
        Err(e) => return scan.problems.push(format!("{}: cannot read folder: {e}", shown(dir))),
    };
    if skip_out && canonical == out_canon {
        return; // the output folder inside an input folder: our own results, not inputs
    }
    if !visited.insert(canonical) {
        return scan
            .warnings
            .push(format!("{}: folder already scanned (a symbolic link), skipped", shown(dir)));
    }
    let mut entries: Vec<PathBuf> = match std::fs::read_dir(dir) {
        Ok(rd) => rd.filter_map(|e| e.ok().map(|e| e.path())).collect(),
        Err(e) => return scan.problems.push(format!("{}: cannot read folder: {e}", shown(dir))),
    };
    entries.sort();
    for path in entries {
        let Some(name) = path.file_name().map(PathBuf::from) else { continue };
        let meta = std::fs::metadata(&path);
        if meta.as_ref().is_ok_and(|m| m.is_dir()) {
            walk(&path, &rel.join(&name), true, out_canon, visited, scan);
        } else if !image_io::is_image_path(&path) {
            continue;
        } else if !meta.as_ref().is_ok_and(|m| m.is_file()) {
            scan.warnings.push(format!(
                "{}: not a regular file (a FIFO, socket, device or broken link), skipped",
                shown(&path)
            ));
        } else if output::is_own_output(&path) {
            scan.own_outputs_skipped += 1;
        } else {
            scan.jobs.push(job(path, rel.to_path_buf()));
        }
    }
}

/// The output files of a job: `.npy` and `.png` always, the others as asked.
fn targets(base: &Path, args: &PredictArgs) -> Vec<PathBuf> {
    let mut suffixes = vec![".npy", ".png"];
    if args.color.is_some() {
        suffixes.push("_color.png");
    }
    if args.png16 {
        suffixes.push("_16bit.png");
    }
    if args.side_by_side {
        suffixes.push("_side.png");
    }
    if args.ply {
        suffixes.push(".ply");
    }
    if args.align_to.is_some() {
        suffixes.extend(["_metric.npy", "_align.json"]);
    }
    suffixes.into_iter().map(|s| with_suffix(base, s)).collect()
}

/// Gives every job output names that no other job's outputs, and no input, share.
///
/// A job's outputs are `<stem>.npy`, `<stem>.png`, ... in its folder. Where one of those names is
/// also another job's output or an input file, every job involved uses its whole file name
/// instead (`x.jpg.npy`, `x.png.npy`); file names in one folder are distinct and all end in an
/// image extension, so those names cannot collide. What still collides (the same file name from
/// two input arguments) is an error before anything runs.
fn name_outputs(jobs: &mut [Job], out: &Path, args: &PredictArgs) -> anyhow::Result<()> {
    let inputs: HashSet<PathBuf> =
        jobs.iter().filter_map(|j| std::fs::canonicalize(&j.input).ok()).collect();
    let canonical_target = |p: &Path| -> PathBuf {
        match (p.parent().and_then(|d| std::fs::canonicalize(d).ok()), p.file_name()) {
            (Some(dir), Some(name)) => dir.join(name),
            _ => p.to_path_buf(),
        }
    };
    loop {
        let mut owners: HashMap<PathBuf, Vec<usize>> = HashMap::new();
        for (i, j) in jobs.iter().enumerate() {
            for t in targets(&j.base(out), args) {
                owners.entry(t).or_default().push(i);
            }
        }
        let mut clash: Vec<(PathBuf, Vec<usize>)> = owners
            .into_iter()
            .filter(|(t, o)| o.len() > 1 || inputs.contains(&canonical_target(t)))
            .collect();
        clash.sort();
        let renames: HashSet<usize> = clash
            .iter()
            .flat_map(|(_, o)| o.iter().copied())
            .filter(|&i| !jobs[i].full_name)
            .collect();
        if renames.is_empty() {
            if let Some((target, o)) = clash.first() {
                let who: Vec<String> = o.iter().map(|&i| shown(&jobs[i].input)).collect();
                anyhow::bail!(
                    "{} would be written for {}: give these inputs in separate runs or with \
                     different --out folders",
                    shown(target),
                    if who.len() > 1 {
                        who.join(" and ")
                    } else {
                        format!("{} and is an input", who[0])
                    }
                );
            }
            return Ok(());
        }
        for i in renames {
            jobs[i].full_name = true;
        }
    }
}

fn collect_out_dirs(jobs: &[Job], out: &Path) -> Vec<PathBuf> {
    let dirs: std::collections::BTreeSet<PathBuf> =
        jobs.iter().map(|j| out.join(&j.rel_dir)).collect();
    dirs.into_iter().collect()
}

fn with_suffix(base: &Path, suffix: &str) -> PathBuf {
    let name = base.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    base.with_file_name(format!("{name}{suffix}"))
}

pub fn run(args: PredictArgs) -> anyhow::Result<Outcome> {
    if crate::cmd::predict_video::wanted(&args) {
        return crate::cmd::predict_video::run(args);
    }
    let video_only = [
        (args.temporal != TemporalArg::Auto, "--temporal"),
        (args.independent_frames, "--independent-frames"),
        (args.streaming, "--streaming"),
        (args.as_relative, "--as-relative"),
    ];
    if let Some((_, flag)) = video_only.iter().find(|(on, _)| *on) {
        anyhow::bail!("{flag} is for videos: pass --video with folders of frames, or video files");
    }
    let device = args.device.device()?;
    let precision = args.dtype.precision();
    let out_canon = common::check_out_dir(&args.out, "--out")?;
    let mut inputs = args.inputs.clone();
    if let Some(list) = &args.from_list {
        let listed = runlist::read_list(list)?;
        if listed.is_empty() && inputs.is_empty() {
            anyhow::bail!("--from-list {}: lists no paths", shown(list));
        }
        inputs.extend(listed);
    }
    let mut log = RunLog::open(args.log.as_deref())?;
    let mut scan = scan_inputs(&inputs, &out_canon);
    for w in &scan.warnings {
        eprintln!("warning: {w}");
    }
    if scan.own_outputs_skipped > 0 {
        eprintln!(
            "note: {} file(s) written by depthkit (earlier outputs) were not taken as inputs",
            scan.own_outputs_skipped
        );
    }
    if scan.jobs.is_empty() {
        let names: Vec<String> = match (&args.from_list, inputs.len()) {
            (Some(list), n) if n > 3 => vec![format!("the {n} inputs of {}", shown(list))],
            _ => inputs.iter().map(|p| shown(p)).collect(),
        };
        for p in &scan.problems {
            eprintln!("error: {p}");
            log.record(None, Status::Error { message: p }, 0.0)?;
        }
        anyhow::bail!("no images found in {}", names.join(", "));
    }
    // Names are chosen over all the inputs, so that every shard names its outputs alike.
    name_outputs(&mut scan.jobs, &args.out, &args)?;
    if let Some(shard) = args.shard {
        let all = scan.jobs.len();
        scan.jobs.retain(|j| shard.owns(&runlist::shard_key(&j.rel_dir, &j.file_name)));
        if !args.quiet {
            eprintln!("shard {shard}: {} of {all} input(s)", scan.jobs.len());
        }
    }
    let limits = ImageLimits { max_pixels: args.max_image_pixels, ..ImageLimits::default() };
    // Camera and alignment inputs are checked before the model loads (exit status 2).
    let extras = Extras::from_args(&args, &scan.jobs, &limits)?;
    for dir in collect_out_dirs(&scan.jobs, &args.out) {
        // Left by a run that was killed: nothing else could have written them.
        let _ = fsutil::remove_stale_temporaries(&dir);
    }
    let load_start = Instant::now();
    let opts = depthkit::pipeline::LoadOptions { device, precision, ..Default::default() };
    let model = Predictor::open(&args.model, &opts)
        .and_then(|m| m.with_post_process(args.post_process))
        .and_then(|m| match args.input_size {
            Some(n) => m.with_input_size(n),
            None => Ok(m),
        })
        .with_context(|| format!("loading model {}", args.model))?;
    let load_time = load_start.elapsed();
    extras.check_model(&model)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create --out {}", shown(&args.out)))?;
    let stop = common::interrupt_flag("finishing the current image, then stopping");

    for p in &scan.problems {
        eprintln!("error: {p}");
        log.record(None, Status::Error { message: p }, 0.0)?;
    }
    let progress = common::progress_bar(scan.jobs.len() as u64, "predict", args.quiet);
    let mut failures: Vec<String> = scan.problems;
    let (mut done, mut skipped, mut interrupted) = (0usize, 0usize, false);
    let start = Instant::now();
    for job in &scan.jobs {
        if stop.load(Ordering::SeqCst) {
            interrupted = true;
            break;
        }
        progress.set_message(shown(&job.input));
        let began = Instant::now();
        match predict_one(&model, job, &args, &out_canon, &limits, &extras) {
            Ok(Some(notes)) => {
                done += 1;
                let outputs = targets(&job.base(&args.out), &args);
                log.record(Some(&job.input), Status::Ok { outputs: &outputs }, secs(began))?;
                progress.suspend(|| notes.iter().for_each(|n| eprintln!("{n}")));
            }
            Ok(None) => {
                skipped += 1;
                log.record(Some(&job.input), Status::Skipped, secs(began))?;
            }
            Err(e) => {
                let msg = format!("{e:#}");
                log.record(Some(&job.input), Status::Error { message: &msg }, secs(began))?;
                progress.suspend(|| eprintln!("error: {msg}"));
                failures.push(msg);
            }
        }
        progress.inc(1);
    }
    progress.finish_and_clear();
    let elapsed = start.elapsed();
    let per = if done > 0 { elapsed.as_secs_f64() * 1000.0 / done as f64 } else { 0.0 };
    let mut tail = String::new();
    if skipped > 0 {
        tail += &format!(", {skipped} skipped (outputs exist)");
    }
    if !failures.is_empty() {
        tail += &format!(", {} failed", failures.len());
    }
    eprintln!(
        "{done} image(s) written to {} in {:.2} s ({per:.0} ms per image; model {} loaded in {:.2} s){tail}",
        shown(&args.out),
        elapsed.as_secs_f64(),
        model.source(),
        load_time.as_secs_f64(),
    );
    if interrupted {
        eprintln!("interrupted: rerun the same command with --skip-existing to continue");
        return Ok(Outcome::Interrupted);
    }
    Ok(if failures.is_empty() { Outcome::Success } else { Outcome::PartialFailure })
}

fn secs(since: Instant) -> f64 {
    since.elapsed().as_secs_f64()
}

/// Predicts one image and writes its outputs; returns the lines to report (the camera and the
/// fit used), or `None` when it was skipped (`--skip-existing`).
fn predict_one(
    model: &Predictor,
    job: &Job,
    args: &PredictArgs,
    out_canon: &Path,
    limits: &ImageLimits,
    extras: &Extras,
) -> anyhow::Result<Option<Vec<String>>> {
    let base = job.base(&args.out);
    let targets = targets(&base, args);
    let existing: Vec<&PathBuf> = targets.iter().filter(|p| p.symlink_metadata().is_ok()).collect();
    if args.skip_existing && existing.len() == targets.len() {
        return Ok(None);
    }
    if let Some(first) = existing.first() {
        // With --skip-existing, a partial set is what a killed run left: completed again.
        if !args.overwrite && !args.skip_existing {
            anyhow::bail!(
                "{}: output {} already exists (pass --overwrite to replace it, or \
                 --skip-existing to keep it)",
                shown(&job.input),
                shown(first)
            );
        }
        let is_link = |p: &Path| p.symlink_metadata().is_ok_and(|m| m.file_type().is_symlink());
        if let Some(foreign) = existing.iter().find(|p| is_link(p) || !output::is_own_output(p)) {
            anyhow::bail!(
                "{}: {} exists and was not written by depthkit; it is not replaced (not even \
                 with --overwrite)",
                shown(&job.input),
                shown(foreign)
            );
        }
    }
    let dir = base.parent().unwrap_or(&args.out);
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", shown(dir)))?;
    if !std::fs::canonicalize(dir).is_ok_and(|d| d.starts_with(out_canon)) {
        anyhow::bail!(
            "{}: output folder {} leads outside --out (a symbolic link); refused",
            shown(&job.input),
            shown(dir)
        );
    }
    let image = image_io::load_rgb(&job.input, limits)?;
    let camera = extras.camera(&job.input, &image)?;
    let depth = model
        .predict(&image)
        .with_context(|| format!("{}: prediction failed", shown(&job.input)))?;
    // Encode everything before writing anything, so that a failure leaves no partial set.
    let (geometry, notes) = extras.geometry(model, job, args, &image, &depth, camera)?;
    let gray = depth.to_gray()?;
    let colored = match (args.color, args.side_by_side) {
        (None, false) => None,
        (c, _) => Some(colorize(&depth, c.unwrap_or(Colormap::Spectral))?),
    };
    let path = |suffix: &str| with_suffix(&base, suffix);
    output::write_npy(&depth, &path(".npy"))?;
    output::write_gray_png(&gray, &path(".png"))?;
    if let (Some(_), Some(img)) = (args.color, &colored) {
        viz::save_rgb(img, &path("_color.png"))?;
    }
    if args.png16 {
        output::write_png16(&depth, &path("_16bit.png"))?;
    }
    if let (true, Predictor::Run(_)) = (args.side_by_side, model) {
        // The tutorial's figure: "Original Image" | "Predicted Depth Map" (jet).
        crate::cmd::demo::prediction_figure(&image, &depth)?.save(&path("_side.png"))?;
    } else if let (true, Some(img)) = (args.side_by_side, &colored) {
        // Input | colour map with a white gap, as the Depth Anything V2 repository's run.py does.
        let side = viz::side_by_side(&[&image, img], 50);
        viz::save_rgb(&side, &path("_side.png"))?;
    }
    if let Some((cloud, comments)) = &geometry.cloud {
        geometry::write_ply(&path(".ply"), cloud, comments)?;
    }
    if let Some((metric, report)) = &geometry.aligned {
        depthkit::npy::write_npy_f32(&path("_metric.npy"), &[depth.height, depth.width], metric)?;
        fsutil::write_bytes_atomic(&path("_align.json"), report.as_bytes())?;
    }
    Ok(Some(notes))
}

/// What --ply and --align-to need beyond the depth map, checked before the model loads.
struct Extras {
    /// The camera of the point clouds (with --ply).
    camera: Option<CameraSpec>,
    /// The metric depth map to align to (with --align-to).
    align: Option<MetricMap>,
}

/// What [`Extras::geometry`] made for one image, encoded and ready to write.
struct GeometryOutputs {
    /// The point cloud and its PLY comments.
    cloud: Option<(PointCloud, Vec<String>)>,
    /// The aligned metric depth and the fit's JSON report.
    aligned: Option<(Vec<f32>, String)>,
}

/// What `_align.json`'s `scale` and `shift` mean.
const FIT_FORMULA: &str =
    "1 / depth = scale * x + shift, x = the prediction (a metric one inverted first)";

/// What to pass when a photo gives no camera.
const CAMERA_HINT: &str = "pass --fov-x DEG (the horizontal field of view), --fx PX \
    [--fy --cx --cy] (pixels of this image) or --intrinsics FILE (JSON or COLMAP cameras.txt)";

impl Extras {
    fn from_args(args: &PredictArgs, jobs: &[Job], limits: &ImageLimits) -> anyhow::Result<Self> {
        let camera = if args.ply { Some(camera_spec(args)?) } else { None };
        if let (Some(m), true) = (args.max_depth, args.ply) {
            if m.is_nan() || m <= 0.0 {
                anyhow::bail!("--max-depth {m}: expected a positive number of metres");
            }
        }
        if camera == Some(CameraSpec::Exif) {
            // Refused before any work when no input has a usable EXIF camera; otherwise each
            // input without one fails on its own.
            let errors: Vec<String> =
                jobs.iter().filter_map(|j| exif_camera_error(&j.input)).collect();
            if !jobs.is_empty() && errors.len() == jobs.len() {
                let others = match jobs.len() {
                    1 => String::new(),
                    n => format!(" (nor has any of the other {} inputs)", n - 1),
                };
                anyhow::bail!("{}{others}; {CAMERA_HINT}", errors[0]);
            }
        }
        let align = match &args.align_to {
            None => None,
            Some(path) => {
                let [job] = jobs else {
                    anyhow::bail!(
                        "--align-to {} is the depth of one image, but {} images were given: \
                         run one image at a time",
                        shown(path),
                        jobs.len()
                    );
                };
                let map = geometry::read_metric_map(path, args.align_scale)?;
                // The sizes are compared now, so that a wrong map is refused before any work.
                if let Ok(image) = image_io::load_rgb(&job.input, limits) {
                    map.check_size(image.width() as usize, image.height() as usize)?;
                }
                Some(map)
            }
        };
        Ok(Extras { camera, align })
    }

    /// Refuses a point cloud from a relative model without an alignment.
    fn check_model(&self, model: &Predictor) -> anyhow::Result<()> {
        if self.camera.is_some() && self.align.is_none() && model.kind() == DepthKind::Relative {
            anyhow::bail!(
                "--ply: {} is a relative model (disparity up to an unknown scale and shift), so a \
                 point cloud from it would be wrongly scaled; pass --align-to FILE with metric \
                 depth of the image (sparse is fine, e.g. projected LiDAR), or use a metric \
                 model (depth-anything/Depth-Anything-V2-Metric-Indoor-Small-hf, \
                 ...-Metric-Outdoor-Small-hf, or a depthkit train run)",
                model.source()
            );
        }
        Ok(())
    }

    /// The camera of one image, when a point cloud is asked for.
    fn camera(&self, input: &Path, image: &RgbImage) -> anyhow::Result<Option<Camera>> {
        let Some(spec) = &self.camera else { return Ok(None) };
        match spec.resolve(input, image.width(), image.height()) {
            Ok(c) => Ok(Some(c)),
            Err(e @ depthkit::Error::Camera { .. }) if *spec == CameraSpec::Exif => {
                anyhow::bail!("{e}; {CAMERA_HINT}")
            }
            Err(e) => Err(anyhow::Error::new(e).context(format!("{}: camera", shown(input)))),
        }
    }

    /// The fit, the metric depth and the point cloud of one image, and the lines reporting them.
    fn geometry(
        &self,
        model: &Predictor,
        job: &Job,
        args: &PredictArgs,
        image: &RgbImage,
        depth: &DepthMap,
        camera: Option<Camera>,
    ) -> anyhow::Result<(GeometryOutputs, Vec<String>)> {
        let name = shown(&job.input);
        let mut notes = Vec::new();
        let mut out = GeometryOutputs { cloud: None, aligned: None };
        let fit = match &self.align {
            None => None,
            Some(map) => {
                map.check_size(depth.width, depth.height)?;
                let fit = geometry::fit_disparity(&depth.data, depth.kind, map)?;
                notes.push(format!(
                    "{name}: aligned to {}: {}",
                    shown(&map.path),
                    describe_fit(&fit)
                ));
                Some(fit)
            }
        };
        let metric: Option<Vec<f32>> = fit.as_ref().map(|f| f.depth(&depth.data));
        if let (Some(f), Some(m), Some(map)) = (&fit, &metric, &self.align) {
            let report = serde_json::json!({
                "software": depthkit::output::SOFTWARE,
                "image": job.input.to_string_lossy(),
                "align_to": map.path.to_string_lossy(),
                "model": model.source(),
                "fit": FIT_FORMULA,
                "scale": f.scale,
                "shift": f.shift,
                "known_pixels": f.known,
                "inliers": f.inliers,
                "iterations": f.iterations,
                "converged": f.converged,
                "sigma_relative": f.sigma,
                "abs_rel_inliers": f.abs_rel,
                "prediction": f.prediction,
            });
            out.aligned = Some((m.clone(), serde_json::to_string_pretty(&report)? + "\n"));
        }
        if let Some(camera) = camera {
            if depth.kind == DepthKind::Relative && fit.is_none() {
                anyhow::bail!(
                    "{name}: --ply needs metric depth (a relative model needs --align-to)"
                );
            }
            // Metres: the fit's, else the metric model's own.
            let mut z: Vec<f32> = metric.clone().unwrap_or_else(|| depth.data.clone());
            let stride = args.ply_stride as usize;
            let mut dropped_sky = 0usize;
            if let (Some(ceiling), DepthKind::Metric) = (model.depth_ceiling(), depth.kind) {
                // The sigmoid head saturates at max_depth for the sky: no surface there.
                let sky = (0.99 * ceiling) as f32;
                for (k, (zi, &p)) in z.iter_mut().zip(&depth.data).enumerate() {
                    if p > sky {
                        *zi = f32::INFINITY;
                        let (u, v) = (k % depth.width, k / depth.width);
                        dropped_sky += usize::from(u % stride == 0 && v % stride == 0);
                    }
                }
            }
            let opts = CloudOptions { stride, max_depth: args.max_depth.map(|m| m as f32) };
            let cloud = geometry::unproject(&z, image, &camera.intrinsics, &opts)?;
            let i = &camera.intrinsics;
            let file_name = job.input.file_name().map(|n| n.to_string_lossy()).unwrap_or_default();
            let mut comments = vec![
                format!("source: {file_name}"),
                "frame: camera, x right, y down, z forward (OpenCV, COLMAP); units: metres".into(),
                format!(
                    "intrinsics: fx {} fy {} cx {} cy {} for {}x{} (the centre of the top-left \
                     pixel is 0,0)",
                    i.fx, i.fy, i.cx, i.cy, i.width, i.height
                ),
                format!("camera: {}", camera.source),
                format!("model: {} ({})", model.source(), kind_name(depth.kind)),
            ];
            if let Some(f) = &fit {
                comments.push(format!("aligned: 1/depth = {} * prediction + {}", f.scale, f.shift));
            }
            comments.push(format!(
                "pixels: every {} kept{}",
                opts.stride,
                args.max_depth.map(|m| format!(", up to {m} m")).unwrap_or_default()
            ));
            let ply = with_suffix(&job.base(&args.out), ".ply");
            let sky = if dropped_sky > 0 {
                format!(", {dropped_sky} sky pixels (at the model's max_depth) left out")
            } else {
                String::new()
            };
            notes.push(format!(
                "{name}: {}: {} points{sky}; camera: {}",
                shown(&ply),
                cloud.len(),
                camera.source
            ));
            out.cloud = Some((cloud, comments));
        }
        Ok((out, notes))
    }
}

/// The camera the flags ask for: pixels, fields of view, a file, or else the EXIF.
fn camera_spec(args: &PredictArgs) -> anyhow::Result<CameraSpec> {
    let spec = if let Some(fx) = args.fx {
        let focal = |name: &str, v: f64| {
            anyhow::ensure!(v.is_finite() && v > 0.0, "{name} {v}: a focal length is > 0 pixels");
            Ok(())
        };
        focal("--fx", fx)?;
        if let Some(fy) = args.fy {
            focal("--fy", fy)?;
        }
        for (name, v) in [("--cx", args.cx), ("--cy", args.cy)] {
            if let Some(v) = v.filter(|v| !v.is_finite()) {
                anyhow::bail!("{name} {v}: expected a finite number of pixels");
            }
        }
        let camera = PixelCamera::new(fx, args.fy, args.cx, args.cy);
        CameraSpec::Pixels { camera, source: "--fx/--fy/--cx/--cy".to_string() }
    } else if args.fov_x.is_some() || args.fov_y.is_some() {
        Intrinsics::from_fov(args.fov_x, args.fov_y, 2, 2).context("--fov-x/--fov-y")?;
        CameraSpec::Fov { x: args.fov_x, y: args.fov_y }
    } else if let Some(path) = &args.intrinsics {
        geometry::read_camera_file(path, args.camera_id)?
    } else {
        CameraSpec::Exif
    };
    Ok(spec)
}

/// Why the EXIF of `input` gives no camera, or `None` when it does (any size will do here).
fn exif_camera_error(input: &Path) -> Option<String> {
    match depthkit::image_io::exif::read_exif_camera(input) {
        Ok(exif) => Intrinsics::from_exif(exif.as_ref(), 2, 2, input).err().map(|e| e.to_string()),
        // An unreadable file is reported when it is loaded.
        Err(_) => None,
    }
}

fn describe_fit(f: &DisparityFit) -> String {
    format!(
        "1/depth = {:.6} · prediction + {:.6} (1/m); {} of {} known pixels inliers ({} trimming \
         round{}{}), AbsRel {:.2} % on them, σ {:.2} %",
        f.scale,
        f.shift,
        f.inliers,
        f.known,
        f.iterations,
        if f.iterations == 1 { "" } else { "s" },
        if f.converged { "" } else { ", not converged" },
        100.0 * f.abs_rel,
        100.0 * f.sigma
    )
}

fn kind_name(kind: DepthKind) -> &'static str {
    match kind {
        DepthKind::Relative => "relative",
        DepthKind::Metric => "metric",
    }
}

fn colorize(depth: &DepthMap, cmap: Colormap) -> anyhow::Result<RgbImage> {
    Ok(viz::colorize(&depth.data, depth.width, depth.height, cmap, None, None)?)
}
