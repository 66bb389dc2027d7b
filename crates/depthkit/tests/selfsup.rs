//! The grid-sampling op and the self-supervised stereo loss against PyTorch: fixtures from
//! `scripts/reference/export_selfsup_fixtures.py` (`tests/fixtures/selfsup/`, versions and
//! seeds in its `manifest.json`).

use std::collections::HashMap;
use std::path::PathBuf;

use candle::{DType, Device, Tensor, Var};
use depthkit::ops::{grid_sample, GridPadding};
use depthkit::stereo::{stereo_loss, SelfSupWeights};

fn fixture(name: &str) -> HashMap<String, Tensor> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/selfsup").join(name);
    candle::safetensors::load(&path, &Device::Cpu).unwrap()
}

/// `max |a − b| / max |b|` over the tensor.
fn rel(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.dims(), b.dims());
    let a = a.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
    let b = b.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
    let scale = b.iter().fold(0f64, |m, v| m.max(v.abs())).max(1e-30);
    a.iter().zip(&b).fold(0f64, |m, (x, y)| m.max((x - y).abs())) / scale
}

#[test]
fn grid_sample_matches_torch_forward_and_gradients() {
    let f = fixture("grid_sample.safetensors");
    for (dtype, name, tol) in [(DType::F32, "f32", 2e-6), (DType::F64, "f64", 1e-13)] {
        let x = f["input"].to_dtype(dtype).unwrap();
        let g = f["grid"].to_dtype(dtype).unwrap();
        let w = f["weights"].to_dtype(dtype).unwrap();
        for (padding, pad_name) in [(GridPadding::Zeros, "zeros"), (GridPadding::Border, "border")]
        {
            for (ac, ac_name) in [(true, "ac"), (false, "noac")] {
                let key = format!("{name}.{pad_name}.{ac_name}");
                let (vx, vg) = (Var::from_tensor(&x).unwrap(), Var::from_tensor(&g).unwrap());
                let y = grid_sample(&vx, &vg, padding, ac).unwrap();
                let grads = (&y * &w).unwrap().sum_all().unwrap().backward().unwrap();
                let errs = [
                    rel(&y, &f[&format!("{key}.output")]),
                    rel(grads.get(&vx).unwrap(), &f[&format!("{key}.grad_input")]),
                    rel(grads.get(&vg).unwrap(), &f[&format!("{key}.grad_grid")]),
                ];
                eprintln!(
                    "{key}: output / input grad / grid grad relative errors {:.1e} {:.1e} {:.1e}",
                    errs[0], errs[1], errs[2]
                );
                assert!(errs.iter().all(|&e| e < tol), "{key}: {errs:?}");
            }
        }
    }
}

#[test]
fn stereo_loss_matches_torch_value_and_gradients() {
    let f = fixture("loss.safetensors");
    for (dtype, name, tol) in [(DType::F32, "f32", 1e-4), (DType::F64, "f64", 1e-12)] {
        let var = |k: &str| Var::from_tensor(&f[k].to_dtype(dtype).unwrap()).unwrap();
        let (left, right) = (var("left"), var("right"));
        let dl: Vec<Var> = (0..4).map(|i| var(&format!("disp_left.{i}"))).collect();
        let dr: Vec<Var> = (0..4).map(|i| var(&format!("disp_right.{i}"))).collect();
        let tl: Vec<Tensor> = dl.iter().map(|v| v.as_tensor().clone()).collect();
        let tr: Vec<Tensor> = dr.iter().map(|v| v.as_tensor().clone()).collect();
        let loss = stereo_loss(&left, &right, &tl, &tr, &SelfSupWeights::default()).unwrap();
        let terms =
            Tensor::stack(&[&loss.total, &loss.appearance, &loss.smoothness, &loss.left_right], 0)
                .unwrap();
        let expected = &f[&format!("{name}.terms")];
        let value_err = rel(&terms, expected);
        let grads = loss.total.backward().unwrap();
        let mut worst = (0f64, String::new());
        let mut check = |v: &Var, key: String| {
            let e = rel(grads.get(v).unwrap(), &f[&key]);
            if e > worst.0 {
                worst = (e, key.clone());
            }
            assert!(e < tol, "{key}: {e}");
        };
        check(&left, format!("{name}.grad_left"));
        check(&right, format!("{name}.grad_right"));
        for i in 0..4 {
            check(&dl[i], format!("{name}.grad_disp_left.{i}"));
            check(&dr[i], format!("{name}.grad_disp_right.{i}"));
        }
        eprintln!(
            "{name}: terms {:?}, relative error {value_err:.1e}; worst gradient {:.1e} ({})",
            terms.to_dtype(DType::F64).unwrap().to_vec1::<f64>().unwrap(),
            worst.0,
            worst.1
        );
        assert!(value_err < tol / 10.0, "{name}: terms {value_err}");
    }
}
