//! `depthkit eval`: score a model, or saved predictions, on a DIODE-format dataset.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use depthkit::data::Domain;
use depthkit::eval::runner::{self, Selection, SourceSpec, Subset};
use depthkit::eval::{worst, AlignMode, DepthRange, EvalOptions, NonFinite, PredKind};
use depthkit::pipeline::LoadOptions;

use crate::cmd::common::{self, DeviceArgs};
use crate::Outcome;

/// The flags of `depthkit eval` (its help text is the `Eval` variant's doc in `main.rs`).
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Dataset folder: the DIODE root, a split (val/) or one domain (val/indoors); or a folder
    /// of sequences (`depthkit synth --sequence`), scored by --protocol video.
    #[arg(long, value_name = "DIR", required_unless_present = "stereo")]
    pub data: Option<PathBuf>,

    /// Score a stereo disparity map (PFM, +inf where invalid, e.g. `depthkit stereo`'s
    /// disp0<NAME>.pfm or another matcher's) against --gt, as Middlebury's evaldisp does:
    /// bad-1.0, bad-2.0, bad-4.0 (invalid pixels count as bad), average and RMS error, written
    /// to --report.
    #[arg(
        long,
        value_name = "DISP.pfm",
        requires = "gt",
        conflicts_with_all = ["data", "model", "pred_dir"],
        help_heading = "Stereo"
    )]
    pub stereo: Option<PathBuf>,

    /// Ground-truth disparities for --stereo (PFM, +inf where unknown; Middlebury's disp0.pfm).
    #[arg(long, value_name = "GT.pfm", requires = "stereo", help_heading = "Stereo")]
    pub gt: Option<PathBuf>,

    /// Score only where this mask is 255 (Middlebury's mask0nocc.png: non-occluded pixels).
    #[arg(long, value_name = "FILE", requires = "stereo", help_heading = "Stereo")]
    pub mask: Option<PathBuf>,

    /// Clip valid predicted disparities to [0, N] before scoring (evaldisp's maxdisp; the
    /// scene's ndisp).
    #[arg(long, value_name = "N", requires = "stereo", help_heading = "Stereo")]
    pub max_disp: Option<u32>,

    /// Model to run: a Depth Anything V2 hub id (optionally `@revision`), a local model folder
    /// or an original checkpoint, as for `predict` [default: depth-anything/Depth-Anything-V2-Small-hf
    /// unless --pred-dir is given].
    #[arg(long, short, value_name = "ID|DIR|RUN_DIR", conflicts_with = "pred_dir")]
    pub model: Option<String>,

    /// With a stereo-trained run as --model: Monodepth's flipped-image post-processing, as
    /// `predict --post-process` (two forward passes per image).
    #[arg(long, requires = "model")]
    pub post_process: bool,

    /// Score saved predictions instead of running a model: one <stem>.npy per image
    /// ([H, W] or [1, H, W]), anywhere below DIR (e.g. the output of `depthkit predict`).
    #[arg(long, value_name = "DIR")]
    pub pred_dir: Option<PathBuf>,

    /// What the saved predictions hold: depth (larger = farther) or disparity (larger = nearer,
    /// as relative Depth Anything models output).
    #[arg(long, value_enum, default_value = "depth", requires = "pred_dir")]
    pub pred_kind: PredKindArg,

    /// Which images: all, or the train / val part of the seeded split `train` uses.
    #[arg(long, value_enum, default_value = "all")]
    pub subset: SubsetArg,

    /// Validation fraction of the split, with --subset train|val [default: 0.2].
    #[arg(long, value_name = "F")]
    pub val_split: Option<f64>,

    /// Seed of the dataset order and of the split [default: 42].
    #[arg(long, value_name = "S")]
    pub seed: Option<u64>,

    /// Domains to score, comma-separated (default: all).
    #[arg(long, value_delimiter = ',', value_name = "LIST")]
    pub domains: Vec<String>,

    /// Alignment before scoring: auto (none for metric models, lsq-disparity for relative ones),
    /// none, median (scale), lsq-depth or lsq-disparity (least-squares scale and shift).
    #[arg(long, value_enum, default_value = "auto")]
    pub align: AlignArg,

    /// image: every image alone (one alignment per image); video: the sequences below --data
    /// (each a folder with a sequence.json, as `depthkit synth --sequence` writes), with one
    /// alignment per sequence over all its frames, the per-frame metrics and the temporal
    /// alignment error TAE (Video Depth Anything's benchmark: each frame's aligned depth
    /// reprojected into the next with the true poses, both ways; docs/video.md); auto: video
    /// when --data holds a sequence.json.
    #[arg(long, value_enum, default_value = "auto")]
    pub protocol: ProtocolArg,

    /// Smallest scored ground-truth depth, metres (DIODE's scanner range starts at 0.6 m).
    #[arg(long, default_value_t = 0.6, value_name = "M")]
    pub min_depth: f32,

    /// Largest scored ground-truth depth, metres; predictions are clamped to the range.
    #[arg(long, default_value_t = 350.0, value_name = "M")]
    pub max_depth: f32,

    /// Where to write the JSON report (every number, the options, the model and the dataset).
    #[arg(long, default_value = "report.json", value_name = "FILE")]
    pub report: PathBuf,

    /// Also draw the N worst images by AbsRel (image | ground truth | prediction | error) into
    /// worst.png next to the report.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    pub worst: Option<u64>,

    /// NaN or infinite predicted values: error (the image fails, naming the file), or mask
    /// (those pixels are left out of the score; the report counts them per image).
    #[arg(long, value_enum, default_value = "error")]
    pub nonfinite: NonFiniteArg,

    /// Replace an existing report (and worst.png).
    #[arg(long)]
    pub overwrite: bool,

    #[command(flatten)]
    pub device: DeviceArgs,

    #[command(flatten)]
    pub dtype: common::DtypeArgs,

    /// Do not show a progress bar.
    #[arg(long, short)]
    pub quiet: bool,
}

