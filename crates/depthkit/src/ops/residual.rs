//! A residual block's last step, `relu(y + shortcut)`, as one op with its backward.
//!
//! As two candle ops the forward makes two passes and the backward about ten: candle's ReLU
//! gradient compares its input with a fresh zero tensor, converts the mask to floats and
//! multiplies, then the sum's gradient is added to a fresh zero tensor for each of the two
//! inputs. Here the forward is one pass and the backward one masked copy, shared by both
//! inputs. The gradient flows where the output is positive, as PyTorch's ReLU backward has it
//! (`threshold_backward`: none at exactly 0, where candle's passes it); a NaN sum gives 0, as
//! candle's `relu` and depthkit's fused BatchNorm + ReLU do.

use candle::backend::BackendStorage;
use candle::{CpuStorage, CustomOp2, DType, Device, Layout, Shape, Tensor, WithDType};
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
        let (res, grad) = (res.contiguous()?, grad.contiguous()?);
        let (shape, dev) = (res.shape().clone(), res.device().clone());
        let g = match res.dtype() {
            DType::F32 => {
                let g = with_cpu_slice::<f32, _>(&res, |o| {
                    with_cpu_slice::<f32, _>(&grad, |d| masked(o, d))
                })??;
                Tensor::from_vec(g, shape, &dev)?
            }
            DType::F64 => {
                let g = with_cpu_slice::<f64, _>(&res, |o| {
                    with_cpu_slice::<f64, _>(&grad, |d| masked(o, d))
                })??;
                Tensor::from_vec(g, shape, &dev)?
            }
            d => candle::bail!("add_relu: gradient of {d:?}"),
        };
        let ga = a.track_op().then(|| g.clone());
        Ok((ga, b.track_op().then_some(g)))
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
}
