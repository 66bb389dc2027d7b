//! BatchNorm in training mode as one custom op with its own gradient.
//!
//! candle's `BatchNorm::forward_train` is a dozen tensor ops (transpose, copy, mean, subtract,
//! square, mean, add, sqrt, divide, multiply, add, transpose back), and its backward twice as
//! many, each a pass over the activation and a fresh allocation; the result is a transposed view
//! that the next convolution copies again. Here the forward is two reading passes (per-channel
//! mean, then the variance about it) and one writing pass; the backward is one reading pass (the
//! per-channel sums of `dy` and `dy · (x − mean)`) and one writing pass.
//!
//! For an input `x [b, c, …]` with `n = b · ∏…` values per channel:
//! - `mean_c = Σ x / n`, `var_c = Σ (x − mean_c)² / n` (biased, as normalisation uses; the sums
//!   in f64 over f32 blocks), `invstd_c = 1 / √(var_c + eps)`;
//! - `y = (x − mean_c) · invstd_c · γ_c + β_c`;
//! - backward, with `g = ∂L/∂y`: `∂β_c = Σ g`, `∂γ_c = invstd_c · Σ g · (x − mean_c)`,
//!   `∂x = γ_c · invstd_c · (g − ∂β_c / n − (x − mean_c) · invstd_c · ∂γ_c / n)`.
//!
//! A ReLU after the normalisation can be part of the op (ResNet's `bn → relu`): the backward
//! then zeroes the gradient where the output is 0 before the sums.
//!
//! The running statistics are the caller's (see [`batch_norm_train`]): PyTorch updates them
//! with the unbiased variance, `var_c · n / (n − 1)`.

use std::sync::{Arc, OnceLock};

use candle::{CpuStorage, CustomOp3, DType, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::profile;

/// The batch statistics of one [`batch_norm_train`] call, per channel.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchStats {
    /// Mean over the batch and the spatial positions.
    pub mean: Vec<f32>,
    /// Biased variance (divided by `n`).
    pub var: Vec<f32>,
    /// Values per channel, `n`.
    pub count: usize,
}

/// BatchNorm of `x [b, c, …]` with batch statistics, then a ReLU if `relu`, differentiable in
/// `x`, `gamma` and `beta` (the ReLU's gradient is PyTorch's: zero where the output is 0).
///
/// Returns `None` where the fused op does not apply (not an f32 tensor on the CPU, or
/// `DEPTHKIT_BATCHNORM=candle` in the environment, for before/after comparisons), so the
/// caller can fall back to candle's ops; otherwise the normalised output (contiguous, the shape
/// of `x`) and the batch statistics for the running averages.
///
/// # Errors
/// If `x` has fewer than two dimensions, `gamma` or `beta` is not `[c]`, or a channel has no
/// values.
pub fn batch_norm_train(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
    relu: bool,
) -> candle::Result<Option<(Tensor, BatchStats)>> {
    if !x.device().is_cpu() || x.dtype() != DType::F32 || forced_candle() {
        return Ok(None);
    }
    if x.rank() < 2 {
        candle::bail!("batch-norm input must have at least two dimensions, got {:?}", x.shape());
    }
    let c = x.dim(1)?;
    for (name, t) in [("weight", gamma), ("bias", beta)] {
        if t.dims() != [c] {
            candle::bail!("batch-norm {name} must be [{c}], got {:?}", t.shape());
        }
    }
    let n = x.elem_count() / c.max(1);
    if n == 0 {
        candle::bail!("batch-norm input {:?} has no values per channel", x.shape());
    }
    let op = BatchNormTrain { eps, relu, stats: Arc::new(OnceLock::new()) };
    let stats = Arc::clone(&op.stats);
    let gamma = gamma.to_dtype(DType::F32)?.contiguous()?;
    let beta = beta.to_dtype(DType::F32)?.contiguous()?;
    let y = x.contiguous()?.apply_op3(&gamma, &beta, op)?;
    let s = stats.get().ok_or_else(|| candle::Error::Msg("batch-norm ran no forward".into()))?;
    Ok(Some((y, BatchStats { mean: s.mean.clone(), var: s.var.clone(), count: n })))
}

