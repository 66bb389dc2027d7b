//! Shapes (planes, yawed boxes, spheres) and ray intersection.

use super::material::Material;
use super::math::{v3, V3};

#[derive(Debug, Clone, Copy)]
pub(super) enum Shape {
    /// `n · p = d`.
    Plane {
        n: V3,
        d: f32,
    },
    /// A box rotated by `yaw` about the vertical axis through `c`.
    Cuboid {
        c: V3,
        half: V3,
        cos: f32,
        sin: f32,
    },
    Sphere {
        c: V3,
        r: f32,
    },
}

#[derive(Debug, Clone, Copy)]
pub(super) struct Object {
    pub(super) shape: Shape,
    pub(super) mat: Material,
    /// Bounding sphere (centre, radius); radius infinite for planes.
    pub(super) bound: (V3, f32),
}

pub(super) struct Hit {
    pub(super) t: f32,
    /// World normal (unit).
    pub(super) n: V3,
    /// Hit point and normal in the object's own frame (for texturing).
    pub(super) local: V3,
    pub(super) local_n: V3,
    pub(super) obj: usize,
}

impl Object {
    pub(super) fn new(shape: Shape, mat: Material) -> Object {
        let bound = match shape {
            Shape::Plane { .. } => (v3(0.0, 0.0, 0.0), f32::INFINITY),
            Shape::Cuboid { c, half, .. } => (c, half.len()),
            Shape::Sphere { c, r } => (c, r),
        };
        Object { shape, mat, bound }
    }

    /// The nearest hit with `t` in `(t_min, t_max)` along `o + t·d` (`d` need not be unit).
    pub(super) fn intersect(
        &self,
        o: V3,
        d: V3,
        t_min: f32,
        t_max: f32,
    ) -> Option<(f32, V3, V3, V3)> {
        match self.shape {
            Shape::Plane { n, d: off } => {
                let den = n.dot(d);
                if den.abs() < 1e-9 {
                    return None;
                }
                let t = (off - n.dot(o)) / den;
                (t > t_min && t < t_max).then(|| {
                    let p = o + d * t;
                    (t, n, p, n)
                })
            }
            Shape::Sphere { c, r } => {
                let oc = o - c;
                let a = d.dot(d);
                let b = oc.dot(d);
                let cc = oc.dot(oc) - r * r;
                let disc = b * b - a * cc;
                if disc < 0.0 {
                    return None;
                }
                let sq = disc.sqrt();
                let mut t = (-b - sq) / a;
                if t <= t_min {
                    t = (-b + sq) / a;
                }
                (t > t_min && t < t_max).then(|| {
                    let p = o + d * t;
                    let n = (p - c) * (1.0 / r);
                    (t, n, p - c, n)
                })
            }
            Shape::Cuboid { c, half, cos, sin } => {
                // Into the box frame: rotate by -yaw about y.
                let to_local = |v: V3| v3(cos * v.x - sin * v.z, v.y, sin * v.x + cos * v.z);
                let lo = to_local(o - c);
                let ld = to_local(d);
                let (mut t0, mut t1) = (t_min, t_max);
                let mut axis_n = v3(0.0, 0.0, 0.0);
                for (oa, da, h, axis) in [
                    (lo.x, ld.x, half.x, v3(1.0, 0.0, 0.0)),
                    (lo.y, ld.y, half.y, v3(0.0, 1.0, 0.0)),
                    (lo.z, ld.z, half.z, v3(0.0, 0.0, 1.0)),
                ] {
                    if da.abs() < 1e-12 {
                        if oa.abs() > h {
                            return None;
                        }
                        continue;
                    }
                    let inv = 1.0 / da;
                    let (mut ta, mut tb) = ((-h - oa) * inv, (h - oa) * inv);
                    if ta > tb {
                        std::mem::swap(&mut ta, &mut tb);
                    }
                    if ta > t0 {
                        t0 = ta;
                        axis_n = if da > 0.0 { -axis } else { axis };
                    }
                    t1 = t1.min(tb);
                    if t0 > t1 {
                        return None;
                    }
                }
                if t0 <= t_min || axis_n.dot(axis_n) == 0.0 {
                    return None; // starts inside: no front face (cameras are kept outside)
                }
                let lp = lo + ld * t0;
                let wn =
                    v3(cos * axis_n.x + sin * axis_n.z, axis_n.y, -sin * axis_n.x + cos * axis_n.z);
                Some((t0, wn, lp + half, axis_n))
            }
        }
    }
}

pub(super) fn yaw_box(c: V3, half: V3, yaw: f32, mat: Material) -> Object {
    Object::new(Shape::Cuboid { c, half, cos: yaw.cos(), sin: yaw.sin() }, mat)
}
