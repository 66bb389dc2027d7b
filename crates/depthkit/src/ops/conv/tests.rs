//! The candle ops against candle's own convolution (f64: summation order only), finite
//! differences, and the f32 kernels against the f64 path.

use super::*;
use candle::Var;
use depthkit_kernels::Precision;

fn rand(shape: &[usize], seed: u64, dtype: DType) -> Tensor {
    crate::ops::test_rand::uniform(shape, seed, dtype, |u| u * 2.0 - 1.0)
}

fn max_rel(a: &Tensor, b: &Tensor) -> f64 {
    let d = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_dtype(DType::F64).unwrap();
    let s = b.abs().unwrap().max_all().unwrap().to_dtype(DType::F64).unwrap();
    d.to_scalar::<f64>().unwrap() / s.to_scalar::<f64>().unwrap().max(1e-30)
}

/// (b, c_in, h, w, c_out, k, stride, padding, bias)
type Case = (usize, usize, usize, usize, usize, usize, usize, usize, bool);
const CASES: &[Case] = &[
    (2, 3, 9, 7, 4, 3, 1, 1, true),
    (1, 5, 11, 13, 3, 3, 2, 1, false),
    (3, 3, 15, 10, 5, 7, 2, 3, false),
    (2, 4, 6, 5, 6, 1, 1, 0, true),
    (2, 6, 7, 9, 3, 1, 2, 0, false),
    (1, 2, 5, 5, 2, 3, 1, 0, true),
    (2, 3, 8, 8, 4, 3, 2, 0, false),
    (1, 2, 4, 6, 3, 7, 1, 3, true),
    (2, 3, 10, 9, 2, 2, 2, 0, false),
];

/// Forward and both gradients against candle's own conv2d (in f64, so that differences are
/// summation order only).
#[test]
fn matches_candle_forward_and_gradients() {
    for (i, &(b, ci, h, w, co, k, s, p, bias)) in CASES.iter().enumerate() {
        let seed = i as u64 * 10;
        let x = Var::from_tensor(&rand(&[b, ci, h, w], seed, DType::F64)).unwrap();
        let wt = Var::from_tensor(&rand(&[co, ci, k, k], seed + 1, DType::F64)).unwrap();
        let bt = Var::from_tensor(&rand(&[co], seed + 2, DType::F64)).unwrap();
        let bias_t = bias.then(|| bt.as_tensor());
        let ours = conv2d(&x, &wt, bias_t, s, p).unwrap();
        let mut theirs = x.conv2d(&wt, p, s, 1, 1).unwrap();
        if bias {
            theirs = theirs.broadcast_add(&bt.reshape((1, co, 1, 1)).unwrap()).unwrap();
        }
        assert_eq!(ours.dims(), theirs.dims(), "case {i}");
        let e = max_rel(&ours, &theirs);
        assert!(e < 1e-12, "case {i}: forward relative error {e}");
        let up = rand(ours.dims(), seed + 3, DType::F64);
        let g1 = (&ours * &up).unwrap().sum_all().unwrap().backward().unwrap();
        // candle's own backward derives the transposed conv's output padding from the height
        // alone, so it fails when height and width need different ones (15×10 with k7 s2 p3,
        // 10×9 with k2 s2); finite differences cover those cases.
        let (ho, wo) = (ours.dim(2).unwrap(), ours.dim(3).unwrap());
        let pad_h = h + 2 * p - ((ho - 1) * s + k);
        let pad_w = w + 2 * p - ((wo - 1) * s + k);
        let Ok(g2) = (&theirs * &up).unwrap().sum_all().unwrap().backward() else {
            assert_ne!(pad_h, pad_w, "candle's backward failed on case {i}");
            continue;
        };
        for (what, v) in [("x", &x), ("w", &wt)] {
            let (a, b) = (g1.get(v).unwrap(), g2.get(v).unwrap());
            let e = max_rel(a, b);
            assert!(e < 1e-12, "case {i}: d{what} relative error {e}");
        }
        if bias {
            let e = max_rel(g1.get(&bt).unwrap(), g2.get(&bt).unwrap());
            assert!(e < 1e-12, "case {i}: dbias relative error {e}");
        }
    }
}

