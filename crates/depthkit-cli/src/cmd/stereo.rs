//! `depthkit stereo`: disparity and depth from a rectified stereo pair (semi-global matching).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use depthkit::fsutil::{self, shown};
use depthkit::geometry::{self, CloudOptions, Distortion, Intrinsics, PointCloud};
use depthkit::image_io::ImageLimits;
use depthkit::pipeline::DepthMap;
use depthkit::stereo::{
    self, Calibration, DisparityMap, MiddleburyScene, SgmParams, SgmPaths, StereoMetrics,
};
use depthkit::viz::{self, Colormap, Figure, Panel};
use depthkit::{npy, output, DepthKind};
use image::RgbImage;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::cmd::common;
use crate::Outcome;

/// Disparity and depth from a rectified stereo pair, by semi-global matching.
///
/// Census costs (9 × 7), aggregation along 8 paths (or 5) with penalties P1 and P2,
/// winner-take-all with sub-pixel refinement, a left-right consistency check and a speckle
/// filter (docs/stereo.md). Writes into --out: disp0<NAME>.pfm (Middlebury's format, +inf
/// where invalid), disparity.npy (float32 [H, W], +inf where invalid), disparity_color.png,
/// disparity_16bit.png and stereo.png (the left image beside the disparity map); with a
/// calibration also depth.npy (metres, Z = f·B / (d + doffs), NaN where invalid) and
/// depth_16bit.png; with ground truth metrics.json (and an error map in stereo.png); and
/// time<NAME>.txt (the matching time in seconds, as Middlebury's tools read it); with --ply
/// points.ply (the depth as a coloured point cloud).
///
/// Give a Middlebury scene folder (im0.png, im1.png, calib.txt; disp0.pfm and mask0nocc.png
/// are used for scoring when present), or --left and --right.
#[derive(Debug, Args)]
pub struct StereoArgs {
    /// A Middlebury scene folder: im0.png (left), im1.png (right), calib.txt, and optionally
    /// disp0.pfm (ground truth) and mask0nocc.png (the non-occluded pixels that are scored).
    #[arg(value_name = "SCENE", conflicts_with_all = ["left", "right"], required_unless_present = "left")]
    pub scene: Option<PathBuf>,

    /// The left image of a rectified pair (its disparity map is computed).
    #[arg(long, requires = "right", value_name = "FILE")]
    pub left: Option<PathBuf>,

    /// The right image of the pair, of the left image's size.
    #[arg(long, requires = "left", value_name = "FILE")]
    pub right: Option<PathBuf>,

    /// A Middlebury calib.txt (cam0, baseline in mm, doffs; its ndisp sets the default
    /// --max-disp). Instead of --focal-px and --baseline-m.
    #[arg(long, value_name = "FILE", conflicts_with_all = ["focal_px", "baseline_m", "doffs"])]
    pub calib: Option<PathBuf>,

    /// Focal length of the left camera in pixels (for depth; with --baseline-m).
    #[arg(long, value_name = "F", requires = "baseline_m")]
    pub focal_px: Option<f64>,

    /// Distance between the cameras in metres (for depth; with --focal-px).
    #[arg(long, value_name = "B", requires = "focal_px")]
    pub baseline_m: Option<f64>,

    /// Principal-point offset cx_right − cx_left in pixels (default 0).
    #[arg(long, value_name = "D", requires = "focal_px", allow_negative_numbers = true)]
    pub doffs: Option<f64>,

    /// Disparities searched: 0..N, rounded up to a multiple of 16; at most the image width.
    /// Default: the calibration's ndisp, else 256 (or the image width, if smaller).
    #[arg(long, value_name = "N")]
    pub max_disp: Option<usize>,

    /// Output folder (created if missing).
    #[arg(long, short, default_value = "stereo-out")]
    pub out: PathBuf,

    /// The method name in Middlebury's file names: disp0<NAME>.pfm and time<NAME>.txt.
    #[arg(long, default_value = "depthkit", value_name = "NAME")]
    pub name: String,

    /// Colour map of disparity_color.png and stereo.png (jet, turbo, inferno, spectral,
    /// gray).
    #[arg(long, value_name = "CMAP", default_value = "jet")]
    pub color: Colormap,

