//! `depthkit show`: the tutorial's figure for a few DIODE samples.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use depthkit::data::diode::{self, DiodeIndex, ScanOptions};

use crate::Outcome;

/// Draw the tutorial's figure (image, raw depth, masked depth) for DIODE samples.
///
/// For N samples of a DIODE-format dataset: "Image", "Raw Depth Map"
/// (jet, every pixel) and "Masked Depth Map" (jet, invalid pixels black, with a colour bar in
/// metres). One PNG per sample, <out>/<stem>.png.
#[derive(Debug, Args)]
pub struct ShowArgs {
    /// Dataset folder: the DIODE root, a split (val/) or one domain (val/indoors).
    #[arg(long)]
    pub data: PathBuf,

    /// Number of samples to draw (taken in the seeded order `train` uses).
    #[arg(long, default_value_t = 3)]
    pub n: usize,

    /// Output folder (created if missing).
    #[arg(long, default_value = "show-out")]
    pub out: PathBuf,

    /// Seed of the sample order.
    #[arg(long, default_value_t = 42)]
    pub seed: u64,

    /// Write JPEG instead of PNG.
    #[arg(long)]
    pub jpeg: bool,

    /// Replace figures that already exist.
    #[arg(long)]
    pub overwrite: bool,
}

pub fn run(args: ShowArgs) -> anyhow::Result<Outcome> {
    anyhow::ensure!(args.n > 0, "--n must be at least 1");
    crate::cmd::common::check_out_dir(&args.out, "--out")?;
    let opts = ScanOptions { seed: args.seed, ..ScanOptions::default() };
    let (index, warnings) = DiodeIndex::scan_with(&args.data, &opts)?;
    for w in &warnings {
        eprintln!("warning: {w}");
    }
    let mut failed = 0;
    let drawn = &index.samples()[..args.n.min(index.len())];
    let mut stem_count: HashMap<&str, usize> = HashMap::new();
    for s in drawn {
        *stem_count.entry(s.stem.as_str()).or_default() += 1;
    }
    for sample in drawn {
        let ext = if args.jpeg { "jpg" } else { "png" };
        // A stem drawn twice (copies in two folders) keeps its folder below --out, so that
        // one figure never replaces the other.
        let dir = match sample.image.parent().and_then(|d| d.strip_prefix(index.root()).ok()) {
            Some(rel) if stem_count[sample.stem.as_str()] > 1 => args.out.join(rel),
            _ => args.out.clone(),
        };
        let path = dir.join(format!("{}.{ext}", sample.stem));
        if path.exists() && !args.overwrite {
            eprintln!("error: {} already exists (pass --overwrite to replace it)", path.display());
            failed += 1;
            continue;
        }
        let result = (|| -> anyhow::Result<()> {
            let raw = diode::load_raw(sample)?;
            let figure = depthkit::data::sample_figure(&raw)?;
            figure.save(&path).with_context(|| format!("writing {}", path.display()))?;
            Ok(())
        })();
        match result {
            Ok(()) => eprintln!("wrote {}", path.display()),
            Err(e) => {
                eprintln!("error: {}: {e:#}", sample.image.display());
                failed += 1;
            }
        }
    }
    Ok(if failed == 0 { Outcome::Success } else { Outcome::PartialFailure })
}
