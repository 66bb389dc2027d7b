//! Figures: a row or grid of image panels with titles and optional colour bars, on white, like
//! `plt.subplots(1, n)` with `imshow` panels and `plt.colorbar`.
//!
//! ```
//! use depthkit::viz::{colorize, Colormap, ColorBar, Figure, Panel};
//! let depth: Vec<f32> = (0..64 * 48).map(|i| (i % 64) as f32 / 8.0).collect();
//! let colored = colorize(&depth, 64, 48, Colormap::Jet, None, None).unwrap();
//! let figure = Figure::new()
//!     .panel(Panel::new(colored.clone()).title("Raw Depth Map"))
//!     .panel(Panel::new(colored).title("Masked Depth Map").colorbar(ColorBar::new(Colormap::Jet, 0.0, 7.9).unit("m")));
//! let img = figure.render();
//! assert_eq!((img.width(), img.height()), (figure.layout().width, figure.layout().height));
//! ```

use std::path::Path;

use image::imageops::FilterType;
use image::{Rgb, RgbImage};

use super::colormap::Colormap;
use super::draw::{fill_rect, stroke_rect};
use super::font::{draw_text_aligned, draw_text_vertical, line_height, text_width, Align};
use super::plot::{nice_ticks, tick_labels};
use crate::{Error, Result};

const BLACK: Rgb<u8> = Rgb([0, 0, 0]);
const WHITE: Rgb<u8> = Rgb([255, 255, 255]);
/// Largest panel height a figure renders; taller requests are clamped.
pub const MAX_PANEL_HEIGHT: u32 = 8192;
/// Largest figure side in pixels: [`Figure::render`] clips beyond it and [`Figure::save`] refuses.
pub const MAX_FIGURE_SIDE: u32 = 32768;

/// A vertical colour bar beside a panel: the colormap's gradient from `low` (bottom) to `high`
/// (top), 4–6 tick labels and an optional rotated label.
#[derive(Debug, Clone, PartialEq)]
pub struct ColorBar {
    /// The colormap, which should be the one the panel was colorized with.
    pub cmap: Colormap,
    /// Value at the bottom of the bar.
    pub low: f32,
    /// Value at the top of the bar.
    pub high: f32,
    /// Unit appended to each tick label (e.g. `"m"` gives `"2.5 m"`); empty for none.
    pub unit: String,
    /// Label drawn rotated to the right of the tick labels (e.g. `"Depth"`); empty for none.
    pub label: String,
}

impl ColorBar {
    /// A colour bar for values `low..=high` in `cmap`, without unit or label.
    pub fn new(cmap: Colormap, low: f32, high: f32) -> Self {
        ColorBar { cmap, low, high, unit: String::new(), label: String::new() }
    }

    /// Sets the unit appended to the tick labels.
    pub fn unit(mut self, unit: impl Into<String>) -> Self {
        self.unit = unit.into();
        self
    }

    /// Sets the rotated label.
    pub fn label(mut self, label: impl Into<String>) -> Self {
        self.label = label.into();
        self
    }

    /// The tick values and their labels (with the unit).
    pub fn ticks(&self) -> Vec<(f64, String)> {
        let (lo, hi) = (f64::from(self.low.min(self.high)), f64::from(self.low.max(self.high)));
        let mut ticks = nice_ticks(lo, hi, 6, false);
        if ticks.len() < 4 && hi > lo {
            // A range like 0.3..0.9 has few nice steps: take a finer one.
            let finer = nice_ticks(lo, hi, 9, false);
            if finer.len() <= 6 || ticks.len() < 2 {
                ticks = finer;
            }
        }
        let labels = tick_labels(&ticks);
        ticks
            .into_iter()
            .zip(labels)
            .map(|(t, l)| (t, if self.unit.is_empty() { l } else { format!("{l} {}", self.unit) }))
            .collect()
    }
}

/// One image panel of a [`Figure`].
#[derive(Debug, Clone)]
pub struct Panel {
    /// The image, scaled to the figure's panel height when rendered.
    pub image: RgbImage,
    /// Title centred above the image; empty for none.
    pub title: String,
    /// Colour bar to the right of the image.
    pub colorbar: Option<ColorBar>,
}

impl Panel {
    /// A panel showing `image`, without title or colour bar.
    pub fn new(image: RgbImage) -> Self {
        Panel { image, title: String::new(), colorbar: None }
    }

    /// Sets the title.
    pub fn title(mut self, title: impl Into<String>) -> Self {
        self.title = title.into();
        self
    }

