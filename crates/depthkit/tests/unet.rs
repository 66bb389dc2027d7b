//! Parity of the ResNet U-Net, its loss and Keras-style Adam with PyTorch, plus key audits and
//! checkpoint resume.
//!
//! Fixtures: `tests/fixtures/unet/`, written by `scripts/reference/export_unet_fixtures.py`
//! (torch/torchvision versions and seeds in its `manifest.json`). Initial parameters are a
//! splitmix64 hash of (name, index) recomputed here bit for bit; BatchNorm running statistics
//! of the initial state are stored in `state0.safetensors`.
//!
//! "Relative error" below is `max |rust - torch| / max |torch|` over a tensor.

mod common;

use std::collections::HashMap;

use candle::{DType, Device, Tensor};
use candle_nn::VarMap;
use depthkit::models::resnet::{ResNet, ResNetConfig, ResNetDepth};
use depthkit::models::unet::{ResNetUNet, UNetConfig};
use depthkit::ops::max_pool2d;
use depthkit::train::checkpoint::{self, CheckpointState};
use depthkit::train::init::{trainable_var_builder, ParamSource};
use depthkit::train::loss::{masked_loss, unmasked_loss};
use depthkit::train::optim::{Adam, AdamConfig};
use depthkit::train::trainable_vars;
use serde_json::Value;

const TOL: f64 = 1e-4;

fn load(name: &str) -> HashMap<String, Tensor> {
    candle::safetensors::load(common::fixtures("unet").join(name), &Device::Cpu).unwrap()
}

/// images, targets, masks (stored in float32) in `dtype`.
fn batch(dtype: DType) -> HashMap<String, Tensor> {
    load("batch.safetensors").into_iter().map(|(k, v)| (k, v.to_dtype(dtype).unwrap())).collect()
}

/// The initial parameters of the script (hash, float64) and its initial running statistics,
/// in `dtype`.
fn initial_state(m: &Value, dtype: DType) -> HashMap<String, Tensor> {
    let mut out: HashMap<String, Tensor> = load("state0.safetensors")
        .into_iter()
        .map(|(k, v)| (k, v.to_dtype(dtype).unwrap()))
        .collect();
    out.extend(common::hashed_init(m, dtype));
    out
}

/// The parity model on a fresh VarMap holding exactly the script's initial state.
fn parity_model(m: &Value, dtype: DType) -> (ResNetUNet, VarMap, HashMap<String, Tensor>) {
    let init = initial_state(m, dtype);
    let source = ParamSource {
        seed: 0,
        tensors: init.clone(),
        require_prefix: Some(String::new()),
        ..Default::default()
    };
    let varmap = VarMap::new();
    let (vb, report) = trainable_var_builder(&varmap, source.clone(), dtype, &Device::Cpu);
    let ws = m["model"]["width_scale"].as_u64().unwrap() as usize;
    let model = ResNetUNet::new(UNetConfig { encoder: ResNetDepth::Resnet18, width_scale: ws }, vb)
        .unwrap();
    let report = report.lock().unwrap().clone();
    assert!(report.initialised.is_empty());
    assert!(
        report.unused(&source).is_empty(),
        "unused fixture tensors: {:?}",
        report.unused(&source)
    );
    (model, varmap, init)
}

fn var_tensor(varmap: &VarMap, name: &str) -> Tensor {
    varmap
        .data()
        .lock()
        .unwrap()
        .get(name)
        .unwrap_or_else(|| panic!("no {name}"))
        .as_detached_tensor()
}