/// Both gradients against central finite differences of the loss `Σ y · u` (f64).
#[test]
fn gradients_match_finite_differences() {
    for (i, &(b, ci, h, w, co, k, s, p, _)) in CASES.iter().enumerate() {
        let seed = 100 + i as u64 * 10;
        let x = Var::from_tensor(&rand(&[b, ci, h, w], seed, DType::F64)).unwrap();
        let wt = Var::from_tensor(&rand(&[co, ci, k, k], seed + 1, DType::F64)).unwrap();
        let y = conv2d(&x, &wt, None, s, p).unwrap();
        let up = rand(y.dims(), seed + 3, DType::F64);
        let loss = |x: &Tensor, w: &Tensor| -> f64 {
            let y = conv2d(x, w, None, s, p).unwrap();
            (y * &up).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
        };
        let grads = (&y * &up).unwrap().sum_all().unwrap().backward().unwrap();
        let eps = 1e-6;
        for (what, v) in [("x", &x), ("w", &wt)] {
            let analytic: Vec<f64> =
                grads.get(v).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let base: Vec<f64> = v.flatten_all().unwrap().to_vec1().unwrap();
            // A spread of entries, including the first and the last (borders).
            let n = base.len();
            for idx in [0, n / 3, n / 2, n - 1, (7 * n) / 11] {
                let probe = |d: f64| {
                    let mut p = base.clone();
                    p[idx] += d;
                    Tensor::from_vec(p, v.dims(), &Device::Cpu).unwrap()
                };
                let (plus, minus) = (probe(eps), probe(-eps));
                let fd = if what == "x" {
                    (loss(&plus, &wt) - loss(&minus, &wt)) / (2.0 * eps)
                } else {
                    (loss(&x, &plus) - loss(&x, &minus)) / (2.0 * eps)
                };
                let err = (fd - analytic[idx]).abs() / analytic[idx].abs().max(1.0);
                assert!(err < 1e-7, "case {i}: d{what}[{idx}] fd {fd} vs {}", analytic[idx]);
            }
        }
    }
}

#[test]
fn f32_matches_candle_and_chunks_split_the_batch() {
    // Large enough that COL_BUDGET splits the batch into several chunks.
    let (b, ci, h, w, co) = (5, 8, 200, 190, 4);
    let g = ConvGeometry::new((b, ci, h, w), (co, ci, 3, 3), 1, 1).unwrap();
    assert!(g.chunks().len() > 1 && g.chunks().iter().all(|c| c.nb < b));
    let x = Var::from_tensor(&rand(&[b, ci, h, w], 7, DType::F32)).unwrap();
    let wt = Var::from_tensor(&rand(&[co, ci, 3, 3], 8, DType::F32)).unwrap();
    let ours = conv2d(&x, &wt, None, 1, 1).unwrap();
    let theirs = x.conv2d(&wt, 1, 1, 1, 1).unwrap();
    assert!(max_rel(&ours, &theirs) < 1e-5);
    let up = rand(ours.dims(), 9, DType::F32);
    let g1 = (&ours * &up).unwrap().sum_all().unwrap().backward().unwrap();
    let x64 = x.to_dtype(DType::F64).unwrap();
    let w64 = wt.to_dtype(DType::F64).unwrap();
    let (xv, wv) = (Var::from_tensor(&x64).unwrap(), Var::from_tensor(&w64).unwrap());
    let y64 = conv2d(&xv, &wv, None, 1, 1).unwrap();
    let up64 = up.to_dtype(DType::F64).unwrap();
    let g2 = (&y64 * &up64).unwrap().sum_all().unwrap().backward().unwrap();
    let dx = g1.get(&x).unwrap().to_dtype(DType::F64).unwrap();
    let dw = g1.get(&wt).unwrap().to_dtype(DType::F64).unwrap();
    assert!(max_rel(&dx, g2.get(&xv).unwrap()) < 1e-5);
    assert!(max_rel(&dw, g2.get(&wv).unwrap()) < 1e-5);
}

