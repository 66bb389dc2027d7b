//! `depthkit synth`: write a synthetic dataset in DIODE's exact layout and formats.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use depthkit::data::{Domain, SynthConfig};

/// Generate a synthetic DIODE-format dataset (ray-cast indoor rooms and outdoor scenes).
///
/// Writes `<out>/<split>/<domain>/scene_XXXXX/scan_XXXXX/<stem>.png` (RGB) with
/// `<stem>_depth.npy` (float32 metres, [H, W, 1]) and `<stem>_depth_mask.npy` (float32 0/1,
/// [H, W]), exactly like DIODE, so that every depthkit command reads it as DIODE. The output is
/// identical for a given seed, whatever the number of threads (set RAYON_NUM_THREADS to choose).
#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Output folder; it must not exist or must be empty (nothing is ever overwritten).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,

    /// Split folder to write under the output folder (DIODE has `train` and `val`).
    #[arg(long, default_value = "val", value_name = "NAME")]
    pub split: String,

    /// Domains to render, comma-separated: `indoors` (furnished rooms) and/or `outdoor`
    /// (buildings, trees and objects up to hundreds of metres, sky).
    #[arg(long, value_delimiter = ',', default_value = "indoors,outdoor", value_name = "LIST")]
    pub domains: Vec<String>,

    /// Scenes per domain (a room or an outdoor site).
    #[arg(long, default_value_t = 2, value_name = "N")]
    pub scenes: usize,

    /// Scans per scene: camera positions inside the scene.
    #[arg(long, default_value_t = 2, value_name = "M")]
    pub scans_per_scene: usize,

    /// Images per scan: view directions spread around the scan position.
    #[arg(long, default_value_t = 4, value_name = "K")]
    pub images_per_scan: usize,

    /// Image size as WIDTHxHEIGHT; DIODE is 1024x768. The camera intrinsics (fx 886.81,
    /// fy 927.06, cx 512, cy 384 at 1024x768) are scaled to it.
    #[arg(long, default_value = "1024x768", value_name = "WxH", value_parser = parse_size)]
    pub size: (usize, usize),

    /// Render video sequences instead of DIODE scans: each scan becomes a smooth camera path
    /// of N frames (N >= 2) through its scene, written as
    /// <domain>/scene_XXXXX/seq_XXXXX/ with the DIODE files of every frame and a
    /// sequence.json holding the intrinsics K and each frame's camera-to-world pose (format:
    /// docs/video.md). `depthkit eval --data` on such a folder scores the video protocol
    /// (one alignment per sequence, temporal alignment error).
    #[arg(long, value_name = "N", conflicts_with = "images_per_scan")]
    pub sequence: Option<usize>,

    /// Random seed: the same seed always gives byte-identical files.
    #[arg(long, default_value_t = 42, value_name = "S")]
    pub seed: u64,

    /// Also render each view's right view: the same scene from the camera moved BASELINE_M
    /// metres (0 < B <= 0.35, the clearance the scenes keep around each camera) along its own x
    /// axis (a rectified pair: a point at depth Z in the left view is seen fx*B/Z pixels
    /// further left in the right one). The right views, with their own depth and mask for
    /// evaluation, go to <out>/right/<split>/... under the same names; the baseline and
    /// intrinsics to <out>/stereo.json. The left views are the files written without
    /// --stereo. Not with --sequence (stereo video is not written yet).
    #[arg(long, value_name = "BASELINE_M", conflicts_with = "sequence")]
    pub stereo: Option<f32>,
}

/// Parses `WIDTHxHEIGHT`, e.g. `256x192`.
fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected WIDTHxHEIGHT such as 1024x768, got {s:?}"))?;
    let parse = |v: &str| {
        v.trim().parse::<usize>().map_err(|_| format!("{v:?} in {s:?} is not a whole number"))
    };
    Ok((parse(w)?, parse(h)?))
}

/// Runs `depthkit synth`.
pub fn run(args: SynthArgs) -> anyhow::Result<crate::Outcome> {
    let domains = args
        .domains
        .iter()
        .map(|d| d.parse::<Domain>())
        .collect::<Result<Vec<_>, _>>()
        .context("parsing --domains")?;
    if let Some(frames) = args.sequence {
        return run_sequences(args, domains, frames);
    }
    let cfg = SynthConfig {
        out: args.out,
        split: args.split,
        domains,
        scenes: args.scenes,
        scans_per_scene: args.scans_per_scene,
        images_per_scan: args.images_per_scan,
        width: args.size.0,
        height: args.size.1,
        seed: args.seed,
    };
    cfg.validate().context("invalid synth options")?;
    let start = Instant::now();
    let report = match args.stereo {
        None => depthkit::data::generate(&cfg),
        Some(b) => depthkit::data::generate_stereo(&cfg, b),
    }
    .with_context(|| format!("generating a synthetic DIODE dataset in {}", cfg.out.display()))?;
    let views = if args.stereo.is_some() { 2 } else { 1 };
    eprintln!(
        "wrote {} {}samples ({} files, {}x{}, {:.1}% valid depth) to {} in {:.1} s",
        report.samples,
        if views == 2 { "stereo " } else { "" },
        report.samples * 3 * views + usize::from(views == 2),
        cfg.width,
        cfg.height,
        100.0 * report.valid_fraction,
        report.out.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(crate::Outcome::Success)
}

/// `depthkit synth --sequence N`.
fn run_sequences(
    args: SynthArgs,
    domains: Vec<Domain>,
    frames: usize,
) -> anyhow::Result<crate::Outcome> {
    let cfg = depthkit::data::synth::SequenceConfig {
        out: args.out,
        split: args.split,
        domains,
        scenes: args.scenes,
        sequences_per_scene: args.scans_per_scene,
        frames,
        width: args.size.0,
        height: args.size.1,
        seed: args.seed,
    };
    cfg.validate().context("invalid synth options")?;
    let start = Instant::now();
    let report = depthkit::data::synth::generate_sequences(&cfg)
        .with_context(|| format!("generating synthetic sequences in {}", cfg.out.display()))?;
    eprintln!(
        "wrote {} sequence(s) of {} frames ({} files, {}x{}, {:.1}% valid depth) to {} in {:.1} s",
        report.sequences,
        frames,
        report.frames * 3 + report.sequences,
        cfg.width,
        cfg.height,
        100.0 * report.valid_fraction,
        report.out.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(crate::Outcome::Success)
}