#[test]
fn maxpool_matches_pytorch_with_ties() {
    let e = load("expected.safetensors");
    let x = candle::Var::from_tensor(&e["maxpool.x"]).unwrap();
    let y = max_pool2d(x.as_tensor(), 3, 2, 1).unwrap();
    assert_eq!(common::tensor_rel_err(&y, &e["maxpool.y"]), 0.0);
    let grads = (y * &e["maxpool.upstream"]).unwrap().sum_all().unwrap().backward().unwrap();
    let dx = grads.get(x.as_tensor()).unwrap();
    let err = common::tensor_rel_err(dx, &e["maxpool.dx"]);
    eprintln!("maxpool dx relative error {err:e}");
    assert!(err < 1e-6, "maxpool dx relative error {err}");
}

#[test]
fn eval_forward_matches_pytorch() {
    let m = common::manifest("unet");
    let e = load("expected.safetensors");
    for (dtype, key) in [(DType::F64, "eval_pred"), (DType::F32, "eval_pred_f32")] {
        let (model, _, _) = parity_model(&m, dtype);
        let pred = model.forward_t(&batch(dtype)["images"], false).unwrap();
        let err = common::tensor_rel_err(&pred, &e[key]);
        eprintln!("eval forward {dtype:?}: relative error {err:e}");
        assert!(err <= TOL, "eval forward {dtype:?} relative error {err}");
    }
}

/// Float32: train-mode forward and both losses (continuous quantities, unlike gradients; see
/// the script's docstring for why the step itself is checked in float64).
#[test]
fn f32_train_forward_and_losses_match_pytorch() {
    let m = common::manifest("unet");
    let e = load("expected.safetensors");
    let (model, varmap, _) = parity_model(&m, DType::F32);
    let b = batch(DType::F32);
    let pred = model.forward_t(&b["images"], true).unwrap();
    let err = common::tensor_rel_err(&pred, &e["train_pred_f32"]);
    eprintln!("train forward F32: relative error {err:e}");
    assert!(err <= TOL);
    // The running statistics the train-mode forward leaves (in f32 by the fused BatchNorm op)
    // against PyTorch's float64 ones.
    let mut worst = (0f64, String::new());
    let mut n = 0;
    for (key, expected) in e.iter().filter(|(k, _)| k.starts_with("buffers_after.")) {
        let name = key.trim_start_matches("buffers_after.");
        let err = common::tensor_rel_err(&var_tensor(&varmap, name), expected);
        n += 1;
        if err > worst.0 {
            worst = (err, name.to_string());
        }
    }
    eprintln!("F32: {n} running statistics: worst relative error {:e} ({})", worst.0, worst.1);
    assert_eq!(n, 40);
    assert!(worst.0 <= TOL, "running stat {} relative error {}", worst.1, worst.0);
    let l =
        masked_loss(&pred, &b["targets"], &b["masks"]).unwrap().to_scalar::<f32>().unwrap() as f64;
    let lu = unmasked_loss(&pred, &b["targets"]).unwrap().to_scalar::<f32>().unwrap() as f64;
    let (l_ref, lu_ref) =
        (m["loss_masked_f32"].as_f64().unwrap(), m["loss_unmasked_f32"].as_f64().unwrap());
    eprintln!(
        "F32 loss rel error {:e}, unmasked {:e}",
        (l - l_ref).abs() / l_ref,
        (lu - lu_ref).abs() / lu_ref
    );
    assert!((l - l_ref).abs() / l_ref <= TOL && (lu - lu_ref).abs() / lu_ref <= TOL);
}

