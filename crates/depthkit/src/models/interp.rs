//! Interpolation weights that reproduce PyTorch's CPU kernels, as dense matrices.
//!
//! A separable resize along one axis is a matrix product with an `[out, in]` weight matrix; the
//! model uses that form so that the resize runs on whatever device holds the tensor.

/// Keys cubic convolution with A = −0.75 (PyTorch's `upsample_bicubic2d`).
const A: f32 = -0.75;

fn cubic1(x: f32) -> f32 {
    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
}

fn cubic2(x: f32) -> f32 {
    ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A
}

/// The four taps and weights of output `dst` of a bicubic resize `n_in → n_out`
/// (`align_corners = False`, no antialias), with PyTorch's f32 + FMA source coordinate.
pub fn bicubic_taps(n_in: usize, n_out: usize, dst: usize) -> ([usize; 4], [f32; 4]) {
    let scale = n_in as f32 / n_out as f32;
    let src = scale.mul_add(dst as f32 + 0.5, -0.5);
    let x0 = src.floor().min(n_in as f32 - 1.0);
    let t = (src - x0).clamp(0.0, 1.0);
    let w = [cubic2(t + 1.0), cubic1(t), cubic1(1.0 - t), cubic2(2.0 - t)];
    let last = n_in as i64 - 1;
    let base = x0 as i64;
    let idx = [-1i64, 0, 1, 2].map(|o| (base + o).clamp(0, last) as usize);
    (idx, w)
}

/// Dense `[n_out, n_in]` matrix (row-major) of a bicubic resize along one axis.
pub fn bicubic_matrix(n_in: usize, n_out: usize) -> Vec<f32> {
    let mut m = vec![0f32; n_out * n_in];
    for dst in 0..n_out {
        let (idx, w) = bicubic_taps(n_in, n_out, dst);
        for (i, wi) in idx.iter().zip(w) {
            m[dst * n_in + i] += wi;
        }
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_when_sizes_match() {
        let m = bicubic_matrix(5, 5);
        for r in 0..5 {
            for c in 0..5 {
                let expect = if r == c { 1.0 } else { 0.0 };
                assert!((m[r * 5 + c] - expect).abs() < 1e-7, "{r},{c}: {}", m[r * 5 + c]);
            }
        }
    }

    #[test]
    fn rows_sum_to_one() {
        for (a, b) in [(37, 49), (37, 19), (37, 1), (3, 10)] {
            let m = bicubic_matrix(a, b);
            for r in 0..b {
                let s: f32 = m[r * a..(r + 1) * a].iter().sum();
                assert!((s - 1.0).abs() < 1e-6, "{a}->{b} row {r}: {s}");
            }
        }
    }
}