/// `--pred-kind`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PredKindArg {
    /// Depth: larger is farther.
    Depth,
    /// Disparity-like: larger is nearer.
    Disparity,
}

/// `--nonfinite`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum NonFiniteArg {
    /// A NaN or infinite prediction is an error.
    Error,
    /// Leave such pixels out and count them.
    Mask,
}

/// `--subset`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SubsetArg {
    /// Every image.
    All,
    /// The training part of the seeded split.
    Train,
    /// The validation part of the seeded split.
    Val,
}

/// `--protocol`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ProtocolArg {
    /// video when --data holds a sequence.json, else image.
    Auto,
    /// One alignment per image.
    Image,
    /// One alignment per sequence, and the TAE.
    Video,
}

/// `--align`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum AlignArg {
    /// none for metric models, lsq-disparity for relative ones.
    Auto,
    /// Score as predicted.
    None,
    /// Median scaling.
    Median,
    /// Least-squares scale and shift in depth.
    LsqDepth,
    /// Least-squares scale and shift in disparity (MiDaS / Depth Anything).
    LsqDisparity,
}

impl From<AlignArg> for AlignMode {
    fn from(a: AlignArg) -> Self {
        match a {
            AlignArg::Auto => AlignMode::Auto,
            AlignArg::None => AlignMode::None,
            AlignArg::Median => AlignMode::Median,
            AlignArg::LsqDepth => AlignMode::LsqDepth,
            AlignArg::LsqDisparity => AlignMode::LsqDisparity,
        }
    }
}

/// Where `--worst` writes its figure: `worst.png` in the report's folder (the current folder
/// for a bare file name).
fn worst_path(report: &Path) -> PathBuf {
    match report.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir.join("worst.png"),
        _ => PathBuf::from("worst.png"),
    }
}

