//! `depthkit predict`: depth maps for images and folders of images.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use depthkit::fsutil::{self, shown};
use depthkit::image_io::{self, ImageLimits};
use depthkit::pipeline::DepthMap;
use depthkit::viz::Colormap;
use depthkit::{output, viz, Predictor};
use image::RgbImage;

use crate::cmd::common::{self, DeviceArgs};
use crate::Outcome;

/// Predict depth with Depth Anything V2 (the transformers `depth-estimation` pipeline, in Rust).
///
/// For each input image <stem>, writes into --out: <stem>.npy (float32 [H, W] at the image's
/// size: the pipeline's `predicted_depth`) and <stem>.png (the pipeline's 8-bit `depth` image).
/// Relative models give disparity-like values (larger = nearer); metric models give metres.
#[derive(Debug, Args)]
pub struct PredictArgs {
    /// Image files, or folders searched recursively for images (png, jpg, jpeg, bmp, tif, tiff, webp, gif).
    #[arg(required = true, value_name = "INPUT")]
    pub inputs: Vec<PathBuf>,

    /// Model: a Hugging Face hub id (optionally `@revision`), a local directory with
    /// config.json + model.safetensors (+ preprocessor_config.json), an original
    /// Depth-Anything-V2 checkpoint (depth_anything_v2_vits.pth), or a `depthkit train` run
    /// folder (its best checkpoint; metric depth in metres).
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

    /// Skip inputs whose outputs all exist already (to continue an interrupted run).
    #[arg(long)]
    pub skip_existing: bool,

    /// Refuse images with more pixels than this (decompression-bomb guard).
    #[arg(long, default_value_t = ImageLimits::default().max_pixels, value_name = "N")]
    pub max_image_pixels: u64,

    #[command(flatten)]
    pub device: DeviceArgs,

    #[command(flatten)]
    pub dtype: common::DtypeArgs,

    /// Do not show a progress bar.
    #[arg(long, short)]
    pub quiet: bool,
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
    let device = args.device.device()?;
    let precision = args.dtype.precision();
    let out_canon = common::check_out_dir(&args.out, "--out")?;
    let mut scan = scan_inputs(&args.inputs, &out_canon);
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
        let names: Vec<String> = args.inputs.iter().map(|p| shown(p)).collect();
        for p in &scan.problems {
            eprintln!("error: {p}");
        }
        anyhow::bail!("no images found in {}", names.join(", "));
    }
    name_outputs(&mut scan.jobs, &args.out, &args)?;
    for dir in collect_out_dirs(&scan.jobs, &args.out) {
        // Left by a run that was killed: nothing else could have written them.
        let _ = fsutil::remove_stale_temporaries(&dir);
    }
    let load_start = Instant::now();
    let opts = depthkit::pipeline::LoadOptions { device, precision, ..Default::default() };
    let model = Predictor::open(&args.model, &opts)
        .with_context(|| format!("loading model {}", args.model))?;
    let load_time = load_start.elapsed();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create --out {}", shown(&args.out)))?;
    let limits = ImageLimits { max_pixels: args.max_image_pixels, ..ImageLimits::default() };
    let stop = common::interrupt_flag("finishing the current image, then stopping");

    for p in &scan.problems {
        eprintln!("error: {p}");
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
        match predict_one(&model, job, &args, &out_canon, &limits) {
            Ok(true) => done += 1,
            Ok(false) => skipped += 1,
            Err(e) => {
                let msg = format!("{e:#}");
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

/// Predicts one image and writes its outputs; false when it was skipped (`--skip-existing`).
fn predict_one(
    model: &Predictor,
    job: &Job,
    args: &PredictArgs,
    out_canon: &Path,
    limits: &ImageLimits,
) -> anyhow::Result<bool> {
    let base = job.base(&args.out);
    let targets = targets(&base, args);
    let existing: Vec<&PathBuf> = targets.iter().filter(|p| p.symlink_metadata().is_ok()).collect();
    if args.skip_existing && existing.len() == targets.len() {
        return Ok(false);
    }
    if let Some(first) = existing.first() {
        if !args.overwrite {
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
                "{}: {} exists and was not written by depthkit; it is not replaced, even with \
                 --overwrite",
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
    let depth = model
        .predict(&image)
        .with_context(|| format!("{}: prediction failed", shown(&job.input)))?;
    // Encode everything before writing anything, so that a failure leaves no partial set.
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
    Ok(true)
}

fn colorize(depth: &DepthMap, cmap: Colormap) -> anyhow::Result<RgbImage> {
    Ok(viz::colorize(&depth.data, depth.width, depth.height, cmap, None, None)?)
}
