//! Residual joins as single ops with their backwards: a ResNet block's `relu(y + shortcut)`
//! ([`add_relu`]), a transformer layer's LayerScale join `residual + scale ⊙ y`
//! ([`scaled_residual`]), and the plain [`relu`] of a pre-activation residual unit.
//!
//! As two candle ops the forward makes two passes and the backward about ten: candle's ReLU
//! gradient compares its input with a fresh zero tensor, converts the mask to floats and
//! multiplies, then the sum's gradient is added to a fresh zero tensor for each of the two
//! inputs. Here the forward is one pass and the backward one masked copy, shared by both
//! inputs. The gradient flows where the output is positive, as PyTorch's ReLU backward has it
//! (`threshold_backward`: none at exactly 0, where candle's passes it); a NaN sum gives 0, as
//! candle's `relu` and depthkit's fused BatchNorm + ReLU do.

use candle::backend::BackendStorage;
use candle::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Device, Layout, Shape, Tensor, WithDType,
};
use rayon::prelude::*;

use super::matmul::with_cpu_slice;

/// Values per parallel task.
const CHUNK: usize = 1 << 15;

/// `relu(a + b)` for two tensors of the same shape, differentiable in both.
///
/// f32 and f64 CPU tensors take the fused op; anything else (other devices, dtypes, or
/// `DEPTHKIT_CONV=candle`) falls back to candle's `(a + b).relu()`.
///
/// # Errors
/// If the shapes differ.
pub fn add_relu(a: &Tensor, b: &Tensor) -> candle::Result<Tensor> {
    if a.dims() != b.dims() {
        candle::bail!("add_relu: shapes {:?} and {:?} differ", a.dims(), b.dims())
    }
    let fused = matches!(a.device(), Device::Cpu)
        && a.dtype() == b.dtype()
        && matches!(a.dtype(), DType::F32 | DType::F64)
        && !super::conv::forced_candle();
    if !fused {
        return (a + b)?.relu();
    }
    a.contiguous()?.apply_op2(&b.contiguous()?, AddRelu)
}

struct AddRelu;

/// `f(a[i], b[i])` for every `i`, in parallel chunks.
fn zip_map<T: WithDType>(a: &[T], b: &[T], f: impl Fn(T, T) -> T + Sync) -> Vec<T> {
    let mut out = vec![T::zero(); a.len()];
    out.par_chunks_mut(CHUNK)
        .zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK)))
        .for_each(|(o, (a, b))| o.iter_mut().zip(a).zip(b).for_each(|((o, &x), &y)| *o = f(x, y)));
    out
}

/// The forward: `max(a + b, 0)` (0 for a NaN sum).
fn add_relu_slices<T: WithDType>(a: &[T], b: &[T]) -> Vec<T> {
    zip_map(a, b, |x, y| {
        let s = x + y;
        if s > T::zero() {
            s
        } else {
            T::zero()
        }
    })
}

/// The backward: the output gradient where the output is positive.
fn masked<T: WithDType>(out: &[T], grad: &[T]) -> Vec<T> {
    zip_map(out, grad, |o, d| if o > T::zero() { d } else { T::zero() })
}

/// The output gradient where the ReLU's output `res` is positive, as a tensor.
fn masked_gradient(res: &Tensor, grad: &Tensor, op: &str) -> candle::Result<Tensor> {
    fn typed<T: WithDType>(res: &Tensor, grad: &Tensor) -> candle::Result<Tensor> {
        let g = with_cpu_slice::<T, _>(res, |o| with_cpu_slice::<T, _>(grad, |d| masked(o, d)))??;
        Tensor::from_vec(g, res.shape(), res.device())
    }
    let (res, grad) = (res.contiguous()?, grad.contiguous()?);
    match res.dtype() {
        DType::F32 => typed::<f32>(&res, &grad),
        DType::F64 => typed::<f64>(&res, &grad),
        d => candle::bail!("{op}: gradient of {d:?}"),
    }
}