/// Runs `depthkit eval`.
pub fn run(args: EvalArgs) -> anyhow::Result<Outcome> {
    if let Some(disp) = &args.stereo {
        return run_stereo(&args, disp);
    }
    let Some(data) = args.data.as_deref() else {
        anyhow::bail!("--data DIR is required (or --stereo DISP.pfm --gt GT.pfm)");
    };
    // Flags first, then outputs, then the (slow) work.
    let range =
        DepthRange::new(args.min_depth, args.max_depth).context("--min-depth / --max-depth")?;
    let domains = args
        .domains
        .iter()
        .map(|d| d.parse::<Domain>())
        .collect::<Result<Vec<_>, _>>()
        .context("parsing --domains")?;
    if let Some(f) = args.val_split {
        anyhow::ensure!((0.0..=1.0).contains(&f), "--val-split must be in [0, 1], got {f}");
    }
    let worst_file = args.worst.map(|_| worst_path(&args.report));
    check_report(&args.report, args.overwrite, worst_file.as_deref())?;

    let spec = match &args.pred_dir {
        Some(dir) => SourceSpec::PredDir {
            dir: dir.clone(),
            kind: match args.pred_kind {
                PredKindArg::Depth => PredKind::Depth,
                PredKindArg::Disparity => PredKind::Disparity,
            },
        },
        None => {
            let device = args.device.device()?;
            let precision = args.dtype.precision();
            SourceSpec::Model {
                spec: args.model.clone().unwrap_or_else(|| common::DEFAULT_MODEL.to_string()),
                load: LoadOptions { device, precision, ..LoadOptions::default() },
                post_process: args.post_process,
            }
        }
    };
    let load_start = Instant::now();
    let source = runner::open_source(&spec).with_context(|| match &spec {
        SourceSpec::Model { spec, .. } => format!("loading model {spec}"),
        SourceSpec::PredDir { dir, .. } => format!("reading predictions in {}", dir.display()),
    })?;
    let load_time = load_start.elapsed();

    let video = match args.protocol {
        ProtocolArg::Video => true,
        ProtocolArg::Image => false,
        ProtocolArg::Auto => depthkit::data::sequence::has_sequences(data),
    };
    if video {
        return run_video(&args, data, range, &domains, source.as_ref(), worst_file.as_deref());
    }

    let defaults = Selection::default();
    let (run_val_split, run_seed) =
        source.split_defaults().unwrap_or((defaults.val_split, defaults.seed));
    let subset = match args.subset {
        SubsetArg::All => Subset::All,
        SubsetArg::Train => Subset::Train,
        SubsetArg::Val => Subset::Val,
    };
    let selection = Selection {
        subset,
        domains,
        val_split: args.val_split.unwrap_or(run_val_split),
        seed: args.seed.unwrap_or(run_seed),
    };
    let (samples, warnings) = runner::select_samples(data, &selection)
        .with_context(|| format!("reading the dataset {}", data.display()))?;
    for w in &warnings {
        eprintln!("warning: {w}");
    }

    let mut opts = EvalOptions::new(data);
    opts.range = range;
    opts.align = args.align.into();
    opts.subset = subset.as_str().to_string();
    opts.nonfinite = match args.nonfinite {
        NonFiniteArg::Error => NonFinite::Error,
        NonFiniteArg::Mask => NonFinite::Mask,
    };
    opts.domains = selection.domains.iter().map(|d| d.as_str().to_string()).collect();
    if subset != Subset::All {
        opts.val_split = Some(selection.val_split);
        opts.seed = Some(selection.seed);
    }

    let progress = common::progress_bar(samples.len() as u64, "eval", args.quiet);
    let start = Instant::now();
    let result = runner::evaluate_source(&samples, source.as_ref(), &opts, |n| {
        progress.set_position(n as u64)
    });
    progress.finish_and_clear();
    let report = result?;
    let elapsed = start.elapsed();

    report.write_json(&args.report)?;
    print!("{}", report.format_table());
    let masked: u64 = report.images.iter().map(|i| i.nonfinite_pixels).sum();
    if masked > 0 {
        let images = report.images.iter().filter(|i| i.nonfinite_pixels > 0).count();
        eprintln!(
            "warning: {masked} valid pixel(s) in {images} image(s) had NaN or infinite \
             predictions and were left out (--nonfinite mask)"
        );
    }
    eprintln!(
        "{} image(s) scored in {:.2} s ({}{}); report written to {}",
        report.overall.n_images,
        elapsed.as_secs_f64(),
        if args.pred_dir.is_some() { "saved predictions " } else { "model " },
        if args.pred_dir.is_some() {
            source.id()
        } else {
            format!("{} loaded in {:.2} s", source.id(), load_time.as_secs_f64())
        },
        args.report.display()
    );
    if let (Some(n), Some(path)) = (args.worst, &worst_file) {
        let n = usize::try_from(n).unwrap_or(usize::MAX);
        let drawn = worst::write_worst_figure(&report, &samples, source.as_ref(), n, path)
            .with_context(|| format!("drawing the worst images into {}", path.display()))?;
        eprintln!("worst {drawn} image(s) by AbsRel drawn in {}", path.display());
    }
    Ok(Outcome::Success)
}

