//! The fused epilogue (`act(C + bias) · scale + residual`) against the same ops applied after
//! the product, shared by the f32 and bf16 tests.

use depthkit_kernels::activation::gelu_erf_in_place;
use depthkit_kernels::gemm::blocking;
use depthkit_kernels::{Act, Bias, Epilogue, Gemm, MatMut, MatRef, PackedB};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random(n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

/// On shapes with several inner slabs (the epilogue must run once, after the last) and NC blocks,
/// with and without accumulation, row and column biases, and every activation: the fused
/// product equals the plain one followed by the ops, exactly; sizes that do not fit are errors.
/// `product(a, epi)` is the product under test with the epilogue given.
pub fn check(
    pack: impl Fn(MatRef<'_>) -> PackedB,
    product: impl for<'a> Fn(MatRef<'a>, &Epilogue<'a>) -> Gemm<'a>,
) {
    let plain = |a: MatRef<'_>, b: &PackedB, c: MatMut<'_>, accumulate: bool| {
        let g = product(a, &Epilogue::NONE);
        let g = if accumulate { g.accumulate() } else { g };
        g.run_packed(b, c)
    };
    let fused =
        |a: MatRef<'_>, b: &PackedB, c: MatMut<'_>, accumulate: bool, epi: &Epilogue<'_>| {
            let g = product(a, epi);
            let g = if accumulate { g.accumulate() } else { g };
            g.run_packed(b, c)
        };
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    // Several slabs and column blocks of the f32 blocking, and at least 2·256 + 9 and
    // 2048 + 40, which also cross the bf16 driver's slab and column block on this CPU.
    let bl = blocking(depthkit_kernels::cpu::isa());
    let b16 = depthkit_kernels::bf16::blocking();
    let k = 2 * bl.kc.max(256).max(b16.kc) + 9;
    let n = bl.nc.max(2048).max(b16.nc) + 40;
    for &(m, k, n) in &[(37, k, n), (5, 3, 7), (100, 64, 33)] {
        let a = random(m * k, &mut rng);
        let b = random(k * n, &mut rng);
        let (bias, row_bias, scale) =
            (random(n, &mut rng), random(m, &mut rng), random(n, &mut rng));
        let residual = random(m * (n + 2), &mut rng);
        let c0 = random(m * n, &mut rng);
        let am = MatRef::row_major(&a, m, k).unwrap();
        let packed = pack(MatRef::row_major(&b, n, k).unwrap().t());
        for (act, accumulate, rows) in [
            (Act::GeluErf, false, false),
            (Act::GeluErf, true, true),
            (Act::Relu, true, true),
            (Act::None, false, true),
        ] {
            let epi = Epilogue {
                bias: if rows { Bias::Rows(&row_bias) } else { Bias::Columns(&bias) },
                act,
                scale: Some(&scale),
                residual: Some((&residual, n + 2)),
            };
            let mut want = c0.clone();
            plain(am, &packed, MatMut::row_major(&mut want, m, n).unwrap(), accumulate).unwrap();
            for (i, row) in want.chunks_mut(n).enumerate() {
                for (j, v) in row.iter_mut().enumerate() {
                    *v += if rows { row_bias[i] } else { bias[j] };
                }
                match act {
                    Act::GeluErf => gelu_erf_in_place(row),
                    Act::Relu => row.iter_mut().for_each(|v| *v = v.max(0.0)),
                    Act::None => {}
                }
                for (j, v) in row.iter_mut().enumerate() {
                    *v = *v * scale[j] + residual[i * (n + 2) + j];
                }
            }
            let mut got = c0.clone();
            let gm = MatMut::row_major(&mut got, m, n).unwrap();
            fused(am, &packed, gm, accumulate, &epi).unwrap();
            assert_eq!(got, want, "m={m} k={k} n={n} {act:?} accumulate={accumulate}");
        }
        let mut c = vec![0f32; m * n];
        let short = Epilogue { bias: Bias::Columns(&bias[..n - 1]), ..Epilogue::NONE };
        assert!(
            fused(am, &packed, MatMut::row_major(&mut c, m, n).unwrap(), false, &short).is_err()
        );
        let narrow = Epilogue { residual: Some((&residual[..n], n)), ..Epilogue::NONE };
        let r = fused(am, &packed, MatMut::row_major(&mut c, m, n).unwrap(), false, &narrow);
        assert_eq!(r.is_err(), m > 1);
    }
}
