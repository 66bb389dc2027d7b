//! The exact (erf) GELU as a custom op with an exact backward.
//!
//! candle's `gelu_erf` backward writes `1/√(2π)` as `0.398942` (7e-7 relative off), which an
//! f64 gradient test sees; this op's derivative `Φ(x) + x·φ(x)` is computed in f64 for every
//! element. The f32 forward is the kernels' GELU, the one the fused linear epilogue applies at
//! inference.

use candle::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::custom::{contiguous, with_cpu_slice};

/// `x/2 · (1 + erf(x/√2))`, differentiable: this op for f32 and f64 on the CPU, candle's
/// `gelu_erf` elsewhere.
///
/// # Errors
/// On a failed copy to contiguous memory.
pub fn gelu_erf(x: &Tensor) -> candle::Result<Tensor> {
    if x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64) {
        x.contiguous()?.apply_op1(GeluErf)
    } else {
        x.gelu_erf()
    }
}

fn gelu_f64(x: f64) -> f64 {
    0.5 * x * (1.0 + candle::cpu::erf::erf_f64(x * std::f64::consts::FRAC_1_SQRT_2))
}

/// `d/dx GELU(x) = Φ(x) + x·φ(x)`.
fn gelu_grad_f64(x: f64) -> f64 {
    let cdf = 0.5 * (1.0 + candle::cpu::erf::erf_f64(x * std::f64::consts::FRAC_1_SQRT_2));
    let pdf = (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
    cdf + x * pdf
}

/// `o = g · (Φ(x) + x·φ(x))` for a chunk, in f32: `Φ(x) = gelu(x) / x` from the kernels'
/// vectorised GELU (the scalar f64 `erf` per element took 0.56 s of a V2-Small 518² step), and
/// the f64 formula where that quotient loses accuracy (|x| tiny, or Φ near underflow).
fn gelu_grad_f32(o: &mut [f32], x: &[f32], g: &[f32]) {
    // `o` holds x on entry; the kernel turns it into gelu(x).
    depthkit_kernels::activation::gelu_erf_in_place(o);
    const INV_SQRT_2PI: f32 = 0.398_942_3;
    for ((o, &x), &g) in o.iter_mut().zip(x).zip(g) {
        let d = if x.abs() > 1e-6 && x > -9.0 {
            *o / x + x * INV_SQRT_2PI * (-0.5 * x * x).exp()
        } else {
            gelu_grad_f64(f64::from(x)) as f32
        };
        *o = g * d;
    }
}

struct GeluErf;

impl CustomOp1 for GeluErf {
    fn name(&self) -> &'static str {
        "depthkit-gelu-erf"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle::Result<(CpuStorage, Shape)> {
        let out = match s {
            CpuStorage::F32(v) => {
                let mut y = contiguous(v, l, "gelu_erf", "input")?.to_vec();
                y.par_chunks_mut(4096).for_each(depthkit_kernels::activation::gelu_erf_in_place);
                CpuStorage::F32(y)
            }
            CpuStorage::F64(v) => {
                let x = contiguous(v, l, "gelu_erf", "input")?;
                CpuStorage::F64(x.par_iter().map(|&x| gelu_f64(x)).collect())
            }
            _ => candle::bail!("gelu_erf: f32 or f64 only"),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> candle::Result<Option<Tensor>> {
        let _s = crate::ops::profile::scope("bwd: gelu", 0.0);
        let (x, g) = (arg.contiguous()?, grad.contiguous()?);
        let gx = match x.dtype() {
            DType::F32 => {
                let v = with_cpu_slice(&x, |x: &[f32]| {
                    with_cpu_slice(&g, |g: &[f32]| -> Vec<f32> {
                        let mut out = x.to_vec();
                        out.par_chunks_mut(4096)
                            .zip(x.par_chunks(4096))
                            .zip(g.par_chunks(4096))
                            .for_each(|((o, x), g)| gelu_grad_f32(o, x, g));
                        out
                    })
                })??;
                Tensor::from_vec(v, x.dims(), x.device())?
            }
            DType::F64 => {
                let v = with_cpu_slice(&x, |x: &[f64]| {
                    with_cpu_slice(&g, |g: &[f64]| -> Vec<f64> {
                        x.par_iter().zip(g).map(|(&x, &g)| g * gelu_grad_f64(x)).collect()
                    })
                })??;
                Tensor::from_vec(v, x.dims(), x.device())?
            }
            dt => candle::bail!("gelu_erf: no gradient for {dt:?}"),
        };
        Ok(Some(gx))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::{Device, Var};

    #[test]
    fn f32_gradient_matches_the_f64_formula_densely() {
        // Both branches of `gelu_grad_f32` and their borders, including ±0 and subnormals.
        let mut xs: Vec<f32> = (0..240_001).map(|i| -12.0 + i as f32 * 1e-4).collect();
        xs.extend([0.0, -0.0, 1e-6, -1e-6, 1.1e-6, -1.1e-6, 1e-40, -1e-40, -9.0, -8.999]);
        let g: Vec<f32> = xs.iter().enumerate().map(|(i, _)| 0.5 + (i % 7) as f32 * 0.25).collect();
        let mut o = xs.clone();
        gelu_grad_f32(&mut o, &xs, &g);
        let worst = xs
            .iter()
            .zip(&g)
            .zip(&o)
            .map(|((&x, &g), &o)| (f64::from(o) - f64::from(g) * gelu_grad_f64(f64::from(x))).abs())
            .fold(0f64, f64::max);
        assert!(worst < 1e-6, "worst |f32 − f64| = {worst:e}");
    }

    #[test]
    fn gradient_matches_finite_differences_and_forward_matches_candle() {
        let xs: Vec<f64> = (0..301).map(|i| -7.5 + i as f64 * 0.05 + 1e-3).collect();
        let x = Tensor::from_vec(xs.clone(), xs.len(), &Device::Cpu).unwrap();
        let v = Var::from_tensor(&x).unwrap();
        let y = gelu_erf(&v).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        let g = g.get(&v).unwrap().to_vec1::<f64>().unwrap();
        let h = 1e-5;
        for (&x, &gi) in xs.iter().zip(&g) {
            let fd = (gelu_f64(x + h) - gelu_f64(x - h)) / (2.0 * h);
            // Central differences: O(h²) truncation, O(ε/h) rounding, both below 1e-9.
            assert!((gi - fd).abs() < 1e-9, "x = {x}: {gi} vs {fd}");
        }
        let theirs = x.gelu_erf().unwrap().to_vec1::<f64>().unwrap();
        for ((a, b), x) in y.to_vec1::<f64>().unwrap().iter().zip(&theirs).zip(&xs) {
            assert!((a - b).abs() < 1e-14, "x = {x}: {a} vs {b}");
        }
        // f32: the kernels' forward, the derivative from f64.
        let v32 = Var::from_tensor(&x.to_dtype(DType::F32).unwrap()).unwrap();
        let y32 = gelu_erf(&v32).unwrap();
        let g32 = y32.sum_all().unwrap().backward().unwrap();
        let g32 = g32.get(&v32).unwrap().to_vec1::<f32>().unwrap();
        for ((&a, &b), x) in g32.iter().zip(&g).zip(&xs) {
            assert!((f64::from(a) - b).abs() < 1e-6, "x = {x}: {a} vs {b}");
        }
    }
}