/// The f32 kernels' gradients (the implicit GEMMs on narrow rows and strides: the input
/// gradient as a convolution, the weight gradient with `colᵀ` packed from the input)
/// against the f64 path, on every case above and on 8×8 and 4×4 maps with more channels.
#[test]
fn f32_gradients_match_f64_on_narrow_and_strided_convolutions() {
    // Narrow rows, wide rows with more than 128 output channels (`g·colᵀ` from the
    // padded copy on AVX2; 32² pixels: the gradient's rows padded to 1040 floats apart)
    // and stride 3 (the masked-gather packers).
    let extra: &[Case] = &[
        (4, 16, 8, 8, 24, 3, 1, 1, true),
        (3, 32, 4, 4, 20, 3, 1, 1, false),
        (1, 8, 6, 40, 160, 3, 1, 1, false),
        (1, 8, 32, 32, 136, 3, 1, 1, false),
        (2, 4, 11, 10, 5, 3, 3, 1, true),
    ];
    for (i, &(b, ci, h, w, co, k, s, p, bias)) in CASES.iter().chain(extra).enumerate() {
        let seed = 300 + i as u64 * 10;
        let grads = |dtype: DType| {
            let x = Var::from_tensor(&rand(&[b, ci, h, w], seed, dtype)).unwrap();
            let wt = Var::from_tensor(&rand(&[co, ci, k, k], seed + 1, dtype)).unwrap();
            let bt = Var::from_tensor(&rand(&[co], seed + 2, dtype)).unwrap();
            let y = conv2d(&x, &wt, bias.then(|| bt.as_tensor()), s, p).unwrap();
            let up = rand(y.dims(), seed + 3, dtype);
            let g = (&y * &up).unwrap().sum_all().unwrap().backward().unwrap();
            let get = |v: &Var| g.get(v).unwrap().to_dtype(DType::F64).unwrap();
            (get(&x), get(&wt))
        };
        let ((dx, dw), (dx64, dw64)) = (grads(DType::F32), grads(DType::F64));
        let (ex, ew) = (max_rel(&dx, &dx64), max_rel(&dw, &dw64));
        assert!(ex < 1e-5 && ew < 1e-5, "case {i}: dx {ex:e}, dw {ew:e}");
    }
}

/// One image alone exceeds COL_BUDGET: the work is split into bands of output rows.
#[test]
fn implicit_f32_forward_matches_candle_on_strides_paddings_and_bands() {
    // (b, c_in, h, w, c_out, k, stride, padding): 3×3, 1×1, the 14×14/14 patch embedding,
    // a 7×7/2 stem, stride 2 with odd sizes, one image big enough to be cut in bands, and
    // pointwise convolutions with one and with many output channels.
    let cases = [
        (3, 5, 17, 23, 7, 3, 1, 1),
        (2, 4, 9, 11, 33, 1, 1, 0),
        (1, 3, 28, 42, 16, 14, 14, 0),
        (2, 3, 31, 29, 8, 7, 2, 3),
        (1, 6, 15, 16, 5, 3, 2, 1),
        (1, 64, 256, 256, 3, 3, 1, 1),
        (2, 32, 37, 49, 1, 1, 1, 0),
        (1, 19, 70, 90, 40, 1, 1, 0),
    ];
    for (i, &(b, ci, h, w, co, k, s, p)) in cases.iter().enumerate() {
        let g = ConvGeometry::new((b, ci, h, w), (co, ci, k, k), s, p).unwrap();
        let x = rand(&[b, ci, h, w], 40 + i as u64, DType::F32);
        let wt = rand(&[co, ci, k, k], 50 + i as u64, DType::F32);
        let ours = conv2d(&x, &wt, None, s, p).unwrap();
        let (x64, w64) = (x.to_dtype(DType::F64).unwrap(), wt.to_dtype(DType::F64).unwrap());
        let theirs = x64.conv2d(&w64, p, s, 1, 1).unwrap();
        let e = max_rel(&ours.to_dtype(DType::F64).unwrap(), &theirs);
        assert!(e < 1e-5, "case {i} ({} chunks): relative error {e}", g.chunks().len());
    }
}

