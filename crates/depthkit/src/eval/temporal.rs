//! The temporal alignment error (TAE) of a depth video, as Video Depth Anything's benchmark
//! defines it (`benchmark/eval/eval_tae.py`, `tae_torch` and `eval_TAE`, read at commit
//! 4f5ae23172ba60fd7bc11ef671cca678842c7072; `docs/video.md` gives the formula).
//!
//! For consecutive frames `a`, `b` with aligned depths `D_a`, `D_b`, intrinsics `K` and the
//! true relative pose `T_{b←a}`: every pixel `(u, v)` of `a` is unprojected with `D_a`,
//! moved into `b`'s camera, projected and rounded to the nearest pixel (ties to even, as
//! `torch.round`); its depth in `b`'s camera is written there (a later pixel, in row-major
//! order, overwrites an earlier one, as the benchmark's scatter does on the CPU; there is no
//! z-test). Where that written depth and `D_b` are both positive and `b`'s mask is set, the
//! error is `mean(|D_b − D_proj| / D_b)`; a pair with no such pixel counts 0. The TAE of the
//! video is the sum of both directions over all pairs, divided by `2·(N − 1)`, ×100.

use crate::data::sequence::Pose;

/// `fx, fy, cx, cy` in pixels, OpenCV's pixel centres.
pub type Pinhole = [f64; 4];

/// One direction of one pair: `depth_a` reprojected into frame `b`, the mean relative
/// difference to `depth_b` where `mask_b` is set (see the module docs); 0 without any pixel.
///
/// # Shapes
/// `depth_a`, `depth_b` and `mask_b` are `height × width`, row-major.
pub fn reprojection_error(
    depth_a: &[f32],
    depth_b: &[f32],
    mask_b: &[bool],
    width: usize,
    height: usize,
    b_from_a: &Pose,
    k: Pinhole,
) -> f64 {
    let n = width * height;
    if depth_a.len() != n || depth_b.len() != n || mask_b.len() != n {
        return 0.0;
    }
    let [fx, fy, cx, cy] = k;
    let r = b_from_a;
    let mut proj = vec![0.0f64; n];
    for v in 0..height {
        for u in 0..width {
            let z = f64::from(depth_a[v * width + u]);
            let x = (u as f64 - cx) * z / fx;
            let y = (v as f64 - cy) * z / fy;
            let xb = r[0][0] * x + r[0][1] * y + r[0][2] * z + r[0][3];
            let yb = r[1][0] * x + r[1][1] * y + r[1][2] * z + r[1][3];
            let zb = r[2][0] * x + r[2][1] * y + r[2][2] * z + r[2][3];
            let pu = (xb * fx / zb + cx).round_ties_even();
            let pv = (yb * fy / zb + cy).round_ties_even();
            // NaN and ±∞ (a point on the camera plane) fail these tests too.
            if pu >= 0.0 && pu < width as f64 && pv >= 0.0 && pv < height as f64 {
                proj[pv as usize * width + pu as usize] = zb;
            }
        }
    }
    let (mut sum, mut count) = (0.0f64, 0usize);
    for ((&p, &d), &m) in proj.iter().zip(depth_b).zip(mask_b) {
        let d = f64::from(d);
        if p > 0.0 && d > 0.0 && m {
            sum += (d - p).abs() / d;
            count += 1;
        }
    }
    if count == 0 {
        0.0
    } else {
        sum / count as f64
    }
}

/// The TAE of a video (×100, see the module docs): `depths[i]` and `masks[i]` are frame `i`'s
/// aligned depth and mask, `pose(i, j)` the transform from frame `i`'s camera to frame `j`'s.
/// `None` for fewer than two frames.
pub fn temporal_alignment_error(
    depths: &[&[f32]],
    masks: &[&[bool]],
    width: usize,
    height: usize,
    k: Pinhole,
    pose: impl Fn(usize, usize) -> Option<Pose>,
) -> Option<f64> {
    let n = depths.len().min(masks.len());
    if n < 2 {
        return None;
    }
    let mut sum = 0.0;
    for i in 0..n - 1 {
        let (fwd, back) = (pose(i, i + 1)?, pose(i + 1, i)?);
        sum += reprojection_error(depths[i], depths[i + 1], masks[i + 1], width, height, &fwd, k);
        sum += reprojection_error(depths[i + 1], depths[i], masks[i], width, height, &back, k);
    }
    Some(100.0 * sum / (2.0 * (n - 1) as f64))
}

#[cfg(test)]
mod tests {
    use super::*;

    const I4: Pose =
        [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];

    #[test]
    fn a_fronto_parallel_plane_moved_along_z() {
        // A wall at 4 m; camera b is 1 m nearer: every pixel maps to itself (up to rounding at
        // the edges) with depth 3, so an exact D_b = 3 scores 0 and D_b = 3.3 scores 0.1/1.1.
        let (w, h) = (9, 7);
        let k = [10.0, 10.0, 4.0, 3.0];
        let mut t = I4;
        t[2][3] = -1.0;
        let a = vec![4.0f32; w * h];
        let mask = vec![true; w * h];
        let exact = vec![3.0f32; w * h];
        assert_eq!(reprojection_error(&a, &exact, &mask, w, h, &t, k), 0.0);
        let off = vec![3.3f32; w * h];
        let e = reprojection_error(&a, &off, &mask, w, h, &t, k);
        assert!((e - 0.3 / 3.3).abs() < 1e-6, "{e}");
        assert_eq!(reprojection_error(&a, &off, &vec![false; w * h], w, h, &t, k), 0.0);
    }

    #[test]
    fn ties_round_to_even_and_later_pixels_win() {
        // Half a pixel to the right at z = 1 (0.25 m at fx = 2): u = 0 lands on 0.5 → 0 and
        // u = 1 on 1.5 → 2; u = 2 at z = 2 lands on 2.25 → 2 and overwrites u = 1's depth.
        let (w, h) = (4, 1);
        let k = [2.0, 2.0, 0.0, 0.0];
        let mut t = I4;
        t[0][3] = 0.25;
        let a = [1.0f32, 1.0, 2.0, 1.0];
        let b = [2.0f32; 4];
        let e = reprojection_error(&a, &b, &[true; 4], w, h, &t, k);
        // Pixel 0: |2 − 1| / 2; pixel 2: |2 − 2| / 2 (u = 3 lands on 3.5 → 4, outside).
        assert!((e - 0.25).abs() < 1e-12, "{e}");
    }

    #[test]
    fn a_video_averages_both_directions() {
        let (w, h) = (5, 5);
        let k = [5.0, 5.0, 2.0, 2.0];
        let frames = [vec![2.0f32; 25], vec![2.2f32; 25]];
        let masks = [vec![true; 25], vec![true; 25]];
        let d: Vec<&[f32]> = frames.iter().map(Vec::as_slice).collect();
        let m: Vec<&[bool]> = masks.iter().map(Vec::as_slice).collect();
        let tae = temporal_alignment_error(&d, &m, w, h, k, |_, _| Some(I4)).unwrap();
        let want = 100.0 * (0.2 / 2.2 + 0.2 / 2.0) / 2.0;
        assert!((tae - want).abs() < 1e-5, "{tae} vs {want}"); // 2.2 in f32
        assert!(temporal_alignment_error(&d[..1], &m[..1], w, h, k, |_, _| Some(I4)).is_none());
    }
}
