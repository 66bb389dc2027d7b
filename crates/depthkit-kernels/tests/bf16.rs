//! The bf16 engines (AMX, and AVX512-BF16 where there is no AMX) against f64 products of the
//! bf16-rounded operands; every engine this CPU has is tested, whichever the process prefers.

use depthkit_kernels::bf16::{self, from_bf16, to_bf16, Engine};
use depthkit_kernels::{Gemm, MatMut, MatRef, PackedB, Precision};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The engines this CPU and OS can run.
fn engines() -> Vec<Engine> {
    let all = [Engine::Amx, Engine::Avx512Bf16];
    let here: Vec<Engine> = all.into_iter().filter(|&e| bf16::supported(e)).collect();
    if here.is_empty() {
        eprintln!("no bf16 engine (AMX or AVX512-BF16) here: skipped");
    }
    here
}

#[test]
fn bf16_rounding_is_to_nearest_even() {
    assert_eq!(to_bf16(1.0), 0x3f80);
    // 1 + 2⁻⁸ lies halfway between two bf16 values: ties go to the even one (1.0).
    assert_eq!(to_bf16(1.0 + 1.0 / 256.0), 0x3f80);
    assert_eq!(to_bf16(1.0 + 3.0 / 256.0), 0x3f82);
    assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
    assert_eq!(from_bf16(to_bf16(-2.5)), -2.5);
}

/// Where the CPU has AVX512-BF16 (AMD Zen 4, this project's test machine), that engine runs
/// here: the tests below do not skip.
#[test]
fn the_avx512_bf16_engine_is_found_where_the_cpu_has_it() {
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    if std::arch::is_x86_feature_detected!("avx512bf16") {
        assert!(bf16::supported(Engine::Avx512Bf16));
        assert!(bf16::available());
    }
    assert_eq!(bf16::available(), bf16::engine().is_some());
}

#[test]
fn bf16_product_matches_the_rounded_reference() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let k_long = 2 * bf16::blocking().kc + 76;
    for engine in engines() {
        for &(m, k, n, bt, acc) in &[
            (1, 1, 1, false, false),
            (32, 32, 32, false, false),
            (33, 31, 65, true, true),
            (300, 700, 100, false, true),
            (17, 1100, 2100, true, false),
            (40, k_long, 70, false, true),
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
            let g = Gemm::new(am).engine(engine);
            let g = if acc { g.accumulate() } else { g };
            g.run(&bm, MatMut::row_major(&mut c, m, n).unwrap()).unwrap();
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
                        "{engine:?} m={m} k={k} n={n}: C[{i},{j}] = {got}, want {want}"
                    );
                }
            }
        }
    }
}

#[test]
fn prepacked_and_precision_option_give_the_same_bf16_product() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let (m, k, n) = (70, 600, 2100);
    let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    let am = MatRef::row_major(&a, m, k).unwrap();
    let bm = MatRef::row_major(&b, n, k).unwrap().t();
    let diff =
        |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    let packed = PackedB::new(bm, Precision::Bf16);
    for engine in engines() {
        let mut want = vec![0f32; m * n];
        Gemm::new(am).engine(engine).run(&bm, MatMut::row_major(&mut want, m, n).unwrap()).unwrap();
        assert_eq!(packed.precision(), Precision::Bf16);
        let mut got = vec![0f32; m * n];
        let serial = Gemm::new(am).engine(engine).serial();
        serial.run_packed(&packed, MatMut::row_major(&mut got, m, n).unwrap()).unwrap();
        assert_eq!(diff(&got, &want), 0.0, "{engine:?}: prepacked");
        assert_eq!(diff(&serial.run_new(&packed).unwrap(), &want), 0.0, "{engine:?}: run_new");
        if Some(engine) != bf16::engine() {
            continue;
        }
        // The precision option routes on-the-fly and packed products through the same kernels.
        let mut via_gemm = vec![0f32; m * n];
        let bf16 = Gemm::new(am).precision(Precision::Bf16);
        bf16.run(&bm, MatMut::row_major(&mut via_gemm, m, n).unwrap()).unwrap();
        let mut via_packed = vec![0f32; m * n];
        bf16.run_packed(&packed, MatMut::row_major(&mut via_packed, m, n).unwrap()).unwrap();
        assert_eq!(diff(&via_gemm, &want), 0.0, "gemm at bf16 precision");
        assert_eq!(diff(&via_packed, &want), 0.0, "PackedB at bf16 precision");
        // A packed operand runs only on what it was packed for.
        let mut c = vec![0f32; m * n];
        let f32 = Gemm::new(am).precision(Precision::F32);
        assert!(f32.run_packed(&packed, MatMut::row_major(&mut c, m, n).unwrap()).is_err());
        let packed32 = PackedB::new(bm, Precision::F32);
        assert!(bf16.run_packed(&packed32, MatMut::row_major(&mut c, m, n).unwrap()).is_err());
    }
}

#[path = "common/epilogue.rs"]
mod epilogue;

/// The fused epilogue on the bf16 engines (the f32 one is in tests/gemm.rs).
#[test]
fn fused_epilogue_on_bf16_equals_the_separate_ops() {
    for engine in engines() {
        epilogue::check(
            |b| PackedB::new(b, Precision::Bf16),
            |a, epi| Gemm::new(a).engine(engine).epilogue(epi),
        );
    }
}
