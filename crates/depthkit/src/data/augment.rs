//! Colour augmentation of training images: Monodepth2's colour jitter (brightness, contrast,
//! saturation and hue, applied to a share of the samples) and a random permutation of the RGB
//! channels. Only the image changes; the depth target and the mask do not.
//!
//! Depth does not depend on colour, but a small training set is full of colour coincidences
//! (on the synthetic set, green lower frames are nearly always outdoor grass), and a network
//! trained on it takes them as depth cues: an indoor room with a large green box is then
//! predicted at outdoor scale. Permuting the channels keeps the shading, the edges and the
//! geometry and takes the hue away as a cue.
//!
//! **Determinism:** the loader draws one [`ColorParams`] per position of the epoch's order from
//! a ChaCha8 stream seeded by `(seed, epoch)` (a stream of its own, so the order and the flips
//! are those of a run without colour augmentation). A fixed number of values is drawn per
//! sample whatever the settings, and the parameters depend neither on the worker that loads the
//! sample nor on when it is loaded; resuming an epoch replays them exactly.
//!
//! # The operations, in order (each result clamped to `[0, 1]`)
//! With `g(p) = 0.299 r + 0.587 g + 0.114 b` (the grey level torchvision uses):
//! 1. brightness `b`: `p ← b · p`;
//! 2. contrast `c`: `p ← c · p + (1 − c) · mean(g)` (the mean over the whole image);
//! 3. saturation `s`: `p ← s · p + (1 − s) · g(p)`;
//! 4. hue `h` (a fraction of a turn): a rotation of `p` by `2π h` about the grey axis
//!    `(1, 1, 1)/√3`, which shifts the hue and keeps `r + g + b`;
//! 5. channel permutation: one of the five non-identity orders of `(r, g, b)`, drawn uniformly.
//!
//! Steps 1–4 happen together, on a share `probability` of the samples (Monodepth2's ½), with
//! `b`, `c`, `s` uniform in `[1 − x, 1 + x]` for the configured `x` and `h` uniform in
//! `[−hue, hue]`; torchvision draws the order of the four at random, this keeps it fixed.
//! Step 5 happens, independently, on a share `channel_shuffle` of the samples.

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

use super::rng;

/// Colour augmentation settings; the default ([`ColorAugment::OFF`]) changes nothing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ColorAugment {
    /// Share of the samples that get the brightness / contrast / saturation / hue jitter.
    pub probability: f32,
    /// Brightness factor range `[1 − x, 1 + x]`.
    pub brightness: f32,
    /// Contrast factor range `[1 − x, 1 + x]`.
    pub contrast: f32,
    /// Saturation factor range `[1 − x, 1 + x]`.
    pub saturation: f32,
    /// Hue shift range `[−x, x]`, in turns (at most 0.5).
    pub hue: f32,
    /// Share of the samples whose RGB channels are permuted (independent of the jitter).
    pub channel_shuffle: f32,
}

impl Default for ColorAugment {
    fn default() -> Self {
        ColorAugment::OFF
    }
}

impl ColorAugment {
    /// No colour augmentation.
    pub const OFF: ColorAugment = ColorAugment {
        probability: 0.0,
        brightness: 0.0,
        contrast: 0.0,
        saturation: 0.0,
        hue: 0.0,
        channel_shuffle: 0.0,
    };

    /// Monodepth2's colour jitter (brightness, contrast, saturation ±0.2, hue ±0.1 turn, on half
    /// of the samples) and a channel permutation on half of the samples: `depthkit train
    /// --color-aug`, and the `small` and `tiny` presets.
    pub const STANDARD: ColorAugment = ColorAugment {
        probability: 0.5,
        brightness: 0.2,
        contrast: 0.2,
        saturation: 0.2,
        hue: 0.1,
        channel_shuffle: 0.5,
    };

    /// Whether any sample can change.
    pub fn is_active(&self) -> bool {
        let jitter = self.brightness != 0.0
            || self.contrast != 0.0
            || self.saturation != 0.0
            || self.hue != 0.0;
        (self.probability > 0.0 && jitter) || self.channel_shuffle > 0.0
    }

