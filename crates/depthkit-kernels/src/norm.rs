//! LayerNorm over rows, two-pass (mean, then the centred variance), as PyTorch computes it.
//!
//! The sums run in 16 interleaved partial sums (one vector register's lanes), which LLVM turns
//! into AVX-512 code where the CPU has it (the same Rust is compiled twice, with and without
//! `avx512f`, and picked at run time).

use crate::cpu;
#[cfg(target_arch = "x86_64")]
use crate::cpu::Isa;

/// `out = (x − mean) / √(var + eps) · gamma + beta` for each `gamma.len()`-long row of `x`.
///
/// # Panics
/// If `x` and `out` differ in length, `gamma` and `beta` differ, or the row length is 0 or
/// does not divide `x.len()`.
pub fn layer_norm_rows(x: &[f32], out: &mut [f32], gamma: &[f32], beta: &[f32], eps: f32) {
    let n = gamma.len();
    assert!(
        n > 0 && beta.len() == n && x.len() == out.len() && x.len().is_multiple_of(n),
        "layer_norm_rows: {} values, rows of {n}, beta {}",
        x.len(),
        beta.len()
    );
    match cpu::isa() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU supports AVX-512F (that is what `isa` reported).
        Isa::Avx512 => unsafe { rows_avx512(x, out, gamma, beta, eps) },
        _ => rows(x, out, gamma, beta, eps),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn rows_avx512(x: &[f32], out: &mut [f32], gamma: &[f32], beta: &[f32], eps: f32) {
    rows(x, out, gamma, beta, eps)
}

#[inline(always)]
fn rows(x: &[f32], out: &mut [f32], gamma: &[f32], beta: &[f32], eps: f32) {
    let n = gamma.len();
    for (xr, or) in x.chunks_exact(n).zip(out.chunks_exact_mut(n)) {
        let mean = lane_sum(xr, |v| v) / n as f32;
        let var = lane_sum(xr, |v| (v - mean) * (v - mean)) / n as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for (((o, &v), &g), &b) in or.iter_mut().zip(xr).zip(gamma).zip(beta) {
            *o = (v - mean) * inv * g + b;
        }
    }
}

/// Σ f(v) in 16 partial sums.
#[inline(always)]
fn lane_sum(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; 16];
    let mut chunks = x.chunks_exact(16);
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += f(v);
        }
    }
    let mut tail = 0f32;
    for &v in chunks.remainder() {
        tail += f(v);
    }
    acc.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_f64_with_a_large_mean() {
        let n = 37;
        let x: Vec<f32> = (0..3 * n).map(|i| 1000.0 + ((i * 7919) % 101) as f32 / 17.0).collect();
        let gamma: Vec<f32> = (0..n).map(|i| 0.5 + i as f32 / n as f32).collect();
        let beta: Vec<f32> = (0..n).map(|i| i as f32 / 10.0 - 1.0).collect();
        let mut out = vec![0f32; x.len()];
        layer_norm_rows(&x, &mut out, &gamma, &beta, 1e-6);
        for r in 0..3 {
            let row: Vec<f64> = x[r * n..(r + 1) * n].iter().map(|&v| v as f64).collect();
            let mean = row.iter().sum::<f64>() / n as f64;
            let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
            for j in 0..n {
                let want = (row[j] - mean) / (var + 1e-6).sqrt() * gamma[j] as f64 + beta[j] as f64;
                let got = out[r * n + j] as f64;
                assert!(
                    (got - want).abs() < 2e-4 * want.abs().max(1.0),
                    "row {r} col {j}: {got} vs {want}"
                );
            }
        }
    }
}
