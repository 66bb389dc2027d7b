//! Line plots (training and validation loss per epoch), drawn like a plain matplotlib figure:
//! a framed axes box with outward ticks, "nice" tick values, a title, axis labels and a legend.

use image::{Rgb, RgbImage};

use super::draw::{fill_rect, stroke_rect, Coverage};
use super::font::{draw_text_aligned, draw_text_vertical, line_height, text_width, Align};

/// One named curve.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Series {
    /// Legend entry; series with an empty name are left out of the legend.
    pub name: String,
    /// `(x, y)` points, drawn in order; points with a non-finite coordinate (or `y <= 0` on a
    /// log axis) are skipped and break the line.
    pub points: Vec<(f64, f64)>,
}

impl Series {
    /// A series from its name and points.
    pub fn new(name: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Series { name: name.into(), points }
    }
}

/// How [`line_plot`] draws its figure.
#[derive(Debug, Clone, PartialEq)]
pub struct PlotOptions {
    /// Image width in pixels at scale 1 (default 640, matplotlib's 6.4 in at 100 dpi).
    pub width: u32,
    /// Image height in pixels at scale 1 (default 480).
    pub height: u32,
    /// Integer magnification of everything (text, lines, margins and the image size).
    pub scale: u32,
    /// Title above the axes.
    pub title: String,
    /// Label under the x axis.
    pub x_label: String,
    /// Label left of the y axis, reading upwards.
    pub y_label: String,
    /// Logarithmic y axis (decades), for losses spanning orders of magnitude.
    pub log_y: bool,
    /// Light grid lines at the major ticks.
    pub grid: bool,
    /// Draw a legend in the upper right corner of the axes.
    pub legend: bool,
    /// Draw a marker at every point of series with at most this many points (0: never).
    pub markers_up_to: usize,
}

impl Default for PlotOptions {
    fn default() -> Self {
        PlotOptions {
            width: 640,
            height: 480,
            scale: 1,
            title: String::new(),
            x_label: String::new(),
            y_label: String::new(),
            log_y: false,
            grid: true,
            legend: true,
            markers_up_to: 30,
        }
    }
}