    /// Ground-truth disparities (PFM, +inf where unknown) to score the result against:
    /// bad-1.0, bad-2.0, bad-4.0 (holes count as bad), average and RMS error, as Middlebury
    /// reports them. Default: the scene's disp0.pfm.
    #[arg(long, value_name = "GT.pfm")]
    pub eval: Option<PathBuf>,

    /// Score only where this mask is 255 (Middlebury's mask0nocc.png: non-occluded pixels).
    /// Default: the scene's mask0nocc.png.
    #[arg(long, value_name = "FILE")]
    pub mask: Option<PathBuf>,

    /// Also write points.ply: the depth as a point cloud (binary little-endian PLY; x right,
    /// y down, z forward in metres, the left camera's frame; colours from the left image;
    /// pixels without a disparity left out). Needs a calibration; the principal point is
    /// cam0's, or the image centre for --focal-px/--baseline-m (docs/point-clouds.md).
    #[arg(long, help_heading = "Point clouds")]
    pub ply: bool,

    /// Every N-th pixel along each axis becomes a point (1 = all).
    #[arg(long, default_value_t = 1, value_name = "N", requires = "ply", value_parser = clap::value_parser!(u32).range(1..), help_heading = "Point clouds")]
    pub ply_stride: u32,

    /// Leave out points farther than this (metres, along z).
    #[arg(long, value_name = "M", requires = "ply", help_heading = "Point clouds")]
    pub max_depth: Option<f64>,

    /// Aggregation directions: 8 (two passes over a stored volume) or 5 (one pass, little
    /// memory, faster, a little less accurate).
    #[arg(long, value_enum, default_value = "8")]
    pub paths: PathsArg,

    /// Penalty of a one-pixel disparity change between neighbours (in census bits, of 62).
    #[arg(long, default_value_t = SgmParams::default().p1)]
    pub p1: u16,

    /// Penalty of a larger disparity change (census bits; P1 ≤ P2 ≤ 2048).
    #[arg(long, default_value_t = SgmParams::default().p2)]
    pub p2: u16,

    /// Uniqueness margin in percent (OpenCV's uniquenessRatio); 0 turns it off.
    #[arg(long, default_value_t = SgmParams::default().uniqueness)]
    pub uniqueness: u8,

    /// Largest left-right disparity difference kept (pixels); a negative value turns the
    /// check off.
    #[arg(long, default_value_t = 2.0, allow_negative_numbers = true)]
    pub lr_max_diff: f32,

    /// Regions of at most this many pixels (of similar disparity) are removed; 0 turns the
    /// speckle filter off.
    #[arg(long, default_value_t = SgmParams::default().speckle_size)]
    pub speckle_size: usize,

    /// Disparity difference within a speckle region (pixels).
    #[arg(long, default_value_t = SgmParams::default().speckle_range)]
    pub speckle_range: f32,

    /// Threads (default: all cores).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,

    /// Replace outputs that already exist (only files depthkit wrote).
    #[arg(long)]
    pub overwrite: bool,

    /// Refuse images with more pixels than this (decompression-bomb guard).
    #[arg(long, default_value_t = ImageLimits::default().max_pixels, value_name = "N")]
    pub max_image_pixels: u64,

    /// No progress indication.
    #[arg(long, short)]
    pub quiet: bool,
}

/// `--paths`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PathsArg {
    /// The four axis directions and the four diagonals.
    #[value(name = "8")]
    Eight,
    /// →, ↓, ↘, ↙ and ← in one pass without a stored volume (OpenCV's default scheme).
    #[value(name = "5")]
    Five,
}

/// A disparity count as the kernels search it: rounded up to a multiple of 16.
fn rounded(n: usize) -> usize {
    n.div_ceil(16) * 16
}

/// The inputs after every check: nothing has been written yet.
struct Plan {
    left: PathBuf,
    right: PathBuf,
    calib: Option<Calibration>,
    gt: Option<(PathBuf, DisparityMap)>,
    mask: Option<PathBuf>,
    params: SgmParams,
}

