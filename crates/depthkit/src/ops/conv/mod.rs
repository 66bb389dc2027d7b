//! 2-D convolution as candle ops, forward **and** backward, on `depthkit_kernels::conv`.
//!
//! candle 0.11's CPU `conv2d` is a tiled direct loop (~30 GFLOP/s here), and its backward
//! computes the input gradient with `conv_transpose2d` (a naive loop) and the weight gradient
//! with a dilated convolution whose kernel is the whole output gradient; a training step spent
//! 5–13× its forward time there. [`conv2d`] and [`conv2d_fused`] are custom ops whose forward
//! and gradients run a [`ConvPlan`] (the kernels choose the algorithm per geometry: Winograd,
//! direct, implicit GEMM); f64 tensors take a plain im2col + matmul path (`reference`), for
//! the gradient tests. Gradients are only computed for the operands that need one (the network
//! input gets none).
//!
//! The kernels are taken on the CPU for f32 and f64 with `dilation = 1` and `groups = 1`;
//! everything else (other devices, half types, or `DEPTHKIT_CONV=candle`) falls back to
//! candle's own `conv2d`, with candle's gradients.
//!
//! - [`Conv2d`] (`layer`): the layer the models hold (weight, bias, configuration), with
//!   `forward` and the fused bias + ReLU form.
//! - [`ConvTranspose2d`], [`conv_transpose2d_k_eq_s`] (`transpose`): the transposed
//!   convolution whose kernel equals its stride, as one matrix product.

mod layer;
mod reference;
#[cfg(test)]
mod tests;
mod transpose;

use std::sync::{Arc, OnceLock};

use candle::backend::BackendStorage;
use candle::{CpuStorage, CustomOp2, CustomOp3, DType, Device, Layout, Shape, Tensor};
use depthkit_kernels::conv::{ConvGeometry, ConvPlan};
use rayon::prelude::*;

use super::custom::kernel_error;
use super::profile;

pub use layer::Conv2d;
pub use transpose::{conv_transpose2d_k_eq_s, ConvTranspose2d};

pub(crate) fn forced_candle() -> bool {
    depthkit_kernels::switches::switches().candle_conv
}

/// Whether [`conv2d`] takes depthkit's kernels for these operands.
pub fn fast_path_available(x: &Tensor, weight: &Tensor) -> bool {
    matches!(x.device(), Device::Cpu)
        && matches!(weight.device(), Device::Cpu)
        && x.dtype() == weight.dtype()
        && matches!(x.dtype(), DType::F32 | DType::F64)
        && !forced_candle()
}

/// The geometry of `conv2d(x, weight, stride, padding)`, its errors as candle's.
fn geometry(
    x: &Tensor,
    weight: &Tensor,
    stride: usize,
    padding: usize,
) -> candle::Result<ConvGeometry> {
    ConvGeometry::new(x.dims4()?, weight.dims4()?, stride, padding).map_err(kernel_error)
}

/// A differentiable 2-D convolution with optional bias (PyTorch's `conv2d` with `dilation = 1`,
/// `groups = 1`): depthkit's kernels forward and backward on the CPU, candle's `conv2d`
/// elsewhere. The bias is added as a separate op.
///
/// # Shapes
/// - `x`: `[b, c_in, h, w]`; `weight`: `[c_out, c_in, kh, kw]`; `bias`: `[c_out]`.
/// - returns `[b, c_out, (h + 2p - kh) / stride + 1, (w + 2p - kw) / stride + 1]`.
///
/// # Errors
/// On mismatched shapes or dtypes, or a kernel larger than the padded input.
pub fn conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> candle::Result<Tensor> {
    let g = geometry(x, weight, stride, padding)?;
    let y = if fast_path_available(x, weight) {
        x.contiguous()?.apply_op2(&weight.contiguous()?, ConvForward(ConvPlan::new(g)))?
    } else {
        x.conv2d(weight, padding, stride, 1, 1)?
    };
    match bias {
        Some(b) => y.broadcast_add(&b.reshape((1, g.c_out, 1, 1))?),
        None => Ok(y),
    }
}

