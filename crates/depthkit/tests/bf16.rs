//! bf16 precision (AMX tiles or AVX512-BF16, f32 accumulation) against f32 on the Depth Anything fixtures.
//!
//! A test binary of its own: the precision is process-wide, and the f32 parity tests must not
//! see it switched.

mod common;

use depthkit::ops::{precision, set_precision, Precision};
use depthkit::pipeline::{DepthAnything, LoadOptions};
use serde_json::Value;

fn forward(model: &DepthAnything, m: &Value, case: &str) -> Vec<f32> {
    let x = common::forward_input(m, case);
    model.model().forward(&x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn bf16_forward_is_within_1e_2_of_f32() {
    let m = common::manifest("depth_anything");
    for name in ["tiny-relative", "tiny-metric"] {
        let dir = common::tiny_model(name);
        let model =
            DepthAnything::from_pretrained(dir.to_str().unwrap(), &LoadOptions::default()).unwrap();
        set_precision(Precision::F32);
        let want = forward(&model, &m, "forward_b2_364x518");
        set_precision(Precision::Bf16);
        let ran_bf16 = precision() == Precision::Bf16;
        let got = forward(&model, &m, "forward_b2_364x518");
        set_precision(Precision::F32);
        let e = common::rel_err(&got, &want);
        println!("{name}: bf16 vs f32 max relative error {e:.2e} (bf16 engine used: {ran_bf16})");
        assert!(e <= 1e-2, "{name}: bf16 relative error {e:e}");
        if ran_bf16 {
            // The products really ran in bf16 (f32 would agree to ~1e-6).
            assert!(e > 1e-5, "{name}: bf16 output equals f32");
        }
    }
}