/// The output files, by suffix.
fn targets(out: &Path, name: &str, depth: bool, scored: bool, ply: bool) -> Vec<PathBuf> {
    let mut names = vec![
        format!("disp0{name}.pfm"),
        format!("time{name}.txt"),
        "disparity.npy".into(),
        "disparity_color.png".into(),
        "disparity_16bit.png".into(),
        "stereo.png".into(),
    ];
    if depth {
        names.extend(["depth.npy".into(), "depth_16bit.png".into()]);
    }
    if scored {
        names.push("metrics.json".into());
    }
    if ply {
        names.push("points.ply".into());
    }
    names.into_iter().map(|n| out.join(n)).collect()
}

pub fn run(args: StereoArgs) -> anyhow::Result<Outcome> {
    let valid_name = !args.name.is_empty()
        && args.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
    anyhow::ensure!(
        valid_name,
        "--name {:?}: use letters, digits, '-' and '_' (it becomes disp0<NAME>.pfm)",
        fsutil::escape(&args.name)
    );
    let pool = thread_pool(args.threads)?;
    let out_canon = common::check_out_dir(&args.out, "--out")?;
    let plan = plan(&args)?;
    let (left, right) = stereo::load_pair(
        &plan.left,
        &plan.right,
        &ImageLimits { max_pixels: args.max_image_pixels, ..ImageLimits::default() },
    )?;
    let (w, h) = (left.width() as usize, left.height() as usize);
    let mut params = plan.params.clone();
    params.num_disp = match (args.max_disp, plan.calib.as_ref().and_then(|c| c.ndisp)) {
        (Some(n), _) => {
            anyhow::ensure!(n > 0, "--max-disp must be at least 1");
            anyhow::ensure!(
                rounded(n) <= w,
                "--max-disp {n}: a disparity range of {} is wider than the {w}-pixel-wide images",
                rounded(n)
            );
            n
        }
        (None, Some(n)) => {
            let c = plan.calib.as_ref().and_then(|c| c.source.clone()).unwrap_or_default();
            anyhow::ensure!(
                rounded(n) <= w,
                "{}: ndisp={n} is wider than the {w}-pixel-wide images",
                shown(&c)
            );
            n
        }
        (None, None) => 256.min(w / 16 * 16).max(16),
    };
    if let Some(c) = &plan.calib {
        c.check_size(w, h)?;
    }
    if let Some(m) = args.max_depth {
        anyhow::ensure!(m.is_finite() && m > 0.0, "--max-depth {m}: must be a positive distance");
    }
    anyhow::ensure!(
        !args.ply || plan.calib.is_some(),
        "--ply needs depth, and depth needs a calibration: give a scene folder with calib.txt, \
         --calib calib.txt, or --focal-px and --baseline-m"
    );
    if let Some((p, gt)) = &plan.gt {
        anyhow::ensure!(
            (gt.width, gt.height) == (w, h),
            "{}: the ground truth is {}×{}, the images are {w}×{h}",
            shown(p),
            gt.width,
            gt.height
        );
    }
    let mask = match &plan.mask {
        Some(p) => Some(stereo::read_mask(p, w, h)?),
        None => None,
    };
    common::check_memory("matching this pair", params.memory(w, h))?;
    let targets = targets(&args.out, &args.name, plan.calib.is_some(), plan.gt.is_some(), args.ply);
    check_targets(&targets, &[&plan.left, &plan.right], args.overwrite, &out_canon)?;
    let _ = fsutil::remove_stale_temporaries(&args.out);

    let bar = progress(args.quiet);
    let start = Instant::now();
    let mut stages: Vec<(stereo::Stage, Instant)> = Vec::new();
    let disp = pool.install(|| {
        stereo::match_stereo_with(&left, &right, &params, &mut |stage| {
            stages.push((stage, Instant::now()));
            bar.set_message(stage.name());
        })
    })?;
    let end = Instant::now();
    let seconds = (end - start).as_secs_f64();
    bar.finish_and_clear();
    let ends = stages.iter().skip(1).map(|s| s.1).chain([end]);
    let split: Vec<String> = stages
        .iter()
        .zip(ends)
        .map(|((stage, t0), t1)| {
            format!("{} {:.0} ms", stage.name(), (t1 - *t0).as_secs_f64() * 1e3)
        })
        .collect();
    eprintln!(
        "matched {w}×{h}, {} disparities, {} paths in {seconds:.3} s ({}, {} threads: {}); {:.1}% of pixels valid",
        params.disparities(),
        if params.paths == SgmPaths::Eight { 8 } else { 5 },
        stereo::sgm::kernel_name(),
        pool.current_num_threads(),
        split.join(", "),
        100.0 * disp.density()
    );
    let metrics = match &plan.gt {
        Some((_, gt)) => {
            let m = stereo::stereo_metrics(
                &disp,
                gt,
                mask.as_deref(),
                Some(params.disparities() as f32),
            )?;
            println!("{}", m.summary());
            Some(m)
        }
        None => None,
    };
    let cloud = match (&plan.calib, args.ply) {
        (Some(calib), true) => Some(point_cloud(&args, &plan, calib, &disp)?),
        _ => None,
    };
    write_outputs(
        &args,
        &plan,
        &disp,
        &left,
        seconds,
        metrics.as_ref(),
        plan.gt.as_ref().map(|g| &g.1),
        cloud.as_ref(),
    )?;
    eprintln!("wrote {} files to {}", targets.len(), shown(&args.out));
    Ok(Outcome::Success)
}

