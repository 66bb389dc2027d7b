//! Evaluation: the field's standard depth metrics, alignment protocols, and the report that
//! `depthkit eval` prints and writes.
//!
//! The protocol (formulas, valid-pixel rule, ranges, alignments, SILog convention, references)
//! is documented in `docs/evaluation.md`; each part also in its module:
//! - [`crate::metrics`] (below both this module and training, which scores its validation with
//!   it): [`DepthMetrics`], [`compute_metrics`], [`MetricAccumulator`], [`DepthRange`].
//! - [`align`](mod@align): [`Alignment`], [`AlignMode`] (`auto`), [`PredKind`], [`align()`].
//! - `resize`: [`resize_bilinear`], used when a prediction is not at the ground-truth size.
//! - [`report`]: [`EvalReport`], its JSON and its table.
//! - `baseline`: a training run against the mean-log-depth baseline ([`evaluate_samples`]).
//! - [`video`]: the video protocol over `sequence.json` sequences ([`evaluate_sequences`]: one
//!   alignment per sequence) and [`temporal`], the temporal alignment error (TAE).
//!
//! [`evaluate`] ties them together over a stream of [`EvalSample`]s: for each image it resizes
//! the prediction to the ground truth, aligns it, scores it, and accumulates per domain and
//! overall.
//!
//! ```
//! use depthkit::eval::{evaluate, EvalOptions, EvalSample, PredKind};
//!
//! let gt = vec![1.0, 2.0, 4.0, 8.0];
//! let sample = EvalSample {
//!     stem: "img".into(),
//!     domain: "indoors".into(),
//!     // A relative model's disparity: 1/depth up to scale and shift.
//!     pred: gt.iter().map(|d| 3.0 / d + 0.5).collect(),
//!     pred_height: 2,
//!     pred_width: 2,
//!     gt,
//!     valid_mask: vec![true; 4],
//!     height: 2,
//!     width: 2,
//! };
//! let mut opts = EvalOptions::new("data/diode/val");
//! opts.pred_kind = PredKind::Disparity; // auto → lsq-disparity
//! let report = evaluate([Ok(sample)], &opts, |_| {}).unwrap();
//! assert_eq!(report.alignment.as_str(), "lsq-disparity");
//! assert!(report.overall.metrics.abs_rel < 1e-5);
//! ```

/// The alignments, at the metrics' layer so that training's validation uses them too.
pub use crate::align;
pub(crate) mod baseline;

mod options;
pub mod report;
pub(crate) mod resize;
pub mod runner;
pub mod temporal;
pub mod video;
pub mod worst;

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub use crate::metrics::{
    compute_metrics, AccumulatedMetrics, DepthMetrics, DepthRange, MetricAccumulator, PixelSums,
    SILOG_LAMBDA,
};
pub use align::{align, AlignMode, AlignedPrediction, Alignment, PredKind};
pub use baseline::{evaluate_samples, mean_log_depth, Evaluation};
pub use options::{EvalOptions, NonFinite};
pub use report::{
    EvalReport, ImageResult, SequenceResult, SilogConvention, SkippedImage, Summary, VideoSummary,
};
pub use resize::resize_bilinear;
pub use video::evaluate_sequences;

use crate::{Error, Result};

/// One image to score: its ground truth and a prediction (at any size).
#[derive(Debug, Clone, PartialEq)]
pub struct EvalSample {
    /// The image's stem, e.g. `00019_00183_indoors_000_010`.
    pub stem: String,
    /// The domain the image belongs to (`indoors` or `outdoor` in DIODE).
    pub domain: String,
    /// Ground-truth depth in metres, `height × width`, row-major (DIODE's trailing channel
    /// squeezed).
    pub gt: Vec<f32>,
    /// The dataset's validity mask, `height × width`.
    pub valid_mask: Vec<bool>,
    /// Ground-truth height.
    pub height: usize,
    /// Ground-truth width.
    pub width: usize,
    /// The prediction (depth or disparity, see [`EvalOptions::pred_kind`]),
    /// `pred_height × pred_width`, row-major.
    pub pred: Vec<f32>,
    /// Prediction height.
    pub pred_height: usize,
    /// Prediction width.
    pub pred_width: usize,
}

