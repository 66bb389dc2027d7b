//! `depthkit bench`: time the model forward, the whole predict path, or (`--train-step`) one
//! training step of the ResNet U-Net.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use candle::{DType, Device, Tensor};
use candle_nn::VarMap;
use clap::Args;
use depthkit::image_io::{self, ImageLimits};
use depthkit::models::resnet::ResNetDepth;
use depthkit::models::unet::{ResNetUNet, UNetConfig};
use depthkit::ops::{profile, Precision};
use depthkit::pipeline::{DepthAnything, LoadOptions};
use depthkit::train::{
    fine_tuning_parts, init, loss, optim, trainable_vars, NoProgress, Parts, TrainConfig,
};

use crate::cmd::common::{self, DeviceArgs};
use crate::Outcome;

/// Time Depth Anything V2 (forward or whole predict path) or a U-Net training step.
///
/// Time Depth Anything V2: the network forward on a random input (default), or with --image the
/// whole predict path (decode, preprocess, forward, resize back); or with --train-step one
/// training step of the ResNet U-Net (forward, masked loss, backward, Adam) on random data.
/// Warm-up runs first, then --runs timed runs; prints median/min/max in milliseconds (and, for
/// --train-step, the median of each phase and the peak resident memory).
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Model: hub id, local directory, or original checkpoint (as for `predict`).
    #[arg(long, short, default_value = common::DEFAULT_MODEL)]
    pub model: String,

    /// Input size HxW of the random pixel_values (multiples of 14).
    #[arg(long, default_value = "518x686", value_parser = parse_size)]
    pub size: (usize, usize),

    /// Batch size of the random input.
    #[arg(long, default_value_t = 1)]
    pub batch: usize,

    /// Number of timed runs.
    #[arg(long, default_value_t = 10)]
    pub runs: usize,

    /// Number of untimed warm-up runs.
    #[arg(long, default_value_t = 2)]
    pub warmup: usize,

    /// Time the whole predict path on this image instead of the forward alone.
    #[arg(long, value_name = "FILE")]
    pub image: Option<PathBuf>,

    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,

    /// Time one training step of the ResNet U-Net instead of Depth Anything (--model and
    /// --size are ignored; see --encoder, --width-scale, --img-size and --batch).
    #[arg(long)]
    pub train_step: bool,

    /// Time one fine-tuning step of Depth Anything V2 (--model, metric: forward, SiLog,
    /// backward, AdamW with the recipe's two groups) at --img-size² with --batch, on random
    /// data (--size is ignored).
    #[arg(long, conflicts_with = "train_step")]
    pub finetune_step: bool,

    /// With --finetune-step: recompute each encoder layer's activations in the backward
    /// (`train --recompute`), to time it and see its peak memory.
    #[arg(long, requires = "finetune_step")]
    pub recompute: bool,

    /// Encoder for --train-step: resnet18, resnet34 or resnet50.
    #[arg(long, default_value = "resnet50")]
    pub encoder: ResNetDepth,

    /// Decoder width divisor for --train-step (1 = the tutorial's widths).
    #[arg(long, default_value_t = 1)]
    pub width_scale: usize,

    /// Square image size for --train-step (a multiple of 32) or --finetune-step (a multiple of
    /// 14, e.g. 518).
    #[arg(long, default_value_t = 256)]
    pub img_size: usize,

    #[command(flatten)]
    pub device: DeviceArgs,

    #[command(flatten)]
    pub dtype: common::DtypeArgs,
}

fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (h, w) = s.split_once(['x', 'X']).ok_or_else(|| format!("expected HxW, got {s:?}"))?;
    let h = h.trim().parse().map_err(|_| format!("bad height in {s:?}"))?;
    let w = w.trim().parse().map_err(|_| format!("bad width in {s:?}"))?;
    if h == 0 || w == 0 {
        return Err(format!("size {s:?} must be positive"));
    }
    Ok((h, w))
}

