//! The outdoor scene generator: a road, buildings, trees, cars and spheres under a sun and sky.

use std::f32::consts::PI;

use rand_chacha::ChaCha8Rng;

use super::geometry::{yaw_box, Object, Shape};
use super::material::{random_color, Material, Pattern};
use super::math::{smoothstep, v3, V3};
use super::scene::{Light, Scene};
use crate::data::diode::Domain;
use crate::data::rng::{self, range, unit};

/// Scanner range outdoors, metres.
pub const OUTDOOR_RANGE: f32 = 300.0;

pub(super) fn outdoor_scene(rng: &mut ChaCha8Rng) -> Scene {
    let mut objects = Vec::new();
    // The road runs along z at x = 0; the camera stands on or beside it.
    let road_half = range(rng, 3.0, 7.0);
    let road_x = 0.0;
    let ground = Material::new(v3(0.3, 0.3, 0.2), Pattern::Ground, road_half, rng);
    objects.push(Object::new(Shape::Plane { n: v3(0.0, 1.0, 0.0), d: 0.0 }, ground));
    let keep_clear = |c: V3, r: f32| (v3(c.x, 0.0, c.z) - v3(road_x, 0.0, 0.0)).len() > r + 6.0;
    for _ in 0..(6 + rng::below(rng, 12)) {
        let half = v3(range(rng, 4.0, 20.0), range(rng, 3.0, 35.0), range(rng, 4.0, 15.0));
        let u = unit(rng);
        let dist = 20.0 + 220.0 * u * u; // more buildings near than far
        let ang = range(rng, 0.0, 2.0 * PI);
        let c = v3(road_x + dist * ang.cos(), half.y, dist * ang.sin());
        if c.x.abs() < half.x.max(half.z) + road_half + 1.0 {
            continue; // not on the road
        }
        let tone = range(rng, 0.35, 0.85);
        let base = v3(tone, tone * range(rng, 0.85, 1.0), tone * range(rng, 0.75, 1.0));
        let mut m = Material::new(base, Pattern::Windows, range(rng, 3.0, 3.8), rng);
        m.alt = v3(0.08, 0.1, 0.14) * range(rng, 0.7, 1.6);
        m.spec = range(rng, 0.0, 0.15);
        objects.push(yaw_box(c, half, range(rng, -0.4, 0.4) + ang, m));
    }
    for _ in 0..(8 + rng::below(rng, 18)) {
        let dist = range(rng, 7.0, 150.0);
        let ang = range(rng, 0.0, 2.0 * PI);
        let (x, z) = (road_x + dist * ang.cos(), dist * ang.sin());
        match rng::below(rng, 3) {
            0 => {
                // A tree: trunk and crown.
                let th = range(rng, 1.5, 4.0);
                let r = range(rng, 1.2, 3.5);
                if !keep_clear(v3(x, 0.0, z), r) || x.abs() < road_half + r {
                    continue;
                }
                let bark = Material::new(v3(0.3, 0.2, 0.12), Pattern::Plain, 0.3, rng);
                objects.push(yaw_box(v3(x, th * 0.5, z), v3(0.2, th * 0.5, 0.2), ang, bark));
                let leaf = Material::new(
                    v3(range(rng, 0.08, 0.2), range(rng, 0.25, 0.45), range(rng, 0.05, 0.15)),
                    Pattern::Plain,
                    0.4,
                    rng,
                );
                objects.push(Object::new(Shape::Sphere { c: v3(x, th + r * 0.8, z), r }, leaf));
            }
            1 => {
                // A car-sized box, often on the road.
                let half = v3(2.2, range(rng, 0.7, 1.0), 0.95);
                let on_road = unit(rng) < 0.6;
                let cx = if on_road { range(rng, -road_half + 1.2, road_half - 1.2) } else { x };
                if !keep_clear(v3(cx, 0.0, z), 2.5) {
                    continue;
                }
                let mut m = Material::new(random_color(rng, 0.1, 0.9), Pattern::Plain, 0.5, rng);
                m.spec = 0.6;
                let yaw = if on_road { PI / 2.0 + range(rng, -0.1, 0.1) } else { ang };
                objects.push(yaw_box(v3(cx, half.y + 0.2, z), half, yaw, m));
            }
            _ => {
                let r = range(rng, 0.5, 3.0);
                if !keep_clear(v3(x, 0.0, z), r) || x.abs() < road_half + r {
                    continue;
                }
                let pattern = if unit(rng) < 0.5 { Pattern::Checker } else { Pattern::Plain };
                let m = Material::new(random_color(rng, 0.2, 0.9), pattern, r * 0.5, rng);
                objects.push(Object::new(Shape::Sphere { c: v3(x, r, z), r }, m));
            }
        }
    }
    let elev = range(rng, 0.25, 1.1);
    let az = range(rng, 0.0, 2.0 * PI);
    let sun_dir = v3(elev.cos() * az.cos(), elev.sin(), elev.cos() * az.sin());
    let warm = 1.0 - smoothstep(0.2, 0.8, elev);
    let sun = Light {
        pos: sun_dir,
        color: v3(1.35, 1.22 - 0.2 * warm, 1.05 - 0.4 * warm),
        directional: true,
    };
    let zenith = v3(0.22, 0.4, range(rng, 0.7, 0.9));
    let horizon = v3(0.7, 0.78, 0.88).lerp(v3(0.85, 0.75, 0.65), warm * 0.5);
    Scene {
        domain: Domain::Outdoor,
        objects,
        lights: vec![sun],
        ambient: zenith.lerp(horizon, 0.5) * 0.45,
        sky_zenith: zenith,
        sky_horizon: horizon,
        haze: range(rng, 250.0, 1500.0),
        range: OUTDOOR_RANGE,
        stand: (v3(road_x - road_half - 3.0, 1.4, -3.0), v3(road_x + road_half + 3.0, 2.2, 3.0)),
        roam: (v3(road_x - road_half - 3.0, 1.4, -60.0), v3(road_x + road_half + 3.0, 2.2, 60.0)),
        cloud_seed: rng::below(rng, 1 << 30) as u32,
    }
}