/// The path to name in an error about `sample`'s prediction: its saved file, when there is one.
fn prediction_path(opts: &EvalOptions, stem: &str) -> PathBuf {
    match &opts.pred_dir {
        Some(dir) => dir.join(format!("{stem}.npy")),
        None => opts.dataset.clone(),
    }
}

/// Checks a sample's shapes and returns its prediction at the ground-truth size.
fn prediction_at_gt_size<'a>(s: &'a EvalSample, opts: &EvalOptions) -> Result<Cow<'a, [f32]>> {
    let data = opts.dataset.as_path();
    let (h, w) = (s.height, s.width);
    let gt_len = h.checked_mul(w).filter(|&n| n > 0);
    if gt_len != Some(s.gt.len()) {
        return Err(sample_error(
            data,
            s,
            format!("ground truth has {} values, not {h}×{w}", s.gt.len()),
        ));
    }
    if s.valid_mask.len() != s.gt.len() {
        return Err(sample_error(
            data,
            s,
            format!("mask has {} values, ground truth {h}×{w}", s.valid_mask.len()),
        ));
    }
    let (ph, pw) = (s.pred_height, s.pred_width);
    let pred_path = prediction_path(opts, &s.stem);
    let pred_len = ph.checked_mul(pw).filter(|&n| n > 0);
    if pred_len != Some(s.pred.len()) {
        return Err(sample_error(
            &pred_path,
            s,
            format!("prediction has {} values, not {ph}×{pw}", s.pred.len()),
        ));
    }
    if (ph, pw) == (h, w) {
        return Ok(Cow::Borrowed(&s.pred));
    }
    if let Some(tolerance) = opts.max_aspect_change {
        let change = (ph as f64 / pw as f64) / (h as f64 / w as f64) - 1.0;
        if change.abs() > tolerance {
            let hint = if (ph, pw) == (w, h) { " (transposed?)" } else { "" };
            return Err(sample_error(
                &pred_path,
                s,
                format!(
                    "prediction is {ph}×{pw}{hint}, ground truth {h}×{w}: aspect ratios differ by \
                     {:.0}% (more than {:.0}% is taken as a mismatch)",
                    change.abs() * 100.0,
                    tolerance * 100.0
                ),
            ));
        }
    }
    resize_bilinear(&s.pred, ph, pw, h, w).map(Cow::Owned)
}

/// The sample's validity mask, less the pixels where the prediction (at the ground truth's
/// size) is not finite, and how many valid pixels that removed. Non-finite values are an error
/// unless [`EvalOptions::nonfinite`] is [`NonFinite::Mask`]: scored silently they would turn
/// every metric into NaN, or vanish from a sum.
fn finite_mask<'a>(
    s: &'a EvalSample,
    pred: &[f32],
    opts: &EvalOptions,
) -> Result<(Cow<'a, [bool]>, u64)> {
    let bad = s.pred.iter().filter(|v| !v.is_finite()).count();
    if bad == 0 {
        return Ok((Cow::Borrowed(&s.valid_mask), 0));
    }
    if opts.nonfinite == NonFinite::Error {
        return Err(sample_error(
            &prediction_path(opts, &s.stem),
            s,
            format!(
                "prediction has {bad} non-finite value(s) (NaN or infinity) of {}; pass \
                 --nonfinite mask to leave those pixels out of the score and count them",
                s.pred.len()
            ),
        ));
    }
    let mut removed = 0;
    let mask = s
        .valid_mask
        .iter()
        .zip(pred)
        .map(|(&valid, v)| {
            let keep = valid && v.is_finite();
            removed += u64::from(valid && !keep);
            keep
        })
        .collect();
    Ok((Cow::Owned(mask), removed))
}