#[test]
fn row_bands_match_candle() {
    for (i, &(b, ci, h, w, co, s)) in
        [(2, 64, 128, 128, 3, 1), (1, 128, 255, 255, 2, 2)].iter().enumerate()
    {
        let g = ConvGeometry::new((b, ci, h, w), (co, ci, 3, 3), s, 1).unwrap();
        let plan = g.chunks();
        assert!(plan.len() > b && plan.iter().all(|c| c.nb == 1), "case {i}: {plan:?}");
        let x = Var::from_tensor(&rand(&[b, ci, h, w], 80 + i as u64, DType::F64)).unwrap();
        let wt = Var::from_tensor(&rand(&[co, ci, 3, 3], 90 + i as u64, DType::F64)).unwrap();
        let ours = conv2d(&x, &wt, None, s, 1).unwrap();
        let theirs = x.conv2d(&wt, 1, s, 1, 1).unwrap();
        assert!(max_rel(&ours, &theirs) < 1e-12, "case {i}: forward");
        let up = rand(ours.dims(), 7, DType::F64);
        let g1 = (&ours * &up).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (&theirs * &up).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [&x, &wt] {
            let e = max_rel(g1.get(v).unwrap(), g2.get(v).unwrap());
            assert!(e < 1e-12, "case {i}: gradient relative error {e}");
        }
    }
}

#[test]
fn transposed_conv_kernel_equals_stride_matches_candle() {
    for (i, &(b, ci, h, w, co, s)) in
        [(1, 3, 5, 7, 4, 4), (2, 5, 3, 2, 3, 2), (1, 2, 1, 1, 2, 3)].iter().enumerate()
    {
        let x = rand(&[b, ci, h, w], 50 + i as u64, DType::F32);
        let wt = rand(&[ci, co, s, s], 60 + i as u64, DType::F32);
        let bias = rand(&[co], 70 + i as u64, DType::F32);
        let ours = conv_transpose2d_k_eq_s(&x, &wt, Some(&bias), Precision::F32).unwrap();
        let theirs = x
            .conv_transpose2d(&wt, 0, 0, s, 1)
            .unwrap()
            .broadcast_add(&bias.reshape((1, co, 1, 1)).unwrap())
            .unwrap();
        assert_eq!(ours.dims(), &[b, co, h * s, w * s]);
        let e = max_rel(&ours, &theirs);
        assert!(e < 1e-6, "case {i}: relative error {e}");
    }
    let x = rand(&[1, 3, 2, 2], 1, DType::F32);
    assert!(conv_transpose2d_k_eq_s(&x, &rand(&[4, 2, 2, 2], 2, DType::F32), None, Precision::F32)
        .is_err());
}

/// The k = s transposed convolution's gradients (x, weight, bias) against central finite
/// differences in f64 on every entry, and the f32 gradients against the f64 ones.
#[test]
fn transposed_conv_kernel_equals_stride_gradients() {
    for (i, &(b, ci, h, w, co, s)) in [(2, 3, 3, 5, 5, 4), (1, 5, 4, 3, 3, 2)].iter().enumerate() {
        let seed = 200 + i as u64 * 10;
        let x = Var::from_tensor(&rand(&[b, ci, h, w], seed, DType::F64)).unwrap();
        let wt = Var::from_tensor(&rand(&[ci, co, s, s], seed + 1, DType::F64)).unwrap();
        let bias = Var::from_tensor(&rand(&[co], seed + 2, DType::F64)).unwrap();
        let up = rand(&[b, co, h * s, w * s], seed + 3, DType::F64);
        let loss = |x: &Tensor, w: &Tensor, bias: &Tensor| -> Tensor {
            let y = conv_transpose2d_k_eq_s(x, w, Some(bias), Precision::F32).unwrap();
            (y * up.to_dtype(x.dtype()).unwrap()).unwrap().sum_all().unwrap()
        };
        let grads = loss(&x, &wt, &bias).backward().unwrap();
        // The loss is linear in each operand: central differences have no truncation error,
        // so a wide step keeps the rounding error (≈ 1e-14 / step) small.
        let eps = 1e-3;
        for (what, v) in [("x", &x), ("w", &wt), ("bias", &bias)] {
            let analytic: Vec<f64> =
                grads.get(v).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let base: Vec<f64> = v.flatten_all().unwrap().to_vec1().unwrap();
            for idx in 0..base.len() {
                let probe = |d: f64| {
                    let mut p = base.clone();
                    p[idx] += d;
                    let p = Tensor::from_vec(p, v.dims(), &Device::Cpu).unwrap();
                    let l = match what {
                        "x" => loss(&p, &wt, &bias),
                        "w" => loss(&x, &p, &bias),
                        _ => loss(&x, &wt, &p),
                    };
                    l.to_scalar::<f64>().unwrap()
                };
                let fd = (probe(eps) - probe(-eps)) / (2.0 * eps);
                let err = (fd - analytic[idx]).abs() / analytic[idx].abs().max(1.0);
                assert!(err < 1e-10, "case {i}: d{what}[{idx}] fd {fd} vs {}", analytic[idx]);
            }
        }
        let vars32 =
            [&x, &wt, &bias].map(|v| Var::from_tensor(&v.to_dtype(DType::F32).unwrap()).unwrap());
        let g32 = loss(&vars32[0], &vars32[1], &vars32[2]).backward().unwrap();
        for (what, v32, v) in
            [("x", &vars32[0], &x), ("w", &vars32[1], &wt), ("bias", &vars32[2], &bias)]
        {
            let e = max_rel(
                &g32.get(v32).unwrap().to_dtype(DType::F64).unwrap(),
                grads.get(v).unwrap(),
            );
            assert!(e < 1e-6, "case {i}: f32 d{what} relative error {e}");
        }
    }
}

