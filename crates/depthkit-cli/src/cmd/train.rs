//! `depthkit train`: train the tutorial's ResNet U-Net, or fine-tune Depth Anything V2
//! (`--model`), on a DIODE-format dataset.

use std::path::PathBuf;

use clap::Args;
use depthkit::models::resnet::ResNetDepth;
use depthkit::run_dir::RUN_FILE;
use depthkit::train::{self, Preset, StopReason, TrainConfig, TrainOptions};

use crate::cmd::common::DeviceArgs;
use crate::cmd::train_progress;
use crate::Outcome;

/// Train the tutorial's model (ResNet encoder + U-Net decoder, log-depth, MSE + 0.1·Huber on
/// valid pixels, Keras Adam) on a DIODE-format dataset, or, with --model, fine-tune Depth
/// Anything V2: metric (the official recipe: SiLog, AdamW with the decoder at 10× the encoder's
/// rate, polynomial decay, flips, 518² crops) or relative (MiDaS's scale-and-shift-invariant
/// loss). Each checkpoint folder of a fine-tuning is also a Hugging Face model folder
/// (config.json, model.safetensors, preprocessor_config.json) for depthkit predict/eval
/// --model and transformers.
///
/// With --supervision stereo the U-Net learns depth from rectified stereo pairs without ever
/// reading depth (Monodepth: it predicts both views' disparities from the left image and is
/// trained by how well each view, warped by them, rebuilds the other; docs/self-supervised.md).
/// --data is then the root of a stereo dataset (depthkit synth --stereo B): the left views,
/// their right views at the same paths below right/, and stereo.json (baseline, focal length),
/// which the run records, so that predict/eval --model RUN_DIR give metres from one image.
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

    /// Training height and width: a multiple of 32 for the U-Net; for --model the side of the
    /// square crop, a multiple of 14 (518).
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

    /// Adam's learning rate (for --model: AdamW's, the encoder's; default 5e-6).
    #[arg(long)]
    pub lr: Option<f64>,

    /// Fine-tune Depth Anything V2 from this checkpoint: a hub id
    /// (depth-anything/Depth-Anything-V2-Small-hf), a model folder, or an original .pth /
    /// .safetensors file. Defaults become the official recipe's (see --target).
    #[arg(long, value_name = "ID|DIR|FILE")]
    pub model: Option<String>,

    /// With --model: metric (depth in metres, sigmoid × --max-depth head, SiLog loss; the
    /// default) or relative (disparity up to scale and shift, MiDaS's SSI loss).
    #[arg(long, value_enum, requires = "model")]
    pub target: Option<TargetArg>,

    /// With --model: the metric head's maximum and the largest depth trained on, metres (20).
    #[arg(long, requires = "model")]
    pub max_depth: Option<f64>,

    /// With --model: the smallest depth trained on, metres (0.001).
    #[arg(long, requires = "model")]
    pub min_depth: Option<f64>,

    /// With --model: the decoder's learning rate as a multiple of --lr (10).
    #[arg(long, requires = "model")]
    pub head_lr_mult: Option<f64>,

    /// AdamW's decoupled weight decay (for --model; 0.01).
    #[arg(long, requires = "model")]
    pub weight_decay: Option<f64>,

    /// With --model: train the neck and head only, the encoder stays as loaded.
    #[arg(long, requires = "model")]
    pub freeze_encoder: bool,

    /// With --model: keep only each encoder layer's input for the backward and run the layer
    /// again there (activation recomputation): far less memory for Base and Large, about a
    /// third more encoder compute per step. See docs/fine-tuning.md for what fits.
    #[arg(long, requires = "model")]
    pub recompute: bool,

    /// With --model: start from all of the checkpoint's tensors (the default) or from its
    /// encoder only, the decoder initialised as PyTorch does (what the official script does).
    #[arg(long, value_enum, requires = "model")]
    pub init_from: Option<InitArg>,

    /// What the U-Net learns from: depth (the default: log-depth targets, MSE + 0.1·Huber) or
    /// stereo (self-supervised from rectified image pairs, Monodepth's appearance,
    /// smoothness and left-right consistency loss; the depth files are read only to report
    /// validation AbsRel/δ1, in metres through the rig with no alignment).
    #[arg(long, value_enum, conflicts_with = "model")]
    pub supervision: Option<SupervisionArg>,

    /// With --supervision stereo: the disparity heads' largest value, a fraction of the image
    /// width (max-disp · sigmoid; Monodepth's 0.3). Lower it for a rig whose disparities are
    /// all small (a short baseline, far scenes).
    #[arg(long, value_name = "FRACTION")]
    pub max_disp: Option<f64>,

    /// With --supervision stereo: score every disparity scale at the training size
    /// (Monodepth2's multi-scale estimation): the ½, ¼ and ⅛ disparities are resized
    /// bilinearly to the images' size before the warps, so their appearance and left-right
    /// terms compare full-resolution images; the smoothness stays at each scale. Default:
    /// each scale scored at its own size, as Monodepth. The other loss settings are the
    /// "stereo" object of a --config file: scales, alpha, smoothness, left_right, smooth_y,
    /// border_padding, full_res_scales, decoder_elu (docs/self-supervised.md).
    #[arg(long)]
    pub full_res_scales: bool,

    /// Average the loss over all pixels, as the tutorial does (default: valid pixels only).
    #[arg(long)]
    pub loss_all_pixels: bool,

    /// Random horizontal flips of training samples (with --supervision stereo Monodepth's: both
    /// views mirrored and swapped, so that the pair stays a left-right pair).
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

/// `--supervision`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SupervisionArg {
    /// Depth targets (the tutorial's training).
    Depth,
    /// Self-supervised from stereo pairs (Monodepth).
    Stereo,
}