pub fn run(args: BenchArgs) -> anyhow::Result<Outcome> {
    anyhow::ensure!(args.runs > 0, "--runs must be at least 1");
    anyhow::ensure!(args.batch > 0, "--batch must be at least 1");
    // Sizes are checked against the memory they need before anything is allocated: a failed
    // allocation aborts the process instead of returning an error.
    if args.train_step {
        let s = args.img_size;
        anyhow::ensure!(
            s >= 32 && s.is_multiple_of(32) && s <= 4096,
            "--img-size must be a multiple of 32 from 32 to 4096, got {s}"
        );
        anyhow::ensure!(args.width_scale > 0, "--width-scale must be at least 1");
        // Measured peaks: 17.7 KiB per pixel of the batch for ResNet50 /1, 2.2 for ResNet18 /4.
        let per_pixel = 18u64 << 10;
        let need = (args.batch as u64)
            .saturating_mul((s * s) as u64)
            .saturating_mul(per_pixel / args.width_scale as u64);
        common::check_memory("--train-step with this --batch and --img-size", need)?;
    } else if args.finetune_step {
        let s = args.img_size;
        anyhow::ensure!(
            s >= 14 && s.is_multiple_of(14) && s <= 4102,
            "--img-size must be a multiple of 14 from 14 to 4102 for --finetune-step, got {s}"
        );
        // Measured: 4.1 GB for V2-Small at batch 4, 518² (about 4 KiB per pixel of the batch).
        let need = (args.batch as u64).saturating_mul((s * s) as u64).saturating_mul(4096);
        common::check_memory("--finetune-step with this --batch and --img-size", need)?;
    } else if args.image.is_none() {
        let (h, w) = args.size;
        anyhow::ensure!(
            h <= 8192 && w <= 8192,
            "--size {h}x{w}: each side must be at most 8192 pixels"
        );
        // About 2.5 KiB per input pixel for V2-Small at 518x686, more for larger models.
        let need = (args.batch as u64).saturating_mul((h * w) as u64).saturating_mul(2560);
        common::check_memory("a forward at this --size and --batch", need)?;
    }
    let device = args.device.device()?;
    let precision = args.dtype.precision();
    let dtype = precision.name();
    if args.train_step || args.finetune_step {
        anyhow::ensure!(dtype == "f32", "training steps run in f32 (bf16 is for inference)");
        return run_train_step(&args, &device);
    }
    let opts = LoadOptions { device: device.clone(), dtype: DType::F32, precision };
    let model = DepthAnything::from_pretrained(&args.model, &opts)
        .with_context(|| format!("loading model {}", args.model))?;
    let threads = candle::utils::get_num_threads();
    let mut times = Vec::with_capacity(args.runs);
    let mut bf16_error: Option<f32> = None;
    let what;
    if let Some(path) = &args.image {
        what = format!("predict {}", path.display());
        for i in 0..args.warmup + args.runs {
            if i == args.warmup {
                profile::reset();
            }
            let t = Instant::now();
            let image = {
                let _s = profile::scope("predict.decode (read, decode image)", 0.0);
                image_io::load_rgb(path, &ImageLimits::default())?
            };
            let depth = model.predict(&image)?;
            std::hint::black_box(&depth);
            if i >= args.warmup {
                times.push(t.elapsed().as_secs_f64() * 1000.0);
            }
        }
    } else {
        let (h, w) = args.size;
        what = format!("forward {}x3x{h}x{w}", args.batch);
        let x = Tensor::randn(0f32, 1f32, (args.batch, 3, h, w), &device)?;
        if precision == Precision::Bf16 {
            // How far bf16 moves this model's output: one forward at each precision (the f32
            // copy shares the weights).
            let reduced = model.model().forward(&x)?.flatten_all()?.to_vec1::<f32>()?;
            let f32_model = model.model().clone().with_precision(Precision::F32);
            let full = f32_model.forward(&x)?.flatten_all()?.to_vec1::<f32>()?;
            let num = reduced.iter().zip(&full).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            let den = full.iter().map(|v| v.abs()).fold(0f32, f32::max);
            bf16_error = Some(num / den.max(f32::MIN_POSITIVE));
            eprintln!("bf16 vs f32 on this input: max |Δ| / max |f32| = {:.2e}", num / den);
        }
        for i in 0..args.warmup + args.runs {
            if i == args.warmup {
                profile::reset();
            }
            let t = Instant::now();
            let y = model.model().forward(&x)?;
            device.synchronize()?;
            std::hint::black_box(&y);
            if i >= args.warmup {
                times.push(t.elapsed().as_secs_f64() * 1000.0);
            }
        }
    }
    let total_ms: f64 = times.iter().sum();
    let (median, min, max) = stats(&mut times);
    if profile::enabled() {
        let whole = if args.image.is_some() { "predict" } else { "forward" };
        eprint!("{}", profile_table(total_ms, args.runs, whole));
    }
    if args.json {
        let obj = serde_json::json!({
            "what": what, "model": args.model, "median_ms": median, "min_ms": min, "max_ms": max,
            "runs": args.runs, "warmup": args.warmup, "size": format!("{}x{}", args.size.0, args.size.1),
            "batch": args.batch, "threads": threads, "dtype": dtype, "device": format!("{device:?}"),
            "bf16_max_rel_err_vs_f32": bf16_error,
        });
        println!("{obj}");
    } else {
        println!(
            "{what} ({}, {threads} threads, {dtype}, {} runs): median {median:.1} ms, min {min:.1} ms, max {max:.1} ms",
            args.model, args.runs
        );
    }
    Ok(Outcome::Success)
}