#[test]
fn no_gradient_for_a_constant_input_and_bad_shapes_are_errors() {
    let x = rand(&[1, 2, 5, 5], 1, DType::F32);
    let w = Var::from_tensor(&rand(&[3, 2, 3, 3], 2, DType::F32)).unwrap();
    let grads = conv2d(&x, &w, None, 1, 1).unwrap().sum_all().unwrap().backward().unwrap();
    assert!(grads.get(&x).is_none());
    assert!(grads.get(&w).is_some());
    let bad = rand(&[3, 4, 3, 3], 3, DType::F32);
    assert!(conv2d(&x, &bad, None, 1, 1).is_err());
    assert!(conv2d(&x, &w, None, 0, 1).is_err());
    let big = rand(&[3, 2, 9, 9], 4, DType::F32);
    assert!(conv2d(&x, &big, None, 1, 1).is_err());
}

#[test]
fn fused_bias_and_relu_equal_the_separate_ops() {
    // (x shape, weight shape, stride, padding): direct 3×3 with 32 and 64 outputs, 1×1
    // with many and with 3 outputs (plane sums), and a strided conv (implicit GEMM).
    let cases = [
        ([1, 16, 9, 40], [32, 16, 3, 3], 1, 1),
        ([2, 8, 7, 33], [64, 8, 3, 3], 1, 1),
        ([1, 24, 5, 48], [20, 24, 1, 1], 1, 0),
        ([1, 24, 5, 48], [3, 24, 1, 1], 1, 0),
        ([1, 6, 11, 13], [10, 6, 3, 3], 2, 1),
    ];
    for (s, (xs, ws, stride, pad)) in cases.into_iter().enumerate() {
        let x = rand(&xs, s as u64, DType::F32);
        let w = rand(&ws, s as u64 + 10, DType::F32);
        let b = rand(&[ws[0]], s as u64 + 20, DType::F32);
        for relu in [false, true] {
            let want = conv2d(&x, &w, Some(&b), stride, pad).unwrap();
            let want = if relu { want.relu().unwrap() } else { want };
            let got = conv2d_fused(&x, &w, Some(&b), stride, pad, relu).unwrap();
            assert_eq!(got.dims(), want.dims());
            assert!(max_rel(&got, &want) < 1e-6, "case {s} relu {relu}");
        }
        let got = conv2d_fused(&x, &w, None, stride, pad, true).unwrap();
        let want = conv2d(&x, &w, None, stride, pad).unwrap().relu().unwrap();
        assert!(max_rel(&got, &want) < 1e-6, "case {s} without bias");
    }
    let x = rand(&[1, 4, 5, 5], 1, DType::F32);
    let w = rand(&[6, 4, 3, 3], 2, DType::F32);
    assert!(conv2d_fused(&x, &w, Some(&rand(&[5], 3, DType::F32)), 1, 1, false).is_err());
}

