//! `depthkit demo`: the whole tutorial offline, on a synthetic DIODE-format dataset.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use depthkit::data::diode::{self, DiodeIndex, ScanOptions};
use depthkit::data::synth::{generate, SynthConfig};
use depthkit::data::Domain;
use depthkit::eval::{evaluate_samples, mean_log_depth, AccumulatedMetrics, DepthMetrics};
use depthkit::pipeline::DepthMap;
use depthkit::train::{
    Preset, StopReason, TrainConfig, TrainOptions, TrainedModel, WhichCheckpoint,
};
use depthkit::viz::{self, ColorBar, Colormap, Figure, Panel, RgbImage};
use depthkit::{fsutil, output};

use crate::cmd::common::DeviceArgs;
use crate::cmd::train_progress;
use crate::Outcome;

/// Run the tutorial end to end with no network and no dataset: synthesise a small DIODE-format
/// set, draw three samples, train the tiny preset, evaluate it on the validation split against
/// the mean-log-depth baseline, predict a held-out image, and leave the figures, curves,
/// metrics and a summary in --out. A few minutes on two cores.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output folder (must not exist, or be empty).
    #[arg(long, default_value = "demo-out")]
    pub out: PathBuf,

    /// Synthetic scenes per domain (4 views each, indoors and outdoor). 64 gives 410 training
    /// and 102 validation images; with 32 the 2× learning bar held on some data seeds only.
    #[arg(long, default_value_t = 64)]
    pub scenes: usize,

    /// Epochs (default: the tiny preset's).
    #[arg(long)]
    pub epochs: Option<u64>,

    #[command(flatten)]
    pub device: DeviceArgs,

    /// No progress bars.
    #[arg(long, short)]
    pub quiet: bool,
}

/// The tutorial's prediction figure: "Original Image" | "Predicted Depth Map" (jet, with a
/// colour bar in metres).
pub fn prediction_figure(image: &RgbImage, depth: &DepthMap) -> anyhow::Result<Figure> {
    let (lo, hi) = depth.range().unwrap_or((0.0, 1.0));
    let colored =
        viz::colorize(&depth.data, depth.width, depth.height, Colormap::Jet, Some((lo, hi)), None)?;
    Ok(Figure::new()
        .panel(Panel::new(image.clone()).title("Original Image"))
        .panel(
            Panel::new(colored)
                .title("Predicted Depth Map")
                .colorbar(ColorBar::new(Colormap::Jet, lo, hi).unit("m").label("depth")),
        )
        .panel_height(image.height().clamp(192, 512)))
}

fn metric_line(name: &str, m: &DepthMetrics) -> String {
    format!(
        "| {name} | {:.4} | {:.4} | {:.3} | {:.4} | {:.3} | {:.3} | {:.3} |",
        m.abs_rel, m.sq_rel, m.rmse, m.rmse_log, m.d1, m.d2, m.d3
    )
}

fn write_text(path: &Path, text: &str) -> anyhow::Result<()> {
    fsutil::write_bytes_atomic(path, text.as_bytes())?;
    Ok(())
}

