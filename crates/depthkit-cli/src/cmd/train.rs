//! `depthkit train`: train the tutorial's ResNet U-Net on a DIODE-format dataset.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use depthkit::models::resnet::ResNetDepth;
use depthkit::train::metrics::EpochRecord;
use depthkit::train::{
    self, Preset, Progress, StepInfo, StopReason, TrainConfig, TrainOptions, TrainSummary,
};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::cmd::common::DeviceArgs;
use crate::Outcome;

/// Train the tutorial's model (ResNet encoder + U-Net decoder, log-depth, MSE + 0.1·Huber on
/// valid pixels, Keras Adam) on a DIODE-format dataset.
///
/// The configuration is layered: the preset, then --config FILE, then the other flags.
/// RUN_DIR receives run.json (the configuration used, before the first step), last/ and
/// best/ checkpoints (each replaced as a whole, so a kill at any moment leaves a run that
/// resumes), metrics.csv and loss.png (updated every epoch). An existing RUN_DIR is refused
/// unless --resume. Ctrl-C or SIGTERM saves last/ after the current step and exits (130);
/// --resume continues exactly where it stopped.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Dataset folder: the DIODE root, a split (train/) or one domain (train/indoors). With
    /// --resume: the run's dataset at a new location (it must give the same samples).
    #[arg(long)]
    pub data: Option<PathBuf>,

    /// The run folder.
    #[arg(long)]
    pub out: PathBuf,

    /// Defaults for everything else: tutorial (ResNet50, ImageNet, 256², batch 32, 60 epochs),
    /// small (ResNet18, widths/4, 128², 6 epochs), tiny (ResNet18, widths/8, 64², batch 4,
    /// 16 epochs); small and tiny add flips, colour augmentation and a cosine learning rate.
    /// Default: the "preset" of --config, else tutorial.
    #[arg(long, value_enum)]
    pub preset: Option<PresetArg>,

    /// A JSON configuration file (an object of TrainConfig fields) over the preset; flags
    /// given on the command line override it.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,

    /// Epochs (with --resume: the new total).
    #[arg(long)]
    pub epochs: Option<u64>,

    /// Samples per step.
    #[arg(long)]
    pub batch_size: Option<usize>,

    /// Training height and width, a multiple of 32.
    #[arg(long)]
    pub img_size: Option<usize>,

    /// Fraction of the samples held out for validation.
    #[arg(long)]
    pub val_split: Option<f64>,

    /// Seed of the split, the shuffles and the initialisation.
    #[arg(long)]
    pub seed: Option<u64>,

    /// Encoder: resnet18, resnet34 or resnet50.
    #[arg(long, value_enum)]
    pub encoder: Option<EncoderArg>,

    /// Encoder weights: a hub id (timm/resnet50.tv_in1k), a .safetensors/.pth file or folder,
    /// or none (random initialisation).
    #[arg(long, value_name = "ID|PATH|none")]
    pub pretrained: Option<String>,

    /// Divides the decoder widths (1024…64) for small machines.
    #[arg(long)]
    pub width_scale: Option<usize>,

    /// Adam's learning rate.
    #[arg(long)]
    pub lr: Option<f64>,

    /// Average the loss over all pixels, as the tutorial does (default: valid pixels only).
    #[arg(long)]
    pub loss_all_pixels: bool,

    /// Random horizontal flips of training samples.
    #[arg(long)]
    pub flip: bool,

    /// Colour augmentation of training images (on in the small and tiny presets): Monodepth2's
    /// colour jitter (brightness, contrast and saturation ×[0.8, 1.2], hue ±0.1 turn) on half of
    /// the samples and a random permutation of the RGB channels on half of them, drawn per
    /// sample from --seed like the flips. Depth does not depend on colour; this keeps a small
    /// training set's colour coincidences (green ⇒ outdoor grass) from becoming depth cues.
    /// Finer settings: the "color" object of a --config file.
    #[arg(long, conflicts_with = "no_color_aug")]
    pub color_aug: bool,

    /// No colour augmentation (turns off the small and tiny presets' --color-aug).
    #[arg(long)]
    pub no_color_aug: bool,

    /// Loader threads (default: one per core).
    #[arg(long)]
    pub workers: Option<usize>,

    /// Continue the run in --out (its run.json gives the configuration; only --epochs,
    /// --workers and --data may be given).
    #[arg(long)]
    pub resume: bool,

    #[command(flatten)]
    pub device: DeviceArgs,

    /// No progress bars (the per-epoch lines are still printed).
    #[arg(long, short)]
    pub quiet: bool,
}

/// `--preset`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PresetArg {
    /// ResNet50 (ImageNet), full widths, 256², batch 32, 60 epochs.
    Tutorial,
    /// ResNet18 from scratch, widths / 4, 128², 6 epochs.
    Small,
    /// ResNet18 from scratch, widths / 8, 64², batch 4, 16 epochs.
    Tiny,
}