/// Median, minimum and maximum of a non-empty list of times (sorted in place).
fn stats(times: &mut [f64]) -> (f64, f64, f64) {
    times.sort_by(|a, b| a.total_cmp(b));
    let n = times.len();
    if n == 0 {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    let median = if n % 2 == 1 { times[n / 2] } else { (times[n / 2 - 1] + times[n / 2]) / 2.0 };
    (median, times[0], times[n - 1])
}

/// The profile table (`DEPTHKIT_PROFILE=1`) as Markdown: per section and per run, the time, its
/// share of the whole forward, the GFLOPs and the achieved GFLOP/s.
fn profile_table(total_ms: f64, runs: usize, whole: &str) -> String {
    let runs = runs.max(1) as f64;
    let mut rows = profile::snapshot();
    rows.sort_by(|a, b| b.1.seconds.total_cmp(&a.1.seconds));
    let mut out = format!(
        "| section | calls/run | ms/run | % of {whole} | GFLOP/run | GFLOP/s |\n|---|---|---|---|---|---|\n",
    );
    let mut covered = 0.0;
    for (name, e) in rows {
        let ms = e.seconds * 1000.0 / runs;
        covered += ms;
        let gflop = e.flops / 1e9 / runs;
        let rate =
            if e.flops > 0.0 { format!("{:.1}", e.flops / 1e9 / e.seconds) } else { "–".into() };
        let gf = if e.flops > 0.0 { format!("{gflop:.2}") } else { "–".into() };
        out += &format!(
            "| {name} | {:.0} | {ms:.1} | {:.1} | {gf} | {rate} |\n",
            e.calls as f64 / runs,
            100.0 * ms * runs / total_ms.max(1e-9)
        );
    }
    let per_run = total_ms / runs;
    out += &format!(
        "| (not in a section) | | {:.1} | {:.1} | | |\n| **{whole}** | 1 | {per_run:.1} | 100 | | |\n",
        per_run - covered,
        100.0 * (per_run - covered) / per_run.max(1e-9)
    );
    out
}

/// Peak resident set size of this process in MiB (`VmHWM` of `/proc/self/status`; Linux only).
fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 =
        line.trim_start_matches("VmHWM:").trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kib / 1024.0)
}

