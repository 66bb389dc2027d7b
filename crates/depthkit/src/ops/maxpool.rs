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
use depthkit_kernels::pool;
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
        if u32::try_from(h * w).is_err() {
            // Winners are indices within a plane, held as u32.
            candle::bail!("max_pool2d: a {h}×{w} plane has more than 2³² values")
        }
        Ok(Geometry { planes: b * c, h, w, ho, wo, shape: Shape::from((b, c, ho, wo)) })
    }

    /// The input rows (or columns) `lo..hi` that output row (or column) `o` sees, of `n`.
    ///
    /// Never empty because `padding <= kernel / 2`.
    fn window(&self, o: usize, n: usize) -> (usize, usize) {
        let start = (o * self.stride) as isize - self.padding as isize;
        (start.max(0) as usize, ((start + self.kernel as isize) as usize).min(n))
    }

    /// Index (within its plane, rows `w` values long) of the winning input of the window
    /// `rows × cols`: the first maximum in row-major order, a NaN replacing whatever came
    /// before it (PyTorch's `val > maxval || isnan(val)`).
    #[inline]
    fn argmax<T: WithDType>(
        plane: &[T],
        w: usize,
        (y_lo, y_hi): (usize, usize),
        (x_lo, x_hi): (usize, usize),
    ) -> usize {
        let mut best = y_lo * w + x_lo;
        let mut best_val = plane[best];
        for y in y_lo..y_hi {
            let row = &plane[y * w + x_lo..y * w + x_hi];
            for (i, &v) in row.iter().enumerate() {
                // `v != v`: NaN. The first value compared with itself changes nothing.
                #[allow(clippy::eq_op)]
                if v > best_val || v != v {
                    best = y * w + x_lo + i;
                    best_val = v;
                }
            }
        }
        best
    }

    /// The winning input (index within the plane) of every output of one plane, into `win`
    /// (`ho · wo` values, row-major), window by window.
    fn winners<T: WithDType>(&self, plane: &[T], g: &Geometry, win: &mut [u32]) {
        let cols: Vec<(usize, usize)> = (0..g.wo).map(|ox| self.window(ox, g.w)).collect();
        for oy in 0..g.ho {
            let rows = self.window(oy, g.h);
            for (o, &c) in win[oy * g.wo..(oy + 1) * g.wo].iter_mut().zip(&cols) {
                *o = Self::argmax(plane, g.w, rows, c) as u32;
            }
        }
    }

    fn forward_slice<T: Pooled>(&self, x: &[T], g: &Geometry) -> Vec<T> {
        let _s = super::profile::scope("maxpool.fwd", 0.0);
        let (in_plane, out_plane) = (g.h * g.w, g.ho * g.wo);
        let mut out = vec![T::zero(); g.planes * out_plane];
        out.par_chunks_mut(out_plane.max(1)).zip(x.par_chunks(in_plane.max(1))).for_each_init(
            || vec![0u32; out_plane],
            |win, (o, p)| T::pool_plane(self, p, g, o, win),
        );
        out
    }

    fn backward_slice<T: Pooled>(&self, x: &[T], grad: &[T], g: &Geometry) -> Vec<T> {
        let _s = super::profile::scope("maxpool.bwd", 0.0);
        let (in_plane, out_plane) = (g.h * g.w, g.ho * g.wo);
        let mut gx = vec![T::zero(); g.planes * in_plane];
        gx.par_chunks_mut(in_plane.max(1))
            .zip(x.par_chunks(in_plane.max(1)))
            .zip(grad.par_chunks(out_plane.max(1)))
            .for_each_init(
                || (vec![0u32; out_plane], vec![T::zero(); out_plane]),
                |(win, val), ((gp, p), go)| {
                    T::pool_plane(self, p, g, val, win);
                    win.iter().zip(go).for_each(|(&at, &d)| gp[at as usize] += d);
                },
            );
        gx
    }
}

/// The element types the pool runs on, each with its way of pooling one plane.
trait Pooled: WithDType {
    /// The maxima of one plane into `val` and their winners into `win` (`ho · wo` values
    /// each, row-major).
    fn pool_plane(op: &MaxPool2d, plane: &[Self], g: &Geometry, val: &mut [Self], win: &mut [u32]) {
        pool_by_scan(op, plane, g, val, win)
    }
}

/// [`Pooled::pool_plane`] window by window, for any type and settings.
fn pool_by_scan<T: WithDType>(
    op: &MaxPool2d,
    plane: &[T],
    g: &Geometry,
    val: &mut [T],
    win: &mut [u32],
) {
    op.winners(plane, g, win);
    val.iter_mut().zip(win.iter()).for_each(|(o, &at)| *o = plane[at as usize]);
}

impl Pooled for f64 {}
impl Pooled for half::f16 {}
impl Pooled for half::bf16 {}

/// f32 with ResNet's stem settings (3 × 3, stride 2, padding 1) goes through the kernels'
/// vectorised pool, which picks the same winners (tested there and below).
impl Pooled for f32 {
    fn pool_plane(op: &MaxPool2d, plane: &[f32], g: &Geometry, val: &mut [f32], win: &mut [u32]) {
        if (op.kernel, op.stride, op.padding) != (3, 2, 1) {
            return pool_by_scan(op, plane, g, val, win);
        }
        for oy in 0..g.ho {
            let r = oy * g.wo..(oy + 1) * g.wo;
            pool::max_pool_3x3_s2_row(plane, g.h, g.w, oy, &mut val[r.clone()], &mut win[r]);
        }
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
    super::custom::contiguous(data, layout, "max_pool2d", what)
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

    /// The kernels' stem pool (f32, 3×3, stride 2, padding 1) picks the same winners and
    /// maxima as the window-by-window scan of every other type, on inputs full of ties (few
    /// distinct values, many zeros as after a ReLU) and NaNs, odd and even sizes.
    #[test]
    fn stem_kernel_picks_the_same_winners_as_the_scan() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let op = MaxPool2d { kernel: 3, stride: 2, padding: 1 };
        for (h, w) in [(3, 3), (4, 4), (5, 8), (8, 5), (9, 10), (16, 17), (33, 64), (7, 130)] {
            let plane: Vec<f32> = (0..h * w)
                .map(|_| match rng.random_range(0..10) {
                    0 => f32::NAN,
                    1..=4 => 0.0,
                    k => k as f32,
                })
                .collect();
            let (ho, wo) = op.output_hw(h, w).unwrap();
            let g = Geometry { planes: 1, h, w, ho, wo, shape: Shape::from((1, 1, ho, wo)) };
            let (mut val, mut win) = (vec![0f32; ho * wo], vec![0u32; ho * wo]);
            f32::pool_plane(&op, &plane, &g, &mut val, &mut win);
            let mut want = vec![0u32; ho * wo];
            op.winners(&plane, &g, &mut want);
            assert_eq!(win, want, "{h}×{w}");
            for (v, &at) in val.iter().zip(&want) {
                let p = plane[at as usize];
                assert!(*v == p || (v.is_nan() && p.is_nan()), "{h}×{w}");
            }
        }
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