/// `act(conv2d(x, weight, bias))`, with `act` the identity or a ReLU: on the CPU kernel path
/// (f32) the bias and ReLU are applied to each output tile while it is in cache (no passes over
/// the output), and the backward masks the output gradient by `y > 0` (PyTorch's rule at 0),
/// sums it per channel for the bias and runs the two convolution gradients on it. Other dtypes
/// and devices take [`conv2d`] and separate ops.
///
/// # Shapes
/// As [`conv2d`].
///
/// # Errors
/// As [`conv2d`].
pub fn conv2d_fused(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
    relu: bool,
) -> candle::Result<Tensor> {
    let tracked = x.track_op() || weight.track_op() || bias.is_some_and(|b| b.track_op());
    let f32s = x.dtype() == DType::F32
        && weight.dtype() == DType::F32
        && bias.is_none_or(|b| b.dtype() == DType::F32);
    if !f32s || !fast_path_available(x, weight) {
        let y = conv2d(x, weight, bias, stride, padding)?;
        return if relu { y.relu() } else { Ok(y) };
    }
    let g = geometry(x, weight, stride, padding)?;
    let op = ConvFused { plan: ConvPlan::new(g), relu };
    let (x, w) = (x.contiguous()?, weight.contiguous()?);
    match (bias, tracked) {
        (Some(b), true) => x.apply_op3(&w, &b.contiguous()?, op),
        (Some(b), false) => x.apply_op3_no_bwd(&w, &b.contiguous()?, &op),
        (None, true) => x.apply_op2(&w, op),
        (None, false) => x.apply_op2_no_bwd(&w, &op),
    }
}

/// The profile section of one of the three passes (`conv.fwd`, `conv.bwd_input`,
/// `conv.bwd_weight`) for this kind of convolution.
fn section(g: &ConvGeometry, pass: Pass) -> &'static str {
    // 3×3 stride 1 split by output row width: the direct kernels take rows of ≥ 16 pixels.
    let kind = match (g.kh, g.kw, g.stride) {
        (1, 1, 1) => 0,
        (3, 3, 1) if g.wo >= 16 => 1,
        (3, 3, 1) => 4,
        (1, 1, _) => 2,
        _ => 3,
    };
    const NAMES: [[&str; 5]; 3] = [
        [
            "conv.fwd 1x1",
            "conv.fwd 3x3 s1",
            "conv.fwd 1x1 strided",
            "conv.fwd other",
            "conv.fwd 3x3 s1 (rows < 16)",
        ],
        [
            "conv.bwd_input 1x1",
            "conv.bwd_input 3x3 s1",
            "conv.bwd_input 1x1 strided",
            "conv.bwd_input other",
            "conv.bwd_input 3x3 s1 (rows < 16)",
        ],
        [
            "conv.bwd_weight 1x1",
            "conv.bwd_weight 3x3 s1",
            "conv.bwd_weight 1x1 strided",
            "conv.bwd_weight other",
            "conv.bwd_weight 3x3 s1 (rows < 16)",
        ],
    ];
    NAMES[pass as usize][kind]
}

/// The three passes, for [`section`].
#[derive(Clone, Copy)]
enum Pass {
    Forward = 0,
    Input = 1,
    Weight = 2,
}

/// The contiguous slice a layout describes.
fn contiguous<'a, T>(data: &'a [T], layout: &Layout, what: &str) -> candle::Result<&'a [T]> {
    super::custom::contiguous(data, layout, "conv2d", what)
}

fn check_shape(layout: &Layout, expected: &Shape, what: &str) -> candle::Result<()> {
    if layout.shape() != expected {
        candle::bail!("conv2d: {what} has shape {:?}, expected {expected:?}", layout.shape())
    }
    Ok(())
}

fn input_shape(g: &ConvGeometry) -> Shape {
    Shape::from((g.b, g.c_in, g.h, g.w))
}

fn weight_shape(g: &ConvGeometry) -> Shape {
    Shape::from((g.c_out, g.c_in, g.kh, g.kw))
}

fn output_shape(g: &ConvGeometry) -> Shape {
    Shape::from((g.b, g.c_out, g.ho, g.wo))
}

/// Runs one pass on a pair of same-dtype storages: `f32` on the plan, `f64` on the reference
/// path.
fn dispatch(
    name: &str,
    (s1, l1): (&CpuStorage, &Layout),
    (s2, l2): (&CpuStorage, &Layout),
    f32s: impl FnOnce(&[f32], &[f32]) -> candle::Result<Vec<f32>>,
    f64s: impl FnOnce(&[f64], &[f64]) -> candle::Result<Vec<f64>>,
) -> candle::Result<CpuStorage> {
    match (s1, s2) {
        (CpuStorage::F32(a), CpuStorage::F32(b)) => Ok(CpuStorage::F32(f32s(
            contiguous(a, l1, "first operand")?,
            contiguous(b, l2, "second operand")?,
        )?)),
        (CpuStorage::F64(a), CpuStorage::F64(b)) => Ok(CpuStorage::F64(f64s(
            contiguous(a, l1, "first operand")?,
            contiguous(b, l2, "second operand")?,
        )?)),
        (a, b) => candle::bail!("{name}: unsupported dtypes {:?}, {:?}", a.dtype(), b.dtype()),
    }
}

