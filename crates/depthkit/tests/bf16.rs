//! bf16 precision (AMX tiles or AVX512-BF16, f32 accumulation) against f32 on the Depth Anything fixtures.
//!
//! A test binary of its own: the precision is process-wide, and the f32 parity tests must not
//! see it switched.

use std::path::{Path, PathBuf};

use candle::{Device, Tensor};
use depthkit::npy::read_npy;
use depthkit::ops::{precision, set_precision, Precision};
use depthkit::pipeline::{DepthAnything, LoadOptions};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/depth_anything")
}

fn forward(model: &DepthAnything, case: &str) -> Vec<f32> {
    let input =
        read_npy(&root().join("expected/forward_inputs").join(case).join("pixel_values.npy"))
            .unwrap();
    let x = Tensor::from_vec(input.data, input.shape.clone(), &Device::Cpu).unwrap();
    model.model().forward(&x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn bf16_forward_is_within_1e_2_of_f32() {
    for name in ["tiny-relative", "tiny-metric"] {
        let dir = root().join("models").join(name);
        let model =
            DepthAnything::from_pretrained(dir.to_str().unwrap(), &LoadOptions::default()).unwrap();
        set_precision(Precision::F32);
        let want = forward(&model, "forward_b2_364x518");
        set_precision(Precision::Bf16);
        let ran_bf16 = precision() == Precision::Bf16;
        let got = forward(&model, "forward_b2_364x518");
        set_precision(Precision::F32);
        let num = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        let den = want.iter().map(|v| v.abs()).fold(0f32, f32::max);
        println!(
            "{name}: bf16 vs f32 max relative error {:.2e} (bf16 engine used: {ran_bf16})",
            num / den
        );
        assert!(num / den <= 1e-2, "{name}: bf16 relative error {:e}", num / den);
        if ran_bf16 {
            // The products really ran in bf16 (f32 would agree to ~1e-6).
            assert!(num / den > 1e-5, "{name}: bf16 output equals f32");
        }
    }
}
