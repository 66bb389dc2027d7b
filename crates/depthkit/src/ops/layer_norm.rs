//! LayerNorm over the last dimension as one op with its backward (two-pass statistics, as
//! PyTorch), instead of candle's composition of eight ops whose intermediates the backward
//! keeps.
//!
//! Forward: f32 through `depthkit_kernels::norm` (the inference arithmetic), f64 by the same
//! two passes. Backward, per row with `x̂ = (x − μ)·r`, `r = 1/√(σ² + ε)` (recomputed, in f64)
//! and `ĝ = g ⊙ γ`: `dx = r·(ĝ − mean(ĝ) − x̂·mean(ĝ ⊙ x̂))`, `dγ = Σ_rows g ⊙ x̂`,
//! `dβ = Σ_rows g`; the parameter sums are taken per fixed block of rows and added in order,
//! so they do not depend on the thread count.

use candle::{CpuStorage, CustomOp3, DType, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use super::custom::{contiguous, with_cpu_slice};

/// Rows per block of the parallel passes.
const BLOCK: usize = 64;

/// `(x − mean) / √(var + eps) · weight + bias` over the last dimension, differentiable in all
/// three (f32 and f64 on the CPU).
///
/// # Shapes
/// `x`: `[.., n]`, `weight`, `bias`: `[n]` → `[.., n]`.
///
/// # Errors
/// On mismatched shapes, dtypes other than f32 and f64, or a device other than the CPU.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> candle::Result<Tensor> {
    let n = x.dim(candle::D::Minus1)?;
    if n == 0 || weight.dims() != [n] || bias.dims() != [n] {
        candle::bail!(
            "layer_norm: input {:?}, weight {:?}, bias {:?}",
            x.dims(),
            weight.dims(),
            bias.dims()
        )
    }
    x.contiguous()?.apply_op3(&weight.contiguous()?, &bias.contiguous()?, LayerNormOp { eps })
}

struct LayerNormOp {
    eps: f64,
}

/// The element types of the op.
trait Norm: WithDType + Send + Sync {
    fn rows(x: &[Self], out: &mut [Self], gamma: &[Self], beta: &[Self], eps: f64);
}

impl Norm for f32 {
    fn rows(x: &[f32], out: &mut [f32], gamma: &[f32], beta: &[f32], eps: f64) {
        out.par_chunks_mut(gamma.len() * BLOCK).zip(x.par_chunks(gamma.len() * BLOCK)).for_each(
            |(o, x)| depthkit_kernels::norm::layer_norm_rows(x, o, gamma, beta, eps as f32),
        )
    }
}

impl Norm for f64 {
    fn rows(x: &[f64], out: &mut [f64], gamma: &[f64], beta: &[f64], eps: f64) {
        let n = gamma.len();
        out.par_chunks_mut(n).zip(x.par_chunks(n)).for_each(|(o, x)| {
            let mean = x.iter().sum::<f64>() / n as f64;
            let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n as f64;
            let r = 1.0 / (var + eps).sqrt();
            for (((o, &x), &g), &b) in o.iter_mut().zip(x).zip(gamma).zip(beta) {
                *o = (x - mean) * r * g + b;
            }
        })
    }
}

