//! Surface materials: the texture patterns and the albedo at a surface point.

use rand_chacha::ChaCha8Rng;

use super::math::{smoothstep, v3, V3};
use super::texture::{fbm, hash3, pulse};
use crate::data::rng::{self, range};

#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Pattern {
    /// Base colour modulated by noise.
    Plain,
    /// Checkerboard of `base` and `alt` with cells of `scale` metres.
    Checker,
    /// Vertical stripes (wallpaper).
    Stripes,
    /// Wooden planks along x of width `scale`.
    Planks,
    /// Tiles of `scale` metres with grout of colour `alt`.
    Tiles,
    /// A facade of windows (`alt`) on `base`, `scale` metres per storey.
    Windows,
    /// Grass and dirt, with a road along z at x in `[-scale, scale]`.
    Ground,
}

#[derive(Debug, Clone, Copy)]
pub(super) struct Material {
    pub(super) base: V3,
    pub(super) alt: V3,
    pub(super) pattern: Pattern,
    pub(super) scale: f32,
    /// Relative strength of the noise modulation.
    pub(super) rough: f32,
    /// Blinn-Phong specular weight.
    pub(super) spec: f32,
    pub(super) seed: u32,
}

impl Material {
    pub(super) fn new(base: V3, pattern: Pattern, scale: f32, rng: &mut ChaCha8Rng) -> Material {
        Material {
            base,
            alt: base * 0.55,
            pattern,
            scale,
            rough: range(rng, 0.1, 0.35),
            spec: 0.0,
            seed: (rng::below(rng, 1 << 30)) as u32,
        }
    }

    /// Albedo at a surface point `p` with normal `n` (both in the object's frame), for a pixel
    /// footprint of `fw` metres.
    pub(super) fn albedo(&self, p: V3, n: V3, fw: f32) -> V3 {
        let (u, v) = if n.y.abs() > n.x.abs() && n.y.abs() > n.z.abs() {
            (p.x, p.z)
        } else if n.x.abs() > n.z.abs() {
            (p.z, p.y)
        } else {
            (p.x, p.y)
        };
        let s = self.scale.max(1e-3);
        let noise = fbm(p, 1.5 / s, 4, fw, self.seed);
        let modulate = 1.0 + self.rough * (noise - 0.5) * 2.0;
        let c = match self.pattern {
            Pattern::Plain => self.base,
            Pattern::Checker => {
                let (a, b) = (pulse(u / s, 0.5, fw / s), pulse(v / s, 0.5, fw / s));
                self.base.lerp(self.alt, a + b - 2.0 * a * b)
            }
            Pattern::Stripes => self.base.lerp(self.alt, 0.6 * pulse(u / s, 0.5, fw / s)),
            Pattern::Planks => {
                let row = (v / s).floor();
                let shade = 0.8 + 0.4 * hash3(row as i32, 0, 0, self.seed);
                let offset = hash3(row as i32, 1, 0, self.seed) * 3.0;
                let gap = pulse((u + offset * s) / (6.0 * s), 0.985, fw / (6.0 * s))
                    * pulse(v / s, 0.94, fw / s);
                let grain = fbm(v3(u * 0.4, v * 12.0 / s, 0.0), 1.0, 3, fw * 12.0 / s, self.seed);
                (self.base * (shade * (0.85 + 0.3 * grain))).lerp(self.alt * 0.5, 1.0 - gap)
            }
            Pattern::Tiles => {
                let grout = pulse(u / s, 0.94, fw / s) * pulse(v / s, 0.94, fw / s);
                let tile =
                    0.9 + 0.2 * hash3((u / s).floor() as i32, (v / s).floor() as i32, 3, self.seed);
                self.alt.lerp(self.base * tile, grout)
            }
            Pattern::Windows => {
                if n.y.abs() > 0.5 {
                    self.base * 0.8 // roof
                } else {
                    let win = pulse(u / (0.9 * s), 0.55, fw / (0.9 * s))
                        * pulse(v / s - 0.3, 0.5, fw / s);
                    self.base.lerp(self.alt, win)
                }
            }
            Pattern::Ground => {
                let patches = fbm(p, 0.05, 3, fw, self.seed);
                let grass = v3(0.16, 0.27, 0.08)
                    .lerp(v3(0.32, 0.27, 0.16), smoothstep(0.45, 0.65, patches));
                let road_half = s;
                let road = 1.0 - smoothstep(road_half - 0.2 - fw, road_half + 0.2 + fw, p.x.abs());
                let lane = pulse(p.z / 6.0, 0.5, fw / 6.0)
                    * (1.0 - smoothstep(0.06, 0.12 + fw, p.x.abs()));
                let asphalt = v3(0.13, 0.13, 0.14).lerp(v3(0.8, 0.78, 0.6), lane);
                grass.lerp(asphalt, road)
            }
        };
        let c = c * modulate;
        v3(c.x.clamp(0.0, 1.0), c.y.clamp(0.0, 1.0), c.z.clamp(0.0, 1.0))
    }
}

pub(super) fn random_color(rng: &mut ChaCha8Rng, lo: f32, hi: f32) -> V3 {
    v3(range(rng, lo, hi), range(rng, lo, hi), range(rng, lo, hi))
}