    /// Adds a colour bar.
    pub fn colorbar(mut self, colorbar: ColorBar) -> Self {
        self.colorbar = Some(colorbar);
        self
    }
}

/// A figure: panels laid out in rows of `columns`, scaled to one height, on white.
#[derive(Debug, Clone, Default)]
pub struct Figure {
    /// The panels, in reading order.
    pub panels: Vec<Panel>,
    /// Panels per row; `None` puts all panels in one row.
    pub columns: Option<usize>,
    /// Height every panel image is scaled to; `None` uses the tallest panel's height.
    pub panel_height: Option<u32>,
    /// Text and spacing magnification; `None` picks one from the panel height
    /// (1 up to 799 px, 2 up to 1599 px, ...).
    pub scale: Option<u32>,
    /// Title above the whole figure; empty for none.
    pub title: String,
}

/// Where [`Figure::render`] puts things, in pixels.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FigureLayout {
    /// Width of the figure (the rendered image is at most [`MAX_FIGURE_SIDE`] wide).
    pub width: u32,
    /// Height of the figure (the rendered image is at most [`MAX_FIGURE_SIDE`] high).
    pub height: u32,
    /// Text magnification used.
    pub scale: u32,
    /// Each panel's image rectangle `(x, y, width, height)`, in panel order.
    pub images: Vec<(u32, u32, u32, u32)>,
    /// Each panel's colour bar rectangle `(x, y, width, height)`, if it has one.
    pub colorbars: Vec<Option<(u32, u32, u32, u32)>>,
}

struct Metrics {
    s: u32,
    margin: u32,
    h_gap: u32,
    v_gap: u32,
    title_h: u32,
    bar_gap: u32,
    bar_w: u32,
    tick_len: u32,
    pad: u32,
}

impl Metrics {
    fn new(s: u32) -> Self {
        Metrics {
            s,
            margin: 12 * s,
            h_gap: 20 * s,
            v_gap: 14 * s,
            title_h: line_height(s) + 6 * s,
            bar_gap: 10 * s,
            bar_w: 16 * s,
            tick_len: 4 * s,
            pad: 3 * s,
        }
    }

    /// Width of a colour bar with its ticks, labels and gap.
    fn colorbar_extent(&self, bar: &ColorBar) -> u32 {
        let labels = bar.ticks().iter().map(|(_, l)| text_width(l, self.s)).max().unwrap_or(0);
        let label = if bar.label.is_empty() { 0 } else { self.pad * 2 + line_height(self.s) };
        self.bar_gap + self.bar_w + self.tick_len + self.pad + labels + label
    }
}

impl Figure {
    /// An empty figure (all panels in one row, natural height, automatic scale).
    pub fn new() -> Self {
        Figure::default()
    }

    /// Appends a panel.
    pub fn panel(mut self, panel: Panel) -> Self {
        self.panels.push(panel);
        self
    }

    /// Sets the number of panels per row.
    pub fn columns(mut self, columns: usize) -> Self {
        self.columns = Some(columns);
        self
    }

    /// Sets the height every panel image is scaled to.
    pub fn panel_height(mut self, height: u32) -> Self {
        self.panel_height = Some(height);
        self
    }

    /// Sets the text and spacing magnification.
    pub fn scale(mut self, scale: u32) -> Self {
        self.scale = Some(scale);
        self
    }

    /// Sets the figure title.
    pub fn title(mut self, title: impl Into<String>) -> Self {
        self.title = title.into();
        self
    }

    fn height(&self) -> u32 {
        let natural = self.panels.iter().map(|p| p.image.height()).max().unwrap_or(0);
        self.panel_height.unwrap_or(natural).clamp(1, MAX_PANEL_HEIGHT)
    }

    fn scaled_width(image: &RgbImage, h: u32) -> u32 {
        if image.width() == 0 || image.height() == 0 {
            return h;
        }
        let w = (u64::from(image.width()) * u64::from(h) + u64::from(image.height()) / 2)
            / u64::from(image.height());
        w.clamp(1, u64::from(MAX_FIGURE_SIDE)) as u32
    }