/// The three gradients, `(dx, dγ, dβ)`.
fn backward<T: WithDType + Send + Sync>(
    x: &[T],
    gamma: &[T],
    g: &[T],
    eps: f64,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let n = gamma.len();
    let mut dx = vec![T::zero(); x.len()];
    let partials: Vec<(Vec<f64>, Vec<f64>)> = dx
        .par_chunks_mut(n * BLOCK)
        .zip(x.par_chunks(n * BLOCK).zip(g.par_chunks(n * BLOCK)))
        .map(|(dxb, (xb, gb))| {
            let (mut dgam, mut dbet) = (vec![0f64; n], vec![0f64; n]);
            let mut xh = vec![0f64; n];
            for ((dx, x), g) in
                dxb.chunks_exact_mut(n).zip(xb.chunks_exact(n)).zip(gb.chunks_exact(n))
            {
                let mean = x.iter().map(|v| v.to_f64()).sum::<f64>() / n as f64;
                let var = x.iter().map(|v| (v.to_f64() - mean).powi(2)).sum::<f64>() / n as f64;
                let r = 1.0 / (var + eps).sqrt();
                let (mut m1, mut m2) = (0f64, 0f64);
                for (j, (xv, gv)) in x.iter().zip(g).enumerate() {
                    let (xhat, gv) = ((xv.to_f64() - mean) * r, gv.to_f64());
                    xh[j] = xhat;
                    dgam[j] += gv * xhat;
                    dbet[j] += gv;
                    let gh = gv * gamma[j].to_f64();
                    m1 += gh;
                    m2 += gh * xhat;
                }
                let (m1, m2) = (m1 / n as f64, m2 / n as f64);
                for (j, (d, gv)) in dx.iter_mut().zip(g).enumerate() {
                    let gh = gv.to_f64() * gamma[j].to_f64();
                    *d = T::from_f64(r * (gh - m1 - xh[j] * m2));
                }
            }
            (dgam, dbet)
        })
        .collect();
    let (mut dgam, mut dbet) = (vec![0f64; n], vec![0f64; n]);
    for (pg, pb) in &partials {
        dgam.iter_mut().zip(pg).for_each(|(a, b)| *a += b);
        dbet.iter_mut().zip(pb).for_each(|(a, b)| *a += b);
    }
    let back = |v: Vec<f64>| v.into_iter().map(T::from_f64).collect();
    (dx, back(dgam), back(dbet))
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "depthkit-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        fn run<T: Norm>(
            x: &[T],
            l1: &Layout,
            w: &[T],
            l2: &Layout,
            b: &[T],
            l3: &Layout,
            eps: f64,
        ) -> candle::Result<Vec<T>> {
            let x = contiguous(x, l1, "layer_norm", "input")?;
            let w = contiguous(w, l2, "layer_norm", "weight")?;
            let b = contiguous(b, l3, "layer_norm", "bias")?;
            let mut out = vec![T::zero(); x.len()];
            T::rows(x, &mut out, w, b, eps);
            Ok(out)
        }
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(w), CpuStorage::F32(b)) => {
                CpuStorage::F32(run(x, l1, w, l2, b, l3, self.eps)?)
            }
            (CpuStorage::F64(x), CpuStorage::F64(w), CpuStorage::F64(b)) => {
                CpuStorage::F64(run(x, l1, w, l2, b, l3, self.eps)?)
            }
            _ => candle::bail!("layer_norm: f32 or f64 operands of one dtype only"),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let _s = crate::ops::profile::scope("bwd: layer norm", 0.0);
        let (xc, wc, g) = (x.contiguous()?, w.contiguous()?, grad.contiguous()?);
        macro_rules! run {
            ($t:ty) => {{
                let (dx, dw, db) = with_cpu_slice(&xc, |xs: &[$t]| {
                    with_cpu_slice(&wc, |ws: &[$t]| {
                        with_cpu_slice(&g, |gs: &[$t]| backward(xs, ws, gs, self.eps))
                    })
                })???;
                (
                    Tensor::from_vec(dx, x.dims(), x.device())?,
                    Tensor::from_vec(dw, w.dims(), w.device())?,
                    Tensor::from_vec(db, b.dims(), b.device())?,
                )
            }};
        }
        let (dx, dw, db) = match x.dtype() {
            DType::F32 => run!(f32),
            DType::F64 => run!(f64),
            dt => candle::bail!("layer_norm: no gradient for {dt:?}"),
        };
        Ok((x.track_op().then_some(dx), w.track_op().then_some(dw), b.track_op().then_some(db)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::{Var, D};

    fn rand(shape: &[usize], seed: u64, offset: f64) -> Tensor {
        crate::ops::test_rand::uniform(shape, seed, DType::F64, |u| u * 2.0 - 1.0 + offset)
    }

    fn max_rel(a: &Tensor, b: &Tensor) -> f64 {
        let a = a.to_dtype(DType::F64).unwrap();
        let d = (&a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
        d / b.abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap()
    }

    #[test]
    fn gradients_match_the_f64_composition() {
        // 131 rows (three blocks, the last partial) of 37, a mean large against the spread.
        let x = rand(&[131, 37], 1, 3.0);
        let (w, b, up) = (rand(&[37], 2, 0.5), rand(&[37], 3, 0.0), rand(&[131, 37], 4, 0.0));
        let eps = 1e-6;
        let vars = [&x, &w, &b].map(|t| Var::from_tensor(t).unwrap());
        let mean = vars[0].mean_keepdim(D::Minus1).unwrap();
        let c = vars[0].broadcast_sub(&mean).unwrap();
        let var = c.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
        let want_y = c.broadcast_div(&(var + eps).unwrap().sqrt().unwrap()).unwrap();
        let want_y = want_y.broadcast_mul(&vars[1]).unwrap().broadcast_add(&vars[2]).unwrap();
        let want = (&want_y * &up).unwrap().sum_all().unwrap().backward().unwrap();
        for dtype in [DType::F64, DType::F32] {
            let ours = [&x, &w, &b].map(|t| Var::from_tensor(&t.to_dtype(dtype).unwrap()).unwrap());
            let y = layer_norm(&ours[0], &ours[1], &ours[2], eps).unwrap();
            let g = (&y * up.to_dtype(dtype).unwrap()).unwrap().sum_all().unwrap();
            let g = g.backward().unwrap();
            let tol = if dtype == DType::F64 { 1e-12 } else { 2e-6 };
            let e = max_rel(&y, &want_y);
            assert!(e < tol, "{dtype:?} forward {e:e}");
            for (name, o, t) in [("x", 0, 0), ("weight", 1, 1), ("bias", 2, 2)] {
                let e = max_rel(g.get(&ours[o]).unwrap(), want.get(&vars[t]).unwrap());
                assert!(e < tol, "{dtype:?} d{name}: relative error {e:e}");
            }
        }
        assert!(layer_norm(&x, &w.narrow(0, 0, 36).unwrap(), &b, eps).is_err());
    }
}
