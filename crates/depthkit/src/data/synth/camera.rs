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

#[derive(Clone, Copy)]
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

    /// The camera-to-world pose in the frame `sequence.json` uses: the camera's axes are
    /// OpenCV's (x right, y down, z forward), the world is the renderer's with y negated
    /// (y down), so that the rotation is proper (the renderer's camera basis `right, −up,
    /// forward` is left-handed in its y-up world).
    pub(super) fn camera_to_world(&self) -> [[f64; 4]; 4] {
        let f = |v: V3| [f64::from(v.x), -f64::from(v.y), f64::from(v.z)];
        let (x, y, z, t) = (f(self.right), f(-self.up), f(self.forward), f(self.o));
        let mut p = [[0.0; 4]; 4];
        for i in 0..3 {
            p[i] = [x[i], y[i], z[i], t[i]];
        }
        p[3][3] = 1.0;
        p
    }

    /// The intrinsics in OpenCV's convention (pixel centres at integer coordinates): the
    /// renderer's rays go through `u + ½`, so its principal point moves by half a pixel.
    pub(super) fn opencv_k(&self) -> [[f64; 3]; 3] {
        let k = self.k;
        [
            [f64::from(k.fx), 0.0, f64::from(k.cx) - 0.5],
            [0.0, f64::from(k.fy), f64::from(k.cy) - 0.5],
            [0.0, 0.0, 1.0],
        ]
    }

    /// The same camera moved by `dx` metres along its own x axis (image right).
    pub(super) fn shifted_right(&self, dx: f32) -> Camera {
        Camera { o: self.o + self.right * dx, ..*self }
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
