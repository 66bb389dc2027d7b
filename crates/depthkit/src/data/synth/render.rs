//! Rendering one view: camera placement, tracing every pixel (colour, z-depth, validity) and
//! sensor dropouts.

use std::f32::consts::PI;

use rand_chacha::ChaCha8Rng;

use super::camera::{Camera, Intrinsics};
use super::indoor::indoor_scene;
use super::outdoor::outdoor_scene;
use super::scene::Scene;
use super::texture::hash3;
use crate::data::diode::Domain;
use crate::data::rng::{self, range};

/// One rendered view.
///
/// # Shapes
/// `rgb` is interleaved `[height, width, 3]`; `depth` and `mask` are `[height, width]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Render {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// RGB8, interleaved.
    pub rgb: Vec<u8>,
    /// z-depth in metres; 0 where the mask is 0.
    pub depth: Vec<f32>,
    /// 1 where the depth is valid, else 0.
    pub mask: Vec<f32>,
}

/// Renders one view: the scene comes from `scene_seed`, the camera position from `scan_seed`,
/// the view direction (view `view` of `views` around the scan position) and the sensor from
/// `view_seed`.
#[allow(clippy::too_many_arguments)]
pub fn render_view(
    domain: Domain,
    scene_seed: u64,
    scan_seed: u64,
    view_seed: u64,
    view: u64,
    views: u64,
    width: usize,
    height: usize,
) -> Render {
    let mut s = setup_view(domain, scene_seed, scan_seed, view_seed, view, views, width, height);
    let mut out = trace_image(&s.scene, &s.cam, width, height, s.exposure, view_seed);
    add_dropouts(&mut out, &mut s.vrng);
    out
}

/// What a view is traced from: the scene, the camera, the exposure, and the view's stream
/// after those draws (its dropouts come next).
pub(super) struct ViewSetup {
    pub(super) scene: Scene,
    pub(super) cam: Camera,
    pub(super) exposure: f32,
    pub(super) vrng: ChaCha8Rng,
}

#[allow(clippy::too_many_arguments)]
pub(super) fn setup_view(
    domain: Domain,
    scene_seed: u64,
    scan_seed: u64,
    view_seed: u64,
    view: u64,
    views: u64,
    width: usize,
    height: usize,
) -> ViewSetup {
    let mut srng = rng::seeded(scene_seed);
    let scene = match domain {
        Domain::Indoors => indoor_scene(&mut srng),
        Domain::Outdoor => outdoor_scene(&mut srng),
    };
    let mut crng = rng::seeded(scan_seed);
    let (origin, base_yaw) = scene.camera_position(&mut crng);
    let mut vrng = rng::seeded(view_seed);
    let yaw = base_yaw + 2.0 * PI * view as f32 / views.max(1) as f32 + range(&mut vrng, -0.2, 0.2);
    let (pitch, roll) = match domain {
        Domain::Indoors => (range(&mut vrng, -0.35, 0.12), range(&mut vrng, -0.04, 0.04)),
        Domain::Outdoor => (range(&mut vrng, -0.14, 0.12), range(&mut vrng, -0.03, 0.03)),
    };
    let cam = Camera::new(origin, yaw, pitch, roll, Intrinsics::diode(width, height));
    let exposure = range(&mut vrng, 0.85, 1.2);
    ViewSetup { scene, cam, exposure, vrng }
}

