//! 2-D max-pooling with padding, as a candle custom op with a backward pass.
//!
//! Semantics follow PyTorch's `torch.nn.functional.max_pool2d(x, k, s, p)` with
//! `dilation = 1` and `ceil_mode = False` (CPU kernel, `aten/src/ATen/native/cpu/MaxPoolKernel.cpp`):
//! - padding behaves as `-inf`: padded positions never win, an output sees only real inputs;
//! - the window is scanned row by row, and a value replaces the running maximum only when it is
//!   strictly greater (or NaN), so on ties the **first** maximum in row-major order wins and
//!   receives the whole gradient;
//! - the output size is `(h + 2p - k) / s + 1` (floor).
//!
//! Only the CPU has a kernel; on other devices the op returns candle's "no implementation" error.

use candle::backend::BackendStorage;
use candle::{CpuStorage, CustomOp1, CustomOp2, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

/// Max-pooling of an NCHW tensor with a square `kernel`, `stride` and zero-cost `-inf` padding.
///
/// This is the op of ResNet's stem (`max_pool2d(x, 3, 2, 1)`), differentiable (see
/// [`MaxPool2d`]).
///
/// # Shapes
/// - `x`: `[b, c, h, w]`, f32, f64, f16 or bf16.
/// - returns `[b, c, (h + 2p - k) / s + 1, (w + 2p - k) / s + 1]`.
///
/// # Errors
/// If `x` is not 4-D, `kernel` or `stride` is 0, `padding > kernel / 2` (PyTorch's rule), or the
/// padded input is smaller than the kernel.
pub fn max_pool2d(
    x: &Tensor,
    kernel: usize,
    stride: usize,
    padding: usize,
) -> candle::Result<Tensor> {
    let op = MaxPool2d { kernel, stride, padding };
    let (_, _, h, w) = x.dims4()?;
    op.output_hw(h, w)?;
    x.contiguous()?.apply_op1(op)
}

/// The max-pool custom op: `cpu_fwd` pools, `bwd` routes each output gradient to the input
/// position that won its window (the first maximum, as PyTorch does).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MaxPool2d {
    /// Window size (square).
    pub kernel: usize,
    /// Step between windows, in both directions.
    pub stride: usize,
    /// Implicit `-inf` border on each side, at most `kernel / 2`.
    pub padding: usize,
}

impl MaxPool2d {
    /// The output height and width for an `h × w` input, or an error for invalid settings.
    pub fn output_hw(&self, h: usize, w: usize) -> candle::Result<(usize, usize)> {
        if self.kernel == 0 || self.stride == 0 {
            candle::bail!(
                "max_pool2d: kernel ({}) and stride ({}) must be positive",
                self.kernel,
                self.stride
            )
        }
        if self.padding > self.kernel / 2 {
            candle::bail!(
                "max_pool2d: padding {} must be at most half the kernel size {}",
                self.padding,
                self.kernel
            )
        }
        let (hp, wp) = (h + 2 * self.padding, w + 2 * self.padding);
        if hp < self.kernel || wp < self.kernel {
            candle::bail!(
                "max_pool2d: kernel {} is larger than the padded input {hp}×{wp}",
                self.kernel
            )
        }
        Ok(((hp - self.kernel) / self.stride + 1, (wp - self.kernel) / self.stride + 1))
    }

    /// The geometry shared by forward and backward for a contiguous `[b, c, h, w]` input.
    fn geometry(&self, layout: &Layout) -> candle::Result<Geometry> {
        let (b, c, h, w) = layout.shape().dims4()?;
        let (ho, wo) = self.output_hw(h, w)?;
        Ok(Geometry { planes: b * c, h, w, ho, wo, shape: Shape::from((b, c, ho, wo)) })
    }

    /// Index (within its `h × w` plane) of the winning input of output `(oy, ox)`.
    ///
    /// Every window holds at least one real input because `padding <= kernel / 2`.
    #[inline]
    fn argmax<T: WithDType>(&self, plane: &[T], g: &Geometry, oy: usize, ox: usize) -> usize {
        let y0 = (oy * self.stride) as isize - self.padding as isize;
        let x0 = (ox * self.stride) as isize - self.padding as isize;
        let y_lo = y0.max(0) as usize;
        let x_lo = x0.max(0) as usize;
        let y_hi = ((y0 + self.kernel as isize) as usize).min(g.h);
        let x_hi = ((x0 + self.kernel as isize) as usize).min(g.w);
        let mut best = y_lo * g.w + x_lo;
        let mut best_val: Option<T> = None;
        for y in y_lo..y_hi {
            for x in x_lo..x_hi {
                let idx = y * g.w + x;
                let v = plane[idx];
                let take = match best_val {
                    None => true,
                    // `v != v` is NaN: PyTorch lets NaN win (and propagate).
                    Some(bv) => v > bv || v.to_f64().is_nan(),
                };
                if take {
                    best = idx;
                    best_val = Some(v);
                }
            }
        }
        best
    }