/// `--train-step`: forward (train mode), masked loss, backward, Adam, on seeded random data;
/// `--finetune-step`: the same with the parts of a Depth Anything fine-tuning (SiLog, AdamW).
fn run_train_step(args: &BenchArgs, device: &Device) -> anyhow::Result<Outcome> {
    let (b, s) = (args.batch, args.img_size);
    let parts = if args.finetune_step {
        let mut cfg = TrainConfig::fine_tune(&args.model);
        cfg.img_size = s;
        cfg.batch_size = b;
        let mut ft = cfg.finetune.clone().unwrap_or_default();
        ft.recompute = args.recompute;
        fine_tuning_parts(&cfg, &ft, device, None, &mut NoProgress)
            .with_context(|| format!("loading model {}", args.model))?
    } else {
        let config = UNetConfig { encoder: args.encoder, width_scale: args.width_scale };
        let varmap = VarMap::new();
        let source = init::ParamSource { seed: 42, ..Default::default() };
        let (vb, _report) = init::trainable_var_builder(&varmap, source, DType::F32, device);
        let model = ResNetUNet::new(config, vb).context("building the model")?;
        let adam = optim::Adam::new(trainable_vars(&varmap)?, optim::AdamConfig::default())?;
        Parts {
            varmap,
            model: Box::new(model),
            objective: Box::new(loss::LossMode::ValidPixels),
            optimizer: Box::new(adam),
            pretrained_file: None,
            scoring: Default::default(),
            extras: Default::default(),
        }
    };
    let n_params: usize = trainable_vars(&parts.varmap)?.iter().map(|(_, v)| v.elem_count()).sum();
    let (model, objective, mut adam) = (parts.model, parts.objective, parts.optimizer);
    let images = Tensor::rand(0f32, 1f32, (b, 3, s, s), device)?;
    // Log-depth targets for the U-Net, metres in (0.5, 10) for a metric fine-tuning.
    let targets = if args.finetune_step {
        Tensor::rand(0.5f32, 10f32, (b, 1, s, s), device)?
    } else {
        Tensor::randn(0f32, 1f32, (b, 1, s, s), device)?
    };
    let masks = Tensor::ones((b, 1, s, s), DType::F32, device)?;
    let threads = candle::utils::get_num_threads();
    let (mut total, mut fwd, mut bwd, mut opt) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for i in 0..args.warmup + args.runs {
        if i == args.warmup {
            profile::reset();
        }
        let t0 = Instant::now();
        let pred = model.forward_t(&images, true)?;
        let l = objective.loss(&pred, &targets, &masks)?;
        let _ = l.to_scalar::<f32>()?;
        let t1 = Instant::now();
        let grads = model.backward(&l)?;
        device.synchronize()?;
        let t2 = Instant::now();
        adam.step(&grads)?;
        device.synchronize()?;
        let t3 = Instant::now();
        drop(grads);
        if i >= args.warmup {
            let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1000.0;
            total.push(ms(t0, t3));
            fwd.push(ms(t0, t1));
            bwd.push(ms(t1, t2));
            opt.push(ms(t2, t3));
        }
    }
    let (median, min, max) = stats(&mut total);
    let (fwd, bwd, opt) = (stats(&mut fwd).0, stats(&mut bwd).0, stats(&mut opt).0);
    if profile::enabled() {
        eprint!("{}", profile_table(median * args.runs as f64, args.runs, "train step"));
        eprintln!("(median step: forward {fwd:.1} ms, backward {bwd:.1} ms, adam {opt:.1} ms)");
    }
    let peak = peak_rss_mib();
    let what = if args.finetune_step {
        format!("finetune-step {} {b}x3x{s}x{s}", args.model)
    } else {
        format!("train-step {} /{} {b}x3x{s}x{s}", args.encoder.name(), args.width_scale)
    };
    if args.json {
        let obj = serde_json::json!({
            "what": what, "encoder": args.encoder.name(), "width_scale": args.width_scale,
            "img_size": s, "batch": b, "params": n_params,
            "median_ms": median, "min_ms": min, "max_ms": max,
            "forward_ms": fwd, "backward_ms": bwd, "adam_ms": opt, "peak_rss_mib": peak,
            "runs": args.runs, "warmup": args.warmup, "threads": threads, "dtype": "f32",
            "device": format!("{device:?}"),
        });
        println!("{obj}");
    } else {
        let peak = peak.map_or_else(|| "unknown".to_string(), |p| format!("{p:.0} MiB"));
        println!(
            "{what} ({n_params} parameters, {threads} threads, {} runs): median {median:.1} ms \
             (forward {fwd:.1}, backward {bwd:.1}, adam {opt:.1}), min {min:.1} ms, max {max:.1} ms, \
             peak RSS {peak}",
            args.runs
        );
    }
    Ok(Outcome::Success)
}