pub fn run(args: DemoArgs) -> anyhow::Result<Outcome> {
    let t0 = Instant::now();
    // Every flag is checked before anything is written, so that a refused run leaves nothing
    // behind that would block the next one.
    match std::fs::metadata(&args.out) {
        Ok(m) if !m.is_dir() => {
            anyhow::bail!("--out {} is a file, not a folder", fsutil::shown(&args.out))
        }
        Ok(_) => {
            let mut rd = std::fs::read_dir(&args.out)
                .with_context(|| format!("reading --out {}", fsutil::shown(&args.out)))?;
            anyhow::ensure!(
                rd.next().is_none(),
                "{} exists and is not empty; choose a new --out (the demo never overwrites)",
                fsutil::shown(&args.out)
            );
        }
        Err(_) => {}
    }
    let out = &args.out;
    let data = out.join("data");
    let mut cfg = TrainConfig { data: data.clone(), ..TrainConfig::preset(Preset::Tiny) };
    if let Some(e) = args.epochs {
        cfg.epochs = e;
    }
    cfg.validate().context("--epochs")?;
    anyhow::ensure!(
        (1..=4096).contains(&args.scenes),
        "--scenes must be from 1 to 4096, got {}",
        args.scenes
    );
    let device = args.device.device()?;

    // 1. A synthetic DIODE-format dataset.
    let synth = SynthConfig {
        out: data.clone(),
        split: "train".into(),
        domains: Domain::ALL.to_vec(),
        scenes: args.scenes,
        scans_per_scene: 1,
        images_per_scan: 4,
        width: 128,
        height: 96,
        seed: 42,
    };
    synth.validate().context("--scenes")?;
    eprintln!(
        "[1/5] synthesising {} DIODE-format samples into {}",
        synth.sample_count(),
        data.display()
    );
    let report = generate(&synth)?;

    // 2. Three samples, as the tutorial shows them.
    eprintln!("[2/5] drawing three samples into {}", out.join("samples").display());
    let (index, _) = DiodeIndex::scan_with(&data, &ScanOptions { seed: 42, ..Default::default() })?;
    for sample in index.samples().iter().take(3) {
        let figure = depthkit::data::sample_figure(&diode::load_raw(sample)?)?;
        figure.save(&out.join("samples").join(format!("{}.png", sample.stem)))?;
    }

    // 3. Train the tiny preset.
    let run_dir = out.join("run");
    eprintln!(
        "[3/5] training the tiny preset ({} + U-Net widths/{}, {}², batch {}, {} epochs) into {}",
        cfg.model.encoder.name(),
        cfg.model.width_scale,
        cfg.img_size,
        cfg.batch_size,
        cfg.epochs,
        run_dir.display()
    );
    let train_start = Instant::now();
    let opts = TrainOptions {
        device: device.clone(),
        resume: false,
        stop: Some(train_progress::stop_flag()),
    };
    let summary = train_progress::train_with_progress(&cfg, &run_dir, &opts, args.quiet)?;
    let train_secs = train_start.elapsed().as_secs_f64();
    if summary.stop == StopReason::Interrupted {
        train_progress::report(&summary);
        return Ok(Outcome::Interrupted);
    }

    // 4. Evaluate on the validation split against the mean-log-depth baseline.
    eprintln!("[4/5] evaluating on the validation split at full resolution");
    let (index, _) =
        DiodeIndex::scan_with(&data, &ScanOptions { seed: cfg.seed, ..Default::default() })?;
    let (train_s, val_s) = diode::split(index.samples(), cfg.val_split, cfg.seed)?;
    let baseline = mean_log_depth(&train_s, &cfg.preprocess())?;
    let model = TrainedModel::load_with(&run_dir, WhichCheckpoint::BestOrLast, &device)?;
    let eval = evaluate_samples(&model, &val_s, baseline)?;
    #[derive(serde::Serialize)]
    struct EvalJson<'a> {
        samples: usize,
        checkpoint: &'a Path,
        model: &'a AccumulatedMetrics,
        baseline_log_depth: f64,
        baseline_depth_m: f64,
        baseline: &'a AccumulatedMetrics,
    }
    let json = serde_json::to_string_pretty(&EvalJson {
        samples: val_s.len(),
        checkpoint: model.checkpoint(),
        model: &eval.model,
        baseline_log_depth: baseline,
        baseline_depth_m: baseline.exp(),
        baseline: &eval.baseline,
    })?;
    write_text(&out.join("evaluation.json"), &(json + "\n"))?;

    // 5. Predict a held-out image (a scene of another seed, never seen in training).
    eprintln!("[5/5] predicting a held-out image");
    let held = out.join("heldout");
    generate(&SynthConfig {
        out: held.clone(),
        split: "test".into(),
        domains: vec![Domain::Indoors],
        scenes: 1,
        scans_per_scene: 1,
        images_per_scan: 1,
        width: 256,
        height: 192,
        seed: 2024,
    })?;
    let (held_index, _) = DiodeIndex::scan(&held)?;
    let sample = held_index.samples().first().context("the held-out set is empty")?;
    let raw = diode::load_raw(sample)?;
    let depth = model.predict(&raw.image)?;
    prediction_figure(&raw.image, &depth)?.save(&out.join("prediction.png"))?;
    output::write_npy(&depth, &out.join("prediction.npy"))?;

    // Summary.
    let ratio = eval.baseline.mean.abs_rel / eval.model.mean.abs_rel;
    let mut s = String::new();
    let _ = writeln!(s, "# depthkit demo\n");
    let _ = writeln!(
        s,
        "{} synthetic samples ({}×{}, {:.0}% valid pixels): {} train / {} validation.\n",
        report.samples,
        synth.width,
        synth.height,
        report.valid_fraction * 100.0,
        summary.train_samples,
        summary.val_samples
    );
    let _ = writeln!(
        s,
        "Tiny preset: {} + U-Net (widths / {}), {}², batch {}, {} epochs, random init{}{}; \
         trained in {train_secs:.0} s.\n",
        cfg.model.encoder.name(),
        cfg.model.width_scale,
        cfg.img_size,
        cfg.batch_size,
        cfg.epochs,
        if cfg.flip { ", flips" } else { "" },
        if cfg.color.is_active() { ", colour augmentation" } else { "" }
    );
    let _ = writeln!(s, "## Curves (run/metrics.csv, run/loss.png)\n");
    let _ = writeln!(s, "| epoch | train loss | val loss | val MAE (log) | val AbsRel | val δ1 |");
    let _ = writeln!(s, "|---|---|---|---|---|---|");
    for r in &summary.history {
        let _ = writeln!(
            s,
            "| {} | {:.4} | {:.4} | {:.4} | {:.4} | {:.3} |",
            r.epoch, r.train_loss, r.val_loss, r.val_mae_log, r.val_abs_rel, r.val_delta1
        );
    }
    let _ = writeln!(
        s,
        "\n## Validation at full resolution (evaluation.json; checkpoint {}, epoch {})\n",
        model.checkpoint().display(),
        model.epoch()
    );
    let _ = writeln!(s, "| prediction | AbsRel | SqRel | RMSE | RMSE log | δ1 | δ2 | δ3 |");
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
    let _ = writeln!(s, "{}", metric_line("tiny model", &eval.model.mean));
    let _ = writeln!(
        s,
        "{}",
        metric_line(&format!("baseline: {:.2} m everywhere", baseline.exp()), &eval.baseline.mean)
    );
    let _ = writeln!(
        s,
        "\nAbsRel is {ratio:.2}× better than the mean-log-depth baseline (mean over {} images).\n",
        eval.model.n_images
    );
    let _ = writeln!(s, "## Files\n");
    let _ = writeln!(s, "- `data/`: the synthetic dataset; `samples/`: three samples (Image | Raw Depth Map | Masked Depth Map)");
    let _ = writeln!(s, "- `run/`: run.json, last/ and best/ checkpoints, metrics.csv, loss.png");
    let _ = writeln!(
        s,
        "- `prediction.png`, `prediction.npy`: the held-out image and its predicted depth (metres)"
    );
    let _ =
        writeln!(s, "- `evaluation.json`: the validation metrics of the model and of the baseline");
    let _ = writeln!(s, "\nTotal time {:.0} s.", t0.elapsed().as_secs_f64());
    write_text(&out.join("summary.md"), &s)?;
    println!("{s}");
    Ok(Outcome::Success)
}
