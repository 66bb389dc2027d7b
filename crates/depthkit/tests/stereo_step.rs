//! Parity of one self-supervised stereo training step (`depthkit train --supervision stereo`)
//! with PyTorch: the disparity U-Net's train-mode forward at every scale, Monodepth's loss
//! through the trainer's objective, and the gradients of every parameter.
//!
//! The loss is the trainer's default, with the warps' border padding (the zeros of Monodepth's
//! own sampler are `tests/selfsup.rs`'s).
//!
//! Fixtures: `tests/fixtures/stereo_step/`, written by `scripts/reference/export_stereo_step.py`
//! (torch version and seeds in its `manifest.json`). Initial parameters are the splitmix64 hash
//! of `export_unet_fixtures.py`, recomputed here; BatchNorm running statistics start at their
//! defaults (a train-mode step does not read them).
//!
//! "Relative error" is `max |rust − torch| / max |torch|` over a tensor. Gradients are checked
//! in float64 only (a ReLU input within float32 noise of its kink flips single gradient
//! elements; see the U-Net fixture script); float32 checks the loss.

mod common;

use std::collections::HashMap;

use candle::{DType, Device, Tensor};
use candle_nn::VarMap;
use depthkit::data::Batch;
use depthkit::models::disparity::DisparityUNet;
use depthkit::models::resnet::ResNetDepth;
use depthkit::models::unet::UNetConfig;
use depthkit::train::init::{trainable_var_builder, ParamSource};
use depthkit::train::loss::{ModelOutput, Objective};
use depthkit::train::stereo::StereoObjective;
use depthkit::train::{trainable_vars, StereoTrainConfig};
use serde_json::Value;

/// float64: forward, loss and gradients (measured: see the test's output).
const TOL_F64: f64 = 1e-10;
/// float32: the loss and its terms.
const TOL_F32: f64 = 1e-5;

fn load() -> HashMap<String, Tensor> {
    candle::safetensors::load(
        common::fixtures("stereo_step").join("step.safetensors"),
        &Device::Cpu,
    )
    .unwrap()
}

/// The model on a fresh VarMap holding the script's initial parameters, in `dtype`.
fn parity_model(m: &Value, dtype: DType) -> (DisparityUNet, VarMap) {
    let tensors = common::hashed_init(m, dtype);
    let source = ParamSource { seed: 0, tensors, ..Default::default() };
    let varmap = VarMap::new();
    let (vb, report) = trainable_var_builder(&varmap, source.clone(), dtype, &Device::Cpu);
    let cfg = &m["model"];
    let ws = cfg["width_scale"].as_u64().unwrap() as usize;
    let model = DisparityUNet::new(
        UNetConfig { encoder: ResNetDepth::Resnet18, width_scale: ws },
        cfg["scales"].as_u64().unwrap() as usize,
        cfg["max_disp"].as_f64().unwrap(),
        vb,
    )
    .unwrap();
    let report = report.lock().unwrap().clone();
    assert!(report.unused(&source).is_empty(), "unused: {:?}", report.unused(&source));
    // Only BatchNorm's running statistics start from their defaults.
    assert!(report.initialised.iter().all(|n| depthkit::train::is_buffer(n)), "{report:?}");
    (model, varmap)
}

/// The trainer's objective on the fixture's batch: the loss and its terms' total. `full_res`:
/// the configuration's `full_res_scales` (the fixture's `full_res` part).
fn step(
    model: &DisparityUNet,
    e: &HashMap<String, Tensor>,
    dtype: DType,
    full_res: bool,
) -> (Vec<Tensor>, Tensor) {
    let left = e["left"].to_dtype(dtype).unwrap();
    let right = e["right"].to_dtype(dtype).unwrap();
    let disps = model.forward_t(&left, true).unwrap();
    let (b, _, h, w) = left.dims4().unwrap();
    let zeros = Tensor::zeros((b, 1, h, w), dtype, &Device::Cpu).unwrap();
    let batch = Batch {
        images: left,
        targets: zeros.clone(),
        masks: zeros,
        stems: vec!["a".into(), "b".into()],
        max_depths: vec![0.0; 2],
        right: Some(right),
    };
    let out = ModelOutput { pred: disps[0].narrow(1, 0, 1).unwrap(), extra: disps.clone() };
    // The trainer's defaults (border padding in the warps: the fixture's `warp_padding`).
    let config = StereoTrainConfig { full_res_scales: full_res, ..StereoTrainConfig::default() };
    let objective = StereoObjective { weights: config.weights() };
    let loss = objective.batch_loss(&out, &batch).unwrap();
    (disps, loss)
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(f64::MIN_POSITIVE)
}