    /// Checks the ranges; the error names the field.
    pub fn validate(&self) -> Result<()> {
        let share = |name: &str, v: f32| {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(Error::bad_input(format!("color.{name} must lie in [0, 1], got {v}")))
            }
        };
        share("probability", self.probability)?;
        share("channel_shuffle", self.channel_shuffle)?;
        for (name, v) in [
            ("brightness", self.brightness),
            ("contrast", self.contrast),
            ("saturation", self.saturation),
        ] {
            share(name, v)?;
        }
        if !(0.0..=0.5).contains(&self.hue) {
            return Err(Error::bad_input(format!(
                "color.hue must lie in [0, 0.5], got {}",
                self.hue
            )));
        }
        Ok(())
    }

    /// Draws one sample's parameters: always seven values from `r`, whatever the settings.
    pub(crate) fn draw(&self, r: &mut rand_chacha::ChaCha8Rng) -> ColorParams {
        let u: [f32; 7] = std::array::from_fn(|_| rng::unit(r));
        let factor = |x: f32, u: f32| 1.0 - x + 2.0 * x * u;
        let jitter = u[0] < self.probability;
        let shuffle = u[5] < self.channel_shuffle;
        ColorParams {
            brightness: if jitter { factor(self.brightness, u[1]) } else { 1.0 },
            contrast: if jitter { factor(self.contrast, u[2]) } else { 1.0 },
            saturation: if jitter { factor(self.saturation, u[3]) } else { 1.0 },
            hue: if jitter { self.hue * (2.0 * u[4] - 1.0) } else { 0.0 },
            permutation: if shuffle {
                PERMUTATIONS[1 + ((u[6] * 5.0) as usize).min(4)]
            } else {
                PERMUTATIONS[0]
            },
        }
    }
}

/// The six orders of `(r, g, b)`; the first is the identity.
const PERMUTATIONS: [[usize; 3]; 6] =
    [[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]];

/// One sample's colour transform (see the [module docs](self)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColorParams {
    /// Brightness factor.
    pub brightness: f32,
    /// Contrast factor.
    pub contrast: f32,
    /// Saturation factor.
    pub saturation: f32,
    /// Hue shift in turns.
    pub hue: f32,
    /// Output channel `k` is input channel `permutation[k]`.
    pub permutation: [usize; 3],
}

impl ColorParams {
    /// The transform that changes nothing.
    pub const IDENTITY: ColorParams = ColorParams {
        brightness: 1.0,
        contrast: 1.0,
        saturation: 1.0,
        hue: 0.0,
        permutation: [0, 1, 2],
    };

    /// Whether this is the identity.
    pub fn is_identity(&self) -> bool {
        *self == ColorParams::IDENTITY
    }