impl CustomOp2 for AddRelu {
    fn name(&self) -> &'static str {
        "add-relu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() {
            candle::bail!("add_relu: shapes {:?} and {:?} differ", l1.dims(), l2.dims())
        }
        use super::custom::contiguous as c;
        let out = match (s1, s2) {
            (CpuStorage::F32(a), CpuStorage::F32(b)) => CpuStorage::F32(add_relu_slices(
                c(a, l1, "add_relu", "input")?,
                c(b, l2, "add_relu", "input")?,
            )),
            (CpuStorage::F64(a), CpuStorage::F64(b)) => CpuStorage::F64(add_relu_slices(
                c(a, l1, "add_relu", "input")?,
                c(b, l2, "add_relu", "input")?,
            )),
            (a, b) => candle::bail!("add_relu: dtypes {:?} and {:?}", a.dtype(), b.dtype()),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>)> {
        if !a.track_op() && !b.track_op() {
            return Ok((None, None));
        }
        let g = masked_gradient(res, grad, "add_relu")?;
        let ga = a.track_op().then(|| g.clone());
        Ok((ga, b.track_op().then_some(g)))
    }
}

/// `max(x, 0)` with PyTorch's gradient: none where the output is 0 (candle's `relu` passes
/// it at exactly 0), and one pass backward instead of candle's comparison with a fresh zero
/// tensor, conversion and product. A NaN gives 0, as candle's `relu` does. f32 and f64 CPU
/// tensors take the op; anything else, candle's `relu`.
///
/// # Errors
/// On a failed copy to contiguous memory.
pub fn relu(x: &Tensor) -> candle::Result<Tensor> {
    let fused = matches!(x.device(), Device::Cpu) && matches!(x.dtype(), DType::F32 | DType::F64);
    if !fused {
        return x.relu();
    }
    x.contiguous()?.apply_op1(Relu)
}

struct Relu;

fn relu_slice<T: WithDType>(x: &[T]) -> Vec<T> {
    zip_map(x, x, |x, _| if x > T::zero() { x } else { T::zero() })
}