/// `depthkit eval` under the video protocol: the sequences below `data`.
fn run_video(
    args: &EvalArgs,
    data: &Path,
    range: DepthRange,
    domains: &[Domain],
    source: &dyn runner::DepthSource,
    worst_file: Option<&Path>,
) -> anyhow::Result<Outcome> {
    anyhow::ensure!(
        args.subset == SubsetArg::All && args.val_split.is_none(),
        "--subset and --val-split choose images of the image protocol; the video protocol \
         scores whole sequences (pass --protocol image to score frames one by one)"
    );
    let mut seqs = depthkit::data::sequence::find_sequences(data)
        .with_context(|| format!("reading the sequences in {}", data.display()))?;
    anyhow::ensure!(
        !seqs.is_empty(),
        "{}: no sequence.json found (the video protocol scores `depthkit synth --sequence` \
         folders)",
        depthkit::fsutil::shown(data)
    );
    if !domains.is_empty() {
        seqs.retain(|s| domains.contains(&s.domain));
        anyhow::ensure!(!seqs.is_empty(), "no sequence of the --domains asked for");
    }
    let frames: usize = seqs.iter().map(|s| s.frames.len()).sum();
    if !args.quiet {
        eprintln!(
            "video protocol: {} sequence(s), {frames} frame(s); one alignment per sequence",
            seqs.len()
        );
    }
    let mut opts = EvalOptions::new(data);
    opts.range = range;
    opts.align = args.align.into();
    opts.nonfinite = match args.nonfinite {
        NonFiniteArg::Error => NonFinite::Error,
        NonFiniteArg::Mask => NonFinite::Mask,
    };
    opts.domains = domains.iter().map(|d| d.as_str().to_string()).collect();
    let progress = common::progress_bar(frames as u64, "eval", args.quiet);
    let start = Instant::now();
    let result = depthkit::eval::evaluate_sequences(&seqs, source, &opts, |n| {
        progress.set_position(n as u64)
    });
    progress.finish_and_clear();
    let report = result?;
    report.write_json(&args.report)?;
    print!("{}", report.format_table());
    eprintln!(
        "{} frame(s) of {} sequence(s) scored in {:.2} s ({}); report written to {}",
        report.overall.n_images,
        seqs.len(),
        start.elapsed().as_secs_f64(),
        source.id(),
        args.report.display()
    );
    if let (Some(n), Some(path)) = (args.worst, worst_file) {
        let samples: Vec<_> =
            seqs.iter().flat_map(|s| s.frames.iter().map(|f| f.sample.clone())).collect();
        let n = usize::try_from(n).unwrap_or(usize::MAX);
        let drawn = worst::write_worst_figure(&report, &samples, source, n, path)
            .with_context(|| format!("drawing the worst images into {}", path.display()))?;
        eprintln!("worst {drawn} frame(s) by AbsRel drawn in {}", path.display());
    }
    Ok(Outcome::Success)
}

/// The report (and the worst-images figure) may be written: its folder exists and is
/// writable, it is not a folder, and nothing is there unless --overwrite.
fn check_report(report: &Path, overwrite: bool, worst: Option<&Path>) -> anyhow::Result<()> {
    let report_dir = match report.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    common::check_out_dir(&report_dir, "the --report folder")?;
    anyhow::ensure!(
        !report.is_dir(),
        "--report {} is a folder; name a file",
        depthkit::fsutil::shown(report)
    );
    if !overwrite {
        for path in std::iter::once(report).chain(worst) {
            anyhow::ensure!(
                !path.exists(),
                "{} already exists (pass --overwrite to replace it)",
                path.display()
            );
        }
    }
    Ok(())
}

/// `depthkit eval --stereo DISP.pfm --gt GT.pfm`: the Middlebury metrics of one disparity map,
/// printed and written to --report.
fn run_stereo(args: &EvalArgs, disp: &Path) -> anyhow::Result<Outcome> {
    use depthkit::fsutil::{self, shown};
    use depthkit::stereo;
    let gt_path = args.gt.as_deref().context("--stereo needs --gt GT.pfm")?;
    check_report(&args.report, args.overwrite, None)?;
    let pred = stereo::read_pfm(disp)?;
    let gt = stereo::read_pfm(gt_path)?;
    anyhow::ensure!(
        (pred.width, pred.height) == (gt.width, gt.height),
        "{} is {}×{}, but the ground truth {} is {}×{}",
        shown(disp),
        pred.width,
        pred.height,
        shown(gt_path),
        gt.width,
        gt.height
    );
    let mask = match &args.mask {
        Some(p) => Some(stereo::read_mask(p, gt.width, gt.height)?),
        None => None,
    };
    let m = stereo::stereo_metrics(&pred, &gt, mask.as_deref(), args.max_disp.map(|n| n as f32))?;
    println!("{}", m.summary());
    let report = serde_json::json!({
        "disparity": disp.display().to_string(),
        "ground_truth": gt_path.display().to_string(),
        "mask": args.mask.as_ref().map(|p| p.display().to_string()),
        "max_disp": args.max_disp,
        "metrics": m,
    });
    let json = serde_json::to_string_pretty(&report)? + "\n";
    fsutil::write_bytes_atomic(&args.report, json.as_bytes())?;
    if !args.quiet {
        eprintln!("wrote {}", shown(&args.report));
    }
    Ok(Outcome::Success)
}
