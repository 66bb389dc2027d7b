//! The video protocol: per-frame metrics after **one** alignment per sequence (fitted on the
//! valid pixels of all its frames together, as Video Depth Anything's and DepthCrafter's
//! benchmarks do), and the temporal alignment error ([`temporal`](super::temporal)) of the
//! aligned frames with the sequence's true poses and intrinsics.
//!
//! Each sequence's predictions are held at the ground truth's size until its frames are
//! scored (one fit needs them all); sequences are scored one after another.

use super::report::{SequenceResult, VideoSummary};
use super::runner::DepthSource;
use super::temporal::temporal_alignment_error;
use super::{
    align, finish_report, finite_mask, prediction_at_gt_size, runner, EvalOptions, EvalReport,
    ImageResult, SkippedImage,
};
use crate::data::sequence::Sequence;
use crate::metrics::{MetricAccumulator, PixelSums};
use crate::{Error, Result};

/// The protocol's description in reports.
pub const VIDEO_PROTOCOL: &str = "one alignment per sequence over all its frames; per-frame \
    metrics averaged over frames; TAE as Video Depth Anything's benchmark (eval_tae.py at \
    4f5ae231): each frame's aligned depth reprojected into the next with the true poses and K, \
    both directions, mean |D_next - D_proj| / D_next over the next frame's mask, x100";

/// Scores `sequences` with `source`'s predictions under the video protocol (see the module
/// docs); `progress` is called after each frame with the number of frames done.
///
/// # Errors
/// A frame that cannot be loaded or predicted, a frame whose size is not its sequence's, the
/// errors of [`evaluate`](super::evaluate), or no sequence at all.
pub fn evaluate_sequences(
    sequences: &[Sequence],
    source: &dyn DepthSource,
    opts: &EvalOptions,
    mut progress: impl FnMut(usize),
) -> Result<EvalReport> {
    if sequences.is_empty() {
        return Err(Error::dataset(&opts.dataset, "no sequence (sequence.json) to evaluate"));
    }
    let samples: Vec<_> =
        sequences.iter().flat_map(|s| s.frames.iter().map(|f| f.sample.clone())).collect();
    source.check(&samples)?;
    let opts = runner::options_for(source, opts);
    let alignment = opts.alignment();
    let mut acc = Accumulators::default();
    let mut rows = Vec::with_capacity(sequences.len());
    let mut done = 0;
    for seq in sequences {
        let n = seq.width * seq.height;
        let (mut pred, mut gt, mut mask) = (Vec::new(), Vec::new(), Vec::new());
        let (mut stems, mut nonfinite) = (Vec::new(), Vec::new());
        for frame in &seq.frames {
            let s = runner::eval_sample(&frame.sample, source)?;
            if (s.width, s.height) != (seq.width, seq.height) {
                return Err(Error::dataset(
                    &frame.sample.image,
                    format!(
                        "frame {} is {}x{}, but {} says {}x{}",
                        s.stem,
                        s.width,
                        s.height,
                        crate::fsutil::shown(&seq.file),
                        seq.width,
                        seq.height
                    ),
                ));
            }
            let p = prediction_at_gt_size(&s, &opts)?;
            let (m, removed) = finite_mask(&s, &p, &opts)?;
            nonfinite.push(removed);
            pred.extend_from_slice(&p);
            mask.extend_from_slice(&m);
            gt.extend_from_slice(&s.gt);
            stems.push(s.stem);
            done += 1;
            progress(done);
        }
        let aligned = align(&pred, &gt, &mask, alignment, opts.pred_kind, opts.range)?;
        let mut per_seq = MetricAccumulator::new();
        for (f, (stem, removed)) in stems.into_iter().zip(nonfinite).enumerate() {
            let r = f * n..(f + 1) * n;
            let sums = PixelSums::from_pixels(
                &aligned.depth[r.clone()],
                &gt[r.clone()],
                &mask[r],
                opts.range,
            );
            per_seq.add_sums(&sums);
            let frame = Frame { stem, domain: seq.domain.as_str(), nonfinite: removed };
            acc.add(&sums, frame, aligned.scale, aligned.shift, &opts);
        }
        let depths: Vec<&[f32]> = aligned.depth.chunks_exact(n).collect();
        let masks: Vec<&[bool]> = mask.chunks_exact(n).collect();
        let tae = temporal_alignment_error(
            &depths,
            &masks,
            seq.width,
            seq.height,
            seq.intrinsics,
            |a, b| seq.relative_pose(a, b),
        );
        let finished = per_seq.finish();
        rows.push(SequenceResult {
            name: seq.name.clone(),
            domain: seq.domain.as_str().to_string(),
            frames: finished.as_ref().map_or(0, |m| m.n_images),
            scale: aligned.scale,
            shift: aligned.shift,
            metrics: finished.map(|m| m.mean),
            tae,
        });
    }
    let taes: Vec<f64> = rows.iter().filter_map(|r| r.tae).collect();
    let mut report =
        finish_report(&opts, alignment, acc.overall, acc.domains, acc.images, acc.skipped, done)?;
    report.video = Some(VideoSummary {
        protocol: VIDEO_PROTOCOL.into(),
        tae: (!taes.is_empty()).then(|| taes.iter().sum::<f64>() / taes.len() as f64),
        sequences: rows,
    });
    Ok(report)
}

/// A scored frame's name and its pixels left out as non-finite.
struct Frame<'a> {
    stem: String,
    domain: &'a str,
    nonfinite: u64,
}

/// The per-frame accumulators [`finish_report`] takes.
#[derive(Default)]
struct Accumulators {
    overall: MetricAccumulator,
    domains: std::collections::BTreeMap<String, MetricAccumulator>,
    images: Vec<ImageResult>,
    skipped: Vec<SkippedImage>,
}

impl Accumulators {
    fn add(&mut self, sums: &PixelSums, f: Frame<'_>, scale: f64, shift: f64, opts: &EvalOptions) {
        let (stem, domain) = (f.stem, f.domain);
        match self.overall.add_sums(sums) {
            Some(metrics) => {
                self.domains.entry(domain.to_string()).or_default().add_sums(sums);
                self.images.push(ImageResult {
                    stem,
                    domain: domain.to_string(),
                    n_pixels: sums.n,
                    scale,
                    shift,
                    nonfinite_pixels: f.nonfinite,
                    metrics,
                });
            }
            None => self.skipped.push(SkippedImage {
                stem,
                domain: domain.to_string(),
                reason: format!(
                    "no valid ground-truth pixel in [{}, {}] m",
                    opts.range.min(),
                    opts.range.max()
                ),
            }),
        }
    }
}
