//! Colormaps with matplotlib's exact 256-entry lookup, and [`colorize`] for depth maps.
//!
//! matplotlib maps a float `t` to row `int(t * 256)` of a 256-entry table (`t == 1` to the last
//! row, `t < 0` to the first, `t > 1` to the last, NaN to transparent black) and, for
//! `bytes=True`, converts the table with `(lut * 255).astype(np.uint8)`, truncating. [`Colormap::rgb`]
//! does the same, so its output equals `cmap(np.float32(t), bytes=True)[:3]` exactly
//! (`tests/viz.rs` checks this against fixtures exported from matplotlib).
//!
//! turbo, inferno and Spectral_r are stored as generated tables (`lut_data.rs`, from
//! `scripts/reference/export_colormap_fixtures.py`); jet and gray are evaluated at compile time
//! from their piecewise-linear segment data, with the arithmetic of matplotlib's
//! `colors._create_lookup_table`.

use std::fmt;
use std::str::FromStr;

use image::{Rgb, RgbImage};

use super::lut_data;
use crate::{Error, Result};

/// A colormap: a function from `[0, 1]` to RGB.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Colormap {
    /// matplotlib `jet` (blue → cyan → yellow → red); the DIODE tutorial's choice.
    Jet,
    /// matplotlib `turbo`, an improved rainbow.
    Turbo,
    /// matplotlib `inferno` (black → purple → yellow), perceptually uniform.
    Inferno,
    /// matplotlib `Spectral_r` (blue → yellow → red), what the Depth Anything V2 repository uses.
    #[default]
    Spectral,
    /// matplotlib `gray` (black → white).
    Gray,
}

impl Colormap {
    /// Every colormap, in a fixed order.
    pub const ALL: [Colormap; 5] =
        [Colormap::Jet, Colormap::Turbo, Colormap::Inferno, Colormap::Spectral, Colormap::Gray];

    /// The name used by [`FromStr`] and [`Display`](fmt::Display): `jet`, `turbo`, `inferno`,
    /// `spectral` or `gray`.
    pub fn name(self) -> &'static str {
        match self {
            Colormap::Jet => "jet",
            Colormap::Turbo => "turbo",
            Colormap::Inferno => "inferno",
            Colormap::Spectral => "spectral",
            Colormap::Gray => "gray",
        }
    }

    /// The matplotlib name of the same colormap (`Spectral_r` for [`Colormap::Spectral`]).
    pub fn matplotlib_name(self) -> &'static str {
        match self {
            Colormap::Spectral => "Spectral_r",
            other => other.name(),
        }
    }

    /// The 256-entry byte table, as matplotlib's `(cmap._lut[:256, :3] * 255).astype(np.uint8)`.
    pub fn lut(self) -> &'static [[u8; 3]; 256] {
        match self {
            Colormap::Jet => &JET,
            Colormap::Turbo => &lut_data::TURBO,
            Colormap::Inferno => &lut_data::INFERNO,
            Colormap::Spectral => &lut_data::SPECTRAL_R,
            Colormap::Gray => &GRAY,
        }
    }

    /// The colour of `t`: row `int(t * 256)` of [`lut`](Self::lut), clamped to `0..=255`, as
    /// matplotlib's `cmap(t, bytes=True)` computes it for a float32 `t`. `t <= 0` gives the first
    /// colour, `t >= 1` the last, NaN gives black.
    pub fn rgb(self, t: f32) -> [u8; 3] {
        if t.is_nan() {
            return [0, 0, 0];
        }
        // Multiplying by 256 is exact in f32, so truncation picks the same bin as numpy.
        let x = t * 256.0;
        let index = if x <= 0.0 {
            0
        } else if x >= 255.0 {
            255
        } else {
            x as usize
        };
        self.lut()[index]
    }
}

impl fmt::Display for Colormap {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Colormap {
    type Err = Error;