/// matplotlib's `tab10` cycle (`C0`, `C1`, ...), used for series in order.
pub const SERIES_COLORS: [[u8; 3]; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

/// Largest plot side in pixels, after scaling; larger requests are clamped.
pub const MAX_PLOT_SIDE: u32 = 8192;

const BLACK: Rgb<u8> = Rgb([0, 0, 0]);
const WHITE: Rgb<u8> = Rgb([255, 255, 255]);

/// Tick values: multiples of a "nice" step (1, 2, 2.5 or 5 × 10^k) inside `[low, high]`, the
/// smallest step that gives at most `max_ticks` ticks. With `integer`, steps are at least 1.
/// A degenerate or non-finite range gives at most one tick.
pub fn nice_ticks(low: f64, high: f64, max_ticks: usize, integer: bool) -> Vec<f64> {
    if !low.is_finite() || !high.is_finite() || high < low {
        return Vec::new();
    }
    if high == low || max_ticks < 2 {
        return vec![low];
    }
    let step = nice_step(high - low, max_ticks, integer);
    ticks_with_step(low, high, step)
}

fn nice_step(span: f64, max_ticks: usize, integer: bool) -> f64 {
    let raw = span / (max_ticks as f64 - 1.0).max(1.0);
    let mut mag = 10f64.powf(raw.log10().floor() - 1.0);
    if !(mag > 0.0 && mag.is_finite()) {
        return span;
    }
    loop {
        for m in [1.0, 2.0, 2.5, 5.0] {
            let step = m * mag;
            if integer && (step < 1.0 || step.fract() != 0.0) {
                continue;
            }
            let count = (span / step).floor() + 1.0;
            if count <= max_ticks as f64 {
                return step;
            }
        }
        mag *= 10.0;
        if !mag.is_finite() {
            return span;
        }
    }
}

fn ticks_with_step(low: f64, high: f64, step: f64) -> Vec<f64> {
    let eps = step * 1e-9;
    let first = ((low - eps) / step).ceil();
    let last = ((high + eps) / step).floor();
    let mut ticks = Vec::new();
    let mut k = first;
    while k <= last && ticks.len() < 1000 {
        let v = k * step;
        ticks.push(if v.abs() < eps { 0.0 } else { v });
        k += 1.0;
    }
    ticks
}

/// Labels for `ticks`, all with the same number of decimals: the fewest that tell them apart.
pub fn tick_labels(ticks: &[f64]) -> Vec<String> {
    let max_abs = ticks.iter().fold(0.0f64, |m, t| m.max(t.abs()));
    let step = ticks.windows(2).map(|w| (w[1] - w[0]).abs()).fold(f64::INFINITY, f64::min);
    if max_abs >= 1e6 || (max_abs > 0.0 && max_abs < 1e-4) || (step.is_finite() && step < 1e-6) {
        return ticks.iter().map(|t| format_sci(*t)).collect();
    }
    let decimals = if step.is_finite() && step > 0.0 {
        (0..=6).find(|&d| {
            let scaled = step * 10f64.powi(d);
            (scaled - scaled.round()).abs() < 1e-6 * scaled.max(1.0)
        })
    } else {
        (0..=6).find(|&d| ticks.iter().all(|t| (t * 10f64.powi(d)).fract().abs() < 1e-6))
    }
    .unwrap_or(6) as usize;
    ticks
        .iter()
        .map(|t| {
            let s = format!("{t:.decimals$}");
            if s.trim_start_matches('-').chars().all(|c| c == '0' || c == '.') {
                s.trim_start_matches('-').to_string()
            } else {
                s
            }
        })
        .collect()
}

fn format_sci(v: f64) -> String {
    if v == 0.0 {
        return "0".to_string();
    }
    let s = format!("{v:.1e}");
    s.replace(".0e", "e")
}

/// Ticks and labels of a log axis over `[low, high]` (both > 0): the powers of ten inside it,
/// or 1-2-5 × 10^k when fewer than two decades are inside, or linear ticks as a last resort.
fn log_ticks(low: f64, high: f64) -> (Vec<f64>, Vec<String>) {
    let (e0, e1) = (low.log10().ceil() as i32, high.log10().floor() as i32);
    let decades: Vec<f64> = (e0..=e1).map(|e| 10f64.powi(e)).collect();
    if decades.len() >= 2 {
        let stride = decades.len().div_ceil(8);
        let ticks: Vec<f64> = decades.into_iter().step_by(stride).collect();
        let labels = log_labels(&ticks);
        return (ticks, labels);
    }
    let mut ticks = Vec::new();
    for e in (low.log10().floor() as i32)..=(high.log10().ceil() as i32) {
        for m in [1.0, 2.0, 5.0] {
            let v = m * 10f64.powi(e);
            if v >= low * (1.0 - 1e-9) && v <= high * (1.0 + 1e-9) {
                ticks.push(v);
            }
        }
    }
    if ticks.len() >= 2 {
        let labels = log_labels(&ticks);
        (ticks, labels)
    } else {
        let ticks = nice_ticks(low, high, 5, false);
        let labels = tick_labels(&ticks);
        (ticks, labels)
    }
}

fn log_labels(ticks: &[f64]) -> Vec<String> {
    ticks
        .iter()
        .map(|&t| {
            let e = t.log10().floor() as i32;
            if (-3..=4).contains(&e) {
                let decimals = (-e).max(0) as usize;
                format!("{t:.decimals$}")
            } else {
                format_sci(t)
            }
        })
        .collect()
}

/// Expands a degenerate range as matplotlib does for a single value, and adds 5 % margins.
fn view_range(lo: f64, hi: f64, log: bool) -> (f64, f64) {
    if log {
        let (l, h) = view_range(lo.log10(), hi.log10(), false);
        return (10f64.powf(l), 10f64.powf(h));
    }
    if !(lo.is_finite() && hi.is_finite()) || lo > hi {
        return (0.0, 1.0);
    }
    if hi == lo {
        let d = if lo == 0.0 { 1.0 } else { lo.abs() * 0.05 };
        return (lo - d, hi + d);
    }
    let m = (hi - lo) * 0.05;
    (lo - m, hi + m)
}

/// Draws `series` as a line plot (see [`PlotOptions`]); never fails: empty or degenerate data
/// gives empty axes over `[0, 1]`. The image is `width × height` times `scale` (at least
/// 64 × 48, at most [`MAX_PLOT_SIDE`] on a side).
pub fn line_plot(series: &[Series], opts: &PlotOptions) -> RgbImage {
    let s = opts.scale.clamp(1, 16);
    let width = (opts.width.clamp(64, 8192) * s).min(MAX_PLOT_SIDE);
    let height = (opts.height.clamp(48, 8192) * s).min(MAX_PLOT_SIDE);
    let mut img = RgbImage::from_pixel(width, height, WHITE);
    let si = i64::from(s);

    let usable = |x: f64, y: f64| x.is_finite() && y.is_finite() && (!opts.log_y || y > 0.0);
    let pts = series.iter().flat_map(|se| se.points.iter().copied()).filter(|&(x, y)| usable(x, y));
    let (mut x_lo, mut x_hi, mut y_lo, mut y_hi) =
        (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    let mut all_int_x = true;
    let mut any = false;
    for (x, y) in pts {
        any = true;
        x_lo = x_lo.min(x);
        x_hi = x_hi.max(x);
        y_lo = y_lo.min(y);
        y_hi = y_hi.max(y);
        all_int_x &= x.fract() == 0.0;
    }
    let ((x0, x1), (y0, y1)) = if any {
        let xr = view_range(x_lo, x_hi, false);
        let yr = view_range(y_lo, y_hi, opts.log_y);
        (xr, yr)
    } else if opts.log_y {
        ((0.0, 1.0), (0.1, 10.0))
    } else {
        ((0.0, 1.0), (0.0, 1.0))
    };
    let x_ticks = nice_ticks(x0, x1, 8, any && all_int_x);
    let x_labels = tick_labels(&x_ticks);
    let (y_ticks, y_labels) = if opts.log_y {
        log_ticks(y0, y1)
    } else {
        let t = nice_ticks(y0, y1, 8, false);
        let l = tick_labels(&t);
        (t, l)
    };

    // Layout.
    let lh = i64::from(line_height(s));
    let margin = 10 * si;
    let tick_len = 5 * si;
    let pad = 4 * si;
    let y_label_w = y_labels.iter().map(|l| i64::from(text_width(l, s))).max().unwrap_or(0);
    let left =
        margin + if opts.y_label.is_empty() { 0 } else { lh + pad } + y_label_w + pad + tick_len;
    let top = margin + if opts.title.is_empty() { 0 } else { lh + 2 * pad };
    let bottom = tick_len + pad + lh + if opts.x_label.is_empty() { 0 } else { pad + lh } + margin;
    let last_x_label = x_labels.last().map_or(0, |l| i64::from(text_width(l, s)));
    let right = margin + last_x_label / 2 + 2 * si;
    let (ax, ay) = (left, top);
    let aw = (i64::from(width) - left - right).max(16);
    let ah = (i64::from(height) - top - bottom).max(16);

    let map_x = |x: f64| ax as f64 + (x - x0) / (x1 - x0) * aw as f64;
    let map_y = |y: f64| {
        let (v, lo, hi) =
            if opts.log_y { (y.log10(), y0.log10(), y1.log10()) } else { (y, y0, y1) };
        ay as f64 + (1.0 - (v - lo) / (hi - lo)) * ah as f64
    };

    // Grid, then curves, then the frame and ticks on top.
    if opts.grid {
        let grid = Rgb([232, 232, 232]);
        for &t in &x_ticks {
            fill_rect(&mut img, map_x(t).floor() as i64, ay, si, ah, grid);
        }
        for &t in &y_ticks {
            fill_rect(&mut img, ax, map_y(t).floor() as i64, aw, si, grid);
        }
    }
    let (Ok(cw), Ok(ch)) = (u32::try_from(aw), u32::try_from(ah)) else { return img };
    for (i, se) in series.iter().enumerate() {
        let color = Rgb(SERIES_COLORS[i % SERIES_COLORS.len()]);
        let mut cov = Coverage::new(cw, ch);
        let to_local = |(x, y): (f64, f64)| (map_x(x) - ax as f64, map_y(y) - ay as f64);
        let mut prev: Option<(f64, f64)> = None;
        let good: Vec<bool> = se.points.iter().map(|&(x, y)| usable(x, y)).collect();
        for (&p, &ok) in se.points.iter().zip(&good) {
            if !ok {
                prev = None;
                continue;
            }
            let q = to_local(p);
            if let Some(pq) = prev {
                cov.line(pq, q, 2.0 * f64::from(s));
            }
            prev = Some(q);
        }
        let n_good = good.iter().filter(|&&g| g).count();
        if n_good == 1 || n_good <= opts.markers_up_to {
            for (&p, &ok) in se.points.iter().zip(&good) {
                if ok {
                    cov.disc(to_local(p), 3.0 * f64::from(s));
                }
            }
        }
        cov.blend(&mut img, ax, ay, color);
    }

    // Frame (spines) and ticks.
    stroke_rect(&mut img, ax - si, ay - si, aw + 2 * si, ah + 2 * si, si, BLACK);
    for (t, label) in x_ticks.iter().zip(&x_labels) {
        let x = map_x(*t).floor() as i64;
        fill_rect(&mut img, x, ay + ah + si, si, tick_len, BLACK);
        draw_text_aligned(
            &mut img,
            (x, ay + ah + tick_len + pad),
            label,
            s,
            BLACK,
            (Align::Center, Align::Start),
        );
    }
    for (t, label) in y_ticks.iter().zip(&y_labels) {
        let y = map_y(*t).floor() as i64;
        fill_rect(&mut img, ax - si - tick_len, y, tick_len, si, BLACK);
        draw_text_aligned(
            &mut img,
            (ax - si - tick_len - pad, y),
            label,
            s,
            BLACK,
            (Align::End, Align::Center),
        );
    }
    if !opts.title.is_empty() {
        draw_text_aligned(
            &mut img,
            (ax + aw / 2, margin),
            &opts.title,
            s,
            BLACK,
            (Align::Center, Align::Start),
        );
    }
    if !opts.x_label.is_empty() {
        let y = ay + ah + tick_len + pad + lh + pad;
        draw_text_aligned(
            &mut img,
            (ax + aw / 2, y),
            &opts.x_label,
            s,
            BLACK,
            (Align::Center, Align::Start),
        );
    }
    if !opts.y_label.is_empty() {
        draw_text_vertical(&mut img, margin + lh / 2, ay + ah / 2, &opts.y_label, s, BLACK);
    }
    if opts.legend {
        draw_legend(&mut img, series, (ax, ay, aw), s);
    }
    img
}

fn draw_legend(img: &mut RgbImage, series: &[Series], (ax, ay, aw): (i64, i64, i64), s: u32) {
    let entries: Vec<(usize, &str)> = series
        .iter()
        .enumerate()
        .filter(|(_, se)| !se.name.is_empty())
        .map(|(i, se)| (i, se.name.as_str()))
        .collect();
    if entries.is_empty() {
        return;
    }
    let si = i64::from(s);
    let lh = i64::from(line_height(s));
    let (pad, sample, gap) = (6 * si, 24 * si, 6 * si);
    let text_w = entries.iter().map(|(_, n)| i64::from(text_width(n, s))).max().unwrap_or(0);
    let w = pad + sample + gap + text_w + pad;
    let h = pad + lh * entries.len() as i64 + pad;
    let (x, y) = (ax + aw - w - 8 * si, ay + 8 * si);
    fill_rect(img, x, y, w, h, WHITE);
    stroke_rect(img, x, y, w, h, si, Rgb([204, 204, 204]));
    for (row, (i, name)) in entries.iter().enumerate() {
        let color = Rgb(SERIES_COLORS[i % SERIES_COLORS.len()]);
        let cy = y + pad + lh * row as i64 + lh / 2;
        let mut cov = Coverage::new(sample as u32, lh as u32);
        cov.line(
            (2.0, (lh / 2) as f64),
            ((sample - 2) as f64, (lh / 2) as f64),
            2.0 * f64::from(s),
        );
        cov.blend(img, x + pad, cy - lh / 2, color);
        draw_text_aligned(
            img,
            (x + pad + sample + gap, cy),
            name,
            s,
            BLACK,
            (Align::Start, Align::Center),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_nice() {
        assert_eq!(
            nice_ticks(0.0, 1.0, 6, false),
            vec![0.0, 0.2, 0.4, 0.6000000000000001, 0.8, 1.0]
        );
        assert_eq!(
            tick_labels(&nice_ticks(0.0, 1.0, 6, false)),
            ["0.0", "0.2", "0.4", "0.6", "0.8", "1.0"]
        );
        assert_eq!(nice_ticks(0.5, 10.5, 8, true), vec![2.0, 4.0, 6.0, 8.0, 10.0]);
        assert_eq!(tick_labels(&[0.0, 2.5, 5.0, 7.5]), ["0.0", "2.5", "5.0", "7.5"]);
        assert_eq!(tick_labels(&[-0.0, 10.0]), ["0", "10"]);
        assert_eq!(nice_ticks(3.0, 3.0, 6, false), vec![3.0]);
        assert!(nice_ticks(f64::NAN, 1.0, 6, false).is_empty());
        assert_eq!(log_ticks(0.001, 2.0).1, ["0.001", "0.01", "0.1", "1"]);
        assert_eq!(log_ticks(0.15, 2.5).1, ["0.2", "0.5", "1", "2"]);
        assert_eq!(log_ticks(0.694, 0.768).1, ["0.70", "0.72", "0.74", "0.76"]);
    }
}
