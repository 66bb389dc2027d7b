//! A scene (objects, lights, sky, haze, scanner range) and its queries: the nearest hit,
//! shadows, a free camera position, sky colour and shading.

use std::f32::consts::PI;

use rand_chacha::ChaCha8Rng;

use super::geometry::{Hit, Object, Shape};
use super::math::{smoothstep, v3, V3};
use super::texture::fbm;
use crate::data::diode::Domain;
use crate::data::rng::range;

pub(super) struct Light {
    /// Position (point light) or direction towards the light (sun).
    pub(super) pos: V3,
    pub(super) color: V3,
    pub(super) directional: bool,
}

pub(super) struct Scene {
    pub(super) domain: Domain,
    pub(super) objects: Vec<Object>,
    pub(super) lights: Vec<Light>,
    pub(super) ambient: V3,
    pub(super) sky_zenith: V3,
    pub(super) sky_horizon: V3,
    pub(super) haze: f32,
    pub(super) range: f32,
    /// Where cameras may stand: (min corner, max corner) in x/z, and the height range.
    pub(super) stand: (V3, V3),
    /// Where a moving camera may go (`depthkit synth --sequence`): a box, as `stand`.
    pub(super) roam: (V3, V3),
    pub(super) cloud_seed: u32,
}

impl Scene {
    pub(super) fn hit(&self, o: V3, d: V3, t_max: f32, skip: Option<&[usize]>) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut t_best = t_max;
        for (i, obj) in self.objects.iter().enumerate() {
            if skip.is_some_and(|s| s.contains(&i)) {
                continue;
            }
            if let Some((t, n, local, local_n)) = obj.intersect(o, d, 1e-4, t_best) {
                t_best = t;
                best = Some(Hit { t, n, local, local_n, obj: i });
            }
        }
        best
    }

    pub(super) fn occluded(&self, o: V3, d: V3, t_max: f32) -> bool {
        self.objects.iter().any(|obj| obj.intersect(o, d, 1e-3, t_max).is_some())
    }

    /// A free camera position and a base yaw.
    pub(super) fn camera_position(&self, rng: &mut ChaCha8Rng) -> (V3, f32) {
        let (lo, hi) = self.stand;
        let mut best = v3((lo.x + hi.x) * 0.5, lo.y, (lo.z + hi.z) * 0.5);
        for _ in 0..64 {
            let p = v3(range(rng, lo.x, hi.x), range(rng, lo.y, hi.y), range(rng, lo.z, hi.z));
            if self.is_free(p) {
                best = p;
                break;
            }
        }
        (best, range(rng, 0.0, 2.0 * PI))
    }

    /// True when `p` is clear of every object's bounding sphere (planes aside) by 35 cm.
    pub(super) fn is_free(&self, p: V3) -> bool {
        self.objects.iter().all(|o| match o.shape {
            Shape::Plane { .. } => true,
            _ => (p - o.bound.0).len() > o.bound.1 + 0.35,
        })
    }

    pub(super) fn sky(&self, d: V3) -> V3 {
        let up = d.y.max(0.0);
        let mut c = self.sky_horizon.lerp(self.sky_zenith, up.powf(0.6));
        if let Some(sun) = self.lights.first().filter(|l| l.directional) {
            let s = d.dot(sun.pos).max(0.0);
            c = c + v3(1.0, 0.9, 0.7) * (0.25 * s.powi(8) + 2.0 * s.powi(400));
        }
        if d.y > 0.01 {
            let q = v3(d.x / d.y, 0.0, d.z / d.y) * 0.8;
            let cloud = smoothstep(0.5, 0.75, fbm(q, 1.0, 5, 0.002 / d.y, self.cloud_seed));
            c = c.lerp(v3(0.95, 0.95, 0.97), cloud * smoothstep(0.01, 0.15, d.y));
        }
        c
    }

    pub(super) fn shade(&self, o: V3, dn: V3, hit: &Hit, dist: f32, fw: f32) -> V3 {
        let Some(obj) = self.objects.get(hit.obj) else { return self.ambient };
        let p = o + dn * dist;
        let mut n = hit.n;
        if n.dot(dn) > 0.0 {
            n = -n;
        }
        let albedo = obj.mat.albedo(hit.local, hit.local_n, fw);
        let mut light = self.ambient * (0.75 + 0.25 * n.y);
        let p_off = p + n * 2e-3;
        for l in &self.lights {
            let (dir, dist_l, falloff) = if l.directional {
                (l.pos, f32::INFINITY, 1.0)
            } else {
                let to = l.pos - p;
                let dl = to.len().max(1e-3);
                (to * (1.0 / dl), dl, 1.0 / (0.6 + dl * dl * 0.12))
            };
            let ndl = n.dot(dir);
            if ndl <= 0.0 || self.occluded(p_off, dir, dist_l) {
                continue;
            }
            light = light + l.color * (ndl * falloff);
            if obj.mat.spec > 0.0 {
                let h = (dir - dn).norm();
                let s = n.dot(h).max(0.0).powi(40) * obj.mat.spec * falloff;
                light = light + l.color * (s / albedo.dot(v3(0.33, 0.33, 0.33)).max(0.05));
            }
        }
        let mut c = albedo.mul(light);
        if self.domain == Domain::Outdoor {
            let f = 1.0 - (-dist / self.haze).exp();
            c = c.lerp(self.sky_horizon, f);
        }
        c
    }
}
