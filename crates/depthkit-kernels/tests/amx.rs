//! The bf16 GEMM (AMX, or AVX512-BF16 where there is no AMX) against f64 products of the
//! bf16-rounded operands.

use depthkit_kernels::amx::{available, from_bf16, gemm_bf16, to_bf16};
use depthkit_kernels::gemm::{MatMut, MatRef};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn bf16_rounding_is_to_nearest_even() {
    assert_eq!(to_bf16(1.0), 0x3f80);
    // 1 + 2⁻⁸ lies halfway between two bf16 values: ties go to the even one (1.0).
    assert_eq!(to_bf16(1.0 + 1.0 / 256.0), 0x3f80);
    assert_eq!(to_bf16(1.0 + 3.0 / 256.0), 0x3f82);
    assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
    assert_eq!(from_bf16(to_bf16(-2.5)), -2.5);
}

#[test]
fn amx_product_matches_the_rounded_reference() {
    if !available() {
        eprintln!("no bf16 engine (AMX or AVX512-BF16) here: skipped");
        return;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for &(m, k, n, bt, acc) in &[
        (1, 1, 1, false, false),
        (32, 32, 32, false, false),
        (33, 31, 65, true, true),
        (300, 700, 100, false, true),
        (17, 1100, 2100, true, false),
    ] {
        let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let c0: Vec<f32> = (0..m * n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let am = MatRef::row_major(&a, m, k).unwrap();
        let bm = if bt {
            MatRef::row_major(&b, n, k).unwrap().t()
        } else {
            MatRef::row_major(&b, k, n).unwrap()
        };
        let mut c = c0.clone();
        gemm_bf16(am, &bm, MatMut::row_major(&mut c, m, n).unwrap(), acc, true).unwrap();
        let r = |x: f32| from_bf16(to_bf16(x)) as f64;
        for i in 0..m {
            for j in 0..n {
                let (mut want, mut mag) = (if acc { c0[i * n + j] as f64 } else { 0.0 }, 0f64);
                for p in 0..k {
                    let bv = if bt { b[j * k + p] } else { b[p * n + j] };
                    let v = r(a[i * k + p]) * r(bv);
                    want += v;
                    mag += v.abs();
                }
                let got = c[i * n + j] as f64;
                let tol = (k as f64 + 2.0) * f32::EPSILON as f64 * (mag + 1.0);
                assert!(
                    (got - want).abs() <= tol,
                    "m={m} k={k} n={n}: C[{i},{j}] = {got}, want {want}"
                );
            }
        }
    }
}

#[test]
fn prepacked_and_precision_switch_give_the_same_bf16_product() {
    use depthkit_kernels::amx::PackedBf16;
    use depthkit_kernels::gemm::{gemm, gemm_prepacked, set_precision, PackedB, Precision};
    if !available() {
        return;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let (m, k, n) = (70, 600, 2100);
    let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    let am = MatRef::row_major(&a, m, k).unwrap();
    let bm = MatRef::row_major(&b, n, k).unwrap().t();
    let mut want = vec![0f32; m * n];
    gemm_bf16(am, &bm, MatMut::row_major(&mut want, m, n).unwrap(), false, true).unwrap();
    let packed = PackedBf16::new(&bm, true);
    let mut got = vec![0f32; m * n];
    depthkit_kernels::amx::gemm_bf16_prepacked(
        am,
        &packed,
        MatMut::row_major(&mut got, m, n).unwrap(),
        false,
        false,
    )
    .unwrap();
    let diff =
        |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert_eq!(diff(&got, &want), 0.0, "prepacked");
    // The process-wide switch routes gemm and PackedB through the same kernels.
    set_precision(Precision::Bf16);
    let mut via_gemm = vec![0f32; m * n];
    gemm(am, bm, MatMut::row_major(&mut via_gemm, m, n).unwrap(), false).unwrap();
    let pb = PackedB::new(bm);
    let mut via_packed = vec![0f32; m * n];
    gemm_prepacked(am, &pb, MatMut::row_major(&mut via_packed, m, n).unwrap(), false, true)
        .unwrap();
    set_precision(Precision::F32);
    assert_eq!(diff(&via_gemm, &want), 0.0, "gemm at bf16 precision");
    assert_eq!(diff(&via_packed, &want), 0.0, "PackedB at bf16 precision");
}

#[path = "common/epilogue.rs"]
mod epilogue;

/// The fused epilogue on the AMX path (the f32 one is in tests/gemm.rs).
#[test]
fn fused_epilogue_on_amx_equals_the_separate_ops() {
    use depthkit_kernels::amx::{gemm_bf16_prepacked, gemm_bf16_prepacked_with, PackedBf16};
    if !available() {
        return;
    }
    epilogue::check(
        |b| PackedBf16::new(&b, false),
        |a, b, c, acc| gemm_bf16_prepacked(a, b, c, acc, true),
        |a, b, c, acc, epi| gemm_bf16_prepacked_with(a, b, c, acc, true, epi),
    );
}