    /// Computes the layout [`render`](Self::render) uses.
    pub fn layout(&self) -> FigureLayout {
        let h = self.height();
        let s = self.scale.unwrap_or(1 + h / 800).clamp(1, 16);
        let m = Metrics::new(s);
        let n = self.panels.len();
        let cols = self.columns.unwrap_or(n).clamp(1, n.max(1));
        let rows = n.div_ceil(cols);

        let cell_w: Vec<(u32, u32)> = self
            .panels
            .iter()
            .map(|p| {
                let img_w = Self::scaled_width(&p.image, h);
                let bar = p.colorbar.as_ref().map_or(0, |b| m.colorbar_extent(b));
                (img_w, img_w.saturating_add(bar).max(text_width(&p.title, s)))
            })
            .collect();
        let mut col_w = vec![0u32; cols];
        for (i, &(_, w)) in cell_w.iter().enumerate() {
            if let Some(c) = col_w.get_mut(i % cols) {
                *c = (*c).max(w);
            }
        }
        let row_title: Vec<bool> = (0..rows)
            .map(|r| self.panels.iter().skip(r * cols).take(cols).any(|p| !p.title.is_empty()))
            .collect();

        let fig_title_h = if self.title.is_empty() { 0 } else { m.title_h + m.pad };
        // Sums in u64 and saturating conversions, so that absurd inputs cannot overflow.
        let to_u32 = |v: u64| u32::try_from(v).unwrap_or(u32::MAX);
        let gaps = |k: usize, gap: u32| k.saturating_sub(1) as u64 * u64::from(gap);
        let width = 2 * u64::from(m.margin)
            + col_w.iter().map(|&w| u64::from(w)).sum::<u64>()
            + gaps(cols, m.h_gap);
        let rows_h: u64 = row_title
            .iter()
            .map(|&t| u64::from(h) + if t { u64::from(m.title_h) } else { 0 })
            .sum();
        let height =
            2 * u64::from(m.margin) + u64::from(fig_title_h) + rows_h + gaps(rows, m.v_gap);

        let mut images = Vec::with_capacity(n);
        let mut colorbars = Vec::with_capacity(n);
        let mut y = u64::from(m.margin + fig_title_h);
        for (r, &has_title) in row_title.iter().enumerate() {
            let img_y = y + if has_title { u64::from(m.title_h) } else { 0 };
            let mut x = u64::from(m.margin);
            for c in 0..cols {
                let i = r * cols + c;
                let (Some(&(img_w, _)), Some(&cw)) = (cell_w.get(i), col_w.get(c)) else {
                    break;
                };
                let bar_extent = self
                    .panels
                    .get(i)
                    .and_then(|p| p.colorbar.as_ref())
                    .map(|b| m.colorbar_extent(b));
                let content_w = img_w.saturating_add(bar_extent.unwrap_or(0));
                // Centre the image and its colour bar in the column.
                let ix = x + u64::from(cw.saturating_sub(content_w) / 2);
                let (ix32, iy32) = (to_u32(ix), to_u32(img_y));
                images.push((ix32, iy32, img_w, h));
                colorbars.push(
                    bar_extent.map(|_| (ix32.saturating_add(img_w + m.bar_gap), iy32, m.bar_w, h)),
                );
                x += u64::from(cw) + u64::from(m.h_gap);
            }
            y = img_y + u64::from(h) + u64::from(m.v_gap);
        }
        let (width, height) = (to_u32(width), to_u32(height));
        FigureLayout { width: width.max(1), height: height.max(1), scale: s, images, colorbars }
    }

    /// Draws the figure (clipped to [`MAX_FIGURE_SIDE`] on each side).
    pub fn render(&self) -> RgbImage {
        let layout = self.layout();
        let s = layout.scale;
        let m = Metrics::new(s);
        let mut img = RgbImage::from_pixel(
            layout.width.min(MAX_FIGURE_SIDE),
            layout.height.min(MAX_FIGURE_SIDE),
            WHITE,
        );
        if !self.title.is_empty() {
            let cx = i64::from(layout.width / 2);
            draw_text_aligned(
                &mut img,
                (cx, i64::from(m.margin)),
                &self.title,
                s,
                BLACK,
                (Align::Center, Align::Start),
            );
        }
        for ((panel, &(x, y, w, h)), bar_rect) in
            self.panels.iter().zip(&layout.images).zip(&layout.colorbars)
        {
            if panel.image.width() == 0 || panel.image.height() == 0 {
                fill_rect(
                    &mut img,
                    i64::from(x),
                    i64::from(y),
                    i64::from(w),
                    i64::from(h),
                    Rgb([230, 230, 230]),
                );
            } else {
                let scaled;
                let src = if (panel.image.width(), panel.image.height()) == (w, h) {
                    &panel.image
                } else {
                    let filter = if h < panel.image.height() {
                        FilterType::Triangle
                    } else {
                        FilterType::Nearest
                    };
                    scaled = image::imageops::resize(&panel.image, w, h, filter);
                    &scaled
                };
                image::imageops::replace(&mut img, src, i64::from(x), i64::from(y));
            }
            if !panel.title.is_empty() {
                let cx = i64::from(x + w / 2);
                let ty = i64::from(y) - i64::from(m.title_h) + i64::from(2 * s);
                draw_text_aligned(
                    &mut img,
                    (cx, ty),
                    &panel.title,
                    s,
                    BLACK,
                    (Align::Center, Align::Start),
                );
            }
            if let (Some(bar), Some(rect)) = (&panel.colorbar, bar_rect) {
                draw_colorbar(&mut img, bar, *rect, &m);
            }
        }
        img
    }

