//! The worst-N figure of `depthkit eval --worst N`: one row per image, worst AbsRel first, with
//! four panels: the image, the ground truth, the aligned prediction and the error map.
//!
//! - **Ground truth**: jet over the valid pixels' depth range, invalid pixels black, colour bar
//!   in metres.
//! - **Prediction**: the prediction after the report's alignment (exactly what was scored),
//!   every pixel, on the ground truth's colour scale so that the two compare directly.
//! - **Error**: the per-pixel absolute relative error `|p − g| / g` on the scored pixels
//!   (mask set, ground truth in range), inferno from 0 to the image's largest error, other
//!   pixels black.
//!
//! [`evaluate`](super::evaluate) does not keep predictions, so the worst images' predictions are
//! computed again ([`worst_images`]): from the same source, with the same resize and alignment.

use std::path::Path;

use image::RgbImage;

use super::align::{align, Alignment};
use super::report::EvalReport;
use super::resize::resize_bilinear;
use super::runner::{eval_sample_with_image, DepthSource};
use crate::data::diode::Sample;
use crate::viz::{colorize, ColorBar, Colormap, Figure, Panel};
use crate::{Error, Result};

/// The ranking metric of the figure: the highest AbsRel comes first.
pub const WORST_METRIC: &str = "abs_rel";

/// Panel height in the figure; many rows get smaller panels so that the figure stays within
/// [`crate::viz::figure::MAX_FIGURE_SIDE`].
const PANEL_HEIGHT: u32 = 256;

/// One row of the figure: an image with its ground truth and aligned prediction.
///
/// # Shapes
/// `gt`, `valid` and `pred` are `height × width` row-major; `image` is `width × height` RGB8.
#[derive(Debug, Clone, PartialEq)]
pub struct WorstImage {
    /// The image's stem.
    pub stem: String,
    /// Its domain.
    pub domain: String,
    /// Its AbsRel (as in the report).
    pub abs_rel: f64,
    /// The RGB image.
    pub image: RgbImage,
    /// Ground-truth depth in metres.
    pub gt: Vec<f32>,
    /// The pixels that were scored (mask set, ground truth finite and in range).
    pub valid: Vec<bool>,
    /// The aligned prediction, depth in metres, at the ground-truth size.
    pub pred: Vec<f32>,
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
}

/// The `n` worst images of `report` by AbsRel, predicted again by `source` and aligned as the
/// report was (`report.alignment`, `report.pred_kind`, `report.range`). `samples` are the
/// evaluated samples (to find the files by stem).
///
/// # Errors
/// A worst image that is not among `samples`, or that cannot be loaded, predicted or aligned.
pub fn worst_images(
    report: &EvalReport,
    samples: &[Sample],
    source: &dyn DepthSource,
    n: usize,
) -> Result<Vec<WorstImage>> {
    let mut out = Vec::new();
    for row in report.worst(n, WORST_METRIC)? {
        let sample = samples
            .iter()
            .find(|s| s.stem == row.stem && s.domain.as_str() == row.domain)
            .ok_or_else(|| {
                Error::dataset(
                    &report.dataset,
                    format!(
                        "image {} ({}) is not among the evaluated samples",
                        row.stem, row.domain
                    ),
                )
            })?;
        let (mut s, image) = eval_sample_with_image(sample, source)?;
        let (h, w) = (s.height, s.width);
        if (s.pred_height, s.pred_width) != (h, w) {
            s.pred = resize_bilinear(&s.pred, s.pred_height, s.pred_width, h, w)?;
        }
        let aligned =
            align(&s.pred, &s.gt, &s.valid_mask, report.alignment, report.pred_kind, report.range)?;
        let valid: Vec<bool> =
            s.gt.iter()
                .zip(&s.valid_mask)
                .map(|(&g, &m)| m && g.is_finite() && report.range.contains(g))
                .collect();
        out.push(WorstImage {
            stem: row.stem.clone(),
            domain: row.domain.clone(),
            abs_rel: row.metrics.abs_rel,
            image,
            gt: s.gt,
            valid,
            pred: aligned.depth,
            height: h,
            width: w,
        });
    }
    Ok(out)
}

