//! bf16 precision (AMX tiles or AVX512-BF16, f32 accumulation) against f32 on the Depth Anything
//! fixtures. The precision is the model's own (`with_precision`), so one process holds both.

mod common;

use depthkit::ops::Precision;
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
        let opts = LoadOptions { precision: Precision::Bf16, ..LoadOptions::default() };
        let reduced = DepthAnything::from_pretrained(dir.to_str().unwrap(), &opts).unwrap();
        let full = reduced.clone().with_precision(Precision::F32);
        assert_eq!(full.precision(), Precision::F32);
        let ran_bf16 = reduced.precision() == Precision::Bf16;
        assert_eq!(ran_bf16, Precision::Bf16.resolved() == Precision::Bf16);
        let want = forward(&full, &m, "forward_b2_364x518");
        let got = forward(&reduced, &m, "forward_b2_364x518");
        // The f32 model is untouched by its bf16 twin (the weights are shared, not the
        // precision): a second f32 forward after the bf16 one gives the same values.
        assert_eq!(forward(&full, &m, "forward_b2_364x518"), want, "{name}: f32 after bf16");
        let e = common::rel_err(&got, &want);
        println!("{name}: bf16 vs f32 max relative error {e:.2e} (bf16 engine used: {ran_bf16})");
        assert!(e <= 1e-2, "{name}: bf16 relative error {e:e}");
        if ran_bf16 {
            // The products really ran in bf16 (f32 would agree to ~1e-6).
            assert!(e > 1e-5, "{name}: bf16 output equals f32");
        }
    }
}

/// Where the CPU has AVX512-BF16 (AMD Zen 4, this project's test machine), bf16 must not
/// silently fall back to f32.
#[test]
fn a_cpu_with_avx512_bf16_runs_bf16() {
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    if std::arch::is_x86_feature_detected!("avx512bf16") {
        assert_eq!(Precision::Bf16.resolved(), Precision::Bf16);
    }
}