fn sample_error(path: &Path, s: &EvalSample, message: String) -> Error {
    Error::dataset(path, format!("image {} ({}): {message}", s.stem, s.domain))
}

/// Scores every sample and returns the report.
///
/// For each sample, in order: the shapes are checked; a prediction at another size is resized
/// to the ground truth with [`resize_bilinear`] (half-pixel bilinear, PyTorch's
/// `align_corners=False`), unless its aspect ratio differs by more than
/// [`EvalOptions::max_aspect_change`]; it is aligned with the alignment `opts.align` resolves to
/// ([`EvalOptions::alignment`]); it is scored on its valid pixels and added to the overall and
/// per-domain accumulators. An image without a valid pixel is listed in
/// [`EvalReport::skipped`]. `progress` is called after each sample with the number done.
///
/// # Errors
/// The first `Err` item of `samples`; a sample with inconsistent shapes (naming the image and,
/// with [`EvalOptions::pred_dir`], the prediction file); no sample at all; no sample with a
/// valid pixel.
pub fn evaluate<I>(
    samples: I,
    opts: &EvalOptions,
    mut progress: impl FnMut(usize),
) -> Result<EvalReport>
where
    I: IntoIterator<Item = Result<EvalSample>>,
{
    let alignment = opts.alignment();
    let mut overall = MetricAccumulator::new();
    let mut domains: BTreeMap<String, MetricAccumulator> = BTreeMap::new();
    let mut images = Vec::new();
    let mut skipped = Vec::new();
    let mut done = 0;
    for sample in samples {
        let s = sample?;
        let pred = prediction_at_gt_size(&s, opts)?;
        let (valid_mask, nonfinite_pixels) = finite_mask(&s, &pred, opts)?;
        let aligned = align(&pred, &s.gt, &valid_mask, alignment, opts.pred_kind, opts.range)?;
        let sums = PixelSums::from_pixels(&aligned.depth, &s.gt, &valid_mask, opts.range);
        match overall.add_sums(&sums) {
            Some(metrics) => {
                domains.entry(s.domain.clone()).or_default().add_sums(&sums);
                images.push(ImageResult {
                    stem: s.stem,
                    domain: s.domain,
                    n_pixels: sums.n,
                    scale: aligned.scale,
                    shift: aligned.shift,
                    nonfinite_pixels,
                    metrics,
                });
            }
            None => skipped.push(SkippedImage {
                stem: s.stem,
                domain: s.domain,
                reason: format!(
                    "no valid ground-truth pixel in [{}, {}] m",
                    opts.range.min(),
                    opts.range.max()
                ),
            }),
        }
        done += 1;
        progress(done);
    }
    finish_report(opts, alignment, overall, domains, images, skipped, done)
}

