//! The vectorised exponential and row softmax against f64.

use depthkit_kernels::cpu::{self, Isa};
use depthkit_kernels::softmax::{exp_in_place_with, exp_rows_with, softmax_rows_with};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn exponential_is_within_two_ulp_over_softmax_arguments() {
    for isa in [Isa::Avx512, Isa::Avx2Fma, Isa::Portable].into_iter().filter(|&i| cpu::supported(i))
    {
        let mut x: Vec<f32> = (0..200_001).map(|i| -87.0 + 87.0 * i as f32 / 200_000.0).collect();
        x.extend([0.0, -1e-8, -0.5, 1.0, 10.0, 80.0]);
        let mut y = x.clone();
        exp_in_place_with(isa, &mut y);
        let mut worst = 0f64;
        for (&x, &y) in x.iter().zip(&y) {
            let want = (x as f64).exp();
            worst = worst.max(((y as f64) - want).abs() / want);
        }
        assert!(worst <= 2.0 * f32::EPSILON as f64, "{isa:?}: worst relative error {worst:e}");
        // Far below the range: zero, not garbage.
        let mut tiny = vec![-200.0f32, f32::NEG_INFINITY];
        exp_in_place_with(isa, &mut tiny);
        assert!(tiny.iter().all(|&v| v < 1e-37), "{tiny:?}");
    }
}

#[test]
fn softmax_rows_match_f64_on_odd_widths() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for isa in [Isa::Avx512, Isa::Avx2Fma, Isa::Portable].into_iter().filter(|&i| cpu::supported(i))
    {
        for cols in [1usize, 5, 16, 17, 31, 100, 1815] {
            let rows = 3;
            let x: Vec<f32> = (0..rows * cols).map(|_| rng.random_range(-30.0f32..30.0)).collect();
            let mut y = x.clone();
            let scale = 0.125;
            softmax_rows_with(isa, &mut y, cols, scale);
            for r in 0..rows {
                let row = &x[r * cols..(r + 1) * cols];
                let m = row.iter().fold(f64::NEG_INFINITY, |m, &v| m.max(v as f64 * scale as f64));
                let e: Vec<f64> =
                    row.iter().map(|&v| (v as f64 * scale as f64 - m).exp()).collect();
                let s: f64 = e.iter().sum();
                for (j, e) in e.iter().enumerate() {
                    let got = y[r * cols + j] as f64;
                    assert!(
                        (got - e / s).abs() <= 1e-6 * (e / s) + 1e-12,
                        "{isa:?} cols {cols}: {got} vs {}",
                        e / s
                    );
                }
            }
        }
    }
}

#[test]
fn exp_rows_scaled_by_their_inverse_sums_are_the_softmax() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for isa in [Isa::Avx512, Isa::Avx2Fma, Isa::Portable].into_iter().filter(|&i| cpu::supported(i))
    {
        for cols in [1usize, 15, 33, 1815] {
            let rows = 4;
            let x: Vec<f32> = (0..rows * cols).map(|_| rng.random_range(-30.0f32..30.0)).collect();
            let (mut soft, mut e) = (x.clone(), x.clone());
            softmax_rows_with(isa, &mut soft, cols, 0.125);
            let mut inv = vec![0f32; rows];
            exp_rows_with(isa, &mut e, cols, 0.125, &mut inv);
            for r in 0..rows {
                for j in 0..cols {
                    assert_eq!(e[r * cols + j] * inv[r], soft[r * cols + j], "{isa:?} cols {cols}");
                }
                // The row's largest value maps to exp(0) = 1.
                let top = e[r * cols..(r + 1) * cols].iter().fold(0f32, |m, &v| m.max(v));
                assert_eq!(top, 1.0);
            }
        }
    }
}

#[test]
fn probabilities_recomputed_from_saved_statistics_are_the_softmax() {
    use depthkit_kernels::softmax::{exp_rows_given, exp_rows_stats, softmax_rows};
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for cols in [1usize, 7, 33, 1815] {
        let rows = 5;
        let x: Vec<f32> = (0..rows * cols).map(|_| rng.random_range(-30.0f32..30.0)).collect();
        let mut soft = x.clone();
        softmax_rows(&mut soft, cols, 0.125);
        let (mut e, mut inv, mut max) = (x.clone(), vec![0f32; rows], vec![0f32; rows]);
        exp_rows_stats(&mut e, cols, 0.125, &mut inv, &mut max);
        let mut again = x.clone();
        exp_rows_given(&mut again, cols, 0.125, &max, &inv);
        // The same exponentials and the same multiplication: bit for bit.
        assert_eq!(again, soft, "cols {cols}");
        for r in 0..rows {
            let want = x[r * cols..(r + 1) * cols].iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
            assert_eq!(max[r], want);
        }
    }
}
