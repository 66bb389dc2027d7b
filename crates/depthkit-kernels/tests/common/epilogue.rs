//! The fused epilogue (`act(C + bias) · scale + residual`) against the same ops applied after
//! the product, shared by the f32 and AMX tests.

use depthkit_kernels::activation::gelu_erf_in_place;
use depthkit_kernels::gemm::{blocking, Act, Bias, Epilogue, GemmError, MatMut, MatRef};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random(n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

/// On shapes with several inner slabs (the epilogue must run once, after the last) and NC blocks,
/// with and without accumulation, row and column biases, and every activation: the fused
/// product equals the plain one followed by the ops, exactly; sizes that do not fit are errors.
pub fn check<P>(
    pack: impl Fn(MatRef<'_>) -> P,
    plain: impl Fn(MatRef<'_>, &P, MatMut<'_>, bool) -> Result<(), GemmError>,
    fused: impl Fn(MatRef<'_>, &P, MatMut<'_>, bool, &Epilogue<'_>) -> Result<(), GemmError>,
) {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    // Several slabs and column blocks of the f32 blocking, and at least 2·256 + 9 and
    // 2048 + 40, which also cross the AMX driver's fixed slab (512) and column block (2048).
    let bl = blocking(depthkit_kernels::cpu::isa());
    for &(m, k, n) in
        &[(37, 2 * bl.kc.max(256) + 9, bl.nc.max(2048) + 40), (5, 3, 7), (100, 64, 33)]
    {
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
