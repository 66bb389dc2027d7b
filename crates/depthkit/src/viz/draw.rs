//! Small raster primitives shared by figures and plots: clipped rectangles and anti-aliased
//! strokes accumulated in a coverage buffer.

use image::{Rgb, RgbImage};

/// Fills the rectangle `[x, x + w) × [y, y + h)` with `color`, clipped to `img`.
pub(crate) fn fill_rect(img: &mut RgbImage, x: i64, y: i64, w: i64, h: i64, color: Rgb<u8>) {
    let x0 = x.clamp(0, i64::from(img.width()));
    let x1 = x.saturating_add(w).clamp(0, i64::from(img.width()));
    let y0 = y.clamp(0, i64::from(img.height()));
    let y1 = y.saturating_add(h).clamp(0, i64::from(img.height()));
    for py in y0..y1 {
        for px in x0..x1 {
            // In range by the clamps above.
            img.put_pixel(px as u32, py as u32, color);
        }
    }
}

/// Draws the 1-pixel outline of `[x, x + w) × [y, y + h)` with thickness `t`.
pub(crate) fn stroke_rect(
    img: &mut RgbImage,
    x: i64,
    y: i64,
    w: i64,
    h: i64,
    t: i64,
    color: Rgb<u8>,
) {
    fill_rect(img, x, y, w, t, color);
    fill_rect(img, x, y + h - t, w, t, color);
    fill_rect(img, x, y, t, h, color);
    fill_rect(img, x + w - t, y, t, h, color);
}

/// Anti-aliased coverage (0..=1) over a `width × height` area, to be blended once so that
/// overlapping strokes of one colour do not darken where they meet.
pub(crate) struct Coverage {
    width: usize,
    height: usize,
    data: Vec<f32>,
}

impl Coverage {
    pub(crate) fn new(width: u32, height: u32) -> Self {
        let (width, height) = (width as usize, height as usize);
        Coverage { width, height, data: vec![0.0; width * height] }
    }

    fn add(&mut self, x: i64, y: i64, a: f32) {
        if x < 0 || y < 0 || x as usize >= self.width || y as usize >= self.height {
            return;
        }
        if let Some(c) = self.data.get_mut(y as usize * self.width + x as usize) {
            *c = c.max(a);
        }
    }

    /// A round-capped segment of `thickness` pixels from `(x0, y0)` to `(x1, y1)` (pixel centres
    /// are at `i + 0.5`).
    pub(crate) fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), thickness: f64) {
        if !(x0.is_finite() && y0.is_finite() && x1.is_finite() && y1.is_finite()) {
            return;
        }
        let r = thickness / 2.0;
        let pad = r + 1.0;
        let bx0 = (x0.min(x1) - pad).floor().max(0.0);
        let bx1 = (x0.max(x1) + pad).ceil().min(self.width as f64);
        let by0 = (y0.min(y1) - pad).floor().max(0.0);
        let by1 = (y0.max(y1) + pad).ceil().min(self.height as f64);
        let (dx, dy) = (x1 - x0, y1 - y0);
        let len2 = dx * dx + dy * dy;
        let mut py = by0;
        while py < by1 {
            let mut px = bx0;
            while px < bx1 {
                let (cx, cy) = (px + 0.5, py + 0.5);
                let t = if len2 > 0.0 {
                    (((cx - x0) * dx + (cy - y0) * dy) / len2).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let (qx, qy) = (x0 + t * dx - cx, y0 + t * dy - cy);
                let d = (qx * qx + qy * qy).sqrt();
                let a = (r + 0.5 - d).clamp(0.0, 1.0);
                if a > 0.0 {
                    self.add(px as i64, py as i64, a as f32);
                }
                px += 1.0;
            }
            py += 1.0;
        }
    }

    /// A filled disc of radius `r` centred at `(cx, cy)`.
    pub(crate) fn disc(&mut self, c: (f64, f64), r: f64) {
        self.line(c, c, 2.0 * r);
    }

    /// Blends `color` through this coverage into `img`, with this buffer's origin at `(x, y)`.
    pub(crate) fn blend(&self, img: &mut RgbImage, x: i64, y: i64, color: Rgb<u8>) {
        for (i, &a) in self.data.iter().enumerate() {
            if a <= 0.0 {
                continue;
            }
            let (px, py) = (x + (i % self.width) as i64, y + (i / self.width) as i64);
            let (Ok(px), Ok(py)) = (u32::try_from(px), u32::try_from(py)) else { continue };
            if let Some(dst) = img.get_pixel_mut_checked(px, py) {
                for (d, s) in dst.0.iter_mut().zip(color.0) {
                    *d = (f32::from(s) * a + f32::from(*d) * (1.0 - a)).round() as u8;
                }
            }
        }
    }
}