    fn forward_slice<T: WithDType>(&self, x: &[T], g: &Geometry) -> Vec<T> {
        let (in_plane, out_plane) = (g.h * g.w, g.ho * g.wo);
        let mut out = vec![T::zero(); g.planes * out_plane];
        out.par_chunks_mut(out_plane.max(1)).zip(x.par_chunks(in_plane.max(1))).for_each(
            |(o, p)| {
                for oy in 0..g.ho {
                    for ox in 0..g.wo {
                        o[oy * g.wo + ox] = p[self.argmax(p, g, oy, ox)];
                    }
                }
            },
        );
        out
    }

    fn backward_slice<T: WithDType>(&self, x: &[T], grad: &[T], g: &Geometry) -> Vec<T> {
        let (in_plane, out_plane) = (g.h * g.w, g.ho * g.wo);
        let mut gx = vec![T::zero(); g.planes * in_plane];
        gx.par_chunks_mut(in_plane.max(1))
            .zip(x.par_chunks(in_plane.max(1)))
            .zip(grad.par_chunks(out_plane.max(1)))
            .for_each(|((gp, p), go)| {
                for oy in 0..g.ho {
                    for ox in 0..g.wo {
                        gp[self.argmax(p, g, oy, ox)] += go[oy * g.wo + ox];
                    }
                }
            });
        gx
    }
}

struct Geometry {
    planes: usize,
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
    shape: Shape,
}

/// The contiguous slice a layout describes, or an error for a strided view.
fn contiguous<'a, T>(data: &'a [T], layout: &Layout, what: &str) -> candle::Result<&'a [T]> {
    super::contiguous(data, layout, "max_pool2d", what)
}

impl CustomOp1 for MaxPool2d {
    fn name(&self) -> &'static str {
        "max-pool2d-padded"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        let g = self.geometry(layout)?;
        let out = match storage {
            CpuStorage::F32(v) => {
                CpuStorage::F32(self.forward_slice(contiguous(v, layout, "input")?, &g))
            }
            CpuStorage::F64(v) => {
                CpuStorage::F64(self.forward_slice(contiguous(v, layout, "input")?, &g))
            }
            CpuStorage::F16(v) => {
                CpuStorage::F16(self.forward_slice(contiguous(v, layout, "input")?, &g))
            }
            CpuStorage::BF16(v) => {
                CpuStorage::BF16(self.forward_slice(contiguous(v, layout, "input")?, &g))
            }
            other => candle::bail!("max_pool2d: unsupported dtype {:?}", other.dtype()),
        };
        Ok((out, g.shape))
    }

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle::Result<Option<Tensor>> {
        let grad = grad_res.contiguous()?;
        let grad_arg = arg.contiguous()?.apply_op2_no_bwd(&grad, &MaxPool2dBackward(*self))?;
        Ok(Some(grad_arg))
    }
}

/// The backward of [`MaxPool2d`]: `(input, grad_output) -> grad_input`.
struct MaxPool2dBackward(MaxPool2d);