impl From<PresetArg> for Preset {
    fn from(p: PresetArg) -> Self {
        match p {
            PresetArg::Tutorial => Preset::Tutorial,
            PresetArg::Small => Preset::Small,
            PresetArg::Tiny => Preset::Tiny,
        }
    }
}

/// `--encoder`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EncoderArg {
    /// ResNet18.
    Resnet18,
    /// ResNet34.
    Resnet34,
    /// ResNet50 (the tutorial's).
    Resnet50,
}

impl From<EncoderArg> for ResNetDepth {
    fn from(e: EncoderArg) -> Self {
        match e {
            EncoderArg::Resnet18 => ResNetDepth::Resnet18,
            EncoderArg::Resnet34 => ResNetDepth::Resnet34,
            EncoderArg::Resnet50 => ResNetDepth::Resnet50,
        }
    }
}

/// The configuration: run.json when resuming, else preset ← --config ← flags. Everything is
/// checked here, before any work.
pub fn resolve_config(args: &TrainArgs) -> anyhow::Result<TrainConfig> {
    if args.resume {
        train::run::check_resumable(&args.out)?;
        let mut cfg = train::run::run_config(&args.out)?;
        let ignored = [
            ("--preset", args.preset.is_some()),
            ("--config", args.config.is_some()),
            ("--batch-size", args.batch_size.is_some()),
            ("--img-size", args.img_size.is_some()),
            ("--val-split", args.val_split.is_some()),
            ("--seed", args.seed.is_some()),
            ("--encoder", args.encoder.is_some()),
            ("--pretrained", args.pretrained.is_some()),
            ("--width-scale", args.width_scale.is_some()),
            ("--lr", args.lr.is_some()),
            ("--loss-all-pixels", args.loss_all_pixels),
            ("--flip", args.flip),
            ("--color-aug", args.color_aug),
            ("--no-color-aug", args.no_color_aug),
        ];
        let given: Vec<&str> = ignored.iter().filter(|(_, g)| *g).map(|(n, _)| *n).collect();
        anyhow::ensure!(
            given.is_empty(),
            "--resume takes the configuration from {}; only --epochs, --workers and --data may \
             be given, not {}",
            args.out.join(train::run::RUN_FILE).display(),
            given.join(", ")
        );
        if let Some(e) = args.epochs {
            cfg.epochs = e;
        }
        if let Some(w) = args.workers {
            cfg.workers = w;
        }
        if let Some(d) = &args.data {
            cfg.data = d.clone();
        }
        cfg.validate()?;
        return Ok(cfg);
    }
    let preset = args.preset.map(Preset::from);
    let mut cfg = match &args.config {
        Some(path) => TrainConfig::from_json_file_with(path, preset)?,
        None => TrainConfig::preset(preset.unwrap_or_default()),
    };
    if let Some(d) = &args.data {
        cfg.data = d.clone();
    }
    macro_rules! set {
        ($field:expr, $value:expr) => {
            if let Some(v) = $value {
                $field = v;
            }
        };
    }
    set!(cfg.epochs, args.epochs);
    set!(cfg.batch_size, args.batch_size);
    set!(cfg.img_size, args.img_size);
    set!(cfg.val_split, args.val_split);
    set!(cfg.seed, args.seed);
    set!(cfg.pretrained, args.pretrained.clone());
    set!(cfg.model.width_scale, args.width_scale);
    set!(cfg.adam.lr, args.lr);
    set!(cfg.workers, args.workers);
    if let Some(e) = args.encoder {
        cfg.model.encoder = e.into();
    }
    if args.loss_all_pixels {
        cfg.loss = depthkit::train::loss::LossMode::AllPixels;
    }
    if args.flip {
        cfg.flip = true;
    }
    if args.color_aug {
        cfg.color = depthkit::data::ColorAugment::STANDARD;
    }
    if args.no_color_aug {
        cfg.color = depthkit::data::ColorAugment::OFF;
    }
    anyhow::ensure!(
        !cfg.data.as_os_str().is_empty(),
        "--data is required (or \"data\" in the --config file)"
    );
    cfg.validate()?;
    Ok(cfg)
}

/// Progress bars: one for the epochs, one for the steps of the current epoch.
pub struct Bars {
    epochs: ProgressBar,
    steps: ProgressBar,
    _multi: MultiProgress,
}

impl Bars {
    /// Bars on stderr, hidden with `quiet` or when stderr is not a terminal.
    pub fn new(quiet: bool) -> Self {
        let multi = MultiProgress::new();
        if quiet {
            multi.set_draw_target(ProgressDrawTarget::hidden());
        }
        let style = |t: &str| {
            ProgressStyle::with_template(t).unwrap_or_else(|_| ProgressStyle::default_bar())
        };
        let epochs = multi.add(ProgressBar::new(0));
        epochs
            .set_style(style("epoch {pos}/{len} {bar:30} [{elapsed_precise}<{eta_precise}] {msg}"));
        let steps = multi.add(ProgressBar::new(0));
        steps.set_style(style(
            "  step {pos}/{len} {bar:30} [{elapsed_precise}<{eta_precise}] {msg}",
        ));
        epochs.enable_steady_tick(Duration::from_millis(500));
        Bars { epochs, steps, _multi: multi }
    }