fn forced_candle() -> bool {
    depthkit_kernels::switches::switches().candle_batchnorm
}

/// What the forward pass leaves for the backward.
#[derive(Debug)]
struct Saved {
    mean: Vec<f32>,
    var: Vec<f32>,
    invstd: Vec<f32>,
}

/// `(x, gamma, beta) -> y`; see the [module docs](self).
struct BatchNormTrain {
    eps: f64,
    relu: bool,
    stats: Arc<OnceLock<Saved>>,
}

fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle::Result<&'a [f32]> {
    super::custom::contiguous(s.as_slice::<f32>()?, l, "batch-norm", what)
}

/// `(b, c, plane)` of a `[b, c, …]` layout.
fn split_dims(l: &Layout) -> (usize, usize, usize) {
    let d = l.dims();
    let plane = d[2..].iter().product::<usize>();
    (d[0], d[1], plane)
}

/// Sum of a slice in eight f32 lanes per block of 1024, blocks added in f64.
fn sum_f64(v: &[f32]) -> f64 {
    v.chunks(1024)
        .map(|block| {
            let mut acc = [0f32; 8];
            let mut it = block.chunks_exact(8);
            for ch in &mut it {
                for k in 0..8 {
                    acc[k] += ch[k];
                }
            }
            let tail: f32 = it.remainder().iter().sum();
            (acc.iter().sum::<f32>() + tail) as f64
        })
        .sum()
}

/// `Σ (v − m)²` like [`sum_f64`].
fn sum_sq_dev_f64(v: &[f32], m: f32) -> f64 {
    v.chunks(1024)
        .map(|block| {
            let mut acc = [0f32; 8];
            let mut it = block.chunks_exact(8);
            for ch in &mut it {
                for k in 0..8 {
                    let d = ch[k] - m;
                    acc[k] += d * d;
                }
            }
            let tail: f32 = it.remainder().iter().map(|&x| (x - m) * (x - m)).sum();
            (acc.iter().sum::<f32>() + tail) as f64
        })
        .sum()
}

/// `(Σ g, Σ g · (x − m))` like [`sum_f64`].
fn sums_grad_f64(g: &[f32], x: &[f32], m: f32) -> (f64, f64) {
    let (mut s0, mut s1) = (0f64, 0f64);
    for (gb, xb) in g.chunks(1024).zip(x.chunks(1024)) {
        let (mut a0, mut a1) = ([0f32; 8], [0f32; 8]);
        let (mut gi, mut xi) = (gb.chunks_exact(8), xb.chunks_exact(8));
        for (gc, xc) in (&mut gi).zip(&mut xi) {
            for k in 0..8 {
                a0[k] += gc[k];
                a1[k] += gc[k] * (xc[k] - m);
            }
        }
        let (mut t0, mut t1) = (0f32, 0f32);
        for (&gv, &xv) in gi.remainder().iter().zip(xi.remainder()) {
            t0 += gv;
            t1 += gv * (xv - m);
        }
        s0 += (a0.iter().sum::<f32>() + t0) as f64;
        s1 += (a1.iter().sum::<f32>() + t1) as f64;
    }
    (s0, s1)
}

/// `out = a · u + k · v + k0` per channel, planes in parallel (`v` is `x`, `u` the gradient or
/// `x` alone, then `k` unused); with `relu` (only without `v`) the result is clamped at 0.
fn affine_planes(
    out: &mut [f32],
    u: &[f32],
    v: Option<&[f32]>,
    c: usize,
    plane: usize,
    coef: &[(f32, f32, f32)],
    relu: bool,
) {
    out.par_chunks_mut(plane).enumerate().for_each(|(i, o)| {
        let (a, k, k0) = coef[i % c];
        let us = &u[i * plane..(i + 1) * plane];
        match v {
            Some(v) => {
                let vs = &v[i * plane..(i + 1) * plane];
                for ((o, &uu), &vv) in o.iter_mut().zip(us).zip(vs) {
                    *o = a * uu + (k * vv + k0);
                }
            }
            None if relu => {
                for (o, &uu) in o.iter_mut().zip(us) {
                    *o = (a * uu + k0).max(0.0);
                }
            }
            None => {
                for (o, &uu) in o.iter_mut().zip(us) {
                    *o = a * uu + k0;
                }
            }
        }
    });
}