impl CustomOp1 for Relu {
    fn name(&self) -> &'static str {
        "relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle::Result<(CpuStorage, Shape)> {
        use super::custom::contiguous as c;
        let out = match s {
            CpuStorage::F32(x) => CpuStorage::F32(relu_slice(c(x, l, "relu", "input")?)),
            CpuStorage::F64(x) => CpuStorage::F64(relu_slice(c(x, l, "relu", "input")?)),
            x => candle::bail!("relu: dtype {:?}", x.dtype()),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> candle::Result<Option<Tensor>> {
        let g = masked_gradient(res, grad, "relu")?;
        Ok(Some(g))
    }
}

/// `residual + scale ⊙ y`, `scale` broadcast along the last axis (DINOv2's LayerScale and
/// residual add), differentiable in all three.
///
/// As candle ops the backward broadcasts `scale` to `y`'s shape, gives that view and the
/// product a zero-filled gradient each, and sums `scale`'s gradient on one thread through
/// strided reads: half a second of a V2-Small 518² batch-2 step on 2 cores. Here the forward
/// is one pass and the backward one pass for `y` and one parallel column sum for `scale`;
/// `residual`'s gradient is the output's. The forward rounds like the two separate ops
/// (`y·s`, then `+ r`), so it equals candle's and PyTorch's bit for bit. f32 and f64 CPU
/// tensors take the op; anything else, candle's ops.
///
/// # Shapes
/// `y`, `residual`: `[.., C]` (the same), `scale`: `[C]` → `[.., C]`.
///
/// # Errors
/// If the shapes or dtypes disagree.
pub fn scaled_residual(y: &Tensor, scale: &Tensor, residual: &Tensor) -> candle::Result<Tensor> {
    let c = y.dim(candle::D::Minus1)?;
    if y.dims() != residual.dims() || scale.dims() != [c] {
        candle::bail!(
            "scaled_residual: y {:?}, scale {:?}, residual {:?}",
            y.dims(),
            scale.dims(),
            residual.dims()
        )
    }
    let fused = matches!(y.device(), Device::Cpu)
        && y.dtype() == scale.dtype()
        && y.dtype() == residual.dtype()
        && matches!(y.dtype(), DType::F32 | DType::F64);
    if !fused {
        return residual + y.broadcast_mul(scale)?;
    }
    y.contiguous()?.apply_op3(&scale.contiguous()?, &residual.contiguous()?, ScaledResidual)
}

struct ScaledResidual;

/// Rows per parallel task of the forward and of `y`'s gradient.
fn rows_per_task(c: usize) -> usize {
    (CHUNK / c.max(1)).max(1)
}

fn scaled_residual_slices<T: WithDType>(y: &[T], s: &[T], r: &[T]) -> Vec<T> {
    let c = s.len();
    let mut out = vec![T::zero(); y.len()];
    let step = rows_per_task(c) * c;
    out.par_chunks_mut(step).zip(y.par_chunks(step).zip(r.par_chunks(step))).for_each(
        |(o, (y, r))| {
            for ((o, y), r) in o.chunks_mut(c).zip(y.chunks(c)).zip(r.chunks(c)) {
                for (((o, &y), &s), &r) in o.iter_mut().zip(y).zip(s).zip(r) {
                    *o = y * s + r;
                }
            }
        },
    );
    out
}

/// `(g ⊙ s, Σ_rows g ⊙ y)`: `y`'s and `scale`'s gradients; the column sums are accumulated
/// in f64 per task and over tasks.
fn scaled_residual_grads<T: WithDType>(
    g: &[T],
    s: &[T],
    y: &[T],
    want_y: bool,
    want_s: bool,
) -> (Vec<T>, Vec<T>) {
    let c = s.len();
    let step = rows_per_task(c) * c;
    let gy = if want_y {
        let mut gy = vec![T::zero(); g.len()];
        gy.par_chunks_mut(step).zip(g.par_chunks(step)).for_each(|(o, g)| {
            for (o, g) in o.chunks_mut(c).zip(g.chunks(c)) {
                for ((o, &g), &s) in o.iter_mut().zip(g).zip(s) {
                    *o = g * s;
                }
            }
        });
        gy
    } else {
        Vec::new()
    };
    let gs = if want_s {
        let sums = g
            .par_chunks(step)
            .zip(y.par_chunks(step))
            .map(|(g, y)| {
                let mut acc = vec![0f64; c];
                for (g, y) in g.chunks(c).zip(y.chunks(c)) {
                    for ((a, &g), &y) in acc.iter_mut().zip(g).zip(y) {
                        *a += g.to_f64() * y.to_f64();
                    }
                }
                acc
            })
            .reduce(
                || vec![0f64; c],
                |mut a, b| {
                    a.iter_mut().zip(&b).for_each(|(a, b)| *a += b);
                    a
                },
            );
        sums.into_iter().map(T::from_f64).collect()
    } else {
        Vec::new()
    };
    (gy, gs)
}

impl CustomOp3 for ScaledResidual {
    fn name(&self) -> &'static str {
        "scaled-residual"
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
        use super::custom::contiguous as c;
        let n = "scaled_residual";
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(y), CpuStorage::F32(s), CpuStorage::F32(r)) => {
                CpuStorage::F32(scaled_residual_slices(
                    c(y, l1, n, "y")?,
                    c(s, l2, n, "scale")?,
                    c(r, l3, n, "residual")?,
                ))
            }
            (CpuStorage::F64(y), CpuStorage::F64(s), CpuStorage::F64(r)) => {
                CpuStorage::F64(scaled_residual_slices(
                    c(y, l1, n, "y")?,
                    c(s, l2, n, "scale")?,
                    c(r, l3, n, "residual")?,
                ))
            }
            (y, _, _) => candle::bail!("scaled_residual: dtype {:?}", y.dtype()),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        y: &Tensor,
        scale: &Tensor,
        residual: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (want_y, want_s) = (y.track_op(), scale.track_op());
        let grad = grad.contiguous()?;
        let (gy, gs) = if want_y || want_s {
            let _s = super::profile::scope("bwd: layerscale + residual", 0.0);
            let dev = y.device();
            macro_rules! grads {
                ($t:ty) => {{
                    let (gy, gs) = with_cpu_slice::<$t, _>(&grad, |g| {
                        with_cpu_slice::<$t, _>(scale, |s| {
                            with_cpu_slice::<$t, _>(y, |y| {
                                scaled_residual_grads(g, s, y, want_y, want_s)
                            })
                        })
                    })???;
                    let gy = want_y.then(|| Tensor::from_vec(gy, y.shape(), dev)).transpose()?;
                    let gs =
                        want_s.then(|| Tensor::from_vec(gs, scale.shape(), dev)).transpose()?;
                    (gy, gs)
                }};
            }
            match grad.dtype() {
                DType::F32 => grads!(f32),
                DType::F64 => grads!(f64),
                d => candle::bail!("scaled_residual: gradient of {d:?}"),
            }
        } else {
            (None, None)
        };
        Ok((gy, gs, residual.track_op().then_some(grad)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::Var;

    fn rand(shape: &[usize], seed: u64, dtype: DType) -> Tensor {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap().to_dtype(dtype).unwrap()
    }

    /// Forward and both gradients equal candle's `(a + b).relu()` (no exact zeros in random
    /// data, where the two differ by design), in f32 and f64, and one input may be constant.
    #[test]
    fn matches_candle_add_then_relu() {
        for dtype in [DType::F32, DType::F64] {
            let shape = [3, 5, 7, 9];
            let a = Var::from_tensor(&rand(&shape, 1, dtype)).unwrap();
            let b = Var::from_tensor(&rand(&shape, 2, dtype)).unwrap();
            let up = rand(&shape, 3, dtype);
            let run = |fused: bool| {
                let y = if fused {
                    add_relu(a.as_tensor(), b.as_tensor()).unwrap()
                } else {
                    (a.as_tensor() + b.as_tensor()).unwrap().relu().unwrap()
                };
                let g = (&y * &up).unwrap().sum_all().unwrap().backward().unwrap();
                let f = |t: &Tensor| t.to_dtype(DType::F64).unwrap().flatten_all().unwrap();
                let v = |t: &Tensor| f(t).to_vec1::<f64>().unwrap();
                (v(&y), v(g.get(a.as_tensor()).unwrap()), v(g.get(b.as_tensor()).unwrap()))
            };
            assert_eq!(run(true), run(false), "{dtype:?}");
        }
        // A constant shortcut: no gradient for it, the same one for the other input.
        let a = Var::from_tensor(&rand(&[2, 8], 4, DType::F32)).unwrap();
        let c = rand(&[2, 8], 5, DType::F32);
        let g = add_relu(a.as_tensor(), &c).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(g.get(&c).is_none());
        let ga = g.get(a.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let s = (a.as_tensor() + &c).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (g, s) in ga.iter().zip(&s) {
            assert_eq!(*g, if *s > 0.0 { 1.0 } else { 0.0 });
        }
        assert!(add_relu(a.as_tensor(), &rand(&[2, 7], 6, DType::F32)).is_err());
    }

    /// At a sum of exactly 0 no gradient flows (PyTorch's rule).
    #[test]
    fn no_gradient_at_zero() {
        let a = Var::from_slice(&[1f32, -1.0, 0.5], 3, &Device::Cpu).unwrap();
        let b = Tensor::from_slice(&[-1f32, 2.0, -1.0], 3, &Device::Cpu).unwrap();
        let y = add_relu(a.as_tensor(), &b).unwrap();
        assert_eq!(y.to_vec1::<f32>().unwrap(), [0.0, 1.0, 0.0]);
        let g = y.sum_all().unwrap().backward().unwrap();
        assert_eq!(g.get(a.as_tensor()).unwrap().to_vec1::<f32>().unwrap(), [0.0, 1.0, 0.0]);
    }
    /// The LayerScale join equals candle's `r + y ⊙ s` (forward and `y`'s and `r`'s
    /// gradients bit for bit; `s`'s summed in another order), in f32 and f64, with any of the
    /// three constant, and refuses mismatched shapes.
    #[test]
    fn scaled_residual_matches_candle_ops() {
        for dtype in [DType::F32, DType::F64] {
            // 300 rows of 37: several parallel tasks, the last one short.
            let (shape, c) = ([3, 100, 37], 37);
            let y = Var::from_tensor(&rand(&shape, 11, dtype)).unwrap();
            let s = Var::from_tensor(&rand(&[c], 12, dtype)).unwrap();
            let r = Var::from_tensor(&rand(&shape, 13, dtype)).unwrap();
            let up = rand(&shape, 14, dtype);
            let run = |fused: bool| {
                let (yt, st, rt) = (y.as_tensor(), s.as_tensor(), r.as_tensor());
                let out = if fused {
                    scaled_residual(yt, st, rt).unwrap()
                } else {
                    (rt + yt.broadcast_mul(st).unwrap()).unwrap()
                };
                let g = (&out * &up).unwrap().sum_all().unwrap().backward().unwrap();
                let v = |t: &Tensor| {
                    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap()
                };
                (v(&out), v(g.get(yt).unwrap()), v(g.get(st).unwrap()), v(g.get(rt).unwrap()))
            };
            let (ours, theirs) = (run(true), run(false));
            assert_eq!(ours.0, theirs.0, "{dtype:?} forward");
            assert_eq!(ours.1, theirs.1, "{dtype:?} y's gradient");
            assert_eq!(ours.3, theirs.3, "{dtype:?} residual's gradient");
            let tol = if dtype == DType::F64 { 1e-13 } else { 1e-5 };
            for (a, b) in ours.2.iter().zip(&theirs.2) {
                assert!((a - b).abs() <= tol * b.abs().max(1.0), "{dtype:?} scale: {a} vs {b}");
            }
        }
        // Constant scale and residual: only y gets a gradient.
        let y = Var::from_tensor(&rand(&[4, 6], 15, DType::F32)).unwrap();
        let (s, r) = (rand(&[6], 16, DType::F32), rand(&[4, 6], 17, DType::F32));
        let g = scaled_residual(y.as_tensor(), &s, &r).unwrap().sum_all().unwrap().backward();
        let g = g.unwrap();
        assert!(g.get(&s).is_none() && g.get(&r).is_none());
        let want = s.broadcast_as((4, 6)).unwrap().flatten_all().unwrap().to_vec1::<f32>();
        let got = g.get(y.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>();
        assert_eq!(got.unwrap(), want.unwrap());
        assert!(scaled_residual(y.as_tensor(), &rand(&[5], 18, DType::F32), &r).is_err());
        assert!(scaled_residual(y.as_tensor(), &s, &rand(&[4, 5], 19, DType::F32)).is_err());
    }
    /// [`relu`] equals candle's away from 0 and, at exactly 0, passes no gradient (PyTorch).
    #[test]
    fn relu_matches_candle_and_pytorch_at_zero() {
        for dtype in [DType::F32, DType::F64] {
            let x = Var::from_tensor(&rand(&[3, 50, 7], 21, dtype)).unwrap();
            let up = rand(&[3, 50, 7], 22, dtype);
            let run = |ours: bool| {
                let y = if ours { relu(x.as_tensor()) } else { x.as_tensor().relu() }.unwrap();
                let g = (&y * &up).unwrap().sum_all().unwrap().backward().unwrap();
                let v = |t: &Tensor| {
                    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap()
                };
                (v(&y), v(g.get(x.as_tensor()).unwrap()))
            };
            assert_eq!(run(true), run(false), "{dtype:?}");
        }
        let x = Var::from_slice(&[-1f32, 0.0, 2.0, f32::NAN], 4, &Device::Cpu).unwrap();
        let y = relu(x.as_tensor()).unwrap();
        assert_eq!(y.to_vec1::<f32>().unwrap(), [0.0, 0.0, 2.0, 0.0]);
        let g = y.sum_all().unwrap().backward().unwrap();
        assert_eq!(g.get(x.as_tensor()).unwrap().to_vec1::<f32>().unwrap(), [0.0, 0.0, 1.0, 0.0]);
    }
}