    /// Prints a line above the bars.
    pub fn println(&self, line: &str) {
        self.epochs.suspend(|| eprintln!("{line}"));
    }

    /// Removes the bars.
    pub fn finish(&self) {
        self.steps.finish_and_clear();
        self.epochs.finish_and_clear();
    }
}

impl Progress for Bars {
    fn start(&mut self, first_epoch: u64, epochs: u64, _steps: usize) {
        self.epochs.set_length(epochs);
        self.epochs.set_position(first_epoch);
        self.epochs.reset_eta();
    }

    fn epoch_start(&mut self, epoch: u64, _epochs: u64, steps: usize) {
        self.epochs.set_position(epoch);
        self.steps.reset();
        self.steps.set_length(steps as u64);
        self.steps.set_message("");
    }

    fn step(&mut self, i: &StepInfo) {
        self.steps.set_position(i.step as u64);
        self.steps.set_message(format!(
            "loss {:.4} (mean {:.4}) · {:.1} img/s",
            i.loss, i.mean_loss, i.images_per_s
        ));
    }

    fn validation_start(&mut self, batches: usize) {
        self.steps.set_message(format!("validating ({batches} batches)"));
    }

    fn epoch_end(&mut self, r: &EpochRecord, best: bool) {
        self.epochs.set_position(r.epoch);
        self.epochs.set_message(format!("val loss {:.4}", r.val_loss));
        self.println(&format!(
            "epoch {:>3}: train loss {:.4}  val loss {:.4}  val MAE(log) {:.4}  AbsRel {:.4}  \
             δ1 {:.3}  ({:.1} s, {:.1} img/s){}",
            r.epoch,
            r.train_loss,
            r.val_loss,
            r.val_mae_log,
            r.val_abs_rel,
            r.val_delta1,
            r.seconds,
            r.images_per_s,
            if best { "  * best" } else { "" }
        ));
    }

    fn message(&mut self, text: &str) {
        self.println(text);
    }
}

/// The process-wide stop flag, set by the first Ctrl-C or SIGTERM (a second one exits at once).
pub fn stop_flag() -> Arc<AtomicBool> {
    crate::cmd::common::interrupt_flag("finishing the current step, then saving a checkpoint")
}

/// Runs the training with progress bars and the Ctrl-C handler.
pub fn run_training(
    cfg: &TrainConfig,
    out: &std::path::Path,
    resume: bool,
    device: candle::Device,
    quiet: bool,
) -> anyhow::Result<TrainSummary> {
    let opts = TrainOptions { device, resume, stop: Some(stop_flag()) };
    let mut bars = Bars::new(quiet);
    let result = train::train(cfg, out, &opts, &mut bars);
    bars.finish();
    result.with_context(|| format!("training into {}", out.display()))
}

pub fn run(args: TrainArgs) -> anyhow::Result<Outcome> {
    let cfg = resolve_config(&args)?;
    let device = args.device.device()?;
    eprintln!(
        "training {} + U-Net (widths / {}) at {}², batch {}, {} epochs, pretrained: {} → {}",
        cfg.model.encoder.name(),
        cfg.model.width_scale,
        cfg.img_size,
        cfg.batch_size,
        cfg.epochs,
        cfg.pretrained,
        args.out.display()
    );
    let summary = run_training(&cfg, &args.out, args.resume, device, args.quiet)?;
    report(&summary);
    Ok(match summary.stop {
        StopReason::Finished => Outcome::Success,
        StopReason::Interrupted => Outcome::Interrupted,
    })
}

/// Prints how the run ended.
pub fn report(s: &TrainSummary) {
    match s.stop {
        StopReason::Finished => eprintln!(
            "done: {} epoch(s), {} steps ({} train / {} val samples); run in {}",
            s.epochs_done,
            s.steps,
            s.train_samples,
            s.val_samples,
            s.run_dir.display()
        ),
        StopReason::Interrupted => eprintln!(
            "interrupted after {} step(s) ({} complete epoch(s)); checkpoint saved in {}; \
             continue with: depthkit train --out {} --resume",
            s.steps,
            s.epochs_done,
            s.run_dir.join(train::run::LAST_DIR).display(),
            s.run_dir.display()
        ),
    }
    if let Some(b) = s.best {
        eprintln!(
            "best epoch {}: val loss {:.4}, AbsRel {:.4}, δ1 {:.3} (checkpoint {})",
            b.epoch,
            b.val_loss,
            b.val_abs_rel,
            b.val_delta1,
            s.run_dir.join(train::run::BEST_DIR).display()
        );
    }
}