    /// Applies the transform to a channel-first `[3, H, W]` image in `[0, 1]`, in place.
    pub fn apply(&self, image: &mut [f32]) {
        if self.is_identity() || image.is_empty() || !image.len().is_multiple_of(3) {
            return;
        }
        let n = image.len() / 3;
        let clamp = |v: f32| v.clamp(0.0, 1.0);
        let grey = |r: f32, g: f32, b: f32| 0.299 * r + 0.587 * g + 0.114 * b;
        let (rs, rest) = image.split_at_mut(n);
        let (gs, bs) = rest.split_at_mut(n);
        if self.brightness != 1.0 {
            for v in rs.iter_mut().chain(gs.iter_mut()).chain(bs.iter_mut()) {
                *v = clamp(*v * self.brightness);
            }
        }
        if self.contrast != 1.0 {
            let mean = (0..n).map(|i| grey(rs[i], gs[i], bs[i]) as f64).sum::<f64>() / n as f64;
            let m = (1.0 - self.contrast) * mean as f32;
            for v in rs.iter_mut().chain(gs.iter_mut()).chain(bs.iter_mut()) {
                *v = clamp(self.contrast * *v + m);
            }
        }
        if self.saturation != 1.0 {
            let s = self.saturation;
            for i in 0..n {
                let y = (1.0 - s) * grey(rs[i], gs[i], bs[i]);
                rs[i] = clamp(s * rs[i] + y);
                gs[i] = clamp(s * gs[i] + y);
                bs[i] = clamp(s * bs[i] + y);
            }
        }
        if self.hue != 0.0 {
            // Rodrigues' rotation about (1, 1, 1)/√3: M = cos·I + (1 − cos)/3·J + sin/√3·K,
            // with J all ones and K the cross-product matrix of (1, 1, 1).
            let t = 2.0 * std::f32::consts::PI * self.hue;
            let (c, s) = (t.cos(), t.sin());
            let a = c + (1.0 - c) / 3.0;
            let b = (1.0 - c) / 3.0 - s / 3f32.sqrt();
            let d = (1.0 - c) / 3.0 + s / 3f32.sqrt();
            for i in 0..n {
                let (r, g, bl) = (rs[i], gs[i], bs[i]);
                rs[i] = clamp(a * r + b * g + d * bl);
                gs[i] = clamp(d * r + a * g + b * bl);
                bs[i] = clamp(b * r + d * g + a * bl);
            }
        }
        if self.permutation != [0, 1, 2] {
            let src: Vec<f32> = image.to_vec();
            for (k, &p) in self.permutation.iter().enumerate() {
                image[k * n..(k + 1) * n].copy_from_slice(&src[p * n..(p + 1) * n]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image() -> Vec<f32> {
        // 2×2, channel-first: a red, a green, a grey and a dark-blue pixel.
        vec![0.9, 0.1, 0.5, 0.1, 0.1, 0.8, 0.5, 0.1, 0.1, 0.2, 0.5, 0.6]
    }

    #[test]
    fn off_and_identity_change_nothing() {
        assert!(!ColorAugment::OFF.is_active() && ColorAugment::STANDARD.is_active());
        let mut r = rng::seeded(1);
        for _ in 0..50 {
            assert!(ColorAugment::OFF.draw(&mut r).is_identity());
        }
        let mut img = image();
        ColorParams::IDENTITY.apply(&mut img);
        assert_eq!(img, image());
    }

    #[test]
    fn permutation_moves_planes_and_hue_keeps_grey() {
        let mut img = image();
        ColorParams { permutation: [1, 0, 2], ..ColorParams::IDENTITY }.apply(&mut img);
        assert_eq!(&img[0..4], &image()[4..8]);
        assert_eq!(&img[4..8], &image()[0..4]);
        assert_eq!(&img[8..12], &image()[8..12]);
        // A third of a turn maps r → g → b → r.
        let mut img = image();
        ColorParams { hue: 1.0 / 3.0, ..ColorParams::IDENTITY }.apply(&mut img);
        let want = image();
        for i in 0..4 {
            assert!((img[4 + i] - want[i]).abs() < 1e-5, "{img:?}");
            assert!((img[8 + i] - want[4 + i]).abs() < 1e-5, "{img:?}");
            assert!((img[i] - want[8 + i]).abs() < 1e-5, "{img:?}");
        }
        // Grey pixels are fixed by hue and saturation changes.
        let mut img = image();
        ColorParams { hue: 0.07, saturation: 1.2, ..ColorParams::IDENTITY }.apply(&mut img);
        for k in 0..3 {
            assert!((img[k * 4 + 2] - 0.5).abs() < 1e-5, "{img:?}");
        }
    }

    #[test]
    fn draws_are_seeded_in_range_and_mix() {
        let a = ColorAugment::STANDARD;
        let d1: Vec<_> = (0..200)
            .map({
                let mut r = rng::seeded(9);
                move |_| a.draw(&mut r)
            })
            .collect();
        let mut r = rng::seeded(9);
        let d2: Vec<_> = (0..200).map(|_| a.draw(&mut r)).collect();
        assert_eq!(d1, d2);
        let shuffled = d1.iter().filter(|p| p.permutation != [0, 1, 2]).count();
        let jittered = d1.iter().filter(|p| p.brightness != 1.0).count();
        assert!((60..140).contains(&shuffled) && (60..140).contains(&jittered));
        for p in &d1 {
            assert!((0.8..=1.2).contains(&p.brightness) && p.hue.abs() <= 0.1);
        }
        // Every non-identity order occurs.
        for perm in &PERMUTATIONS[1..] {
            assert!(d1.iter().any(|p| &p.permutation == perm), "{perm:?}");
        }
        let mut img = image();
        d1.iter().find(|p| !p.is_identity()).unwrap().apply(&mut img);
        assert!(img.iter().all(|v| (0.0..=1.0).contains(v)) && img != image());
        assert!(ColorAugment { hue: 0.6, ..a }.validate().is_err());
        assert!(ColorAugment { channel_shuffle: -0.1, ..a }.validate().is_err());
        a.validate().unwrap();
    }
}