/// Minimum and maximum of `values` where `valid`, if any.
fn valid_range(values: &[f32], valid: &[bool]) -> Option<(f32, f32)> {
    let mut it = values.iter().zip(valid).filter(|(v, &m)| m && v.is_finite()).map(|(&v, _)| v);
    let first = it.next()?;
    Some(it.fold((first, first), |(lo, hi), v| (lo.min(v), hi.max(v))))
}

/// The figure: one row of four panels per image (see the [module docs](self)), titled with the
/// rank, stem, domain and AbsRel; `alignment` names the prediction column.
///
/// # Errors
/// An image whose arrays do not match its size.
pub fn worst_figure(rows: &[WorstImage], alignment: Alignment) -> Result<Figure> {
    if rows.is_empty() {
        return Err(Error::bad_input("worst-images figure: no image to draw"));
    }
    // Every image is scaled to one panel height, small images up and large ones down.
    let fit = (20_000 / rows.len()).max(32);
    let panel_h = PANEL_HEIGHT.min(fit as u32);
    let mut figure = Figure::new()
        .columns(4)
        .panel_height(panel_h)
        .title(format!("Worst {} image(s) by AbsRel", rows.len()));
    for (i, r) in rows.iter().enumerate() {
        let (w, h) = (r.width, r.height);
        let (lo, hi) = valid_range(&r.gt, &r.valid).unwrap_or((0.0, 1.0));
        let gt = colorize(&r.gt, w, h, Colormap::Jet, Some((lo, hi)), Some(&r.valid))?;
        let pred = colorize(&r.pred, w, h, Colormap::Jet, Some((lo, hi)), None)?;
        let err: Vec<f32> = r
            .pred
            .iter()
            .zip(&r.gt)
            .zip(&r.valid)
            .map(|((&p, &g), &m)| if m { (p - g).abs() / g } else { f32::NAN })
            .collect();
        let (_, err_hi) = valid_range(&err, &r.valid).unwrap_or((0.0, 1.0));
        let err_hi = if err_hi > 0.0 { err_hi } else { 1.0 };
        let err_img = colorize(&err, w, h, Colormap::Inferno, Some((0.0, err_hi)), Some(&r.valid))?;
        figure = figure
            .panel(Panel::new(r.image.clone()).title(format!("#{} {}", i + 1, r.stem)))
            .panel(
                Panel::new(gt)
                    .title(format!("Ground truth ({})", r.domain))
                    .colorbar(ColorBar::new(Colormap::Jet, lo, hi).unit("m")),
            )
            .panel(
                Panel::new(pred)
                    .title(format!("Prediction ({alignment})"))
                    .colorbar(ColorBar::new(Colormap::Jet, lo, hi).unit("m")),
            )
            .panel(
                Panel::new(err_img)
                    .title(format!("|p-g|/g, AbsRel {:.4}", r.abs_rel))
                    .colorbar(ColorBar::new(Colormap::Inferno, 0.0, err_hi)),
            );
    }
    Ok(figure)
}

/// Draws the `n` worst images of `report` ([`worst_images`], [`worst_figure`]) and writes the
/// figure to `path` (PNG or JPEG by extension) atomically. Returns the number of rows drawn
/// (`n`, or fewer when fewer images were scored).
///
/// # Errors
/// Those of [`worst_images`] and [`worst_figure`], and the figure's write.
pub fn write_worst_figure(
    report: &EvalReport,
    samples: &[Sample],
    source: &dyn DepthSource,
    n: usize,
    path: &Path,
) -> Result<usize> {
    let rows = worst_images(report, samples, source, n)?;
    worst_figure(&rows, report.alignment)?.save(path)?;
    Ok(rows.len())
}