/// The fused op's gradients (ReLU mask, bias sums, both convolution gradients) against
/// conv2d + bias + ReLU in f64, with and without bias and ReLU; only what tracks gradients
/// gets one.
#[test]
fn fused_gradients_equal_the_separate_ops_in_f64() {
    let cases = [
        ([2, 16, 9, 40], [12, 16, 3, 3], 1, 1),
        ([2, 8, 7, 33], [40, 8, 3, 3], 1, 1),
        ([3, 5, 20, 17], [4, 5, 3, 3], 1, 1),
        ([1, 24, 5, 48], [20, 24, 1, 1], 1, 0),
        ([1, 6, 11, 13], [10, 6, 3, 3], 2, 1),
    ];
    for (s, (xs, ws, stride, pad)) in cases.into_iter().enumerate() {
        let x = Var::from_tensor(&rand(&xs, s as u64, DType::F32)).unwrap();
        let w = Var::from_tensor(&rand(&ws, s as u64 + 10, DType::F32)).unwrap();
        let b = Var::from_tensor(&rand(&[ws[0]], s as u64 + 20, DType::F32)).unwrap();
        let to64 = |t: &Tensor| Var::from_tensor(&t.to_dtype(DType::F64).unwrap()).unwrap();
        let (x64, w64, b64) = (to64(&x), to64(&w), to64(&b));
        for (relu, bias) in [(true, true), (false, true), (true, false)] {
            let y = conv2d_fused(&x, &w, bias.then_some(b.as_tensor()), stride, pad, relu).unwrap();
            let y64 = conv2d(&x64, &w64, bias.then_some(b64.as_tensor()), stride, pad).unwrap();
            let y64 = if relu { y64.relu().unwrap() } else { y64 };
            let up = rand(y.dims(), s as u64 + 30, DType::F32);
            let g = (&y * &up).unwrap().sum_all().unwrap().backward().unwrap();
            let up64 = up.to_dtype(DType::F64).unwrap();
            let g64 = (&y64 * &up64).unwrap().sum_all().unwrap().backward().unwrap();
            let y32 = y64.to_dtype(DType::F32).unwrap();
            assert!(max_rel(&y, &y32) < 1e-5, "case {s}: forward");
            let mut pairs = vec![("x", &x, &x64), ("w", &w, &w64)];
            if bias {
                pairs.push(("bias", &b, &b64));
            } else {
                assert!(g.get(&b).is_none());
            }
            for (what, v, v64) in pairs {
                let ours = g.get(v).unwrap().to_dtype(DType::F64).unwrap();
                let e = max_rel(&ours, g64.get(v64).unwrap());
                assert!(e < 1e-5, "case {s} relu {relu} bias {bias}: d{what} relative error {e}");
            }
        }
        // A constant input gets no gradient; the weight still does.
        let xc = x.as_tensor().detach();
        let y = conv2d_fused(&xc, &w, Some(b.as_tensor()), stride, pad, true).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        assert!(g.get(&xc).is_none() && g.get(&w).is_some());
    }
}

/// The layer reads `weight` and `bias` (candle-nn's names and shapes), runs as the free
/// functions do, and takes candle's convolution for grouped layers.
#[test]
fn conv2d_layer_loads_candle_nn_names_and_matches_the_free_functions() {
    let map = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
    let cfg = candle_nn::Conv2dConfig { stride: 2, padding: 1, ..Default::default() };
    let layer = Conv2d::load(vb.pp("c"), 4, 6, 3, cfg, true).unwrap();
    let names: Vec<String> = map.data().lock().unwrap().keys().cloned().collect();
    assert!(names.contains(&"c.weight".into()) && names.contains(&"c.bias".into()), "{names:?}");
    assert_eq!(layer.weight().dims(), &[6, 4, 3, 3]);
    let x = rand(&[2, 4, 9, 11], 5, DType::F32);
    let want = conv2d(&x, layer.weight(), layer.bias(), 2, 1).unwrap();
    assert_eq!(max_rel(&layer.forward(&x).unwrap(), &want), 0.0);
    let fused = conv2d_fused(&x, layer.weight(), layer.bias(), 2, 1, true).unwrap();
    assert_eq!(max_rel(&layer.forward_fused(&x, true).unwrap(), &fused), 0.0);
    let grouped = candle_nn::Conv2dConfig { groups: 2, ..Default::default() };
    let w = rand(&[6, 2, 3, 3], 6, DType::F32);
    let layer = Conv2d::new(w.clone(), None, grouped);
    let want = x.conv2d(&w, 0, 1, 1, 2).unwrap();
    assert_eq!(max_rel(&layer.forward(&x).unwrap(), &want), 0.0);
}
