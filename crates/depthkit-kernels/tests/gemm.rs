//! Every micro-kernel family against a straightforward f64 triple loop: random shapes, odd sizes
//! and tails, strided and transposed operands, accumulation, and shapes that cross the KC/NC
//! blocking.

use depthkit_kernels::cpu::{self, Isa};
use depthkit_kernels::gemm::{blocking, Gemm};
use depthkit_kernels::{MatMut, MatRef};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const ISAS: [Isa; 3] = [Isa::Avx512, Isa::Avx2Fma, Isa::Portable];

fn random(n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

/// Checks one product: `a` is `m × k` stored transposed or not, likewise `b`; C has a row
/// stride wider than `n` so that writes outside the tile would show.
#[allow(clippy::too_many_arguments)]
fn check(
    isa: Isa,
    m: usize,
    k: usize,
    n: usize,
    a_t: bool,
    b_t: bool,
    accumulate: bool,
    seed: u64,
) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let a = random(m * k, &mut rng);
    let b = random(k * n, &mut rng);
    let ld = n + 3;
    let c0 = random(m * ld, &mut rng);
    let am = if a_t {
        MatRef::row_major(&a, k, m).unwrap().t()
    } else {
        MatRef::row_major(&a, m, k).unwrap()
    };
    let bm = if b_t {
        MatRef::row_major(&b, n, k).unwrap().t()
    } else {
        MatRef::row_major(&b, k, n).unwrap()
    };
    let at = |i: usize, p: usize| if a_t { a[p * m + i] } else { a[i * k + p] } as f64;
    let bt = |p: usize, j: usize| if b_t { b[j * k + p] } else { b[p * n + j] } as f64;
    let mut c = c0.clone();
    let g = Gemm::new(am).isa(isa);
    let g = if accumulate { g.accumulate() } else { g };
    g.run(&bm, MatMut::new(&mut c, m, n, ld).unwrap()).unwrap();
    for i in 0..m {
        for j in 0..ld {
            let got = c[i * ld + j] as f64;
            if j >= n {
                assert_eq!(got, c0[i * ld + j] as f64, "{isa:?}: wrote outside C at ({i}, {j})");
                continue;
            }
            let (mut want, mut mag) = (0f64, 0f64);
            for p in 0..k {
                want += at(i, p) * bt(p, j);
                mag += (at(i, p) * bt(p, j)).abs();
            }
            if accumulate {
                want += c0[i * ld + j] as f64;
                mag += (c0[i * ld + j] as f64).abs();
            }
            // f32 accumulation over k terms: within k·ε of the sum of magnitudes.
            let tol = (k as f64 + 2.0) * f32::EPSILON as f64 * mag + 1e-30;
            assert!(
                (got - want).abs() <= tol,
                "{isa:?} m={m} k={k} n={n} a_t={a_t} b_t={b_t} acc={accumulate}: C[{i},{j}] = {got}, want {want} (tol {tol:e})"
            );
        }
    }
}

#[test]
fn every_kernel_matches_the_reference_on_odd_shapes() {
    let shapes = [
        (1, 1, 1),
        (1, 7, 1),
        (3, 5, 2),
        (14, 9, 32),
        (15, 17, 33),
        (13, 31, 31),
        (29, 64, 65),
        (6, 3, 16),
        (7, 100, 17),
        (100, 1, 100),
        (257, 37, 45),
    ];
    for isa in ISAS.into_iter().filter(|&i| cpu::supported(i)) {
        for (s, &(m, k, n)) in shapes.iter().enumerate() {
            for (a_t, b_t, acc) in [
                (false, false, false),
                (true, false, true),
                (false, true, false),
                (true, true, true),
            ] {
                check(isa, m, k, n, a_t, b_t, acc, s as u64);
            }
        }
    }
}

#[test]
fn blocking_boundaries_in_k_and_n_and_many_row_blocks() {
    for isa in ISAS.into_iter().filter(|&i| cpu::supported(i)) {
        // The blocking this CPU derives for the family (slabs, column blocks, row blocks).
        let bl = blocking(isa);
        check(isa, 37, bl.kc + 1, 40, false, false, true, 1);
        check(isa, 9, 2 * bl.kc + 5, bl.nc + 19, false, true, false, 2);
        check(isa, 500, 70, 33, true, false, false, 3);
        check(isa, 2 * bl.mc + 7, 70, 33, false, false, true, 4);
    }
}

