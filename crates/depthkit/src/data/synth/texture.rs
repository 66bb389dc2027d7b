//! Procedural texture primitives: a hash, value noise, fractal noise and a box-filtered pulse
//! train, each filtered by the pixel footprint so that distant surfaces do not alias.

use super::math::{smoothstep, V3};

pub(super) fn hash3(x: i32, y: i32, z: i32, seed: u32) -> f32 {
    let mut h = (x as u32).wrapping_mul(0x8DA6_B343)
        ^ (y as u32).wrapping_mul(0xD816_3841)
        ^ (z as u32).wrapping_mul(0xCB1A_B31F)
        ^ seed.wrapping_mul(0x1656_67B1);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2C1B_3C6D);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297A_2D39);
    h ^= h >> 15;
    (h >> 8) as f32 * (1.0 / (1u32 << 24) as f32)
}

/// Trilinear value noise in `[0, 1]`.
pub(super) fn value_noise(p: V3, seed: u32) -> f32 {
    let (fx, fy, fz) = (p.x.floor(), p.y.floor(), p.z.floor());
    let (ix, iy, iz) = (fx as i32, fy as i32, fz as i32);
    let s = |t: f32| t * t * (3.0 - 2.0 * t);
    let (tx, ty, tz) = (s(p.x - fx), s(p.y - fy), s(p.z - fz));
    let c = |dx, dy, dz| hash3(ix + dx, iy + dy, iz + dz, seed);
    let x00 = c(0, 0, 0) + (c(1, 0, 0) - c(0, 0, 0)) * tx;
    let x10 = c(0, 1, 0) + (c(1, 1, 0) - c(0, 1, 0)) * tx;
    let x01 = c(0, 0, 1) + (c(1, 0, 1) - c(0, 0, 1)) * tx;
    let x11 = c(0, 1, 1) + (c(1, 1, 1) - c(0, 1, 1)) * tx;
    let y0 = x00 + (x10 - x00) * ty;
    let y1 = x01 + (x11 - x01) * ty;
    y0 + (y1 - y0) * tz
}

/// Fractal noise in about `[0, 1]`; octaves finer than the footprint `fw` fade to their mean.
pub(super) fn fbm(p: V3, freq: f32, octaves: u32, fw: f32, seed: u32) -> f32 {
    let (mut sum, mut amp, mut f, mut norm) = (0.0, 1.0, freq, 0.0);
    for o in 0..octaves {
        let keep = 1.0 - smoothstep(0.25, 1.0, fw * f);
        let n = if keep > 0.0 { value_noise(p * f, seed.wrapping_add(o * 7919)) } else { 0.5 };
        sum += amp * (0.5 + (n - 0.5) * keep);
        norm += amp;
        amp *= 0.5;
        f *= 2.0;
    }
    sum / norm
}

/// A box-filtered pulse train of period 1 and duty `k` (1 inside `[n, n + k)`), filter width `w`.
pub(super) fn pulse(x: f32, k: f32, w: f32) -> f32 {
    let integral = |x: f32| x.floor() * k + (x - x.floor()).min(k);
    if w < 1e-4 {
        return if x - x.floor() < k { 1.0 } else { 0.0 };
    }
    ((integral(x + 0.5 * w) - integral(x - 0.5 * w)) / w).clamp(0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn filtered_pulse_tends_to_its_duty() {
        assert_eq!(pulse(0.25, 0.5, 0.0), 1.0);
        assert_eq!(pulse(0.75, 0.5, 0.0), 0.0);
        assert!((pulse(0.3, 0.5, 10.0) - 0.5).abs() < 0.05);
    }
}