#[test]
fn one_training_step_matches_pytorch() {
    let m = common::manifest("unet");
    let (model, varmap, init) = parity_model(&m, DType::F64);
    let batch = batch(DType::F64);
    let e = load("expected.safetensors");

    let pred = model.forward_t(&batch["images"], true).unwrap();
    let err = common::tensor_rel_err(&pred, &e["train_pred"]);
    eprintln!("train forward relative error {err:e}");
    assert!(err <= TOL, "train forward relative error {err}");

    let loss = masked_loss(&pred, &batch["targets"], &batch["masks"]).unwrap();
    let l = loss.to_scalar::<f64>().unwrap();
    let l_ref = m["loss_masked"].as_f64().unwrap();
    let lu = unmasked_loss(&pred, &batch["targets"]).unwrap().to_scalar::<f64>().unwrap();
    let lu_ref = m["loss_unmasked"].as_f64().unwrap();
    eprintln!(
        "loss {l} vs {l_ref} (rel {:e}); unmasked {lu} vs {lu_ref} (rel {:e})",
        (l - l_ref).abs() / l_ref,
        (lu - lu_ref).abs() / lu_ref
    );
    assert!((l - l_ref).abs() / l_ref <= TOL);
    assert!((lu - lu_ref).abs() / lu_ref <= TOL);

    let grads = loss.backward().unwrap();
    let vars = trainable_vars(&varmap).unwrap();
    common::assert_gradients("", &m, &e, &vars, &grads, TOL);

    // One Adam step.
    let cfg = AdamConfig::default();
    assert_eq!(m["adam"]["eps"].as_f64().unwrap(), cfg.eps);
    let mut adam = Adam::new(vars.clone(), cfg).unwrap();
    adam.step(&grads).unwrap();
    let mut worst = (0f64, String::new());
    for name in m["selected"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()) {
        let Some(expected) = e.get(&format!("updated.{name}")) else { continue };
        let err = common::tensor_rel_err(&var_tensor(&varmap, name), expected);
        if err > worst.0 {
            worst = (err, name.to_string());
        }
    }
    eprintln!("selected updated weights: worst relative error {:e} ({})", worst.0, worst.1);
    assert!(worst.0 <= TOL, "updated {} relative error {}", worst.1, worst.0);
    // The update (w1 - w0) of every parameter: L1 and L2 against PyTorch's.
    let ustats = m["update_stats"].as_object().unwrap();
    let mut worst = (0f64, String::new());
    for (name, _) in &vars {
        let delta = (var_tensor(&varmap, name).to_dtype(DType::F64).unwrap()
            - init[name].to_dtype(DType::F64).unwrap())
        .unwrap();
        let s = &ustats[name];
        let l2 =
            delta.sqr().unwrap().sum_all().unwrap().sqrt().unwrap().to_scalar::<f64>().unwrap();
        let l1 = delta.abs().unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap();
        for (ours, theirs) in
            [(l2, s["l2"].as_f64().unwrap()), (l1, s["abs_sum"].as_f64().unwrap())]
        {
            let err = (ours - theirs).abs() / theirs.abs().max(f64::MIN_POSITIVE);
            if err > worst.0 {
                worst = (err, name.clone());
            }
        }
    }
    eprintln!("all updates (L1, L2 of w1 - w0): worst relative error {:e} ({})", worst.0, worst.1);
    assert!(worst.0 <= TOL, "update of {} relative error {}", worst.1, worst.0);

    // BatchNorm running statistics after the train-mode forward.
    let mut worst = (0f64, String::new());
    let mut n = 0;
    for (key, expected) in e.iter().filter(|(k, _)| k.starts_with("buffers_after.")) {
        let name = key.trim_start_matches("buffers_after.");
        let err = common::tensor_rel_err(&var_tensor(&varmap, name), expected);
        n += 1;
        if err > worst.0 {
            worst = (err, name.to_string());
        }
    }
    eprintln!(
        "{n} running statistics after the step: worst relative error {:e} ({})",
        worst.0, worst.1
    );
    assert_eq!(n, 40); // 20 BatchNorms in ResNet18
    assert!(worst.0 <= TOL, "running stat {} relative error {}", worst.1, worst.0);
}

/// The torchvision layouts (names and shapes) from the script, as zero tensors.
fn torchvision_layout(which: &str) -> HashMap<String, Tensor> {
    let text =
        std::fs::read_to_string(common::fixtures("unet").join("torchvision_resnet_keys.json"))
            .unwrap();
    let v: Value = serde_json::from_str(&text).unwrap();
    v[which]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, s)| {
            let shape: Vec<usize> =
                s.as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect();
            // num_batches_tracked is a 0-d int64 in torch; its shape is all we need.
            (k.clone(), Tensor::zeros(shape, DType::F32, &Device::Cpu).unwrap())
        })
        .collect()
}

