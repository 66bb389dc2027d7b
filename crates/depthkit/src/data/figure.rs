//! The tutorial's figure of a DIODE sample: "Image", "Raw Depth Map" (jet, every pixel) and
//! "Masked Depth Map" (jet over the valid pixels' range, invalid pixels black, with a colour
//! bar in metres). `depthkit show` and `depthkit demo` draw it.

use super::diode::RawSample;
use crate::viz::{self, ColorBar, Colormap, Figure, Panel};
use crate::Result;

/// The three-panel figure of `raw`, at most 384 pixels high.
///
/// # Errors
/// The sample's arrays do not match its size.
pub fn sample_figure(raw: &RawSample) -> Result<Figure> {
    let (w, h) = (raw.width, raw.height);
    let raw_map = viz::colorize(&raw.depth, w, h, Colormap::Jet, None, None)?;
    let (lo, hi) = raw
        .depth
        .iter()
        .zip(&raw.mask)
        .filter(|(_, &m)| m)
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), (&v, _)| (a.min(v), b.max(v)));
    let range = (lo.is_finite() && hi.is_finite()).then_some((lo, hi));
    let masked = viz::colorize(&raw.depth, w, h, Colormap::Jet, range, Some(raw.mask.as_slice()))?;
    let (lo, hi) = range.unwrap_or((0.0, 1.0));
    Ok(Figure::new()
        .panel(Panel::new(raw.image.clone()).title("Image"))
        .panel(Panel::new(raw_map).title("Raw Depth Map"))
        .panel(
            Panel::new(masked)
                .title("Masked Depth Map")
                .colorbar(ColorBar::new(Colormap::Jet, lo, hi).unit("m").label("depth")),
        )
        .panel_height(h.min(384) as u32))
}