/// The gradients of `(x, weight)` from the output gradient `grad` (only for the operands that
/// track one).
fn conv_grads(
    plan: ConvPlan,
    x: &Tensor,
    w: &Tensor,
    grad: &Tensor,
) -> candle::Result<(Option<Tensor>, Option<Tensor>)> {
    let gx = if x.track_op() {
        Some(grad.apply_op2_no_bwd(&w.contiguous()?, &ConvBackwardInput(plan))?)
    } else {
        None
    };
    let gw = if w.track_op() {
        Some(x.contiguous()?.apply_op2_no_bwd(grad, &ConvBackwardWeight(plan))?)
    } else {
        None
    };
    Ok((gx, gw))
}

/// The forward op `(x, weight) -> y` of [`conv2d`] (no bias); its `bwd` computes both gradients
/// with [`ConvBackwardInput`] and [`ConvBackwardWeight`].
#[derive(Debug, Clone, Copy)]
struct ConvForward(ConvPlan);

impl CustomOp2 for ConvForward {
    fn name(&self) -> &'static str {
        "conv2d-im2col"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        let g = self.0.geometry();
        check_shape(l1, &input_shape(g), "input")?;
        check_shape(l2, &weight_shape(g), "weight")?;
        let _s = profile::scope(section(g, Pass::Forward), 2.0 * g.macs() as f64);
        let out = dispatch(
            "conv2d",
            (s1, l1),
            (s2, l2),
            |x, w| self.0.forward(x, w, None, false).map_err(kernel_error),
            |x, w| reference::forward(g, x, w),
        )?;
        Ok((out, output_shape(g)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>)> {
        conv_grads(self.0, x, w, &grad.contiguous()?)
    }
}

/// `(grad_y, weight) -> grad_x` of a convolution.
#[derive(Debug, Clone, Copy)]
struct ConvBackwardInput(ConvPlan);

impl CustomOp2 for ConvBackwardInput {
    fn name(&self) -> &'static str {
        "conv2d-im2col-bwd-input"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        let g = self.0.geometry();
        check_shape(l1, &output_shape(g), "output gradient")?;
        check_shape(l2, &weight_shape(g), "weight")?;
        let _s = profile::scope(section(g, Pass::Input), 2.0 * g.macs() as f64);
        let out = dispatch(
            "conv2d backward",
            (s1, l1),
            (s2, l2),
            |gy, w| self.0.backward_input(gy, w).map_err(kernel_error),
            |gy, w| reference::backward_input(g, gy, w),
        )?;
        Ok((out, input_shape(g)))
    }
}

/// `(x, grad_y) -> grad_weight` of a convolution, summed over the batch.
#[derive(Debug, Clone, Copy)]
struct ConvBackwardWeight(ConvPlan);

impl CustomOp2 for ConvBackwardWeight {
    fn name(&self) -> &'static str {
        "conv2d-im2col-bwd-weight"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        let g = self.0.geometry();
        check_shape(l1, &input_shape(g), "input")?;
        check_shape(l2, &output_shape(g), "output gradient")?;
        let _s = profile::scope(section(g, Pass::Weight), 2.0 * g.macs() as f64);
        let out = dispatch(
            "conv2d backward",
            (s1, l1),
            (s2, l2),
            |x, gy| self.0.backward_weight(x, gy).map_err(kernel_error),
            |x, gy| reference::backward_weight(g, x, gy),
        )?;
        Ok((out, weight_shape(g)))
    }
}

/// The op of [`conv2d_fused`] (f32).
struct ConvFused {
    plan: ConvPlan,
    relu: bool,
}

impl ConvFused {
    fn run(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        bias: Option<(&CpuStorage, &Layout)>,
    ) -> candle::Result<(CpuStorage, Shape)> {
        let g = self.plan.geometry();
        check_shape(l1, &input_shape(g), "input")?;
        check_shape(l2, &weight_shape(g), "weight")?;
        let (CpuStorage::F32(x), CpuStorage::F32(w)) = (s1, s2) else {
            candle::bail!("conv2d_fused: f32 input and weight expected")
        };
        let (x, w) = (contiguous(x, l1, "input")?, contiguous(w, l2, "weight")?);
        let b = match bias {
            Some((CpuStorage::F32(b), lb)) => {
                check_shape(lb, &Shape::from(g.c_out), "bias")?;
                Some(contiguous(b, lb, "bias")?)
            }
            Some(_) => candle::bail!("conv2d_fused: f32 bias expected"),
            None => None,
        };
        let y = self.plan.forward(x, w, b, self.relu).map_err(kernel_error)?;
        Ok((CpuStorage::F32(y), output_shape(g)))
    }

