//! The stride-1 weight gradient (AVX-512, AVX2 and portable) against a straightforward f64
//! loop: widths around the 16- and 8-pixel vectors (AVX2 also reads whole vectors unmasked), padding 0 to 2, 1×1 to 5×5 kernels, every block height
//! and width (output channels mod 4, taps mod 6), batches that split into several row ranges,
//! and more rows than one slab.

use depthkit_kernels::conv::weight_grad::conv2d_s1_weight_grad_with;
use depthkit_kernels::conv::ConvGeometry;
use depthkit_kernels::cpu::{self, Isa};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random(n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

#[test]
fn weight_gradient_matches_an_f64_loop() {
    // (b, c_in, h, w, c_out, k, pad)
    let cases = [
        (2, 3, 7, 9, 5, 3, 1),
        (1, 4, 5, 40, 15, 3, 1),
        (3, 2, 6, 33, 7, 1, 0),
        (2, 5, 8, 16, 4, 3, 0),
        (1, 3, 9, 17, 2, 5, 2),
        (2, 7, 12, 31, 6, 3, 1),
        (9, 2, 5, 18, 3, 3, 1),
        (1, 1, 3, 3, 1, 3, 1),
        (2, 16, 70, 20, 9, 3, 1),
        (1, 6, 4, 50, 1, 3, 2),
        (2, 2, 300, 16, 2, 3, 1),
        // AVX2: whole 8-lane vectors between masked row ends, blocks of 3 × 4.
        (2, 4, 9, 41, 7, 3, 1),
        (1, 8, 6, 64, 3, 3, 1),
        (2, 3, 7, 24, 5, 3, 0),
        // AVX2 rows of more than 64 pixels (one row at a time; up to 64, the rows of an
        // image run into one another).
        (1, 3, 5, 70, 4, 3, 1),
        (2, 2, 4, 130, 5, 3, 1),
        (3, 5, 33, 8, 4, 3, 1),
    ];
    for isa in [Isa::Avx512, Isa::Avx2Fma, Isa::Portable].into_iter().filter(|&i| cpu::supported(i))
    {
        for (s, &(b, ci, h, w, co, k, pad)) in cases.iter().enumerate() {
            let g = ConvGeometry::new((b, ci, h, w), (co, ci, k, k), 1, pad).unwrap();
            let (ho, wo) = (g.ho, g.wo);
            let mut rng = ChaCha8Rng::seed_from_u64(100 + s as u64);
            let x = random(b * ci * h * w, &mut rng);
            let gy = random(b * co * ho * wo, &mut rng);
            let gw = conv2d_s1_weight_grad_with(isa, &g, &x, &gy).unwrap();
            assert_eq!(gw.len(), co * ci * k * k);
            for o in 0..co {
                for c in 0..ci {
                    for ky in 0..k {
                        for kx in 0..k {
                            let (mut want, mut mag) = (0f64, 0f64);
                            for n in 0..b {
                                for oy in 0..ho {
                                    for ox in 0..wo {
                                        let iy = (oy + ky) as isize - pad as isize;
                                        let ix = (ox + kx) as isize - pad as isize;
                                        if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize
                                        {
                                            continue;
                                        }
                                        let v = gy[((n * co + o) * ho + oy) * wo + ox] as f64
                                            * x[((n * ci + c) * h + iy as usize) * w + ix as usize]
                                                as f64;
                                        want += v;
                                        mag += v.abs();
                                    }
                                }
                            }
                            let got = gw[((o * ci + c) * k + ky) * k + kx] as f64;
                            let tol = (b * ho * wo) as f64 * f32::EPSILON as f64 * mag + 1e-30;
                            assert!(
                                (got - want).abs() <= tol,
                                "{isa:?} case {s}: gw[{o},{c},{ky},{kx}] = {got}, want {want}"
                            );
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn weight_gradient_checks_sizes_and_is_deterministic() {
    let strided = ConvGeometry::new((1, 1, 4, 4), (1, 1, 3, 3), 2, 0).unwrap();
    assert!(conv2d_s1_weight_grad_with(cpu::isa(), &strided, &[0.0; 16], &[0.0; 1]).is_err());
    let g = ConvGeometry::new((2, 2, 4, 4), (1, 2, 3, 3), 1, 1).unwrap();
    assert!(conv2d_s1_weight_grad_with(cpu::isa(), &g, &[0.0; 63], &[0.0; 32]).is_err());
    assert!(conv2d_s1_weight_grad_with(cpu::isa(), &g, &[0.0; 64], &[0.0; 33]).is_err());
    // The same result on one thread and on several (fixed row ranges, added in order).
    let g = ConvGeometry::new((4, 3, 20, 37), (5, 3, 3, 3), 1, 1).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let x = random(4 * 3 * 20 * 37, &mut rng);
    let gy = random(4 * 5 * 20 * 37, &mut rng);
    let many = conv2d_s1_weight_grad_with(cpu::isa(), &g, &x, &gy).unwrap();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let one = pool.install(|| conv2d_s1_weight_grad_with(cpu::isa(), &g, &x, &gy).unwrap());
    assert_eq!(many, one);
}