    /// Parses `jet`, `turbo`, `inferno`, `spectral` or `gray` (ASCII case-insensitive; `grey`,
    /// `spectral_r` and `Spectral_r` are accepted too).
    fn from_str(s: &str) -> Result<Self> {
        let lower = s.trim().to_ascii_lowercase();
        let cmap = match lower.as_str() {
            "jet" => Colormap::Jet,
            "turbo" => Colormap::Turbo,
            "inferno" => Colormap::Inferno,
            "spectral" | "spectral_r" => Colormap::Spectral,
            "gray" | "grey" => Colormap::Gray,
            _ => {
                let names: Vec<&str> = Colormap::ALL.iter().map(|c| c.name()).collect();
                return Err(Error::bad_input(format!(
                    "unknown colormap {s:?}; expected one of {}",
                    names.join(", ")
                )));
            }
        };
        Ok(cmap)
    }
}

/// Maps a `height × width` row-major array of values to colours.
///
/// `range` is the `(low, high)` pair mapped to the ends of the colormap; values outside it are
/// clamped. Without it, the range is the minimum and maximum over the valid, finite values.
/// `t = (v - low) / (high - low)` in f32; when `low == high` every valid value maps to `t = 0`,
/// as matplotlib's `Normalize` does. Pixels that are invalid (`valid[i] == false`) or not finite
/// are black.
///
/// # Shapes
/// `values` and `valid` (when given) have `width * height` elements, row-major.
///
/// # Errors
/// [`Error::BadInput`] when a length does not match `width * height`, when `range` is not
/// finite or has `low > high`, or when the image would be larger than `u32` allows.
pub fn colorize(
    values: &[f32],
    width: usize,
    height: usize,
    cmap: Colormap,
    range: Option<(f32, f32)>,
    valid: Option<&[bool]>,
) -> Result<RgbImage> {
    let n = width.checked_mul(height).ok_or_else(|| {
        Error::bad_input(format!("colorize: {width}x{height} overflows the pixel count"))
    })?;
    if values.len() != n {
        return Err(Error::shape(
            "colorize",
            format!("{n} values for a {width}x{height} image"),
            format!("{}", values.len()),
        ));
    }
    if let Some(mask) = valid {
        if mask.len() != n {
            return Err(Error::shape(
                "colorize",
                format!("a mask of {n} values for a {width}x{height} image"),
                format!("{}", mask.len()),
            ));
        }
    }
    let (w32, h32) = match (u32::try_from(width), u32::try_from(height)) {
        (Ok(w), Ok(h)) => (w, h),
        _ => return Err(Error::bad_input(format!("colorize: {width}x{height} is too large"))),
    };
    let is_valid =
        |i: usize, v: f32| v.is_finite() && valid.is_none_or(|m| m.get(i) == Some(&true));
    let (low, high) = match range {
        Some((lo, hi)) => {
            if !lo.is_finite() || !hi.is_finite() || lo > hi {
                return Err(Error::bad_input(format!(
                    "colorize: range ({lo}, {hi}) must be finite with low <= high"
                )));
            }
            (lo, hi)
        }
        None => {
            let mut lo = f32::INFINITY;
            let mut hi = f32::NEG_INFINITY;
            for (i, &v) in values.iter().enumerate() {
                if is_valid(i, v) {
                    lo = lo.min(v);
                    hi = hi.max(v);
                }
            }
            if lo > hi {
                // No valid pixel at all: the image is entirely black anyway.
                (0.0, 0.0)
            } else {
                (lo, hi)
            }
        }
    };
    let span = high - low;
    let mut img = RgbImage::new(w32, h32);
    for ((i, &v), px) in values.iter().enumerate().zip(img.pixels_mut()) {
        if !is_valid(i, v) {
            continue; // already black
        }
        let t = if span > 0.0 { (v - low) / span } else { 0.0 };
        *px = Rgb(cmap.rgb(t));
    }
    Ok(img)
}

/// A piecewise-linear channel: rows of `(x, y_left, y_right)` as in matplotlib segment data.
type Segments = &'static [(f64, f64, f64)];

const JET_SEGMENTS: [Segments; 3] = [
    &[(0.0, 0.0, 0.0), (0.35, 0.0, 0.0), (0.66, 1.0, 1.0), (0.89, 1.0, 1.0), (1.0, 0.5, 0.5)],
    &[
        (0.0, 0.0, 0.0),
        (0.125, 0.0, 0.0),
        (0.375, 1.0, 1.0),
        (0.64, 1.0, 1.0),
        (0.91, 0.0, 0.0),
        (1.0, 0.0, 0.0),
    ],
    &[(0.0, 0.5, 0.5), (0.11, 1.0, 1.0), (0.34, 1.0, 1.0), (0.65, 0.0, 0.0), (1.0, 0.0, 0.0)],
];

const GRAY_SEGMENTS: [Segments; 3] = [
    &[(0.0, 0.0, 0.0), (1.0, 1.0, 1.0)],
    &[(0.0, 0.0, 0.0), (1.0, 1.0, 1.0)],
    &[(0.0, 0.0, 0.0), (1.0, 1.0, 1.0)],
];

static JET: [[u8; 3]; 256] = segment_lut(&JET_SEGMENTS);
static GRAY: [[u8; 3]; 256] = segment_lut(&GRAY_SEGMENTS);

/// matplotlib's `_create_lookup_table(256, data, gamma=1)` for each channel, then
/// `(lut * 255).astype(np.uint8)`, with the same floating-point operations in the same order so
/// that the truncation lands on the same byte.
const fn segment_lut(channels: &[Segments; 3]) -> [[u8; 3]; 256] {
    const N: usize = 256;
    // np.linspace(0, 1, N): arange(N) * (1 / (N - 1)), last element set to exactly 1.
    let step = 1.0 / (N - 1) as f64;
    let mut lut = [[0u8; 3]; N];
    let mut c = 0;
    while c < 3 {
        let seg = channels[c];
        let last = seg.len() - 1;
        let mut i = 0;
        while i < N {
            let value = if i == 0 {
                seg[0].2
            } else if i == N - 1 {
                seg[last].1
            } else {
                let xind = (N - 1) as f64 * (i as f64 * step);
                // np.searchsorted(x * (N - 1), xind, side="left"), over the interior only.
                let mut k = 0;
                while k < last && (seg[k].0 * (N - 1) as f64) < xind {
                    k += 1;
                }
                let x_lo = seg[k - 1].0 * (N - 1) as f64;
                let x_hi = seg[k].0 * (N - 1) as f64;
                let distance = (xind - x_lo) / (x_hi - x_lo);
                distance * (seg[k].1 - seg[k - 1].2) + seg[k - 1].2
            };
            let clipped = if value < 0.0 {
                0.0
            } else if value > 1.0 {
                1.0
            } else {
                value
            };
            lut[i][c] = (clipped * 255.0) as u8;
            i += 1;
        }
        c += 1;
    }
    lut
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for c in Colormap::ALL {
            assert_eq!(c.to_string().parse::<Colormap>().unwrap(), c);
        }
        assert_eq!("Spectral_r".parse::<Colormap>().unwrap(), Colormap::Spectral);
        assert!("viridis".parse::<Colormap>().is_err());
    }

    #[test]
    fn ends_and_nan() {
        for c in Colormap::ALL {
            assert_eq!(c.rgb(-1.0), c.lut()[0]);
            assert_eq!(c.rgb(1.0), c.lut()[255]);
            assert_eq!(c.rgb(f32::INFINITY), c.lut()[255]);
            assert_eq!(c.rgb(f32::NAN), [0, 0, 0]);
        }
        assert_eq!(Colormap::Gray.rgb(0.0), [0, 0, 0]);
        assert_eq!(Colormap::Gray.rgb(1.0), [255, 255, 255]);
    }
}
