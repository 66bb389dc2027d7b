//! The indoor scene generator: a furnished box room lit by point lights.

use std::f32::consts::PI;

use rand_chacha::ChaCha8Rng;

use super::geometry::{yaw_box, Object, Shape};
use super::material::{random_color, Material, Pattern};
use super::math::{v3, V3};
use super::scene::{Light, Scene};
use crate::data::diode::Domain;
use crate::data::rng::{self, range, unit};

/// Scanner range indoors, metres: farther surfaces are masked out.
pub const INDOOR_RANGE: f32 = 50.0;

pub(super) fn indoor_scene(rng: &mut ChaCha8Rng) -> Scene {
    let w = range(rng, 3.5, 9.0);
    let dp = range(rng, 3.5, 11.0);
    let h = range(rng, 2.4, 3.3);
    let mut objects = Vec::new();
    let floor_pattern =
        [Pattern::Planks, Pattern::Tiles, Pattern::Checker][rng::below(rng, 3) as usize];
    let floor_color = match floor_pattern {
        Pattern::Planks => v3(range(rng, 0.45, 0.7), range(rng, 0.3, 0.45), range(rng, 0.15, 0.25)),
        _ => random_color(rng, 0.45, 0.85),
    };
    let mut floor = Material::new(floor_color, floor_pattern, range(rng, 0.15, 0.6), rng);
    floor.spec = range(rng, 0.0, 0.25);
    objects.push(Object::new(Shape::Plane { n: v3(0.0, 1.0, 0.0), d: 0.0 }, floor));
    let ceiling = Material::new(random_color(rng, 0.8, 0.95), Pattern::Plain, 1.0, rng);
    objects.push(Object::new(Shape::Plane { n: v3(0.0, -1.0, 0.0), d: -h }, ceiling));
    let wall_color = random_color(rng, 0.5, 0.9);
    let wall_pattern = if unit(rng) < 0.35 { Pattern::Stripes } else { Pattern::Plain };
    let mut wall = Material::new(wall_color, wall_pattern, range(rng, 0.08, 0.3), rng);
    wall.alt = wall_color * 0.75;
    let accent = Material::new(random_color(rng, 0.3, 0.8), Pattern::Plain, 1.0, rng);
    let accent_wall = rng::below(rng, 4);
    let walls = [
        (v3(1.0, 0.0, 0.0), 0.0),
        (v3(-1.0, 0.0, 0.0), -w),
        (v3(0.0, 0.0, 1.0), 0.0),
        (v3(0.0, 0.0, -1.0), -dp),
    ];
    for (i, (n, d)) in walls.into_iter().enumerate() {
        let m = if i as u64 == accent_wall { accent } else { wall };
        objects.push(Object::new(Shape::Plane { n, d }, m));
    }
    // Furniture: cabinets against walls, free boxes, tables, spheres.
    let mut tops: Vec<(V3, f32)> = Vec::new(); // (top centre, half size) to put spheres on
    for _ in 0..(3 + rng::below(rng, 6)) {
        let half = v3(range(rng, 0.2, 1.0), range(rng, 0.15, 1.0), range(rng, 0.2, 0.6));
        let against = unit(rng) < 0.5;
        let (c, yaw) = if against {
            match rng::below(rng, 4) {
                0 => (
                    v3(half.z + 0.02, half.y, range(rng, half.x, (dp - half.x).max(half.x))),
                    PI / 2.0,
                ),
                1 => (
                    v3(w - half.z - 0.02, half.y, range(rng, half.x, (dp - half.x).max(half.x))),
                    PI / 2.0,
                ),
                2 => (v3(range(rng, half.x, (w - half.x).max(half.x)), half.y, half.z + 0.02), 0.0),
                _ => (
                    v3(range(rng, half.x, (w - half.x).max(half.x)), half.y, dp - half.z - 0.02),
                    0.0,
                ),
            }
        } else {
            (v3(range(rng, 0.8, w - 0.8), half.y, range(rng, 0.8, dp - 0.8)), range(rng, 0.0, PI))
        };
        let pattern = [Pattern::Plain, Pattern::Plain, Pattern::Checker, Pattern::Stripes]
            [rng::below(rng, 4) as usize];
        let mut m = Material::new(random_color(rng, 0.15, 0.9), pattern, range(rng, 0.1, 0.4), rng);
        m.spec = range(rng, 0.0, 0.3);
        objects.push(yaw_box(c, half, yaw, m));
        tops.push((c + v3(0.0, half.y, 0.0), half.x.min(half.z)));
    }
    for _ in 0..rng::below(rng, 3) {
        let (tw, td, th) = (range(rng, 0.4, 0.9), range(rng, 0.3, 0.6), range(rng, 0.65, 0.8));
        let c = v3(range(rng, 1.0, w - 1.0), th, range(rng, 1.0, dp - 1.0));
        let yaw = range(rng, 0.0, PI);
        let wood = Material::new(
            v3(range(rng, 0.35, 0.6), range(rng, 0.22, 0.35), range(rng, 0.1, 0.2)),
            Pattern::Planks,
            0.12,
            rng,
        );
        objects.push(yaw_box(c, v3(tw, 0.025, td), yaw, wood));
        let (cs, sn) = (yaw.cos(), yaw.sin());
        for (sx, sz) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
            let lx = sx * (tw - 0.06);
            let lz = sz * (td - 0.06);
            // local -> world: inverse of the box's rotation
            let off = v3(cs * lx + sn * lz, 0.0, -sn * lx + cs * lz);
            objects.push(yaw_box(
                v3(c.x + off.x, th * 0.5, c.z + off.z),
                v3(0.03, th * 0.5, 0.03),
                yaw,
                wood,
            ));
        }
        tops.push((c + v3(0.0, 0.025, 0.0), tw.min(td)));
    }
    for _ in 0..(1 + rng::below(rng, 4)) {
        let r = range(rng, 0.1, 0.5);
        let c = if !tops.is_empty() && unit(rng) < 0.5 {
            let k = rng::below(rng, tops.len() as u64) as usize;
            let (top, size) = tops.get(k).copied().unwrap_or((v3(w * 0.5, 0.0, dp * 0.5), 0.0));
            let r2 = r.min(size.max(0.1));
            v3(top.x, top.y + r2, top.z)
        } else {
            v3(range(rng, r + 0.3, w - r - 0.3), r, range(rng, r + 0.3, dp - r - 0.3))
        };
        let mut m = Material::new(random_color(rng, 0.2, 0.95), Pattern::Plain, 0.3, rng);
        m.spec = range(rng, 0.1, 0.8);
        objects.push(Object::new(Shape::Sphere { c, r }, m));
    }
    let mut lights = Vec::new();
    let n_lights = 1 + rng::below(rng, 3);
    for _ in 0..n_lights {
        let warm = range(rng, 0.0, 1.0);
        let color = v3(1.0, 0.92 - 0.1 * warm, 0.85 - 0.25 * warm)
            * (range(rng, 1.2, 2.2) / n_lights as f32).max(0.6);
        lights.push(Light {
            pos: v3(range(rng, 0.5, w - 0.5), h - 0.3, range(rng, 0.5, dp - 0.5)),
            color,
            directional: false,
        });
    }
    Scene {
        domain: Domain::Indoors,
        objects,
        lights,
        ambient: v3(0.16, 0.16, 0.17) * range(rng, 0.7, 1.3),
        sky_zenith: v3(0.0, 0.0, 0.0),
        sky_horizon: v3(0.0, 0.0, 0.0),
        haze: f32::INFINITY,
        range: INDOOR_RANGE,
        // Stand in the middle half of the room, so that views see the room and not one wall.
        stand: (v3(w * 0.25, 1.2, dp * 0.25), v3(w * 0.75, 1.75, dp * 0.75)),
        roam: (v3(0.5, 1.1, 0.5), v3(w - 0.5, 1.85, dp - 0.5)),
        cloud_seed: 0,
    }
}
