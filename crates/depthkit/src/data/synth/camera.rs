//! The pinhole camera: DIODE's intrinsics and the ray through a pixel.

use super::math::{v3, V3};

/// DIODE's focal lengths and principal point at 1024 × 768.
pub const DIODE_INTRINSICS: Intrinsics =
    Intrinsics { fx: 886.81, fy: 927.06, cx: 512.0, cy: 384.0 };

/// Pinhole intrinsics in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Horizontal focal length.
    pub fx: f32,
    /// Vertical focal length.
    pub fy: f32,
    /// Principal point, x.
    pub cx: f32,
    /// Principal point, y.
    pub cy: f32,
}

impl Intrinsics {
    /// DIODE's intrinsics scaled to a `width × height` image.
    pub fn diode(width: usize, height: usize) -> Intrinsics {
        let sx = width as f32 / 1024.0;
        let sy = height as f32 / 768.0;
        let d = DIODE_INTRINSICS;
        Intrinsics { fx: d.fx * sx, fy: d.fy * sy, cx: d.cx * sx, cy: d.cy * sy }
    }
}

pub(super) struct Camera {
    pub(super) o: V3,
    pub(super) forward: V3,
    pub(super) right: V3,
    pub(super) up: V3,
    pub(super) k: Intrinsics,
}

impl Camera {
    pub(super) fn new(o: V3, yaw: f32, pitch: f32, roll: f32, k: Intrinsics) -> Camera {
        let forward = v3(yaw.sin() * pitch.cos(), pitch.sin(), yaw.cos() * pitch.cos());
        let world_up = v3(0.0, 1.0, 0.0);
        let right0 = world_up.cross(forward).norm();
        let up0 = forward.cross(right0);
        let (c, s) = (roll.cos(), roll.sin());
        let right = right0 * c + up0 * s;
        let up = up0 * c - right0 * s;
        Camera { o, forward, right, up, k }
    }

    /// The ray through pixel centre `(u, v)`, scaled so that its forward component is 1.
    pub(super) fn ray(&self, u: usize, v: usize) -> V3 {
        let x = (u as f32 + 0.5 - self.k.cx) / self.k.fx;
        let y = (v as f32 + 0.5 - self.k.cy) / self.k.fy;
        self.forward + self.right * x - self.up * y
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intrinsics_scale_with_size() {
        let k = Intrinsics::diode(256, 192);
        assert!((k.fx - 886.81 / 4.0).abs() < 1e-4 && (k.fy - 927.06 / 4.0).abs() < 1e-4);
        assert_eq!((k.cx, k.cy), (128.0, 96.0));
    }
}