impl CustomOp2 for MaxPool2dBackward {
    fn name(&self) -> &'static str {
        "max-pool2d-padded-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        let op = self.0;
        let g = op.geometry(l1)?;
        if l2.shape() != &g.shape {
            candle::bail!(
                "max_pool2d backward: gradient shape {:?}, expected {:?}",
                l2.shape(),
                g.shape
            )
        }
        let out = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(d)) => CpuStorage::F32(op.backward_slice(
                contiguous(x, l1, "input")?,
                contiguous(d, l2, "gradient")?,
                &g,
            )),
            (CpuStorage::F64(x), CpuStorage::F64(d)) => CpuStorage::F64(op.backward_slice(
                contiguous(x, l1, "input")?,
                contiguous(d, l2, "gradient")?,
                &g,
            )),
            (CpuStorage::F16(x), CpuStorage::F16(d)) => CpuStorage::F16(op.backward_slice(
                contiguous(x, l1, "input")?,
                contiguous(d, l2, "gradient")?,
                &g,
            )),
            (CpuStorage::BF16(x), CpuStorage::BF16(d)) => CpuStorage::BF16(op.backward_slice(
                contiguous(x, l1, "input")?,
                contiguous(d, l2, "gradient")?,
                &g,
            )),
            (a, b) => candle::bail!(
                "max_pool2d backward: unsupported dtypes {:?}, {:?}",
                a.dtype(),
                b.dtype()
            ),
        };
        Ok((out, l1.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::{DType, Device, Var};

    fn t(data: &[f32], shape: (usize, usize, usize, usize)) -> Tensor {
        Tensor::from_slice(data, shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn output_shape_matches_pytorch() {
        let op = MaxPool2d { kernel: 3, stride: 2, padding: 1 };
        assert_eq!(op.output_hw(128, 128).unwrap(), (64, 64));
        assert_eq!(op.output_hw(7, 6).unwrap(), (4, 3));
        assert_eq!(op.output_hw(1, 1).unwrap(), (1, 1));
        assert!(MaxPool2d { kernel: 3, stride: 2, padding: 2 }.output_hw(8, 8).is_err());
        assert!(MaxPool2d { kernel: 3, stride: 0, padding: 1 }.output_hw(8, 8).is_err());
        assert!(MaxPool2d { kernel: 5, stride: 1, padding: 0 }.output_hw(4, 8).is_err());
    }

    #[test]
    fn negative_inputs_ignore_padding() {
        // All inputs negative: a zero-padded pool would return 0 at the border. Windows cover
        // rows/cols {-1, 0, 1} and {1, 2, 3}; the maximum is each window's top-left real element.
        let x = t(&[-1., -2., -3., -4., -5., -6., -7., -8., -9.], (1, 1, 3, 3));
        let y = max_pool2d(&x, 3, 2, 1).unwrap();
        assert_eq!(y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), vec![-1., -2., -4., -5.]);
    }

    #[test]
    fn ties_send_the_gradient_to_the_first_maximum() {
        // A constant input: every window ties; PyTorch sends each output's gradient to the
        // first (top-left-most) real element of its window.
        let x = Var::from_tensor(&Tensor::ones((1, 1, 4, 4), DType::F32, &Device::Cpu).unwrap())
            .unwrap();
        let y = max_pool2d(x.as_tensor(), 3, 2, 1).unwrap();
        let grads = y.sum_all().unwrap().backward().unwrap();
        let g = grads.get(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        // Windows start at rows/cols {-1, 1}: first real element (0,0), (0,1), (1,0), (1,1).
        #[rustfmt::skip]
        let expected = [1., 1., 0., 0.,
                        1., 1., 0., 0.,
                        0., 0., 0., 0.,
                        0., 0., 0., 0.];
        assert_eq!(g, expected);
    }

    #[test]
    fn non_contiguous_input_is_handled() {
        let x = Tensor::arange(0f32, 32., &Device::Cpu).unwrap().reshape((1, 2, 4, 4)).unwrap();
        let xt = x.transpose(2, 3).unwrap();
        let y = max_pool2d(&xt, 3, 2, 1).unwrap();
        let y_ref = max_pool2d(&xt.contiguous().unwrap(), 3, 2, 1).unwrap();
        let d = (y - y_ref).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(d, 0.0);
    }

    /// Central finite differences in f64 on distinct random values (no ties), against the
    /// analytic gradient of `sum(pool(x) * r)` for a random `r`.
    #[test]
    fn gradient_matches_finite_differences() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (b, c, h, w) = (2, 3, 7, 6);
        let n = b * c * h * w;
        let xs: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let op = MaxPool2d { kernel: 3, stride: 2, padding: 1 };
        let (ho, wo) = op.output_hw(h, w).unwrap();
        let rs: Vec<f64> = (0..b * c * ho * wo).map(|_| rng.random_range(-1.0..1.0)).collect();
        let dev = Device::Cpu;
        let r = Tensor::from_slice(&rs, (b, c, ho, wo), &dev).unwrap();
        let f = |v: &[f64]| -> f64 {
            let x = Tensor::from_slice(v, (b, c, h, w), &dev).unwrap();
            (max_pool2d(&x, 3, 2, 1).unwrap() * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let x = Var::from_slice(&xs, (b, c, h, w), &dev).unwrap();
        let loss = (max_pool2d(x.as_tensor(), 3, 2, 1).unwrap() * &r).unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        let g = g.get(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let eps = 1e-6;
        let mut max_err = 0f64;
        for i in 0..n {
            let mut p = xs.clone();
            p[i] += eps;
            let mut m = xs.clone();
            m[i] -= eps;
            let fd = (f(&p) - f(&m)) / (2.0 * eps);
            max_err = max_err.max((fd - g[i]).abs());
        }
        assert!(max_err < 1e-8, "max |fd - analytic| = {max_err}");
    }
}
