//! `depthkit predict`: depth maps for images and folders of images.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use depthkit::image_io::{self, ImageLimits};
use depthkit::pipeline::{DepthAnything, DepthMap};
use depthkit::train::{trained, TrainedModel};
use depthkit::viz::Colormap;
use depthkit::{output, viz};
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

    /// Replace output files that already exist (otherwise such an input fails).
    #[arg(long)]
    pub overwrite: bool,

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

/// One input image and where its outputs go (without extension).
struct Job {
    input: PathBuf,
    base: PathBuf,
}

/// Expands folders into their images and gives every image a distinct output base name.
///
/// Images found under a folder keep their relative sub-folders inside `out`, so `a/x.png` and
/// `b/x.png` never collide; remaining collisions (two direct inputs named alike, `x.png` and
/// `x.jpg`) get `-2`, `-3`, ... suffixes in input order.
fn plan_jobs(inputs: &[PathBuf], out: &Path) -> anyhow::Result<(Vec<Job>, Vec<String>)> {
    let mut jobs = Vec::new();
    let mut problems = Vec::new();
    for input in inputs {
        if input.is_dir() {
            let mut found = Vec::new();
            collect_images(input, &mut found)
                .with_context(|| format!("reading folder {}", input.display()))?;
            found.sort();
            if found.is_empty() {
                problems.push(format!("{}: folder contains no images", input.display()));
            }
            for f in found {
                let rel = f.strip_prefix(input).unwrap_or(&f).with_extension("");
                jobs.push(Job { base: out.join(rel), input: f });
            }
        } else {
            let stem = input.file_stem().map(PathBuf::from).unwrap_or_else(|| "image".into());
            jobs.push(Job { base: out.join(stem), input: input.clone() });
        }
    }
    let mut seen: HashMap<PathBuf, usize> = HashMap::new();
    for job in &mut jobs {
        let n = seen.entry(job.base.clone()).or_insert(0);
        *n += 1;
        if *n > 1 {
            let name =
                job.base.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            job.base.set_file_name(format!("{name}-{n}"));
        }
    }
    Ok((jobs, problems))
}

fn collect_images(dir: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        if path.is_dir() {
            collect_images(&path, out)?;
        } else if image_io::is_image_path(&path) {
            out.push(path);
        }
    }
    Ok(())
}

fn with_suffix(base: &Path, suffix: &str) -> PathBuf {
    let name = base.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    base.with_file_name(format!("{name}{suffix}"))
}

/// Depth Anything, or a trained depthkit run.
enum Predictor {
    DepthAnything(Box<DepthAnything>),
    Run(Box<TrainedModel>),
}

impl Predictor {
    fn predict(&self, image: &RgbImage) -> depthkit::Result<DepthMap> {
        match self {
            Predictor::DepthAnything(m) => m.predict(image),
            Predictor::Run(m) => m.predict(image),
        }
    }

    fn source(&self) -> String {
        match self {
            Predictor::DepthAnything(m) => m.source().to_string(),
            Predictor::Run(m) => m.checkpoint().display().to_string(),
        }
    }
}

pub fn run(args: PredictArgs) -> anyhow::Result<Outcome> {
    let device = args.device.device()?;
    args.dtype.apply();
    let (jobs, problems) = plan_jobs(&args.inputs, &args.out)?;
    let load_start = Instant::now();
    let model = if trained::is_run_dir(Path::new(&args.model)) {
        let which = trained::WhichCheckpoint::BestOrLast;
        Predictor::Run(Box::new(
            TrainedModel::load_with(Path::new(&args.model), which, &device)
                .with_context(|| format!("loading run {}", args.model))?,
        ))
    } else {
        let opts = depthkit::pipeline::LoadOptions { device, ..Default::default() };
        Predictor::DepthAnything(Box::new(
            DepthAnything::from_pretrained(&args.model, &opts)
                .with_context(|| format!("loading model {}", args.model))?,
        ))
    };
    let load_time = load_start.elapsed();
    let limits = ImageLimits { max_pixels: args.max_image_pixels, ..ImageLimits::default() };

    let progress = common::progress_bar(jobs.len() as u64, "predict", args.quiet);
    let mut failures: Vec<String> = problems;
    let mut done = 0usize;
    let start = Instant::now();
    for job in &jobs {
        progress.set_message(job.input.display().to_string());
        match predict_one(&model, job, &args, &limits) {
            Ok(()) => done += 1,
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
    eprintln!(
        "{done} image(s) written to {} in {:.2} s ({per:.0} ms per image; model {} loaded in {:.2} s){}",
        args.out.display(),
        elapsed.as_secs_f64(),
        model.source(),
        load_time.as_secs_f64(),
        if failures.is_empty() { String::new() } else { format!(", {} failed", failures.len()) }
    );
    Ok(if failures.is_empty() { Outcome::Success } else { Outcome::PartialFailure })
}

fn predict_one(
    model: &Predictor,
    job: &Job,
    args: &PredictArgs,
    limits: &ImageLimits,
) -> anyhow::Result<()> {
    let npy_path = with_suffix(&job.base, ".npy");
    let png_path = with_suffix(&job.base, ".png");
    let color_path = with_suffix(&job.base, "_color.png");
    let png16_path = with_suffix(&job.base, "_16bit.png");
    let side_path = with_suffix(&job.base, "_side.png");
    let mut targets = vec![&npy_path, &png_path];
    if args.color.is_some() {
        targets.push(&color_path);
    }
    if args.png16 {
        targets.push(&png16_path);
    }
    if args.side_by_side {
        targets.push(&side_path);
    }
    if !args.overwrite {
        if let Some(existing) = targets.iter().find(|p| p.exists()) {
            anyhow::bail!(
                "{}: output {} already exists (pass --overwrite to replace it)",
                job.input.display(),
                existing.display()
            );
        }
    }
    let image = image_io::load_rgb(&job.input, limits)?;
    let depth = model
        .predict(&image)
        .with_context(|| format!("{}: prediction failed", job.input.display()))?;
    // Encode everything before writing anything, so that a failure leaves no partial set.
    let gray = depth.to_gray()?;
    let colored = match (args.color, args.side_by_side) {
        (None, false) => None,
        (c, _) => Some(colorize(&depth, c.unwrap_or(Colormap::Spectral))?),
    };
    output::write_npy(&depth, &npy_path)?;
    output::write_gray_png(&gray, &png_path)?;
    if let (Some(_), Some(img)) = (args.color, &colored) {
        viz::save_rgb(img, &color_path)?;
    }
    if args.png16 {
        output::write_png16(&depth, &png16_path)?;
    }
    if let (true, Predictor::Run(_)) = (args.side_by_side, model) {
        // The tutorial's figure: "Original Image" | "Predicted Depth Map" (jet).
        crate::cmd::demo::prediction_figure(&image, &depth)?.save(&side_path)?;
    } else if let (true, Some(img)) = (args.side_by_side, &colored) {
        // Input | colour map with a white gap, as the Depth Anything V2 repository's run.py does.
        let side = viz::side_by_side(&[&image, img], 50);
        viz::save_rgb(&side, &side_path)?;
    }
    Ok(())
}

fn colorize(depth: &DepthMap, cmap: Colormap) -> anyhow::Result<RgbImage> {
    Ok(viz::colorize(&depth.data, depth.width, depth.height, cmap, None, None)?)
}
