//! The evaluation report: every number, the options, the model and the dataset, as JSON and as
//! a plain-text table.
//!
//! # JSON layout
//! Scripts find the headline numbers (means over images) at `overall.<metric>` and
//! `per_domain.<domain>.<metric>`, with metric keys `abs_rel`, `sq_rel`, `rmse`, `rmse_log`,
//! `log10`, `silog`, `d1`, `d2`, `d3`, next to `n_images`, `n_pixels` and `alignment`. The
//! pixel-pooled values sit at `overall.pooled.<metric>` and `per_domain.<domain>.pooled.<metric>`.
//! The top level also has `model`, `dataset`, `alignment`, `requested_alignment`, `pred_kind`,
//! `range`, `silog` (the convention), `options`, `images` (one row per scored image: `stem`,
//! `domain`, `n_pixels`, `scale`, `shift`, `metrics`) and `skipped` (images without a valid
//! pixel).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::align::{AlignMode, Alignment, PredKind};
use super::options::EvalOptions;
use crate::metrics::{AccumulatedMetrics, DepthMetrics, DepthRange, SILOG_LAMBDA};
use crate::{Error, Result};

/// The metrics of a set of images (all of them, or one domain).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// The mean over images of the per-image metrics (the headline numbers), flattened into
    /// this object in JSON.
    #[serde(flatten)]
    pub metrics: DepthMetrics,
    /// Number of scored images.
    pub n_images: usize,
    /// Number of valid pixels over those images.
    pub n_pixels: u64,
    /// The alignment used.
    pub alignment: Alignment,
    /// The metrics over all valid pixels pooled together.
    pub pooled: DepthMetrics,
}

impl Summary {
    /// A summary of accumulated metrics.
    pub fn new(acc: &AccumulatedMetrics, alignment: Alignment) -> Self {
        Summary {
            metrics: acc.mean,
            n_images: acc.n_images,
            n_pixels: acc.n_pixels,
            alignment,
            pooled: acc.pooled,
        }
    }
}

/// One scored image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageResult {
    /// The DIODE stem, e.g. `00019_00183_indoors_000_010`.
    pub stem: String,
    /// The domain (`indoors` or `outdoor` in DIODE).
    pub domain: String,
    /// Valid pixels in this image.
    pub n_pixels: u64,
    /// The fitted scale (in the alignment's space; 1 without alignment).
    pub scale: f64,
    /// The fitted shift (0 without alignment and for median scaling).
    pub shift: f64,
    /// Pixels left out because the prediction was NaN or infinite there (only with
    /// [`NonFinite::Mask`](super::NonFinite::Mask); otherwise such a prediction is an error).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub nonfinite_pixels: u64,
    /// This image's metrics.
    pub metrics: DepthMetrics,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

/// An image that was not scored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SkippedImage {
    /// The DIODE stem.
    pub stem: String,
    /// The domain.
    pub domain: String,
    /// Why it was not scored.
    pub reason: String,
}

/// The SILog convention of a report.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SilogConvention {
    /// `silog = sqrt(mean(d²) − λ·mean(d)²)`.
    pub lambda: f64,
    /// Whether the value is multiplied by 100 (never, in depthkit).
    pub times_100: bool,
}

impl Default for SilogConvention {
    fn default() -> Self {
        SilogConvention { lambda: SILOG_LAMBDA, times_100: false }
    }
}

/// What the video protocol adds to an [`EvalReport`] (its `video` object in JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VideoSummary {
    /// How the sequences were scored, in words.
    pub protocol: String,
    /// The mean TAE over the sequences that have one (two frames or more), ×100.
    pub tae: Option<f64>,
    /// One row per sequence, in path order.
    pub sequences: Vec<SequenceResult>,
}

/// One scored sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SequenceResult {
    /// Its folder below the dataset folder.
    pub name: String,
    /// Its domain.
    pub domain: String,
    /// Frames scored (with a valid pixel).
    pub frames: usize,
    /// The sequence's one fitted scale (in the alignment's space).
    pub scale: f64,
    /// The sequence's one fitted shift.
    pub shift: f64,
    /// The mean over its frames of the per-frame metrics.
    pub metrics: Option<DepthMetrics>,
    /// Its temporal alignment error (×100), `None` for a single frame.
    pub tae: Option<f64>,
}

/// The result of an evaluation (see the [module docs](self) for the JSON layout).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// The depthkit version that wrote the report.
    pub depthkit_version: String,
    /// The model id (hub id, directory or run directory), if a model was run.
    pub model: Option<String>,
    /// The dataset path.
    pub dataset: PathBuf,
    /// The alignment used.
    pub alignment: Alignment,
    /// The alignment asked for (`auto` resolves to [`EvalReport::alignment`]).
    pub requested_alignment: AlignMode,
    /// What the predictions held.
    pub pred_kind: PredKind,
    /// The scored depth range.
    pub range: DepthRange,
    /// The SILog convention.
    pub silog: SilogConvention,
    /// All options of the run.
    pub options: EvalOptions,
    /// All scored images.
    pub overall: Summary,
    /// Per domain, in name order.
    pub per_domain: BTreeMap<String, Summary>,
    /// One row per scored image, in evaluation order.
    pub images: Vec<ImageResult>,
    /// Images that had no valid pixel.
    pub skipped: Vec<SkippedImage>,
    /// The video protocol's per-sequence results and TAE, when sequences were scored.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub video: Option<VideoSummary>,
}