/// Resolves the inputs (scene folder or flags), reads the calibration and the ground truth.
fn plan(args: &StereoArgs) -> anyhow::Result<Plan> {
    let scene = args.scene.as_deref().map(MiddleburyScene::open).transpose()?;
    let (left, right) = match (&scene, &args.left, &args.right) {
        (Some(s), _, _) => (s.left.clone(), s.right.clone()),
        (None, Some(l), Some(r)) => (l.clone(), r.clone()),
        _ => anyhow::bail!("give a Middlebury scene folder, or --left and --right"),
    };
    for p in [&left, &right] {
        anyhow::ensure!(p.is_file(), "{}: no such file", shown(p));
    }
    let calib_file = args.calib.clone().or_else(|| scene.as_ref().map(|s| s.calib.clone()));
    let calib = match (&calib_file, args.focal_px, args.baseline_m) {
        (Some(p), _, _) => Some(Calibration::read_middlebury(p)?),
        (None, Some(f), Some(b)) => Some(
            Calibration::new(f, b, args.doffs.unwrap_or(0.0))
                .context("--focal-px / --baseline-m / --doffs")?,
        ),
        _ => None,
    };
    let gt_file = args.eval.clone().or_else(|| scene.as_ref().and_then(|s| s.gt.clone()));
    let gt = match gt_file {
        Some(p) => {
            let map = stereo::read_pfm(&p)?;
            Some((p, map))
        }
        None => None,
    };
    let mask_file = args.mask.clone().or_else(|| scene.as_ref().and_then(|s| s.mask.clone()));
    anyhow::ensure!(
        args.mask.is_none() || gt.is_some(),
        "--mask needs ground truth to score against (--eval, or a scene folder with disp0.pfm)"
    );
    let mask = mask_file.filter(|_| gt.is_some());
    let params = SgmParams {
        num_disp: 0,
        p1: args.p1,
        p2: args.p2,
        paths: match args.paths {
            PathsArg::Five => SgmPaths::Five,
            PathsArg::Eight => SgmPaths::Eight,
        },
        uniqueness: args.uniqueness,
        lr_max_diff: (args.lr_max_diff >= 0.0).then_some(args.lr_max_diff),
        speckle_size: args.speckle_size,
        speckle_range: args.speckle_range,
    };
    anyhow::ensure!(
        params.p1 <= params.p2 && params.p2 <= stereo::sgm::MAX_P2,
        "--p1 {} --p2 {}: need P1 ≤ P2 ≤ {}",
        params.p1,
        params.p2,
        stereo::sgm::MAX_P2
    );
    anyhow::ensure!(args.uniqueness < 100, "--uniqueness {}: must be below 100", args.uniqueness);
    anyhow::ensure!(args.speckle_range >= 0.0, "--speckle-range must be at least 0");
    Ok(Plan { left, right, calib, gt, mask, params })
}