/// `--target`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum TargetArg {
    /// Depth in metres.
    Metric,
    /// Disparity up to scale and shift.
    Relative,
}

/// `--init-from`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum InitArg {
    /// Every tensor of the checkpoint.
    All,
    /// The encoder's only.
    Encoder,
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
        train::check_resumable(&args.out)?;
        let mut cfg = train::run_config(&args.out)?;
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
            ("--model", args.model.is_some()),
            ("--supervision", args.supervision.is_some()),
            ("--max-disp", args.max_disp.is_some()),
            ("--full-res-scales", args.full_res_scales),
        ];
        let given: Vec<&str> = ignored.iter().filter(|(_, g)| *g).map(|(n, _)| *n).collect();
        anyhow::ensure!(
            given.is_empty(),
            "--resume takes the configuration from {}; only --epochs, --workers and --data may \
             be given, not {}",
            args.out.join(RUN_FILE).display(),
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
    if args.model.is_some() {
        let unet_only = [
            ("--preset", args.preset.is_some()),
            ("--encoder", args.encoder.is_some()),
            ("--pretrained", args.pretrained.is_some()),
            ("--width-scale", args.width_scale.is_some()),
            ("--loss-all-pixels", args.loss_all_pixels),
        ];
        let given: Vec<&str> = unet_only.iter().filter(|(_, g)| *g).map(|(n, _)| *n).collect();
        anyhow::ensure!(
            given.is_empty(),
            "{} set the U-Net's training; --model fine-tunes Depth Anything instead",
            given.join(", ")
        );
    }
    let stereo = args.supervision == Some(SupervisionArg::Stereo);
    anyhow::ensure!(
        !(stereo && args.loss_all_pixels),
        "--loss-all-pixels sets the depth loss; --supervision stereo has no depth target"
    );
    anyhow::ensure!(
        args.max_disp.is_none() || stereo,
        "--max-disp sets the disparity heads of --supervision stereo"
    );
    anyhow::ensure!(
        !args.full_res_scales || stereo,
        "--full-res-scales sets the loss of --supervision stereo"
    );
    let mut cfg = match (&args.config, &args.model) {
        (Some(path), _) => TrainConfig::from_json_file_with(path, preset)?,
        (None, Some(model)) => TrainConfig::fine_tune(model),
        (None, None) => TrainConfig::preset(preset.unwrap_or_default()),
    };
    if let Some(model) = &args.model {
        let ft = cfg.finetune.get_or_insert_with(Default::default);
        ft.model = model.clone();
    }
    if let Some(ft) = cfg.finetune.as_mut() {
        set_opt(&mut ft.max_depth, args.max_depth);
        set_opt(&mut ft.min_depth, args.min_depth);
        set_opt(&mut ft.head_lr_mult, args.head_lr_mult);
        if let Some(t) = args.target {
            ft.target = match t {
                TargetArg::Metric => train::FineTuneTarget::Metric,
                TargetArg::Relative => train::FineTuneTarget::Relative,
            };
        }
        if let Some(i) = args.init_from {
            ft.init = match i {
                InitArg::All => train::InitFrom::All,
                InitArg::Encoder => train::InitFrom::Encoder,
            };
        }
        if args.freeze_encoder {
            ft.freeze_encoder = true;
        }
        if args.recompute {
            ft.recompute = true;
        }
    }
    match args.supervision {
        Some(SupervisionArg::Stereo) => {
            let st = cfg.stereo.get_or_insert_with(Default::default);
            set_opt(&mut st.max_disp, args.max_disp);
            if args.full_res_scales {
                st.full_res_scales = true;
            }
        }
        Some(SupervisionArg::Depth) => cfg.stereo = None,
        None => {}
    }
    set_opt(&mut cfg.adam.weight_decay, args.weight_decay);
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

fn set_opt<T>(field: &mut T, value: Option<T>) {
    if let Some(v) = value {
        *field = v;
    }
}

pub fn run(args: TrainArgs) -> anyhow::Result<Outcome> {
    let cfg = resolve_config(&args)?;
    let device = args.device.device()?;
    if let Some(ft) = &cfg.finetune {
        let target = match ft.target {
            train::FineTuneTarget::Metric => format!("metric, max depth {} m", ft.max_depth),
            train::FineTuneTarget::Relative => "relative".to_string(),
        };
        eprintln!(
            "fine-tuning {} ({target}) at {}², batch {}, {} epochs, lr {:e} (decoder × {}) → {}",
            ft.model,
            cfg.img_size,
            cfg.batch_size,
            cfg.epochs,
            cfg.adam.lr,
            ft.head_lr_mult,
            args.out.display()
        );
    } else if let Some(st) = &cfg.stereo {
        eprintln!(
            "training {} + U-Net (widths / {}) from stereo pairs (disparity ≤ {} of the width, \
             {} scales{}) at {}², batch {}, {} epochs, pretrained: {} → {}",
            cfg.model.encoder.name(),
            cfg.model.width_scale,
            st.max_disp,
            st.scales,
            if st.full_res_scales { ", each scored at full resolution" } else { "" },
            cfg.img_size,
            cfg.batch_size,
            cfg.epochs,
            cfg.pretrained,
            args.out.display()
        );
    } else {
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
    }
    let opts =
        TrainOptions { device, resume: args.resume, stop: Some(train_progress::stop_flag()) };
    let summary = train_progress::train_with_progress(&cfg, &args.out, &opts, args.quiet)?;
    train_progress::report(&summary);
    Ok(match summary.stop {
        StopReason::Finished => Outcome::Success,
        StopReason::Interrupted => Outcome::Interrupted,
    })
}
