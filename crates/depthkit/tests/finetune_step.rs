//! One metric fine-tuning step of Depth Anything V2 against PyTorch: the SiLog loss and every
//! parameter's gradient (issue 18, "one step equals PyTorch", the gradient part).
//!
//! Fixture: `tests/fixtures/finetune_step/`, made by `scripts/reference/export_finetune_step.py`
//! (transformers 5.27.1, torch 2.15.0; seeds and versions in its `manifest.json`): a tiny random
//! metric model (4 layers, hidden 24, a 7 × 7 position table), a batch of two 42 × 56 inputs with
//! depths in 0..25 m and a validity mask, and torch's gradients of the official recipe's loss
//! (SiLog, λ = 0.5, on `valid & min ≤ depth ≤ max`) in float32 and float64 (the float64 twin
//! resizes the position table in float64; transformers does it in float32 in every dtype).

mod common;

use candle::{DType, Device, Tensor};
use depthkit::models::DepthAnythingV2;

fn dir() -> std::path::PathBuf {
    common::fixtures("finetune_step")
}

/// `sqrt(mean(d²) − λ·mean(d)²)` with `d = log(depth) − log(pred)` over the valid pixels of
/// the batch (the official `SiLogLoss`), from candle's ops (their own gradients).
fn silog(pred: &Tensor, depth: &Tensor, valid: &Tensor, lambda: f64) -> Tensor {
    let mask = valid.to_dtype(pred.dtype()).unwrap();
    let n = mask.sum_all().unwrap().to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap();
    // Invalid pixels read a depth of 1 (log 0 would be −∞, and 0 · −∞ is NaN).
    let safe = valid.where_cond(depth, &depth.ones_like().unwrap()).unwrap();
    let d = ((safe.log().unwrap() - pred.log().unwrap()).unwrap() * mask).unwrap();
    let mean_sq = (d.sqr().unwrap().sum_all().unwrap() / n).unwrap();
    let mean = (d.sum_all().unwrap() / n).unwrap();
    (mean_sq - (mean.sqr().unwrap() * lambda).unwrap()).unwrap().sqrt().unwrap()
}

/// The loss of the fixture's batch, in `dtype`.
fn loss(model: &DepthAnythingV2, dtype: DType, manifest: &serde_json::Value) -> Tensor {
    let batch = candle::safetensors::load(dir().join("batch.safetensors"), &Device::Cpu).unwrap();
    let recipe = &manifest["recipe"];
    let (lo, hi) = (recipe["min_depth"].as_f64().unwrap(), recipe["max_depth"].as_f64().unwrap());
    let depth = batch["depth"].to_dtype(dtype).unwrap();
    let valid = batch["valid_mask"]
        .eq(1.0)
        .unwrap()
        .mul(&depth.ge(lo).unwrap())
        .unwrap()
        .mul(&depth.le(hi).unwrap())
        .unwrap();
    let pred = model.forward(&batch["pixel_values"].to_dtype(dtype).unwrap()).unwrap();
    silog(&pred, &depth, &valid, recipe["lambda"].as_f64().unwrap())
}

/// max |a − b| / max |b|.
fn rel(a: &Tensor, b: &Tensor) -> f64 {
    let (a, b) = (a.to_dtype(DType::F64).unwrap(), b.to_dtype(DType::F64).unwrap());
    let d = (&a - &b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
    d / b.abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap().max(1e-300)
}

#[test]
fn silog_step_gradients_equal_pytorch() {
    let manifest = common::manifest("finetune_step");
    let torch = candle::safetensors::load(dir().join("grads.safetensors"), &Device::Cpu).unwrap();
    let no_grad: Vec<&str> = manifest["without_gradient"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    // (dtype, torch's loss, loss tolerance, gradient tolerance): f64 against f64 is summation
    // order only (measured: 1e-15 and 8e-15); f32 against f32 is issue 18's bar (measured: the
    // same loss, gradients within 5e-6).
    for (dtype, key, loss_tol, grad_tol) in
        [(DType::F64, "loss_f64", 1e-13, 1e-12), (DType::F32, "loss_f32", 1e-6, 1e-4)]
    {
        let (model, varmap, count) = common::trainable_model(&dir(), dtype);
        assert_eq!(varmap.all_vars().len(), count);
        let l = loss(&model, dtype, &manifest);
        let ours = l.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap();
        let want = manifest[key].as_f64().unwrap();
        let e = (ours - want).abs() / want;
        assert!(e < loss_tol, "{dtype:?}: loss {ours} against torch's {want} ({e:e})");
        let grads = l.backward().unwrap();
        let prefix = if dtype == DType::F64 { "f64" } else { "f32" };
        let mut worst = (0f64, String::new());
        let vars = varmap.data().lock().unwrap().clone();
        for (name, var) in &vars {
            let g = grads.get(var.as_tensor());
            if no_grad.contains(&name.as_str()) {
                assert!(g.is_none(), "{name}: torch has no gradient, we have one");
                continue;
            }
            let want = &torch[&format!("{prefix}.{name}")];
            let g = g.unwrap_or_else(|| panic!("{dtype:?}: no gradient for {name}"));
            if name.ends_with("attention.attention.key.bias") {
                // Zero in exact arithmetic (the softmax cancels a key bias); noise in both.
                let q = &torch[&format!("{prefix}.{}", name.replace(".key.", ".query."))];
                let qmax = q.abs().unwrap().max_all().unwrap().to_dtype(DType::F64).unwrap();
                let gmax = g.abs().unwrap().max_all().unwrap().to_dtype(DType::F64).unwrap();
                let (qmax, gmax) =
                    (qmax.to_scalar::<f64>().unwrap(), gmax.to_scalar::<f64>().unwrap());
                assert!(gmax < 1e-4 * qmax, "{name}: {gmax:e} against the query bias's {qmax:e}");
                continue;
            }
            let e = rel(g, want);
            if e > worst.0 {
                worst = (e, name.clone());
            }
        }
        println!(
            "{dtype:?}: loss {ours:.12} ({e:.1e}), worst gradient {:.2e} ({})",
            worst.0, worst.1
        );
        assert!(worst.0 <= grad_tol, "{dtype:?}: {} relative error {:e}", worst.1, worst.0);
    }
}