fn thread_pool(threads: Option<usize>) -> anyhow::Result<rayon::ThreadPool> {
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
    let n = match threads {
        Some(0) => anyhow::bail!("--threads must be at least 1"),
        Some(n) if n > cores => {
            eprintln!(
                "warning: --threads {n} is more than this machine's {cores} cores; using {cores}"
            );
            cores
        }
        Some(n) => n,
        None => cores,
    };
    Ok(rayon::ThreadPoolBuilder::new().num_threads(n).build()?)
}

/// Refuses outputs that are inputs, or exist (without --overwrite, or not written by depthkit).
fn check_targets(
    targets: &[PathBuf],
    inputs: &[&Path],
    overwrite: bool,
    out_canon: &Path,
) -> anyhow::Result<()> {
    let inputs: Vec<PathBuf> =
        inputs.iter().filter_map(|p| std::fs::canonicalize(p).ok()).collect();
    for t in targets {
        let canon = out_canon.join(t.file_name().unwrap_or_default());
        anyhow::ensure!(!inputs.contains(&canon), "{} is an input; choose another --out", shown(t));
        if t.symlink_metadata().is_err() {
            continue;
        }
        anyhow::ensure!(overwrite, "{} already exists (pass --overwrite to replace it)", shown(t));
        anyhow::ensure!(
            is_own(t),
            "{} exists and was not written by depthkit; it is not replaced, even with --overwrite",
            shown(t)
        );
    }
    Ok(())
}

/// Whether `path` looks like a file this command wrote.
fn is_own(path: &Path) -> bool {
    if path.symlink_metadata().is_ok_and(|m| m.file_type().is_symlink()) {
        return false;
    }
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or_default();
    match ext {
        "pfm" => stereo::read_pfm(path).is_ok(),
        "txt" => std::fs::read_to_string(path).is_ok_and(|s| s.trim().parse::<f64>().is_ok()),
        "json" => std::fs::read_to_string(path)
            .is_ok_and(|s| serde_json::from_str::<StereoMetrics>(&s).is_ok()),
        _ => output::is_own_output(path),
    }
}

/// A spinner with the current stage, shown once matching has taken a second.
fn progress(quiet: bool) -> ProgressBar {
    let bar = ProgressBar::with_draw_target(None, ProgressDrawTarget::hidden());
    bar.set_style(
        ProgressStyle::with_template("stereo {spinner} {msg} [{elapsed}]")
            .unwrap_or_else(|_| ProgressStyle::default_spinner()),
    );
    if !quiet {
        let b = bar.clone();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_secs(1));
            if !b.is_finished() {
                b.set_draw_target(ProgressDrawTarget::stderr());
                b.enable_steady_tick(Duration::from_millis(120));
            }
        });
    }
    bar
}

#[allow(clippy::too_many_arguments)]
fn write_outputs(
    args: &StereoArgs,
    plan: &Plan,
    disp: &DisparityMap,
    left: &image::GrayImage,
    seconds: f64,
    metrics: Option<&StereoMetrics>,
    gt: Option<&DisparityMap>,
    cloud: Option<&(PointCloud, Vec<String>)>,
) -> anyhow::Result<()> {
    let (w, h) = (disp.width, disp.height);
    let out = &args.out;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create --out {}", shown(out)))?;
    // Encode the pictures before writing anything, so that a failure leaves no partial set.
    let valid = disp.valid();
    let colored = viz::colorize(&disp.data, w, h, args.color, None, Some(&valid))?;
    let figure = figure(left, &colored, disp, gt, metrics)?;
    let as_map = |data: Vec<f32>, kind| DepthMap { width: w, height: h, data, kind };
    stereo::write_pfm(disp, &out.join(format!("disp0{}.pfm", args.name)))?;
    fsutil::write_bytes_atomic(
        &out.join(format!("time{}.txt", args.name)),
        format!("{seconds:.6}\n").as_bytes(),
    )?;
    npy::write_npy_f32(&out.join("disparity.npy"), &[h, w], &disp.data)?;
    viz::save_png(&colored, &out.join("disparity_color.png"))?;
    output::write_png16(
        &as_map(disp.data.clone(), DepthKind::Relative),
        &out.join("disparity_16bit.png"),
    )?;
    figure.save(&out.join("stereo.png"))?;
    if let Some(c) = &plan.calib {
        let depth = disp.depth(c);
        npy::write_npy_f32(&out.join("depth.npy"), &[h, w], &depth)?;
        output::write_png16(&as_map(depth, DepthKind::Metric), &out.join("depth_16bit.png"))?;
    }
    if let Some(m) = metrics {
        let json = serde_json::to_string_pretty(m)? + "\n";
        fsutil::write_bytes_atomic(&out.join("metrics.json"), json.as_bytes())?;
    }
    if let Some((cloud, comments)) = cloud {
        geometry::write_ply(&out.join("points.ply"), cloud, comments)?;
    }
    Ok(())
}