#[test]
fn torchvision_resnet_state_dicts_load_with_every_key_used() {
    for (which, depth) in [("resnet18", ResNetDepth::Resnet18), ("resnet50", ResNetDepth::Resnet50)]
    {
        let tensors = torchvision_layout(which);
        let source = ParamSource {
            seed: 0,
            tensors,
            require_prefix: Some(String::new()),
            ..Default::default()
        };
        let varmap = VarMap::new();
        let (vb, report) = trainable_var_builder(&varmap, source.clone(), DType::F32, &Device::Cpu);
        // Every key the model asks for exists with its shape (require_prefix "" makes a
        // missing one an error) ...
        ResNet::new(ResNetConfig { depth, num_classes: Some(1000) }, vb).unwrap();
        // ... and every key of the file is used, except the step counters.
        let report = report.lock().unwrap().clone();
        let unused = report.unused(&source);
        assert!(
            unused.iter().all(|k| k.ends_with(".num_batches_tracked")),
            "{which}: unused {unused:?}"
        );
        let n_bn = source.tensors.keys().filter(|k| k.ends_with(".running_var")).count();
        assert_eq!(unused.len(), n_bn, "{which}");
        assert_eq!(report.loaded.len() + unused.len(), source.tensors.len());
    }
}

#[test]
fn unet_encoder_takes_a_torchvision_resnet50_under_encoder() {
    let tensors = depthkit::train::init::prefixed(torchvision_layout("resnet50"), "encoder.");
    let source = ParamSource {
        seed: 3,
        tensors,
        require_prefix: Some("encoder.".into()),
        ..Default::default()
    };
    let varmap = VarMap::new();
    let (vb, report) = trainable_var_builder(&varmap, source.clone(), DType::F32, &Device::Cpu);
    ResNetUNet::new(UNetConfig { encoder: ResNetDepth::Resnet50, width_scale: 16 }, vb).unwrap();
    let report = report.lock().unwrap().clone();
    let unused = report.unused(&source);
    assert!(
        unused.iter().all(|k| k.ends_with(".num_batches_tracked") || k.starts_with("encoder.fc.")),
        "{unused:?}"
    );
    assert!(report.initialised.iter().all(|k| k.starts_with("decoder.")));
    // 5 stages × 2 convs × (weight, bias) + head (weight, bias).
    assert_eq!(report.initialised.len(), 22);
}

/// A small model and batch for the resume test.
fn tiny_step(model: &ResNetUNet, adam: &mut Adam, seed: u64) {
    let dev = Device::Cpu;
    let images = (Tensor::arange(0f32, (2 * 3 * 32 * 32) as f32, &dev)
        .unwrap()
        .reshape((2, 3, 32, 32))
        .unwrap()
        * (1.0 / (2.0 * 3.0 * 32.0 * 32.0)))
        .unwrap();
    let images = ((images * (seed as f64 + 1.0)).unwrap().sin().unwrap().abs()).unwrap();
    let targets = (images.mean_keepdim(1).unwrap() * 2.0).unwrap();
    let masks = targets.gt(0.2).unwrap().to_dtype(DType::F32).unwrap();
    let pred = model.forward_t(&images, true).unwrap();
    let loss = masked_loss(&pred, &targets, &masks).unwrap();
    adam.step(&loss.backward().unwrap()).unwrap();
}

fn tiny_model(seed: u64) -> (ResNetUNet, VarMap, Adam) {
    let varmap = VarMap::new();
    let (vb, _) = trainable_var_builder(
        &varmap,
        ParamSource { seed, ..Default::default() },
        DType::F32,
        &Device::Cpu,
    );
    let model = ResNetUNet::new(UNetConfig { encoder: ResNetDepth::Resnet18, width_scale: 16 }, vb)
        .unwrap();
    let adam = Adam::new(trainable_vars(&varmap).unwrap(), AdamConfig::default()).unwrap();
    (model, varmap, adam)
}

