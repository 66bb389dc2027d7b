//! `depthkit serve`: the flags; the server itself is `crate::serve`.

use std::net::IpAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::Args;
use depthkit::image_io::ImageLimits;
use depthkit::pipeline::LoadOptions;

use crate::cmd::common::{self, DeviceArgs};
use crate::serve::{self, Config};
use crate::Outcome;

/// Serve depth over HTTP: depthkit's API (/v1/depth), the Open Inference Protocol (KServe v2 /
/// Triton, /v2/...), health checks and Prometheus metrics.
///
/// Requests whose images preprocess to the same size run through the network together (up to
/// --max-batch, waiting at most --max-delay-ms for each other); beyond --queue images at once a
/// request gets 429.
/// SIGTERM or Ctrl-C stops accepting, finishes the admitted requests and exits 0 (a second one
/// quits at once, 130). The API with curl and tritonclient examples: docs/serve.md.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Model: a Hugging Face hub id (optionally `@revision`), a local directory with
    /// config.json + model.safetensors (+ preprocessor_config.json), an original
    /// Depth-Anything-V2 checkpoint, or a `depthkit train` run folder.
    #[arg(long, short, default_value = common::DEFAULT_MODEL)]
    pub model: String,

    /// The model's name in the API (/v2/models/{name}); default: the last part of --model
    /// (Depth-Anything-V2-Small-hf for the default model).
    #[arg(long, value_name = "NAME", value_parser = parse_name)]
    pub model_name: Option<String>,

    /// Address to listen on. The default, 127.0.0.1, takes local clients only; another address
    /// (0.0.0.0 for every interface) without --api-key-file prints a warning.
    #[arg(long, default_value = "127.0.0.1")]
    pub host: IpAddr,

    /// Port to listen on; 0 picks a free one (the "listening on" line names it).
    #[arg(long, default_value_t = 8080)]
    pub port: u16,

    /// Most images in one forward pass (1 = no batching).
    #[arg(long, default_value_t = 4, value_name = "N",
          value_parser = clap::value_parser!(u16).range(1..=256))]
    pub max_batch: u16,

    /// How long an image may wait for others of its input size to share its forward pass, in
    /// milliseconds from its arrival. It waits only while other admitted requests are still
    /// being read or decoded: a lone request never waits.
    #[arg(long, default_value_t = 10, value_name = "MS")]
    pub max_delay_ms: u64,

    /// Most images admitted at once (being read, decoded, queued, run or encoded); a request
    /// beyond it gets 429 Too Many Requests with Retry-After. Bounds memory with
    /// --max-image-pixels.
    #[arg(long, default_value_t = 64, value_name = "N",
          value_parser = clap::value_parser!(u32).range(1..=100_000))]
    pub queue: u32,

    /// Largest request body in MiB (413 Payload Too Large beyond).
    #[arg(long, default_value_t = 32, value_name = "MIB",
          value_parser = clap::value_parser!(u64).range(1..=4096))]
    pub max_body_mb: u64,

    /// Refuse images with more pixels than this (400; a decompression-bomb guard). Each
    /// admitted image takes about 10 bytes per pixel while it is decoded, predicted and encoded.
    #[arg(long, default_value_t = 40_000_000, value_name = "N")]
    pub max_image_pixels: u64,

    /// A file holding the API key (one line, at least 16 characters). With it every route but
    /// the health checks (/healthz, /readyz, /v2/health/*) needs `Authorization: Bearer <key>`.
    #[arg(long, value_name = "FILE")]
    pub api_key_file: Option<PathBuf>,

    /// Seconds a request may take, from its arrival to its answer (503 beyond; its queued work
    /// is dropped). Also bounds how long a shutdown waits.
    #[arg(long, default_value_t = 60, value_name = "S",
          value_parser = clap::value_parser!(u64).range(1..=86_400))]
    pub request_timeout_s: u64,

    /// Seconds a client may take to send a request's line and headers; a connection that
    /// stalls before then, or stays idle between requests that long, is closed.
    #[arg(long, default_value_t = 30, value_name = "S",
          value_parser = clap::value_parser!(u64).range(1..=3_600))]
    pub header_timeout_s: u64,

    #[command(flatten)]
    pub device: DeviceArgs,

    #[command(flatten)]
    pub dtype: common::DtypeArgs,
}

fn parse_name(s: &str) -> Result<String, String> {
    let ok = !s.is_empty()
        && s.len() <= 128
        && s.chars().all(|c| c.is_ascii_alphanumeric() || "._-".contains(c));
    if ok {
        Ok(s.to_string())
    } else {
        Err("use 1 to 128 characters among A-Z, a-z, 0-9, '.', '_' and '-'".into())
    }
}

pub fn run(args: ServeArgs) -> anyhow::Result<Outcome> {
    anyhow::ensure!(args.max_image_pixels > 0, "--max-image-pixels must be at least 1");
    let api_key = args.api_key_file.as_deref().map(serve::auth::read_key).transpose()?;
    let device = args.device.device()?;
    let precision = args.dtype.precision();
    let max_body = usize::try_from(args.max_body_mb << 20).unwrap_or(usize::MAX);
    let cfg = Config {
        host: args.host,
        port: args.port,
        model_name: args.model_name.unwrap_or_else(|| serve::default_model_name(&args.model)),
        model: args.model,
        load: LoadOptions { device, precision, ..LoadOptions::default() },
        max_batch: usize::from(args.max_batch),
        max_delay: Duration::from_millis(args.max_delay_ms),
        queue: args.queue as usize,
        max_body,
        limits: ImageLimits { max_pixels: args.max_image_pixels, ..ImageLimits::default() },
        api_key,
        timeout: Duration::from_secs(args.request_timeout_s),
        header_timeout: Duration::from_secs(args.header_timeout_s),
    };
    serve::run(cfg)
}