/// The depth of every pixel with a disparity as a point in the left camera's frame, coloured
/// by the left image, with the PLY comments that say how it was made.
fn point_cloud(
    args: &StereoArgs,
    plan: &Plan,
    calib: &Calibration,
    disp: &DisparityMap,
) -> anyhow::Result<(PointCloud, Vec<String>)> {
    let limits = ImageLimits { max_pixels: args.max_image_pixels, ..ImageLimits::default() };
    let rgb = depthkit::load_rgb(&plan.left, &limits)?;
    let (w, h) = (disp.width as u32, disp.height as u32);
    let centre = ((f64::from(w) - 1.0) / 2.0, (f64::from(h) - 1.0) / 2.0);
    let (cx, cy) = calib.principal.unwrap_or(centre);
    let f = calib.focal_px;
    let camera =
        Intrinsics { fx: f, fy: f, cx, cy, width: w, height: h, distortion: Distortion::default() };
    let opts = CloudOptions {
        stride: args.ply_stride as usize,
        max_depth: args.max_depth.map(|m| m as f32),
    };
    let cloud = geometry::unproject(&disp.depth(calib), &rgb, &camera, &opts)?;
    let source = calib.source.as_deref().map_or_else(
        || "--focal-px/--baseline-m, principal point at the image centre".to_string(),
        |p| format!("{} (cam0)", shown(p)),
    );
    let comments = vec![
        format!(
            "source: stereo pair {} | {}",
            plan.left.file_name().map(|n| n.to_string_lossy()).unwrap_or_default(),
            plan.right.file_name().map(|n| n.to_string_lossy()).unwrap_or_default()
        ),
        "frame: left camera, x right, y down, z forward (OpenCV, COLMAP); units: metres".into(),
        format!("intrinsics: fx {f} fy {f} cx {cx} cy {cy} for {w}x{h}"),
        format!(
            "depth: Z = f * B / (d + doffs), B {} m, doffs {} px; camera: {source}",
            calib.baseline_m, calib.doffs
        ),
    ];
    Ok((cloud, comments))
}

/// Left image | disparity (| bad-2.0 error map: grey correct, red wrong, black unscored).
fn figure(
    left: &image::GrayImage,
    colored: &RgbImage,
    disp: &DisparityMap,
    gt: Option<&DisparityMap>,
    metrics: Option<&StereoMetrics>,
) -> anyhow::Result<Figure> {
    let rgb = image::DynamicImage::ImageLuma8(left.clone()).to_rgb8();
    let mut fig = Figure::new()
        .panel(Panel::new(rgb).title("Left image"))
        .panel(Panel::new(colored.clone()).title("Disparity (SGM)"));
    if let (Some(gt), Some(m)) = (gt, metrics) {
        let errors = RgbImage::from_fn(disp.width as u32, disp.height as u32, |x, y| {
            let i = y as usize * disp.width + x as usize;
            let (d, g) = (disp.data[i], gt.data[i]);
            if !g.is_finite() {
                image::Rgb([0, 0, 0])
            } else if d.is_finite() && (d - g).abs() <= 2.0 {
                image::Rgb([150, 150, 150])
            } else {
                image::Rgb([230, 30, 30])
            }
        });
        fig = fig.panel(Panel::new(errors).title(format!("Error > 2 px: {:.1}%", m.bad_2)));
    }
    Ok(fig)
}