#[test]
fn f32_loss_matches_pytorch() {
    let m = common::manifest("stereo_step");
    let e = load();
    let (model, _) = parity_model(&m, DType::F32);
    for (part, full_res, elu) in
        [("", false, false), ("full_res", true, false), ("elu", false, true)]
    {
        let want = if part.is_empty() { &m["loss_f32"] } else { &m[part]["loss_f32"] };
        let model = model.clone().with_decoder_elu(elu);
        let (_, loss) = step(&model, &e, DType::F32, full_res);
        let l = f64::from(loss.to_scalar::<f32>().unwrap());
        let err = rel(l, want["total"].as_f64().unwrap());
        eprintln!("f32 loss {part:?} {l}: relative error {err:e}");
        assert!(err <= TOL_F32, "f32 loss {part:?} relative error {err}");
    }
}

#[test]
fn one_stereo_training_step_matches_pytorch() {
    let m = common::manifest("stereo_step");
    let e = load();
    assert_eq!(m["warp_padding"], "border", "the fixture of the trainer's default warp");
    let (model, varmap) = parity_model(&m, DType::F64);
    let (disps, loss) = step(&model, &e, DType::F64, false);
    // Scales ½ to ⅛ in full, the full-resolution map by its statistics.
    let mut worst = 0f64;
    for (i, d) in disps.iter().enumerate().skip(1) {
        worst = worst.max(common::tensor_rel_err(d, &e[&format!("disp.{i}")]));
    }
    let d0 = &disps[0];
    let s0 = &m["disp0_stats"];
    let sum = d0.sum_all().unwrap().to_scalar::<f64>().unwrap();
    let l2 = d0.sqr().unwrap().sum_all().unwrap().sqrt().unwrap().to_scalar::<f64>().unwrap();
    worst =
        worst.max(rel(sum, s0["sum"].as_f64().unwrap())).max(rel(l2, s0["l2"].as_f64().unwrap()));
    eprintln!("disparities at 4 scales: worst relative error {worst:e}");
    assert!(worst <= TOL_F64, "disparity relative error {worst}");

    let l = loss.to_scalar::<f64>().unwrap();
    let err = rel(l, m["loss_f64"]["total"].as_f64().unwrap());
    eprintln!("f64 loss {l}: relative error {err:e}");
    assert!(err <= TOL_F64, "f64 loss relative error {err}");

    let grads = loss.backward().unwrap();
    let vars = trainable_vars(&varmap).unwrap();
    common::assert_gradients("", &m, &e, &vars, &grads, TOL_F64);
}

/// A variant of the step against the fixture's `part` (`full_res`, `elu`): the f64 loss and
/// the gradients of every parameter, with the configuration's `full_res_scales` and
/// `decoder_elu` as given.
fn variant_matches_pytorch(part: &str, full_res: bool, elu: bool) {
    let m = common::manifest("stereo_step");
    let e = load();
    let (model, varmap) = parity_model(&m, DType::F64);
    let model = model.with_decoder_elu(elu);
    let (_, loss) = step(&model, &e, DType::F64, full_res);
    let want = &m[part];
    let l = loss.to_scalar::<f64>().unwrap();
    let err = rel(l, want["loss_f64"]["total"].as_f64().unwrap());
    eprintln!("{part}: f64 loss {l}: relative error {err:e}");
    assert!(err <= TOL_F64, "{part}: f64 loss relative error {err}");
    // Against the default step's, so that the option is seen to change the loss.
    assert!(rel(l, m["loss_f64"]["total"].as_f64().unwrap()) > 1e-3);

    let grads = loss.backward().unwrap();
    let vars = trainable_vars(&varmap).unwrap();
    // The part in the layout `gradient_errors` reads.
    let sub = serde_json::json!({"selected": m["selected"], "grad_stats": want["grad_stats"]});
    let prefix = format!("{part}.");
    let expected: HashMap<String, Tensor> = e
        .iter()
        .filter_map(|(k, v)| Some((k.strip_prefix(&prefix)?.to_string(), v.clone())))
        .collect();
    common::assert_gradients(&format!("{part}: "), &sub, &expected, &vars, &grads, TOL_F64);
}

/// The step with `full_res_scales` (Monodepth2's multi-scale estimation): the coarser
/// disparities resized to the images' size before the warps, through the resize's gradient.
#[test]
fn one_stereo_training_step_with_full_res_scales_matches_pytorch() {
    variant_matches_pytorch("full_res", true, false);
}

/// The step with `decoder_elu`: ELU after the decoder's convolutions (Monodepth's).
#[test]
fn one_stereo_training_step_with_decoder_elu_matches_pytorch() {
    variant_matches_pytorch("elu", false, true);
}
