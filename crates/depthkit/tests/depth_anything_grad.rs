//! Gradients of the whole Depth Anything V2 network built from a `VarMap` of trainable
//! variables (issue 18's foundation): every parameter receives one, and they equal central
//! finite differences of the f64 model.
//!
//! Models: the random-weight fixtures of `tests/fixtures/depth_anything/models/` (made by
//! `scripts/reference/export_depth_anything.py`), loaded into a `VarMap`. Inputs are 42 × 56
//! (a 3 × 4 patch grid, so the 37 × 37 position table is bicubic-interpolated and its gradient
//! passes through the interpolation matrices).

mod common;

use std::collections::BTreeMap;

use candle::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use depthkit::models::DepthAnythingV2;

/// Uniform values in [−1, 1) from a fixed generator (no dependence on candle's RNG).
fn rand(shape: &[usize], seed: u64) -> Tensor {
    let n: usize = shape.iter().product();
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    let data: Vec<f64> = (0..n)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(data, shape, &Device::Cpu).unwrap()
}

/// A fixture model as trainable variables (`common::trainable_model`).
fn trainable(name: &str, dtype: DType) -> (DepthAnythingV2, VarMap, usize) {
    common::trainable_model(&common::tiny_model(name), dtype)
}

/// `Σ prediction ⊙ up`: a loss whose gradient reaches every output pixel with its own weight.
fn loss(model: &DepthAnythingV2, x: &Tensor, up: &Tensor) -> Tensor {
    let y = model.forward(x).unwrap();
    (y * up).unwrap().sum_all().unwrap()
}

fn vars(varmap: &VarMap) -> BTreeMap<String, Var> {
    varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.clone())).collect()
}

/// The key biases: they add `q·b` to every score of a query row, which the softmax cancels, so
/// their gradient is zero in exact arithmetic (PyTorch's too) and rounding noise in practice.
fn cancelled(name: &str) -> bool {
    name.ends_with("attention.attention.key.bias")
}

/// Parameters the forward pass does not use, so their gradient is legitimately absent.
fn unused(name: &str) -> bool {
    // The mask token serves masked image modelling only; the first fusion layer has no skip
    // input, so its `residual_layer1` is never run (both are in every checkpoint).
    name.ends_with("embeddings.mask_token")
        || name.starts_with("neck.fusion_stage.layers.0.residual_layer1.")
}

#[test]
fn every_parameter_receives_a_finite_nonzero_gradient() {
    for name in ["tiny-metric", "tiny-relative"] {
        let (model, varmap, count) = trainable(name, DType::F32);
        // The model asked for exactly the checkpoint's tensors (a fresh name would have been
        // added to the map, zero-initialised).
        assert_eq!(varmap.all_vars().len(), count, "{name}");
        let x = rand(&[2, 3, 42, 56], 1).to_dtype(DType::F32).unwrap();
        let up = rand(&[2, 42, 56], 2).to_dtype(DType::F32).unwrap();
        let grads = loss(&model, &x, &up).backward().unwrap();
        let mut missing = Vec::new();
        for (k, v) in vars(&varmap) {
            let g = grads.get(v.as_tensor());
            if unused(&k) {
                assert!(g.is_none(), "{name}: {k} is documented unused but has a gradient");
                continue;
            }
            let Some(g) = g else {
                missing.push(k);
                continue;
            };
            let norm = |g: &Tensor| {
                let g: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
                assert!(g.iter().all(|v| v.is_finite()), "{name}: {k} has a non-finite gradient");
                g.iter().map(|v| f64::from(*v).powi(2)).sum::<f64>().sqrt()
            };
            if cancelled(&k) {
                // Noise against the same layer's query bias gradient.
                let q = all_vars_get(&varmap, &k.replace(".key.bias", ".query.bias"));
                let qn = norm(grads.get(q.as_tensor()).unwrap());
                assert!(norm(g) < 1e-4 * qn, "{name}: {k}: {} against {qn}", norm(g));
                continue;
            }
            assert!(norm(g) > 0.0, "{name}: {k} has a zero gradient");
        }
        assert!(missing.is_empty(), "{name}: no gradient for {missing:?}");
    }
}

fn all_vars_get(varmap: &VarMap, name: &str) -> Var {
    varmap.data().lock().unwrap().get(name).unwrap_or_else(|| panic!("no tensor {name}")).clone()
}

/// Entries probed per tensor: the first, the last and a few in between.
fn probes(n: usize) -> Vec<usize> {
    let mut v = vec![0, n / 3, (7 * n) / 11, n - 1];
    v.dedup();
    v
}