impl CustomOp3 for BatchNormTrain {
    fn name(&self) -> &'static str {
        "batch-norm-train"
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
        let _s = profile::scope("batchnorm.fwd (train)", 0.0);
        let x = f32_slice(s1, l1, "input")?;
        let gamma = f32_slice(s2, l2, "weight")?;
        let beta = f32_slice(s3, l3, "bias")?;
        let (b, c, plane) = split_dims(l1);
        let n = (b * plane) as f64;
        let planes = |ci: usize| (0..b).map(move |bi| &x[(bi * c + ci) * plane..][..plane]);
        let moments: Vec<(f32, f32)> = (0..c)
            .into_par_iter()
            .map(|ci| {
                let mean = (planes(ci).map(sum_f64).sum::<f64>() / n) as f32;
                let var = planes(ci).map(|p| sum_sq_dev_f64(p, mean)).sum::<f64>() / n;
                (mean, var as f32)
            })
            .collect();
        let mean: Vec<f32> = moments.iter().map(|m| m.0).collect();
        let var: Vec<f32> = moments.iter().map(|m| m.1).collect();
        let invstd: Vec<f32> =
            var.iter().map(|&v| (1.0 / (v as f64 + self.eps).sqrt()) as f32).collect();
        let coef: Vec<(f32, f32, f32)> = (0..c)
            .map(|ci| {
                let a = gamma[ci] * invstd[ci];
                (a, 0.0, beta[ci] - mean[ci] * a)
            })
            .collect();
        let mut y = vec![0f32; x.len()];
        affine_planes(&mut y, x, None, c, plane, &coef, self.relu);
        self.stats
            .set(Saved { mean, var, invstd })
            .map_err(|_| candle::Error::Msg("batch-norm op ran twice".into()))?;
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let saved = self
            .stats
            .get()
            .ok_or_else(|| candle::Error::Msg("batch-norm backward before forward".into()))?;
        let sums = Arc::new(OnceLock::new());
        let op = BatchNormBackward {
            mean: saved.mean.clone(),
            invstd: saved.invstd.clone(),
            gamma: gamma.to_vec1::<f32>()?,
            relu: self.relu,
            sums: Arc::clone(&sums),
        };
        let dx = x.apply_op3_no_bwd(&grad.contiguous()?, &res.contiguous()?, &op)?;
        let (dgamma, dbeta): &(Vec<f32>, Vec<f32>) = sums
            .get()
            .ok_or_else(|| candle::Error::Msg("batch-norm backward ran no pass".into()))?;
        let c = dgamma.len();
        let dgamma = Tensor::from_vec(dgamma.clone(), c, x.device())?;
        let dbeta = Tensor::from_vec(dbeta.clone(), c, x.device())?;
        Ok((Some(dx), Some(dgamma), Some(dbeta)))
    }
}

/// `(x, grad_y) -> grad_x`, leaving `(∂γ, ∂β)` in `sums`.
struct BatchNormBackward {
    mean: Vec<f32>,
    invstd: Vec<f32>,
    gamma: Vec<f32>,
    /// The forward ended in a ReLU: zero the gradient where its output `y` is 0 first.
    relu: bool,
    sums: Arc<OnceLock<(Vec<f32>, Vec<f32>)>>,
}