    /// Renders the figure and writes it atomically as PNG or JPEG, by `path`'s extension.
    ///
    /// # Errors
    /// [`crate::Error::Image`] for an unsupported extension, a figure larger than
    /// [`MAX_FIGURE_SIDE`] on a side, or an encoding failure; [`crate::Error::Io`] when writing
    /// fails.
    pub fn save(&self, path: &Path) -> Result<()> {
        let layout = self.layout();
        if layout.width > MAX_FIGURE_SIDE || layout.height > MAX_FIGURE_SIDE {
            return Err(Error::image(
                path,
                format!(
                    "figure would be {}x{} pixels, more than {MAX_FIGURE_SIDE} on a side; \
                     use fewer panels, more columns or a smaller panel height",
                    layout.width, layout.height
                ),
            ));
        }
        super::save_rgb(&self.render(), path)
    }
}

fn draw_colorbar(
    img: &mut RgbImage,
    bar: &ColorBar,
    (x, y, w, h): (u32, u32, u32, u32),
    m: &Metrics,
) {
    let (x, y, w, h) = (i64::from(x), i64::from(y), i64::from(w), i64::from(h));
    for row in 0..h {
        // Row centres, top = high.
        let t = 1.0 - (row as f32 + 0.5) / h as f32;
        fill_rect(img, x, y + row, w, 1, Rgb(bar.cmap.rgb(t)));
    }
    let si = i64::from(m.s);
    stroke_rect(img, x, y, w, h, si, BLACK);
    let (lo, hi) = (f64::from(bar.low.min(bar.high)), f64::from(bar.low.max(bar.high)));
    let mut label_right = x + w;
    for (t, label) in bar.ticks() {
        let frac = if hi > lo { (t - lo) / (hi - lo) } else { 0.5 };
        let ty = y + ((1.0 - frac) * (h - si) as f64).round() as i64;
        fill_rect(img, x + w, ty, i64::from(m.tick_len), si, BLACK);
        let lx = x + w + i64::from(m.tick_len + m.pad);
        draw_text_aligned(
            img,
            (lx, ty + si / 2),
            &label,
            m.s,
            BLACK,
            (Align::Start, Align::Center),
        );
        label_right = label_right.max(lx + i64::from(text_width(&label, m.s)));
    }
    if !bar.label.is_empty() {
        let cx = label_right + i64::from(m.pad * 2) + i64::from(line_height(m.s)) / 2;
        draw_text_vertical(img, cx, y + h / 2, &bar.label, m.s, BLACK);
    }
}

/// Places `images` side by side, scaled to the tallest one's height, with `gap` white pixels
/// between them (Depth Anything V2's `run.py` uses a 50-pixel gap). The result is clipped to
/// [`MAX_FIGURE_SIDE`] pixels wide. The result is clipped to
/// [`MAX_FIGURE_SIDE`] pixels wide.
pub fn side_by_side(images: &[&RgbImage], gap: u32) -> RgbImage {
    let h = images.iter().map(|i| i.height()).max().unwrap_or(0).clamp(1, MAX_PANEL_HEIGHT);
    let widths: Vec<u32> = images.iter().map(|i| Figure::scaled_width(i, h)).collect();
    let total = widths.iter().map(|&w| u64::from(w)).sum::<u64>()
        + u64::from(gap.min(4096)) * images.len().saturating_sub(1) as u64;
    let total = u32::try_from(total).unwrap_or(u32::MAX).clamp(1, MAX_FIGURE_SIDE);
    let mut out = RgbImage::from_pixel(total, h, WHITE);
    let mut x = 0i64;
    for (image, &w) in images.iter().zip(&widths) {
        if image.width() > 0 && image.height() > 0 {
            if (image.width(), image.height()) == (w, h) {
                image::imageops::replace(&mut out, *image, x, 0);
            } else {
                let scaled = image::imageops::resize(*image, w, h, FilterType::Triangle);
                image::imageops::replace(&mut out, &scaled, x, 0);
            }
        }
        x += i64::from(w) + i64::from(gap.min(4096));
    }
    out
}