/// The report of `done` scored samples from their accumulators.
fn finish_report(
    opts: &EvalOptions,
    alignment: Alignment,
    overall: MetricAccumulator,
    domains: BTreeMap<String, MetricAccumulator>,
    images: Vec<ImageResult>,
    skipped: Vec<SkippedImage>,
    done: usize,
) -> Result<EvalReport> {
    if done == 0 {
        return Err(Error::dataset(
            &opts.dataset,
            "nothing to evaluate: the dataset (or the selected subset and domains) has no image",
        ));
    }
    let Some(total) = overall.finish() else {
        return Err(Error::dataset(
            &opts.dataset,
            format!(
                "none of the {done} image(s) has a valid ground-truth pixel in [{}, {}] m",
                opts.range.min(),
                opts.range.max()
            ),
        ));
    };
    let per_domain = domains
        .iter()
        .filter_map(|(d, acc)| Some((d.clone(), Summary::new(&acc.finish()?, alignment))))
        .collect();
    Ok(EvalReport {
        depthkit_version: env!("CARGO_PKG_VERSION").to_string(),
        model: opts.model.clone(),
        dataset: opts.dataset.clone(),
        alignment,
        requested_alignment: opts.align,
        pred_kind: opts.pred_kind,
        range: opts.range,
        silog: SilogConvention::default(),
        options: opts.clone(),
        overall: Summary::new(&total, alignment),
        per_domain,
        images,
        skipped,
        video: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(stem: &str, domain: &str, gt: Vec<f32>, pred: Vec<f32>, h: usize) -> EvalSample {
        let w = gt.len() / h;
        EvalSample {
            stem: stem.into(),
            domain: domain.into(),
            valid_mask: vec![true; gt.len()],
            gt,
            height: h,
            width: w,
            pred_height: h,
            pred_width: pred.len() / h,
            pred,
        }
    }

    #[test]
    fn empty_and_all_invalid_are_errors() {
        let opts = EvalOptions::new("/data/diode");
        let err = evaluate(Vec::<Result<EvalSample>>::new(), &opts, |_| {}).unwrap_err();
        assert!(err.to_string().contains("nothing to evaluate"), "{err}");
        let s = sample("a", "indoors", vec![0.0; 4], vec![1.0; 4], 2);
        let err = evaluate([Ok(s)], &opts, |_| {}).unwrap_err();
        assert!(err.to_string().contains("none of the 1 image"), "{err}");
    }

    #[test]
    fn shape_errors_name_the_image_and_file() {
        let mut opts = EvalOptions::new("/data/diode");
        opts.pred_dir = Some("/preds".into());
        let mut s = sample("a", "indoors", vec![1.0; 6], vec![1.0; 6], 2);
        s.pred.pop();
        let err = evaluate([Ok(s)], &opts, |_| {}).unwrap_err().to_string();
        assert!(err.contains("/preds/a.npy") && err.contains("image a (indoors)"), "{err}");

        let mut s = sample("b", "outdoor", vec![1.0; 6], vec![1.0; 6], 2);
        (s.pred_height, s.pred_width) = (3, 2);
        let err = evaluate([Ok(s)], &opts, |_| {}).unwrap_err().to_string();
        assert!(err.contains("transposed"), "{err}");

        let mut s = sample("c", "outdoor", vec![1.0; 6], vec![1.0; 6], 2);
        s.valid_mask.pop();
        assert!(evaluate([Ok(s)], &opts, |_| {}).is_err());

        let err = evaluate([Err(Error::bad_input("missing prediction"))], &opts, |_| {});
        assert!(err.unwrap_err().to_string().contains("missing prediction"));
    }

    #[test]
    fn domains_progress_and_skipped() {
        let opts = EvalOptions::new("/data/diode");
        let samples = vec![
            Ok(sample("a", "indoors", vec![1.0, 2.0], vec![1.0, 2.0], 1)),
            Ok(sample("b", "outdoor", vec![10.0, 20.0], vec![20.0, 40.0], 1)),
            Ok(sample("c", "outdoor", vec![0.0, 0.0], vec![1.0, 1.0], 1)),
        ];
        let mut calls = Vec::new();
        let r = evaluate(samples, &opts, |n| calls.push(n)).unwrap();
        assert_eq!(calls, vec![1, 2, 3]);
        assert_eq!(r.alignment, Alignment::None);
        assert_eq!(r.overall.n_images, 2);
        assert!((r.overall.metrics.abs_rel - 0.5).abs() < 1e-12);
        assert_eq!(r.per_domain["indoors"].metrics.abs_rel, 0.0);
        assert!((r.per_domain["outdoor"].metrics.abs_rel - 1.0).abs() < 1e-12);
        assert_eq!(r.skipped.len(), 1);
        assert_eq!(r.worst(1, "abs_rel").unwrap()[0].stem, "b");
        assert_eq!(r.worst(5, "d1").unwrap()[0].stem, "b");
        assert!(r.worst(1, "nope").is_err());
        let table = r.format_table();
        assert!(table.contains("overall") && table.contains("  outdoor"), "{table}");
    }
}