impl EvalReport {
    /// The report as pretty-printed JSON.
    pub fn to_json(&self) -> Result<String> {
        serde_json::to_string_pretty(self)
            .map_err(|e| Error::bad_input(format!("cannot serialise the report: {e}")))
    }

    /// Writes the JSON report to `path` atomically.
    pub fn write_json(&self, path: &Path) -> Result<()> {
        let mut json = self.to_json()?;
        json.push('\n');
        crate::fsutil::write_bytes_atomic(path, json.as_bytes())
    }

    /// The `n` worst images by `key` (one of [`DepthMetrics::KEYS`]): highest first for the
    /// error metrics, lowest first for `d1`, `d2`, `d3`. Ties keep evaluation order.
    pub fn worst(&self, n: usize, key: &str) -> Result<Vec<&ImageResult>> {
        if !DepthMetrics::KEYS.contains(&key) {
            return Err(Error::bad_input(format!(
                "unknown metric {key:?}: expected one of {}",
                DepthMetrics::KEYS.join(", ")
            )));
        }
        let higher_is_better = key.starts_with('d');
        let value = |r: &ImageResult| r.metrics.get(key).unwrap_or(f64::NAN);
        let mut rows: Vec<&ImageResult> = self.images.iter().collect();
        rows.sort_by(|a, b| {
            let (va, vb) = (value(a), value(b));
            if higher_is_better {
                va.total_cmp(&vb)
            } else {
                vb.total_cmp(&va)
            }
        });
        rows.truncate(n);
        Ok(rows)
    }

    /// A plain-text table for the terminal: a header with the model, dataset, alignment, range
    /// and SILog convention, then the means over images and the pixel-pooled values, each for
    /// all images and per domain.
    pub fn format_table(&self) -> String {
        const LABELS: [&str; 9] = [
            "AbsRel",
            "SqRel",
            "RMSE",
            "RMSElog",
            "log10",
            "SILog",
            "δ<1.25",
            "δ<1.25²",
            "δ<1.25³",
        ];
        let mut out = String::new();
        let model = self.model.as_deref().unwrap_or("(saved predictions)");
        let _ = writeln!(out, "model:     {model}");
        let _ = writeln!(out, "dataset:   {}", self.dataset.display());
        let _ = writeln!(
            out,
            "alignment: {} (requested {}), {} predictions",
            self.alignment,
            self.requested_alignment.as_str(),
            match self.pred_kind {
                PredKind::Depth => "depth",
                PredKind::Disparity => "disparity",
            }
        );
        let _ = writeln!(
            out,
            "range:     [{}, {}] m; SILog = sqrt(mean(d²) − {}·mean(d)²){}",
            self.range.min(),
            self.range.max(),
            self.silog.lambda,
            if self.silog.times_100 { " ×100" } else { ", not ×100" }
        );
        let mut header = format!("{:<20}{:>8}", "", "images");
        for l in LABELS {
            let _ = write!(header, "{l:>10}");
        }
        let row = |out: &mut String, name: &str, s: &Summary, pooled: bool| {
            let m = if pooled { &s.pooled } else { &s.metrics };
            let _ = write!(out, "{name:<20}{:>8}", s.n_images);
            for v in m.values() {
                let _ = write!(out, "{v:>10.4}");
            }
            out.push('\n');
        };
        for (title, pooled) in [("mean over images", false), ("pixel-pooled", true)] {
            let _ = writeln!(out, "\n{title}");
            let _ = writeln!(out, "{header}");
            row(&mut out, "overall", &self.overall, pooled);
            for (domain, s) in &self.per_domain {
                row(&mut out, &format!("  {domain}"), s, pooled);
            }
        }
        if let Some(v) = &self.video {
            let _ =
                writeln!(out, "\nvideo protocol: one {} alignment per sequence", self.alignment);
            let _ = writeln!(
                out,
                "{:<40}{:>8}{:>10}{:>10}{:>10}",
                "sequence", "frames", "AbsRel", "δ<1.25", "TAE"
            );
            let num = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.4}"));
            for s in &v.sequences {
                let _ = writeln!(
                    out,
                    "{:<40}{:>8}{:>10}{:>10}{:>10}",
                    s.name,
                    s.frames,
                    num(s.metrics.map(|m| m.abs_rel)),
                    num(s.metrics.map(|m| m.d1)),
                    num(s.tae)
                );
            }
            let _ = writeln!(
                out,
                "{:<40}{:>8}{:>10}{:>10}{:>10}",
                "mean over sequences (TAE)",
                v.sequences.len(),
                "",
                "",
                num(v.tae)
            );
        }
        if !self.skipped.is_empty() {
            let _ = writeln!(out, "\nskipped {} image(s):", self.skipped.len());
            for s in &self.skipped {
                let _ = writeln!(out, "  {} ({}): {}", s.stem, s.domain, s.reason);
            }
        }
        out
    }
}