pub(super) fn trace_image(
    scene: &Scene,
    cam: &Camera,
    w: usize,
    h: usize,
    exposure: f32,
    seed: u64,
) -> Render {
    let mut rgb = vec![0u8; w * h * 3];
    let mut depth = vec![0f32; w * h];
    let mut mask = vec![0f32; w * h];
    let px_angle = 1.0 / cam.k.fx.max(1e-3);
    let noise_seed = (seed & 0xFFFF_FFFF) as u32;
    let pixels = rgb.chunks_exact_mut(3).zip(depth.iter_mut()).zip(mask.iter_mut()).enumerate();
    for (i, ((px, dv), mv)) in pixels {
        let (u, v) = (i % w, i / w);
        let d = cam.ray(u, v);
        let dlen = d.len();
        let dn = d * (1.0 / dlen);
        let color = match scene.hit(cam.o, d, f32::INFINITY, None) {
            Some(hit) => {
                let dist = hit.t * dlen;
                let cos = hit.n.dot(dn).abs().max(0.05);
                let fw = dist * px_angle / cos;
                let c = scene.shade(cam.o, dn, &hit, dist, fw);
                if hit.t <= scene.range && cos > 0.06 {
                    *dv = hit.t;
                    *mv = 1.0;
                }
                c
            }
            None => scene.sky(dn),
        };
        let grain = (hash3(i as i32, 17, 5, noise_seed) - 0.5) * (2.5 / 255.0);
        let tone = |x: f32| {
            let x = x * exposure;
            let mapped = x / (1.0 + 0.15 * x);
            ((mapped.max(0.0).powf(1.0 / 2.2) + grain) * 255.0).round().clamp(0.0, 255.0) as u8
        };
        px[0] = tone(color.x);
        px[1] = tone(color.y);
        px[2] = tone(color.z);
    }
    Render { width: w, height: h, rgb, depth, mask }
}

/// A few elliptical sensor dropouts and scattered missing pixels (mask and depth set to 0).
pub(super) fn add_dropouts(r: &mut Render, rng: &mut ChaCha8Rng) {
    let (w, h) = (r.width as f32, r.height as f32);
    for _ in 0..rng::below(rng, 4) {
        let (cx, cy) = (range(rng, 0.0, w), range(rng, 0.0, h));
        let (rx, ry) = (range(rng, 0.01, 0.05) * w, range(rng, 0.01, 0.05) * h);
        let (x0, x1) = ((cx - rx).max(0.0) as usize, ((cx + rx) as usize).min(r.width));
        let (y0, y1) = ((cy - ry).max(0.0) as usize, ((cy + ry) as usize).min(r.height));
        for y in y0..y1 {
            for x in x0..x1 {
                let (dx, dy) = ((x as f32 + 0.5 - cx) / rx, (y as f32 + 0.5 - cy) / ry);
                if dx * dx + dy * dy <= 1.0 {
                    if let (Some(m), Some(d)) =
                        (r.mask.get_mut(y * r.width + x), r.depth.get_mut(y * r.width + x))
                    {
                        *m = 0.0;
                        *d = 0.0;
                    }
                }
            }
        }
    }
    let rate = range(rng, 0.0, 0.004);
    let salt = rng::below(rng, 1 << 30) as u32;
    for (i, (m, d)) in r.mask.iter_mut().zip(r.depth.iter_mut()).enumerate() {
        if hash3(i as i32, 3, 11, salt) < rate {
            *m = 0.0;
            *d = 0.0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::geometry::{Object, Shape};
    use super::super::material::{Material, Pattern};
    use super::super::math::v3;
    use super::*;

    #[test]
    fn depth_is_z_depth_of_the_geometry() {
        // A camera looking down +z at a wall z = 5: every pixel's depth is exactly 5.
        let mut r = rng::seeded(1);
        let m = Material::new(v3(0.5, 0.5, 0.5), Pattern::Plain, 1.0, &mut r);
        let wall = Object::new(Shape::Plane { n: v3(0.0, 0.0, 1.0), d: 5.0 }, m);
        let scene = Scene {
            domain: Domain::Indoors,
            objects: vec![wall],
            lights: vec![],
            ambient: v3(0.5, 0.5, 0.5),
            sky_zenith: v3(0.0, 0.0, 0.0),
            sky_horizon: v3(0.0, 0.0, 0.0),
            haze: f32::INFINITY,
            range: 50.0,
            stand: (v3(0.0, 0.0, 0.0), v3(0.0, 0.0, 0.0)),
            roam: (v3(0.0, 0.0, 0.0), v3(0.0, 0.0, 0.0)),
            cloud_seed: 0,
        };
        let cam = Camera::new(v3(0.0, 1.0, 0.0), 0.0, 0.0, 0.0, Intrinsics::diode(32, 24));
        let out = trace_image(&scene, &cam, 32, 24, 1.0, 0);
        assert!(out.depth.iter().all(|&d| (d - 5.0).abs() < 1e-5));
        assert!(out.mask.iter().all(|&m| m == 1.0));
    }
}