#[test]
fn resume_from_checkpoint_is_bit_identical() {
    let dir = tempfile::tempdir().unwrap();
    // Model A: step 1, checkpoint, step 2 (the uninterrupted run).
    let (model, varmap, mut adam) = tiny_model(42);
    tiny_step(&model, &mut adam, 0);
    let state = CheckpointState {
        checkpoint_id: String::new(),
        epoch: 1,
        step: adam.iterations(),
        lr: adam.learning_rate(),
        metrics: [("val_loss".to_string(), 0.5)].into_iter().collect(),
        extra: serde_json::json!({"rng": 7}),
    };
    checkpoint::save(&dir.path().join("last"), &varmap, &adam, &state).unwrap();
    tiny_step(&model, &mut adam, 1);
    let straight = checkpoint::varmap_tensors(&varmap).unwrap();
    drop((model, varmap, adam));

    // Model B, built from another seed as a fresh process would: load, step 2.
    let (model, varmap, mut adam) = tiny_model(999);
    let restored = checkpoint::load(&dir.path().join("last"), &varmap, &mut adam).unwrap();
    assert_eq!(restored.epoch, 1);
    assert_eq!(restored.metrics, state.metrics);
    assert_eq!(restored.extra, state.extra);
    assert_eq!(adam.iterations(), 1);
    tiny_step(&model, &mut adam, 1);
    let resumed = checkpoint::varmap_tensors(&varmap).unwrap();

    assert_eq!(straight.len(), resumed.len());
    for (name, a) in &straight {
        let b = &resumed[name];
        let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(
            a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
            "{name} differs after resume"
        );
    }
}

#[test]
fn torn_or_mismatched_checkpoints_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (_model, varmap, adam) = tiny_model(1);
    let state = CheckpointState {
        checkpoint_id: String::new(),
        epoch: 0,
        step: 0,
        lr: 1e-3,
        metrics: Default::default(),
        extra: Value::Null,
    };
    let a = dir.path().join("a");
    let b = dir.path().join("b");
    checkpoint::save(&a, &varmap, &adam, &state).unwrap();
    checkpoint::save(&b, &varmap, &adam, &CheckpointState { epoch: 1, ..state.clone() }).unwrap();
    // A weights file from another checkpoint: torn.
    std::fs::copy(b.join(checkpoint::WEIGHTS_FILE), a.join(checkpoint::WEIGHTS_FILE)).unwrap();
    let (_m2, varmap2, mut adam2) = tiny_model(2);
    let err = checkpoint::load(&a, &varmap2, &mut adam2).unwrap_err().to_string();
    // The manifest written last catches it first ...
    assert!(err.contains("does not match its hash in manifest.json"), "{err}");
    // ... and without one (a run of an older depthkit), the ids inside the files do.
    std::fs::remove_file(a.join(checkpoint::MANIFEST_FILE)).unwrap();
    let err = checkpoint::load(&a, &varmap2, &mut adam2).unwrap_err().to_string();
    assert!(err.contains("another checkpoint"), "{err}");
    // A checkpoint of a different architecture.
    let varmap3 = VarMap::new();
    let (vb, _) = trainable_var_builder(&varmap3, ParamSource::default(), DType::F32, &Device::Cpu);
    let _m3 =
        ResNetUNet::new(UNetConfig { encoder: ResNetDepth::Resnet18, width_scale: 8 }, vb).unwrap();
    let mut adam3 = Adam::new(trainable_vars(&varmap3).unwrap(), AdamConfig::default()).unwrap();
    assert!(checkpoint::load(&b, &varmap3, &mut adam3).is_err());
}