impl BatchNormBackward {
    /// `∂x` from the input and the gradient before the ReLU; leaves `(∂γ, ∂β)` in `sums`.
    fn run(&self, x: &[f32], g: &[f32], l1: &Layout) -> candle::Result<(CpuStorage, Shape)> {
        let (b, c, plane) = split_dims(l1);
        let n = (b * plane) as f64;
        let sums: Vec<(f64, f64)> = (0..c)
            .into_par_iter()
            .map(|ci| {
                (0..b).fold((0f64, 0f64), |(s0, s1), bi| {
                    let at = (bi * c + ci) * plane;
                    let (a, b) =
                        sums_grad_f64(&g[at..at + plane], &x[at..at + plane], self.mean[ci]);
                    (s0 + a, s1 + b)
                })
            })
            .collect();
        let dbeta: Vec<f32> = sums.iter().map(|s| s.0 as f32).collect();
        let dgamma: Vec<f32> =
            sums.iter().zip(&self.invstd).map(|(s, &is)| (s.1 * is as f64) as f32).collect();
        // ∂x = a·g + k·x + k0 with a = γ·invstd, k = −a·invstd·∂γ/n, k0 = −a·∂β/n − k·mean.
        let coef: Vec<(f32, f32, f32)> = (0..c)
            .map(|ci| {
                let a = self.gamma[ci] as f64 * self.invstd[ci] as f64;
                let k = -a * self.invstd[ci] as f64 * dgamma[ci] as f64 / n;
                let k0 = -a * dbeta[ci] as f64 / n - k * self.mean[ci] as f64;
                (a as f32, k as f32, k0 as f32)
            })
            .collect();
        let mut dx = vec![0f32; x.len()];
        affine_planes(&mut dx, g, Some(x), c, plane, &coef, false);
        self.sums
            .set((dgamma, dbeta))
            .map_err(|_| candle::Error::Msg("batch-norm backward ran twice".into()))?;
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

fn same_dims(l1: &Layout, l2: &Layout, what: &str) -> candle::Result<()> {
    if l1.dims() != l2.dims() {
        candle::bail!("batch-norm backward: {what} {:?} for input {:?}", l2.dims(), l1.dims());
    }
    Ok(())
}

/// `(x, grad_y, y) -> grad_x`; `y` (the forward's output) is read only after a fused ReLU.
impl CustomOp3 for BatchNormBackward {
    fn name(&self) -> &'static str {
        "batch-norm-train-bwd"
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
        let _s = profile::scope("batchnorm.bwd (train)", 0.0);
        let x = f32_slice(s1, l1, "input")?;
        let g = f32_slice(s2, l2, "output gradient")?;
        same_dims(l1, l2, "gradient")?;
        if !self.relu {
            return self.run(x, g, l1);
        }
        let y = f32_slice(s3, l3, "output")?;
        same_dims(l1, l3, "output")?;
        let mut masked = vec![0f32; g.len()];
        masked
            .par_chunks_mut(1 << 16)
            .zip(g.par_chunks(1 << 16))
            .zip(y.par_chunks(1 << 16))
            .for_each(|((m, g), y)| {
                for ((m, &g), &y) in m.iter_mut().zip(g).zip(y) {
                    *m = if y > 0.0 { g } else { 0.0 };
                }
            });
        self.run(x, &masked, l1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::{Device, Var};

    fn rand(shape: &[usize], seed: u64, scale: f32, shift: f32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..shape.iter().product::<usize>())
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * scale + shift
            })
            .collect()
    }

    fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
        let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let den = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-12);
        a.iter().zip(&b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / den
    }

    /// The same BatchNorm from candle's ops (f64, as a reference).
    fn reference(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Tensor {
        let c = x.dim(1).unwrap();
        let mut dims = vec![1; x.rank()];
        dims[1] = c;
        let axes: Vec<usize> = (0..x.rank()).filter(|&d| d != 1).collect();
        let mean = x.mean_keepdim(axes.clone()).unwrap();
        let xc = x.broadcast_sub(&mean).unwrap();
        let var = xc.sqr().unwrap().mean_keepdim(axes).unwrap();
        let xhat = xc.broadcast_div(&(var + eps).unwrap().sqrt().unwrap()).unwrap();
        xhat.broadcast_mul(&gamma.reshape(dims.clone()).unwrap())
            .unwrap()
            .broadcast_add(&beta.reshape(dims).unwrap())
            .unwrap()
    }

    #[test]
    fn forward_stats_and_gradients_match_candle_in_f64() {
        let dev = Device::Cpu;
        let cases = [(vec![3usize, 5, 7, 9], 1u64), (vec![2, 4, 33, 31], 2), (vec![4, 3, 1, 1], 3)];
        for ((shape, seed), relu) in cases.iter().flat_map(|c| [(c, false), (c, true)]) {
            let (shape, seed) = (shape.clone(), *seed);
            let c = shape[1];
            let xv = rand(&shape, seed, 4.0, 1.5);
            let gv = rand(&[c], seed + 10, 1.0, 1.0);
            let bv = rand(&[c], seed + 20, 1.0, 0.0);
            let wv = rand(&shape, seed + 30, 2.0, 0.0);
            let x = Var::from_vec(xv.clone(), shape.as_slice(), &dev).unwrap();
            let gamma = Var::from_vec(gv.clone(), c, &dev).unwrap();
            let beta = Var::from_vec(bv.clone(), c, &dev).unwrap();
            let w = Tensor::from_vec(wv.clone(), shape.as_slice(), &dev).unwrap();
            let (y, stats) = batch_norm_train(&x, &gamma, &beta, 1e-5, relu).unwrap().unwrap();
            let loss = (&y * &w).unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();

            let f64v = |v: &[f32], s: &[usize]| {
                Var::from_vec(v.iter().map(|&a| a as f64).collect::<Vec<_>>(), s, &dev).unwrap()
            };
            let (x64, g64, b64) = (f64v(&xv, &shape), f64v(&gv, &[c]), f64v(&bv, &[c]));
            let w64 = w.to_dtype(DType::F64).unwrap();
            let mut y64 = reference(&x64, &g64, &b64, 1e-5);
            if relu {
                y64 = y64.relu().unwrap();
            }
            let grads64 = (&y64 * &w64).unwrap().sum_all().unwrap().backward().unwrap();
            let to32 = |t: &Tensor| t.to_dtype(DType::F32).unwrap();
            assert!(max_rel(&y, &to32(&y64)) < 2e-6, "{shape:?} relu {relu}: forward");
            for (name, a, b) in [("x", &x, &x64), ("gamma", &gamma, &g64), ("beta", &beta, &b64)] {
                let e = max_rel(grads.get(a).unwrap(), &to32(grads64.get(b).unwrap()));
                assert!(e < 1e-5, "{shape:?} relu {relu}: grad {name}: {e}");
            }
            let axes: Vec<usize> = (0..4).filter(|&d| d != 1).collect();
            let mean64 = x64.mean_keepdim(axes.clone()).unwrap();
            let var64 =
                x64.broadcast_sub(&mean64).unwrap().sqr().unwrap().mean_keepdim(axes).unwrap();
            let close = |a: &[f32], b: &Tensor| {
                let b = b.flatten_all().unwrap().to_vec1::<f64>().unwrap();
                a.iter().zip(&b).all(|(x, y)| (*x as f64 - y).abs() <= 1e-5 * y.abs().max(1.0))
            };
            assert!(close(&stats.mean, &mean64) && close(&stats.var, &var64), "{shape:?} stats");
            assert_eq!(stats.count, shape[0] * shape[2] * shape[3]);
        }
    }

    #[test]
    fn bad_shapes_are_errors_and_other_dtypes_fall_back() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((2, 3, 4, 4), DType::F32, &dev).unwrap();
        let g = Tensor::ones(3, DType::F32, &dev).unwrap();
        let bad = Tensor::ones(4, DType::F32, &dev).unwrap();
        assert!(batch_norm_train(&x, &bad, &g, 1e-5, false).is_err());
        assert!(batch_norm_train(&x.flatten_all().unwrap(), &g, &g, 1e-5, false).is_err());
        let x64 = x.to_dtype(DType::F64).unwrap();
        assert!(batch_norm_train(&x64, &g, &g, 1e-5, false).unwrap().is_none());
        // A constant input normalises to beta (variance 0, eps keeps it finite).
        let (y, _) = batch_norm_train(&x, &g, &g, 1e-5, true).unwrap().unwrap();
        assert!(y.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|&v| v == 1.0));
    }
}
