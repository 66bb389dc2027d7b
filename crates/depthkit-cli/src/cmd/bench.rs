//! `depthkit bench`: time the model forward, or the whole predict path.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use candle::{DType, Tensor};
use clap::Args;
use depthkit::image_io::{self, ImageLimits};
use depthkit::pipeline::{DepthAnything, LoadOptions};

use crate::cmd::common::{self, DeviceArgs};
use crate::Outcome;

/// Time Depth Anything V2 (the network forward, or the whole predict path).
///
/// By default the network forward on a random input; with --image the
/// whole predict path (decode, preprocess, forward, resize back). Warm-up runs first, then
/// --runs timed runs; prints median/min/max in milliseconds.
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

    #[command(flatten)]
    pub device: DeviceArgs,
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
    let device = args.device.device()?;
    let opts = LoadOptions { device: device.clone(), dtype: DType::F32 };
    let model = DepthAnything::from_pretrained(&args.model, &opts)
        .with_context(|| format!("loading model {}", args.model))?;
    let threads = candle::utils::get_num_threads();
    let mut times = Vec::with_capacity(args.runs);
    let what;
    if let Some(path) = &args.image {
        what = format!("predict {}", path.display());
        for i in 0..args.warmup + args.runs {
            let t = Instant::now();
            let image = image_io::load_rgb(path, &ImageLimits::default())?;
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
        for i in 0..args.warmup + args.runs {
            let t = Instant::now();
            let y = model.model().forward(&x)?;
            device.synchronize()?;
            std::hint::black_box(&y);
            if i >= args.warmup {
                times.push(t.elapsed().as_secs_f64() * 1000.0);
            }
        }
    }
    times.sort_by(|a, b| a.total_cmp(b));
    let median = if times.len() % 2 == 1 {
        times[times.len() / 2]
    } else {
        (times[times.len() / 2 - 1] + times[times.len() / 2]) / 2.0
    };
    let (min, max) = (times[0], times[times.len() - 1]);
    if args.json {
        let obj = serde_json::json!({
            "what": what, "model": args.model, "median_ms": median, "min_ms": min, "max_ms": max,
            "runs": args.runs, "warmup": args.warmup, "size": format!("{}x{}", args.size.0, args.size.1),
            "batch": args.batch, "threads": threads, "dtype": "fp32", "device": format!("{device:?}"),
        });
        println!("{obj}");
    } else {
        println!(
            "{what} ({}, {threads} threads, {} runs): median {median:.1} ms, min {min:.1} ms, max {max:.1} ms",
            args.model, args.runs
        );
    }
    Ok(Outcome::Success)
}
