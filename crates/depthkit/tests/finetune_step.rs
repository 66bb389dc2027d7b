//! One metric and one relative fine-tuning step of Depth Anything V2 against PyTorch: the SiLog
//! and SSI losses, every parameter's gradient, and the weights after depthkit's AdamW with the
//! recipe's two groups (issue 18, "one step equals PyTorch").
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
use depthkit::ops::recompute::GradSink;
use depthkit::train::finetune_loss::{SiLog, Ssi};
use depthkit::train::Objective;

fn dir() -> std::path::PathBuf {
    common::fixtures("finetune_step")
}

/// The metric recipe's loss: SiLog on `valid & min ≤ depth ≤ max`.
fn silog(manifest: &serde_json::Value) -> Box<dyn Objective> {
    let r = &manifest["recipe"];
    let f = |k: &str| r[k].as_f64().unwrap();
    Box::new(SiLog { lambda: f("lambda"), min_depth: f("min_depth"), max_depth: f("max_depth") })
}

/// The relative recipe's loss: SSI (trimmed, with gradient matching) on the same pixels.
fn ssi(manifest: &serde_json::Value) -> Box<dyn Objective> {
    let (r, s) = (&manifest["recipe"], &manifest["relative_step"]);
    Box::new(Ssi {
        trim: s["trim"].as_f64().unwrap(),
        gradient_weight: s["gradient_weight"].as_f64().unwrap(),
        min_depth: r["min_depth"].as_f64().unwrap(),
        max_depth: r["max_depth"].as_f64().unwrap(),
    })
}

/// The library's loss `objective` of the fixture's batch, in `dtype`.
fn loss(model: &DepthAnythingV2, dtype: DType, objective: &dyn Objective) -> Tensor {
    let batch = candle::safetensors::load(dir().join("batch.safetensors"), &Device::Cpu).unwrap();
    let depth = batch["depth"].to_dtype(dtype).unwrap();
    let pred = model.forward(&batch["pixel_values"].to_dtype(dtype).unwrap()).unwrap();
    // SSI takes [b, 1, h, w], SiLog any shape.
    let (pred, depth, mask) = (
        pred.unsqueeze(1).unwrap(),
        depth.unsqueeze(1).unwrap(),
        batch["valid_mask"].unsqueeze(1).unwrap(),
    );
    objective.loss(&pred, &depth, &mask).unwrap()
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
    step_equals_pytorch(&manifest, silog(&manifest), "metric", "grads.safetensors", &manifest);
}

#[test]
fn ssi_step_gradients_equal_pytorch() {
    let manifest = common::manifest("finetune_step");
    let rel_step = &manifest["relative_step"];
    step_equals_pytorch(&manifest, ssi(&manifest), "relative", "ssi_grads.safetensors", rel_step);
}