    /// The gradients of `(x, weight, bias)` from the output `y` and its gradient.
    fn backward(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: Option<&Tensor>,
        y: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let c_out = self.plan.geometry().c_out;
        let sums = Arc::new(OnceLock::new());
        // Without a ReLU to undo or a bias to sum for, the gradient passes through as it is.
        let gpre = if self.relu || bias.is_some_and(|b| b.track_op()) {
            let op = ActBiasGrad { relu: self.relu, c_out, sums: Arc::clone(&sums) };
            y.contiguous()?.apply_op2_no_bwd(&grad.contiguous()?, &op)?
        } else {
            grad.contiguous()?
        };
        let (gx, gw) = conv_grads(self.plan, x, w, &gpre)?;
        let gb = match bias {
            Some(b) if b.track_op() => {
                let s: &Vec<f32> = sums.get().ok_or_else(|| {
                    candle::Error::Msg("conv2d_fused backward ran no pass".into())
                })?;
                Some(Tensor::from_vec(s.clone(), c_out, x.device())?)
            }
            _ => None,
        };
        Ok((gx, gw, gb))
    }
}

impl CustomOp2 for ConvFused {
    fn name(&self) -> &'static str {
        "conv2d-fused"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        self.run(s1, l1, s2, l2, None)
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>)> {
        let (gx, gw, _) = self.backward(x, w, None, res, grad)?;
        Ok((gx, gw))
    }
}

impl CustomOp3 for ConvFused {
    fn name(&self) -> &'static str {
        "conv2d-fused"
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
        self.run(s1, l1, s2, l2, Some((s3, l3)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        self.backward(x, w, Some(b), res, grad)
    }
}

/// `(y, grad_y) -> grad` before the activation (`grad_y · [y > 0]` after a ReLU, `grad_y`
/// otherwise), leaving its per-channel sums (the bias gradient) in `sums`.
struct ActBiasGrad {
    relu: bool,
    c_out: usize,
    sums: Arc<OnceLock<Vec<f32>>>,
}

impl CustomOp2 for ActBiasGrad {
    fn name(&self) -> &'static str {
        "conv2d-fused-act-bias-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(y), CpuStorage::F32(gy)) = (s1, s2) else {
            candle::bail!("conv2d_fused backward: f32 expected")
        };
        let (y, gy) = (contiguous(y, l1, "output")?, contiguous(gy, l2, "output gradient")?);
        if l1.dims() != l2.dims() || l1.dims().len() != 4 || l1.dims()[1] != self.c_out {
            candle::bail!(
                "conv2d_fused backward: gradient {:?} for output {:?}",
                l2.dims(),
                l1.dims()
            );
        }
        let plane = l1.dims()[2] * l1.dims()[3];
        let c = self.c_out;
        let mut out = vec![0f32; gy.len()];
        // Per (image, channel) plane: the masked gradient and its sum (f64).
        let plane_sums: Vec<f64> = out
            .par_chunks_mut(plane.max(1))
            .enumerate()
            .map(|(i, o)| {
                let (ys, gs) = (&y[i * plane..][..plane], &gy[i * plane..][..plane]);
                let mut s = 0f64;
                for block in 0..plane.div_ceil(1024) {
                    let r = block * 1024..((block + 1) * 1024).min(plane);
                    let mut acc = 0f32;
                    for ((o, &yv), &gv) in o[r.clone()].iter_mut().zip(&ys[r.clone()]).zip(&gs[r]) {
                        let v = if !self.relu || yv > 0.0 { gv } else { 0.0 };
                        *o = v;
                        acc += v;
                    }
                    s += acc as f64;
                }
                s
            })
            .collect();
        let mut sums = vec![0f64; c];
        for (i, s) in plane_sums.iter().enumerate() {
            sums[i % c] += s;
        }
        self.sums
            .set(sums.iter().map(|&s| s as f32).collect())
            .map_err(|_| candle::Error::Msg("conv2d_fused backward ran twice".into()))?;
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}