#[test]
fn empty_and_k_zero_products_and_shape_errors() {
    let isa = cpu::isa();
    let mut c = vec![5.0f32; 6];
    let a: Vec<f32> = vec![];
    // k = 0: C = 0, or C unchanged when accumulating.
    let am = MatRef::row_major(&a, 2, 0).unwrap();
    let bm = MatRef::row_major(&a, 0, 3).unwrap();
    Gemm::new(am).isa(isa).accumulate().run(&bm, MatMut::row_major(&mut c, 2, 3).unwrap()).unwrap();
    assert_eq!(c, vec![5.0; 6]);
    Gemm::new(am).isa(isa).run(&bm, MatMut::row_major(&mut c, 2, 3).unwrap()).unwrap();
    assert_eq!(c, vec![0.0; 6]);
    // Mismatched shapes and views that do not fit are errors, not panics.
    let x = vec![1.0f32; 6];
    let e = Gemm::new(MatRef::row_major(&x, 2, 3).unwrap())
        .isa(isa)
        .run(&MatRef::row_major(&x, 2, 3).unwrap(), MatMut::row_major(&mut c, 2, 3).unwrap())
        .unwrap_err();
    assert!(e.to_string().contains("A is 2×3, B is 2×3"), "{e}");
    assert!(MatRef::row_major(&x, 3, 3).is_err());
    assert!(MatRef::new(&x, 2, 3, 3, 2).is_err());
    assert!(MatMut::new(&mut c, 2, 3, 2).is_err());
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let (m, k, n) = (300, 300, 300);
    let a = random(m * k, &mut rng);
    let b = random(k * n, &mut rng);
    let product = |threads: usize| {
        let mut c = vec![0f32; m * n];
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            Gemm::new(MatRef::row_major(&a, m, k).unwrap())
                .isa(cpu::isa())
                .run(
                    &MatRef::row_major(&b, k, n).unwrap(),
                    MatMut::row_major(&mut c, m, n).unwrap(),
                )
                .unwrap()
        });
        c
    };
    let one = product(1);
    assert_eq!(one, product(2));
    assert_eq!(one, product(3));
}

/// The direct stride-1 convolution against a straightforward loop, with and without a
/// per-channel bias and ReLU.
#[test]
fn direct_stride1_convolution_matches_the_reference() {
    use depthkit_kernels::conv::direct::conv2d_s1_with;
    use depthkit_kernels::conv::ConvGeometry;
    use depthkit_kernels::{Act, Bias, Epilogue};
    // (b, c_in, h, w, c_out, k, pad): tails in width and channels, 1×1, 3×3 with and without
    // padding, a 5×5, more than one 14-channel (AVX2: 6-channel) panel, channel counts that
    // give every panel height, and more taps than one slab (c_in · 9 > 256), without padding too (the last
    // strip of the input is read through a packed copy).
    let cases = [
        (2, 3, 7, 9, 5, 3, 1),
        (1, 4, 5, 40, 15, 3, 1),
        (1, 2, 6, 33, 29, 1, 0),
        (3, 5, 8, 8, 14, 3, 0),
        (1, 3, 9, 11, 2, 5, 2),
        (1, 17, 12, 70, 31, 3, 1),
        (1, 40, 6, 37, 32, 3, 1),
        (2, 31, 5, 35, 13, 3, 0),
        (1, 300, 3, 20, 9, 1, 0),
        (1, 6, 4, 50, 1, 3, 1),
        (1, 7, 4, 19, 27, 3, 1),
        // AVX2 panels of 3 and 4 channels (6-row panels: 7 channels are 2 × 4).
        (1, 5, 6, 23, 7, 3, 1),
        (2, 3, 5, 17, 3, 3, 1),
        // Rows wide enough (≥ 18 tiles on every family) that the border tiles pack their
        // window instead of the input being padded once.
        (1, 3, 3, 600, 5, 3, 1),
    ];
    for isa in [Isa::Avx512, Isa::Avx2Fma, Isa::Portable].into_iter().filter(|&i| cpu::supported(i))
    {
        for (s, &(b, ci, h, w, co, k, pad)) in cases.iter().enumerate() {
            let g = ConvGeometry::new((b, ci, h, w), (co, ci, k, k), 1, pad).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(s as u64);
            let x = random(b * ci * h * w, &mut rng);
            let wt = random(co * ci * k * k, &mut rng);
            let bias = random(co, &mut rng);
            let y = conv2d_s1_with(isa, &g, &x, &wt, &Epilogue::NONE).unwrap();
            let fused = Epilogue { bias: Bias::Rows(&bias), act: Act::Relu, ..Epilogue::NONE };
            let yb = conv2d_s1_with(isa, &g, &x, &wt, &fused).unwrap();
            for (i, (&yb, &y)) in yb.iter().zip(&y).enumerate() {
                let o = (i / (g.ho * g.wo)) % co;
                assert_eq!(yb, (y + bias[o]).max(0.0), "{isa:?} case {s}: bias + ReLU at {i}");
            }
            let (ho, wo) = (g.ho, g.wo);
            assert_eq!(y.len(), b * co * ho * wo);
            for n in 0..b {
                for o in 0..co {
                    for oy in 0..ho {
                        for ox in 0..wo {
                            let (mut want, mut mag) = (0f64, 0f64);
                            for c in 0..ci {
                                for ky in 0..k {
                                    for kx in 0..k {
                                        let (iy, ix) = (
                                            (oy + ky) as isize - pad as isize,
                                            (ox + kx) as isize - pad as isize,
                                        );
                                        if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize
                                        {
                                            continue;
                                        }
                                        let v = x
                                            [((n * ci + c) * h + iy as usize) * w + ix as usize]
                                            as f64
                                            * wt[((o * ci + c) * k + ky) * k + kx] as f64;
                                        want += v;
                                        mag += v.abs();
                                    }
                                }
                            }
                            let got = y[((n * co + o) * ho + oy) * wo + ox] as f64;
                            let tol = (ci * k * k) as f64 * f32::EPSILON as f64 * mag + 1e-30;
                            assert!(
                                (got - want).abs() <= tol,
                                "{isa:?} case {s}: y[{n},{o},{oy},{ox}] = {got}, want {want}"
                            );
                        }
                    }
                }
            }
        }
    }
    // A kernel larger than the padded input is no geometry at all.
    assert!(ConvGeometry::new((1, 1, 2, 2), (1, 1, 3, 3), 1, 0).is_err());
    let g = ConvGeometry::new((1, 1, 3, 3), (1, 1, 3, 3), 1, 0).unwrap();
    let none = Epilogue::NONE;
    assert!(conv2d_s1_with(cpu::isa(), &g, &[0.0; 8], &[0.0; 9], &none).is_err());
    let strided = ConvGeometry::new((1, 1, 3, 3), (1, 1, 1, 1), 2, 0).unwrap();
    assert!(conv2d_s1_with(cpu::isa(), &strided, &[0.0; 9], &[0.0; 1], &none).is_err());
    let g = ConvGeometry::new((1, 1, 3, 3), (2, 1, 3, 3), 1, 0).unwrap();
    let short = Epilogue { bias: Bias::Rows(&[1.0]), ..Epilogue::NONE };
    assert!(conv2d_s1_with(cpu::isa(), &g, &[0.0; 9], &[0.0; 18], &short).is_err());
}