#[test]
fn whole_model_gradient_equals_finite_differences_in_f64() {
    // The micro model keeps the 160 f64 forwards of the differences fast.
    let (model, varmap, _) = trainable("micro-relative", DType::F64);
    let x = rand(&[1, 3, 42, 56], 3);
    let up = rand(&[1, 42, 56], 4);
    let grads = loss(&model, &x, &up).backward().unwrap();
    let all = vars(&varmap);
    // One tensor of every kind of op on the path.
    let checked = [
        "backbone.embeddings.cls_token",
        "backbone.embeddings.position_embeddings",
        "backbone.embeddings.patch_embeddings.projection.weight",
        "backbone.encoder.layer.0.norm1.weight",
        "backbone.encoder.layer.1.attention.attention.query.weight",
        "backbone.encoder.layer.2.attention.attention.query.bias",
        "backbone.encoder.layer.0.attention.attention.value.bias",
        "backbone.encoder.layer.3.attention.attention.value.weight",
        "backbone.encoder.layer.1.attention.output.dense.bias",
        "backbone.encoder.layer.0.layer_scale1.lambda1",
        "backbone.encoder.layer.2.mlp.fc1.weight",
        "backbone.encoder.layer.3.layer_scale2.lambda1",
        "backbone.layernorm.bias",
        "neck.reassemble_stage.layers.0.resize.weight",
        "neck.reassemble_stage.layers.1.resize.bias",
        "neck.reassemble_stage.layers.3.resize.weight",
        "neck.convs.2.weight",
        "neck.fusion_stage.layers.1.residual_layer1.convolution1.weight",
        "neck.fusion_stage.layers.3.projection.bias",
        "head.conv1.weight",
        "head.conv3.bias",
    ];
    // Central differences in f64: truncation O(h²·f‴), rounding ≈ 1e-16·|L|/h; with h = 1e-5
    // both are well below 1e-7 of the gradient's scale (measured: 2e-9). A ReLU kink within h
    // of a probe would show as a larger error (none does for these inputs).
    let h = 1e-5;
    let mut worst = (0f64, String::new());
    for name in checked {
        let v = all.get(name).unwrap_or_else(|| panic!("no tensor {name}"));
        let analytic: Vec<f64> =
            grads.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let scale = analytic.iter().fold(0f64, |m, g| m.max(g.abs()));
        let base: Vec<f64> = v.flatten_all().unwrap().to_vec1().unwrap();
        for idx in probes(base.len()) {
            let at = |d: f64| {
                let mut p = base.clone();
                p[idx] += d;
                v.set(&Tensor::from_vec(p, v.dims(), &Device::Cpu).unwrap()).unwrap();
                loss(&model, &x, &up).to_scalar::<f64>().unwrap()
            };
            let fd = (at(h) - at(-h)) / (2.0 * h);
            v.set(&Tensor::from_vec(base.clone(), v.dims(), &Device::Cpu).unwrap()).unwrap();
            let err = (fd - analytic[idx]).abs() / scale.max(1e-30);
            assert!(err < 1e-7, "{name}[{idx}]: fd {fd:e}, analytic {:e}", analytic[idx]);
            if err > worst.0 {
                worst = (err, format!("{name}[{idx}]"));
            }
        }
    }
    println!("micro-relative: worst finite-difference error {:.2e} ({})", worst.0, worst.1);
}

#[test]
fn f32_gradients_match_the_f64_model() {
    // The metric model: its sigmoid head and max_depth scaling, and wider layers than the
    // differences above use.
    let (m64, v64, _) = trainable("tiny-metric", DType::F64);
    let (m32, v32, _) = trainable("tiny-metric", DType::F32);
    let x = rand(&[2, 3, 42, 56], 5);
    let up = rand(&[2, 42, 56], 6);
    let g64 = loss(&m64, &x, &up).backward().unwrap();
    let x32 = x.to_dtype(DType::F32).unwrap();
    let g32 = loss(&m32, &x32, &up.to_dtype(DType::F32).unwrap()).backward().unwrap();
    let (a64, a32) = (vars(&v64), vars(&v32));
    let mut worst = (0f64, String::new());
    for (k, v) in &a64 {
        let Some(want) = g64.get(v.as_tensor()) else { continue };
        if cancelled(k) {
            continue;
        }
        let got = g32.get(a32[k].as_tensor()).unwrap().to_dtype(DType::F64).unwrap();
        let d =
            (&got - want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
        let s = want.abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
        let e = d / s.max(1e-30);
        if e > worst.0 {
            worst = (e, k.clone());
        }
    }
    println!("tiny-metric: worst f32 gradient relative error {:.2e} ({})", worst.0, worst.1);
    // f32 rounding through four layers and the neck: measured 7e-6 on AVX2 with 2 threads.
    assert!(worst.0 < 5e-5, "{}: relative error {:e}", worst.1, worst.0);
}