/// The loss and every gradient of one step of the model with the `kind` head (the fixture's
/// weights) against torch's `grads` file; `losses` holds torch's `loss_f32` and `loss_f64`.
/// The metric step also checks AdamW's update.
fn step_equals_pytorch(
    manifest: &serde_json::Value,
    objective: Box<dyn Objective>,
    kind: &str,
    grads: &str,
    losses: &serde_json::Value,
) {
    let torch = candle::safetensors::load(dir().join(grads), &Device::Cpu).unwrap();
    let no_grad: Vec<&str> = manifest["without_gradient"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    // (dtype, torch's loss, loss tolerance, gradient tolerance): f64 against f64 is summation
    // order only (measured: 1e-15 and 8e-15); f32 against f32 is issue 18's bar (measured: the
    // same loss, gradients within 5e-6).
    // And the same with the encoder's activations recomputed in the backward (`--recompute`):
    // its layers' weight gradients come back through the sink.
    let cases = [(DType::F64, "loss_f64", 1e-13, 1e-12), (DType::F32, "loss_f32", 1e-6, 1e-4)];
    for ((dtype, key, loss_tol, grad_tol), recompute) in
        cases.into_iter().flat_map(|c| [(c, false), (c, true)])
    {
        let (mut model, varmap, count) = common::trainable_model_as(&dir(), dtype, |c| {
            c.depth_estimation_type = Some(kind.to_string());
            if kind == "relative" {
                c.max_depth = Some(1.0);
            }
        });
        assert_eq!(varmap.all_vars().len(), count);
        let sink = recompute.then(GradSink::new);
        model.recompute_encoder(sink.clone());
        let l = loss(&model, dtype, objective.as_ref());
        let ours = l.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap();
        let want = losses[key].as_f64().unwrap();
        let e = (ours - want).abs() / want;
        assert!(e < loss_tol, "{kind} {dtype:?}: loss {ours} against torch's {want} ({e:e})");
        let mut grads = l.backward().unwrap();
        if let Some(sink) = &sink {
            sink.merge_into(&mut grads).unwrap();
        }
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
            "{kind} {dtype:?} (recompute: {recompute}): loss {ours:.12} ({e:.1e}), worst \
             gradient {:.2e} ({})",
            worst.0, worst.1
        );
        assert!(worst.0 <= grad_tol, "{dtype:?}: {} relative error {:e}", worst.1, worst.0);
        if dtype == DType::F32 && kind == "metric" && !recompute {
            adamw_step_equals_pytorch(&vars, &grads, manifest);
        }
    }
}

/// The recipe's step with depthkit's `AdamW` (torch's update): the encoder (`backbone.*`) at
/// `lr`, the rest at 10 × lr, from the f32 gradients.
fn adamw_step_equals_pytorch(
    vars: &std::collections::HashMap<String, candle::Var>,
    grads: &candle::backprop::GradStore,
    manifest: &serde_json::Value,
) {
    use depthkit::train::optim::{AdamConfig, AdamW};
    use depthkit::train::Optimizer;
    let r = &manifest["recipe"];
    let f = |k: &str| r[k].as_f64().unwrap();
    let prefix = r["encoder_prefix"].as_str().unwrap();
    let config = AdamConfig {
        lr: f("lr_encoder"),
        beta1: r["betas"][0].as_f64().unwrap(),
        beta2: r["betas"][1].as_f64().unwrap(),
        eps: f("eps"),
        weight_decay: f("weight_decay"),
    };
    let mult = f("lr_decoder") / f("lr_encoder");
    let groups = vars
        .iter()
        .map(|(k, v)| (k.clone(), v.clone(), if k.starts_with(prefix) { 1.0 } else { mult }))
        .collect();
    let mut adamw = AdamW::new(groups, config).unwrap();
    adamw.step(grads).unwrap();
    let torch =
        candle::safetensors::load(dir().join("after_step.safetensors"), &Device::Cpu).unwrap();
    let torch_grads =
        candle::safetensors::load(dir().join("grads.safetensors"), &Device::Cpu).unwrap();
    for (name, want) in &torch {
        let got = vars[name].as_tensor();
        let lr = if name.starts_with(prefix) { f("lr_encoder") } else { f("lr_decoder") };
        // At the first step Adam moves a weight by lr·g/(|g| + eps): about lr·sign(g) where
        // |g| ≫ eps. There the largest difference in units of lr says whether any step went
        // another way (that would be about 2). Where |g| is near eps (three position-table
        // entries at 5e-10..4e-9, whose f32 gradients differ from f64 by 5 % in torch too) the
        // step is ill-conditioned; the weights' relative difference covers those.
        let g = torch_grads[&format!("f32.{name}")].abs().unwrap();
        let firm = g.ge(100.0 * f("eps")).unwrap().to_dtype(DType::F32).unwrap();
        let d = ((got - want).unwrap().abs().unwrap() * firm).unwrap();
        let steps = f64::from(d.max_all().unwrap().to_scalar::<f32>().unwrap()) / lr;
        let e = rel(got, want);
        println!("after the step: {name}: {e:.1e} relative, {steps:.1e} lr");
        assert!(steps < 0.01 && e < 1e-5, "{name}: {e:e} relative, {steps:e} lr from torch's");
    }
}