#[test]
fn prepacked_b_gives_the_same_product() {
    use depthkit_kernels::{PackedB, Precision};
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let bl = blocking(cpu::isa());
    for &(m, k, n, bt) in
        &[(37, bl.kc + 9, bl.nc + 40, true), (5, 3, 7, false), (300, 64, 100, true)]
    {
        let a = random(m * k, &mut rng);
        let b = random(k * n, &mut rng);
        let am = MatRef::row_major(&a, m, k).unwrap();
        let bm = if bt {
            MatRef::row_major(&b, n, k).unwrap().t()
        } else {
            MatRef::row_major(&b, k, n).unwrap()
        };
        let mut want = vec![0f32; m * n];
        Gemm::new(am).run(&bm, MatMut::row_major(&mut want, m, n).unwrap()).unwrap();
        let f32 = Precision::F32;
        for (packed, serial) in
            [(PackedB::new(bm, f32), false), (PackedB::new_serial(bm, f32), true)]
        {
            assert_eq!((packed.rows(), packed.cols()), (k, n));
            let mut got = vec![1f32; m * n];
            let g = if serial { Gemm::new(am).serial() } else { Gemm::new(am) };
            g.run_packed(&packed, MatMut::row_major(&mut got, m, n).unwrap()).unwrap();
            assert_eq!(got, want, "m={m} k={k} n={n} serial={serial}");
        }
    }
}

#[path = "common/epilogue.rs"]
mod epilogue;

/// The fused epilogue in f32 (the bf16 one is in tests/bf16.rs).
#[test]
fn fused_epilogue_equals_the_separate_ops() {
    use depthkit_kernels::{PackedB, Precision};
    epilogue::check(
        |b| PackedB::new_serial(b, Precision::F32),
        |a, epi| Gemm::new(a).epilogue(epi),
    );
}

/// The product into a fresh, never zero-filled buffer equals the one into a zeroed buffer,
/// on shapes with several slabs and column blocks, partial tiles, and the degenerate sizes.
#[test]
fn product_into_a_new_buffer_equals_the_zeroed_one() {
    use depthkit_kernels::{Act, Bias, Epilogue, PackedB, Precision};
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    let bl = blocking(cpu::isa());
    for &(m, k, n) in
        &[(37, 2 * bl.kc + 9, bl.nc + 40), (1, 5, 3), (100, 64, 33), (0, 4, 5), (6, 0, 16)]
    {
        let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let bias: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let am = MatRef::row_major(&a, m, k).unwrap();
        let packed = PackedB::new(MatRef::row_major(&b, k, n).unwrap(), Precision::F32);
        for epi in [
            Epilogue::NONE,
            Epilogue { bias: Bias::Columns(&bias), act: Act::GeluErf, ..Epilogue::NONE },
        ] {
            for serial in [false, true] {
                let mut want = vec![0f32; m * n];
                let wm = MatMut::row_major(&mut want, m, n).unwrap();
                let g = Gemm::new(am).epilogue(&epi);
                let g = if serial { g.serial() } else { g };
                g.run_packed(&packed, wm).unwrap();
                let got = g.run_new(&packed).unwrap();
                assert_eq!(got, want, "m={m} k={k} n={n} serial={serial}");
            }
        }
    }
}
