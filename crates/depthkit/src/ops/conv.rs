//! 2-D convolution as im2col + matrix multiply, forward **and** backward, on the CPU.
//!
//! candle 0.11's CPU `conv2d` is a tiled direct loop (~30 GFLOP/s here), and its backward
//! computes the input gradient with `conv_transpose2d` (a naive loop) and the weight gradient
//! with a dilated convolution whose kernel is the whole output gradient; a training step spends
//! 5–13× its forward time there. [`conv2d`] replaces all three with one formulation:
//!
//! - forward: `col = im2col(x)` (`[c_in·kh·kw, b·ho·wo]`, rows `(ci, ky, kx)`), then
//!   `y = W · col` with `W` the weight as `[c_out, c_in·kh·kw]`;
//! - input gradient: `gcol = Wᵀ · g`, then `gx = col2im(gcol)` (a scatter-add, the exact adjoint of
//!   im2col, for any stride and padding);
//! - weight gradient: `gW = g · colᵀ`, with `col` recomputed from the saved input (nothing extra
//!   is kept alive between forward and backward).
//!
//! The images are processed in chunks so that a `col` matrix stays around [`COL_BUDGET`]
//! elements; the matrix products are depthkit's own ([`super::matmul()`]: packed AVX-512/AVX2
//! GEMM from `depthkit-kernels`, threaded). Gradients are only
//! computed for the operands that need one (the network input gets none).
//!
//! The fast path is taken on the CPU for f32 and f64 with `dilation = 1` and `groups = 1`;
//! everything else (other devices, half types, or `DEPTHKIT_CONV=candle` in the environment,
//! read once) falls back to candle's own `conv2d`, with candle's gradients.

use std::sync::{Arc, OnceLock};

use candle::backend::BackendStorage;
use candle::{CpuStorage, CustomOp2, CustomOp3, DType, Device, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use depthkit_kernels::im2col::{copy_short, PaddedColT};
use depthkit_kernels::{Act, Bias, Epilogue, Gemm, MatMut, MatRef, Precision};

use super::kernel_error;
use super::matmul::{Element, Mat, Product};
use super::profile;

/// Target size, in elements, of one im2col matrix (the images of a batch are processed in
/// chunks of about this many `col` elements; at least one image per chunk).
pub const COL_BUDGET: usize = 1 << 23;

/// Geometry of one convolution: input `[b, c_in, h, w]`, weight `[c_out, c_in, kh, kw]`,
/// square `stride` and zero `padding`, output `[b, c_out, ho, wo]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvGeometry {
    /// Batch size.
    pub b: usize,
    /// Input channels.
    pub c_in: usize,
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Output channels.
    pub c_out: usize,
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// Stride, both directions.
    pub stride: usize,
    /// Zero padding on each side, both directions.
    pub padding: usize,
    /// Output height, `(h + 2p - kh) / stride + 1`.
    pub ho: usize,
    /// Output width, `(w + 2p - kw) / stride + 1`.
    pub wo: usize,
}

impl ConvGeometry {
    /// The geometry of `conv2d(x, w, stride, padding)`.
    ///
    /// # Shapes
    /// `x`: `[b, c_in, h, w]`, `weight`: `[c_out, c_in, kh, kw]`.
    ///
    /// # Errors
    /// If the channel counts differ, `stride` is 0, or the padded input is smaller than the
    /// kernel.
    pub fn new(
        x: (usize, usize, usize, usize),
        weight: (usize, usize, usize, usize),
        stride: usize,
        padding: usize,
    ) -> candle::Result<Self> {
        let (b, c_in, h, w) = x;
        let (c_out, c_in_w, kh, kw) = weight;
        if c_in != c_in_w {
            candle::bail!("conv2d: input has {c_in} channels, weight expects {c_in_w}")
        }
        if stride == 0 || kh == 0 || kw == 0 {
            candle::bail!("conv2d: stride ({stride}) and kernel ({kh}×{kw}) must be positive")
        }
        let (hp, wp) = (h + 2 * padding, w + 2 * padding);
        if hp < kh || wp < kw {
            candle::bail!("conv2d: kernel {kh}×{kw} is larger than the padded input {hp}×{wp}")
        }
        let (ho, wo) = ((hp - kh) / stride + 1, (wp - kw) / stride + 1);
        Ok(Self { b, c_in, h, w, c_out, kh, kw, stride, padding, ho, wo })
    }

    /// Rows of the im2col matrix, `c_in · kh · kw`.
    pub fn k(&self) -> usize {
        self.c_in * self.kh * self.kw
    }

    /// The kernels' description of this convolution read as stride 1 (the caller checks the
    /// stride).
    fn stride1(&self) -> depthkit_kernels::conv::Conv2dS1 {
        depthkit_kernels::conv::Conv2dS1 {
            b: self.b,
            c_in: self.c_in,
            h: self.h,
            w: self.w,
            c_out: self.c_out,
            kh: self.kh,
            kw: self.kw,
            pad: self.padding,
        }
    }

    /// Output pixels per image, `ho · wo`.
    pub fn m(&self) -> usize {
        self.ho * self.wo
    }

    /// Multiply-accumulates of the forward pass (the backward costs twice this).
    pub fn macs(&self) -> usize {
        self.b * self.c_out * self.k() * self.m()
    }

    /// The profile section of one of the three passes (`conv.fwd`, `conv.bwd_input`,
    /// `conv.bwd_weight`) for this kind of convolution.
    fn section(&self, pass: &str) -> &'static str {
        // 3×3 stride 1 split by output row width: the direct kernels take rows of ≥ 16 pixels.
        let kind = match (self.kh, self.kw, self.stride) {
            (1, 1, 1) => 0,
            (3, 3, 1) if self.wo >= 16 => 1,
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
        let p = match pass {
            "conv.fwd" => 0,
            "conv.bwd_input" => 1,
            _ => 2,
        };
        NAMES[p][kind]
    }

    /// How the work is split so that one im2col matrix stays near [`COL_BUDGET`] elements:
    /// groups of whole images, or, when one image alone is larger, bands of output rows of one
    /// image.
    fn chunks(&self) -> Vec<Chunk> {
        let per_image = (self.k() * self.m()).max(1);
        let mut plan = Vec::new();
        if per_image <= COL_BUDGET {
            let nb = (COL_BUDGET / per_image).clamp(1, self.b.max(1));
            let mut n0 = 0;
            while n0 < self.b {
                let nb = nb.min(self.b - n0);
                plan.push(Chunk { n0, nb, oy0: 0, oy1: self.ho });
                n0 += nb;
            }
        } else {
            let rows = (COL_BUDGET / (self.k() * self.wo).max(1)).clamp(1, self.ho.max(1));
            for n0 in 0..self.b {
                let mut oy0 = 0;
                while oy0 < self.ho {
                    let oy1 = (oy0 + rows).min(self.ho);
                    plan.push(Chunk { n0, nb: 1, oy0, oy1 });
                    oy0 = oy1;
                }
            }
        }
        plan
    }

    fn out_shape(&self) -> Shape {
        Shape::from((self.b, self.c_out, self.ho, self.wo))
    }

    /// The output positions `lo..hi` along one axis whose input coordinate
    /// `o · stride + tap - padding` lies in `0..len`.
    fn valid(&self, tap: usize, len: usize, out_len: usize) -> (usize, usize) {
        let (s, p) = (self.stride, self.padding);
        let lo = if tap >= p { 0 } else { (p - tap).div_ceil(s) };
        let hi = if len + p > tap { ((len + p - tap - 1) / s + 1).min(out_len) } else { 0 };
        (lo, hi.max(lo))
    }
}

/// Images `n0..n0 + nb`, output rows `oy0..oy1` (all rows unless `nb == 1`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Chunk {
    n0: usize,
    nb: usize,
    oy0: usize,
    oy1: usize,
}

impl Chunk {
    /// Output pixels per image in this chunk.
    fn m(&self, g: &ConvGeometry) -> usize {
        (self.oy1 - self.oy0) * g.wo
    }
}

/// Whether the fast path is switched off by `DEPTHKIT_CONV=candle`.
/// `DEPTHKIT_CONV_WGRAD`: how stride-1 weight gradients are computed.
use depthkit_kernels::switches::ConvWgrad as WgradChoice;

fn wgrad_choice() -> WgradChoice {
    depthkit_kernels::switches::switches().conv_wgrad
}

/// Whether 3×3 stride-1 convolutions may take the Winograd kernel (`DEPTHKIT_CONV_WINOGRAD=0`
/// turns it off, for measurements and comparisons).
fn winograd_allowed() -> bool {
    static ALLOWED: OnceLock<bool> = OnceLock::new();
    *ALLOWED.get_or_init(|| {
        depthkit_kernels::switches::switches().winograd && depthkit_kernels::winograd::available()
    })
}

pub(crate) fn forced_candle() -> bool {
    depthkit_kernels::switches::switches().candle_conv
}

/// Whether [`conv2d`] takes the im2col + matmul path for these operands.
pub fn fast_path_available(x: &Tensor, weight: &Tensor) -> bool {
    matches!(x.device(), Device::Cpu)
        && matches!(weight.device(), Device::Cpu)
        && x.dtype() == weight.dtype()
        && matches!(x.dtype(), DType::F32 | DType::F64)
        && !forced_candle()
}

/// A differentiable 2-D convolution with optional bias (PyTorch's `conv2d` with `dilation = 1`,
/// `groups = 1`): im2col + matmul forward and backward on the CPU, candle's `conv2d` elsewhere.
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
    let g = ConvGeometry::new(x.dims4()?, weight.dims4()?, stride, padding)?;
    let y = if fast_path_available(x, weight) {
        x.contiguous()?.apply_op2(&weight.contiguous()?, Conv2dIm2col(g))?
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
    let g = ConvGeometry::new(x.dims4()?, weight.dims4()?, stride, padding)?;
    let op = Conv2dFused { g, relu };
    let (x, w) = (x.contiguous()?, weight.contiguous()?);
    match (bias, tracked) {
        (Some(b), true) => x.apply_op3(&w, &b.contiguous()?, op),
        (Some(b), false) => x.apply_op3_no_bwd(&w, &b.contiguous()?, &op),
        (None, true) => x.apply_op2(&w, op),
        (None, false) => x.apply_op2_no_bwd(&w, &op),
    }
}

/// [`conv2d_fused`] with a candle-nn [`candle_nn::Conv2d`]'s weight, bias and configuration
/// (as [`conv2d_module`]).
pub fn conv2d_module_fused(
    conv: &candle_nn::Conv2d,
    x: &Tensor,
    relu: bool,
) -> candle::Result<Tensor> {
    let cfg = conv.config();
    if cfg.dilation != 1 || cfg.groups != 1 {
        let y = candle::Module::forward(conv, x)?;
        return if relu { y.relu() } else { Ok(y) };
    }
    conv2d_fused(x, conv.weight(), conv.bias(), cfg.stride, cfg.padding, relu)
}

/// The op of [`conv2d_fused`] (f32, no gradient).
struct Conv2dFused {
    g: ConvGeometry,
    relu: bool,
}

impl Conv2dFused {
    fn run(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        bias: Option<(&CpuStorage, &Layout)>,
    ) -> candle::Result<(CpuStorage, Shape)> {
        let g = &self.g;
        check_shape(l1, &Shape::from((g.b, g.c_in, g.h, g.w)), "input")?;
        check_shape(l2, &Shape::from((g.c_out, g.c_in, g.kh, g.kw)), "weight")?;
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
        let epi = Epilogue {
            bias: b.map_or(Bias::None, Bias::Rows),
            act: if self.relu { Act::Relu } else { Act::None },
            ..Epilogue::NONE
        };
        let y = match f32::direct_s1(x, w, g, &epi)? {
            Some(y) => y,
            None => {
                let mut y = Conv2dIm2col(*g).forward::<f32>(x, w)?;
                apply_epilogue(&mut y, g, &epi);
                y
            }
        };
        Ok((CpuStorage::F32(y), g.out_shape()))
    }
}

impl Conv2dFused {
    /// The gradients of `(x, weight, bias)` from the output `y` and its gradient.
    fn backward(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: Option<&Tensor>,
        y: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = self.g;
        let sums = Arc::new(OnceLock::new());
        // Without a ReLU to undo or a bias to sum for, the gradient passes through as it is.
        let gpre = if self.relu || bias.is_some_and(|b| b.track_op()) {
            let op = ActBiasGrad { relu: self.relu, c_out: g.c_out, sums: Arc::clone(&sums) };
            y.contiguous()?.apply_op2_no_bwd(&grad.contiguous()?, &op)?
        } else {
            grad.contiguous()?
        };
        let gx = if x.track_op() {
            Some(gpre.apply_op2_no_bwd(&w.contiguous()?, &Conv2dBackwardInput(g))?)
        } else {
            None
        };
        let gw = if w.track_op() {
            Some(x.contiguous()?.apply_op2_no_bwd(&gpre, &Conv2dBackwardWeight(g))?)
        } else {
            None
        };
        let gb = match bias {
            Some(b) if b.track_op() => {
                let s: &Vec<f32> = sums.get().ok_or_else(|| {
                    candle::Error::Msg("conv2d_fused backward ran no pass".into())
                })?;
                Some(Tensor::from_vec(s.clone(), g.c_out, x.device())?)
            }
            _ => None,
        };
        Ok((gx, gw, gb))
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

impl CustomOp2 for Conv2dFused {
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

impl CustomOp3 for Conv2dFused {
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

/// [`conv2d`] with a candle-nn [`candle_nn::Conv2d`]'s weight, bias and configuration; layers
/// with `dilation ≠ 1` or `groups ≠ 1` use candle's own forward.
///
/// # Shapes
/// `x`: `[b, c_in, h, w]` → `[b, c_out, ho, wo]`.
pub fn conv2d_module(conv: &candle_nn::Conv2d, x: &Tensor) -> candle::Result<Tensor> {
    let cfg = conv.config();
    if cfg.dilation != 1 || cfg.groups != 1 {
        return candle::Module::forward(conv, x);
    }
    conv2d(x, conv.weight(), conv.bias(), cfg.stride, cfg.padding)
}

/// A transposed convolution whose kernel equals its stride (`padding = 0`, `output_padding = 0`,
/// `dilation = 1`), as DPT's reassemble stage uses for ×4 and ×2 upsampling.
///
/// Every input pixel writes its own disjoint `s × s` output block,
/// `y[b, co, i·s + ky, j·s + kx] = Σ_ci x[b, ci, i, j] · w[ci, co, ky, kx] + bias[co]`, so the
/// whole op is one matrix product `[co·s·s, ci] · [ci, b·h·w]` and a reshuffle. candle's CPU
/// `conv_transpose2d` is a direct loop; this is used on the CPU (unless `DEPTHKIT_CONV=candle`),
/// candle's op elsewhere.
///
/// # Shapes
/// `x`: `[b, c_in, h, w]`, `weight`: `[c_in, c_out, s, s]`, `bias`: `[c_out]` →
/// `[b, c_out, h·s, w·s]`.
///
/// # Errors
/// On mismatched channels or a non-square kernel.
pub fn conv_transpose2d_k_eq_s(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    precision: Precision,
) -> candle::Result<Tensor> {
    let (b, ci, h, w) = x.dims4()?;
    let (ci_w, co, kh, kw) = weight.dims4()?;
    if ci != ci_w || kh != kw || kh == 0 {
        candle::bail!(
            "conv_transpose2d: input {:?} and weight {:?} do not fit a square kernel = stride",
            x.dims(),
            weight.dims()
        )
    }
    let s = kh;
    let y = if matches!(x.device(), Device::Cpu) && !forced_candle() {
        let wm = weight.reshape((ci, co * s * s))?.t()?; // [co·s·s, ci]
        let xm = x.transpose(0, 1)?.reshape((ci, b * h * w))?; // [ci, b·h·w]
        let y = super::matmul::matmul_at(&wm, &xm, precision)?; // [co·s·s, b·h·w], rows (co, ky, kx), columns (b, i, j)
        y.reshape((co, s, s, b, h, w))?
            .permute((3, 0, 4, 1, 5, 2))? // [b, co, i, ky, j, kx]
            .reshape((b, co, h * s, w * s))?
    } else {
        x.conv_transpose2d(weight, 0, 0, s, 1)?
    };
    match bias {
        Some(bias) => y.broadcast_add(&bias.reshape((1, co, 1, 1))?),
        None => Ok(y),
    }
}

/// The im2col matrix of one chunk: `[k, nb·mc]`, rows `(ci, ky, kx)`, columns
/// `(image, oy - oy0, ox)` (see the module docs).
fn im2col<T: WithDType>(x: &[T], g: &ConvGeometry, c: Chunk) -> Vec<T> {
    let (mc, plane) = (c.m(g), g.h * g.w);
    let row_len = c.nb * mc;
    let mut col = vec![T::zero(); g.k() * row_len];
    col.par_chunks_mut(row_len.max(1)).enumerate().for_each(|(r, row)| {
        let (ci, ky, kx) = (r / (g.kh * g.kw), (r / g.kw) % g.kh, r % g.kw);
        let (ylo, yhi) = g.valid(ky, g.h, g.ho);
        let (xlo, xhi) = g.valid(kx, g.w, g.wo);
        for (j, dst) in row.chunks_mut(mc.max(1)).enumerate() {
            let src = &x[((c.n0 + j) * g.c_in + ci) * plane..][..plane];
            for oy in ylo.max(c.oy0)..yhi.min(c.oy1) {
                let iy = oy * g.stride + ky - g.padding;
                let srow = &src[iy * g.w..][..g.w];
                let drow = &mut dst[(oy - c.oy0) * g.wo..][..g.wo];
                if g.stride == 1 {
                    let ix0 = xlo + kx - g.padding;
                    drow[xlo..xhi].copy_from_slice(&srow[ix0..ix0 + (xhi - xlo)]);
                } else {
                    for (ox, d) in drow.iter_mut().enumerate().take(xhi).skip(xlo) {
                        *d = srow[ox * g.stride + kx - g.padding];
                    }
                }
            }
        }
    });
    col
}

/// Adds one chunk's `gcol` (`[k, nb·mc]`) back onto the input grid; `gx` holds the chunk's
/// images, `[nb, c_in, h, w]`.
fn col2im<T: WithDType>(gcol: &[T], g: &ConvGeometry, c: Chunk, gx: &mut [T]) {
    let (mc, plane) = (c.m(g), g.h * g.w);
    let row_len = c.nb * mc;
    gx.par_chunks_mut(plane.max(1)).enumerate().for_each(|(idx, dst)| {
        let (j, ci) = (idx / g.c_in, idx % g.c_in);
        for ky in 0..g.kh {
            let (ylo, yhi) = g.valid(ky, g.h, g.ho);
            for kx in 0..g.kw {
                let (xlo, xhi) = g.valid(kx, g.w, g.wo);
                let r = (ci * g.kh + ky) * g.kw + kx;
                let src = &gcol[r * row_len + j * mc..][..mc];
                for oy in ylo.max(c.oy0)..yhi.min(c.oy1) {
                    let iy = oy * g.stride + ky - g.padding;
                    let drow = &mut dst[iy * g.w..][..g.w];
                    let srow = &src[(oy - c.oy0) * g.wo..][..g.wo];
                    if g.stride == 1 {
                        let ix0 = xlo + kx - g.padding;
                        let n = xhi - xlo;
                        for (d, s) in drow[ix0..ix0 + n].iter_mut().zip(&srow[xlo..xhi]) {
                            *d += *s;
                        }
                    } else {
                        for (ox, s) in srow.iter().enumerate().take(xhi).skip(xlo) {
                            drow[ox * g.stride + kx - g.padding] += *s;
                        }
                    }
                }
            }
        }
    });
}

/// One chunk of NCHW maps with `ch` channels and `m` pixels per plane (`src` is the whole
/// tensor) → `[ch, nb·mc]` (channels first, the chunk's images side by side), rows `ld ≥
/// nb·mc` apart (the values past `nb·mc` in each row are zero).
fn images_to_rows<T: WithDType>(
    src: &[T],
    ch: usize,
    g: &ConvGeometry,
    c: Chunk,
    ld: usize,
) -> Vec<T> {
    let (m, mc, off) = (g.m(), c.m(g), c.oy0 * g.wo);
    let mut dst = vec![T::zero(); ch * ld];
    dst.par_chunks_mut(ld.max(1)).enumerate().for_each(|(k, row)| {
        for (j, d) in row[..c.nb * mc].chunks_mut(mc.max(1)).enumerate() {
            d.copy_from_slice(&src[((c.n0 + j) * ch + k) * m + off..][..mc]);
        }
    });
    dst
}

/// The row stride for `n` values a row that the GEMM reads in place as its A operand: `n`,
/// or 16 more when `n` is a multiple of 1024 (rows 4 KiB apart alias in L1, so the kernels
/// copy such an A into packed panels instead: for the weight gradient of a wide layer that
/// copy was made once per 2048 output columns and thread, 3 % of a ResNet50 /1 step).
fn a_row_stride(n: usize) -> usize {
    if n.is_multiple_of(1024) {
        n + 16
    } else {
        n
    }
}

/// `[ch, nb·mc]` → the chunk's part of the whole NCHW tensor `dst`.
fn rows_to_images<T: WithDType>(src: &[T], ch: usize, g: &ConvGeometry, c: Chunk, dst: &mut [T]) {
    let (m, mc, off) = (g.m(), c.m(g), c.oy0 * g.wo);
    let images = &mut dst[c.n0 * ch * m..(c.n0 + c.nb) * ch * m];
    images.par_chunks_mut(m.max(1)).enumerate().for_each(|(idx, d)| {
        let (j, k) = (idx / ch, idx % ch);
        d[off..off + mc].copy_from_slice(&src[k * c.nb * mc + j * mc..][..mc]);
    });
}

/// Runs `f` on the contiguous CPU data of `t`.
/// The contiguous slice a layout describes.
fn contiguous<'a, T>(data: &'a [T], layout: &Layout, what: &str) -> candle::Result<&'a [T]> {
    super::contiguous(data, layout, "conv2d", what)
}

fn check_shape(layout: &Layout, expected: &Shape, what: &str) -> candle::Result<()> {
    if layout.shape() != expected {
        candle::bail!("conv2d: {what} has shape {:?}, expected {expected:?}", layout.shape())
    }
    Ok(())
}

/// Runs a generic kernel on a pair of same-dtype f32/f64 storages.
macro_rules! dispatch2 {
    ($name:expr, $s1:expr, $l1:expr, $s2:expr, $l2:expr, $this:ident . $f:ident) => {
        match ($s1, $s2) {
            (CpuStorage::F32(a), CpuStorage::F32(b)) => {
                CpuStorage::F32($this.$f(
                    contiguous(a, $l1, "first operand")?,
                    contiguous(b, $l2, "second operand")?,
                )?)
            }
            (CpuStorage::F64(a), CpuStorage::F64(b)) => {
                CpuStorage::F64($this.$f(
                    contiguous(a, $l1, "first operand")?,
                    contiguous(b, $l2, "second operand")?,
                )?)
            }
            (a, b) => {
                candle::bail!("{}: unsupported dtypes {:?}, {:?}", $name, a.dtype(), b.dtype())
            }
        }
    };
}

/// The forward op `(x, weight) -> y` of [`conv2d`] (no bias); its `bwd` computes both gradients
/// with [`Conv2dBackwardInput`] and [`Conv2dBackwardWeight`].
#[derive(Debug, Clone, Copy)]
pub struct Conv2dIm2col(pub ConvGeometry);

impl Conv2dIm2col {
    fn forward<T: ConvElement>(&self, x: &[T], w: &[T]) -> candle::Result<Vec<T>> {
        let g = &self.0;
        let (k, m) = (g.k(), g.m());
        if g.b * g.c_out * m == 0 || k == 0 {
            return Ok(vec![T::zero(); g.b * g.c_out * m]);
        }
        if let Some(y) = T::direct_s1(x, w, g, &Epilogue::NONE)? {
            return Ok(y);
        }
        let mut out = vec![T::zero(); g.b * g.c_out * m];
        let wm = Mat::row_major(w, g.c_out, k);
        let mut y = Vec::new();
        for c in g.chunks() {
            let n = c.nb * c.m(g);
            if c.nb == 1 {
                // One image (or a band of its rows): `[c_out, band]` is already its place in
                // the output, rows m apart.
                let dst = &mut out[c.n0 * g.c_out * m + c.oy0 * g.wo..];
                T::conv_chunk(wm, x, g, c, dst, m)?;
            } else {
                y.resize(g.c_out * n, T::zero());
                T::conv_chunk(wm, x, g, c, &mut y, n)?;
                rows_to_images(&y, g.c_out, g, c, &mut out);
            }
        }
        Ok(out)
    }
}

/// `gw (+)= rows · colᵀ` with the chunk's im2col matrix written out.
fn weight_grad_explicit<T: ConvElement>(
    rows: Mat<'_, T>,
    x: &[T],
    g: &ConvGeometry,
    c: Chunk,
    gw: &mut [T],
    accumulate: bool,
) -> candle::Result<()> {
    let col = im2col(x, g, c);
    let col = Mat::row_major(&col, g.k(), c.nb * c.m(g));
    T::product(rows, col.t(), gw, Product { accumulate, ..Product::default() })
}

/// Element types with a convolution-chunk product `y[c_out, nb·mc] = W · col(x)`.
trait ConvElement: Element {
    /// The whole forward pass by the direct stride-1 kernel, where it applies (`None`: use
    /// the chunked product).
    fn direct_s1(
        _x: &[Self],
        _w: &[Self],
        _g: &ConvGeometry,
        _epi: &Epilogue<'_>,
    ) -> candle::Result<Option<Vec<Self>>> {
        Ok(None)
    }

    /// The weight gradient by the direct stride-1 kernel, where it applies (`None`: use
    /// `g · colᵀ`).
    fn weight_grad_s1(
        _x: &[Self],
        _gy: &[Self],
        _g: &ConvGeometry,
    ) -> candle::Result<Option<Vec<Self>>> {
        Ok(None)
    }

    /// `gw (+)= rows · colᵀ` for one chunk (`rows`: the chunk's output gradient `[c_out,
    /// nb·mc]`, `col` its im2col matrix), the weight gradient's product. By default with
    /// `col` written out.
    fn weight_grad_chunk(
        rows: Mat<'_, Self>,
        x: &[Self],
        g: &ConvGeometry,
        c: Chunk,
        gw: &mut [Self],
        accumulate: bool,
    ) -> candle::Result<()> {
        weight_grad_explicit(rows, x, g, c, gw, accumulate)
    }

    /// Writes the chunk's `W · col` into `y`, rows `ld` apart.
    fn conv_chunk(
        w: Mat<'_, Self>,
        x: &[Self],
        g: &ConvGeometry,
        c: Chunk,
        y: &mut [Self],
        ld: usize,
    ) -> candle::Result<()>;
}

impl ConvElement for f64 {
    /// im2col, then the product (f64 serves the gradient tests).
    fn conv_chunk(
        w: Mat<'_, f64>,
        x: &[f64],
        g: &ConvGeometry,
        c: Chunk,
        y: &mut [f64],
        ld: usize,
    ) -> candle::Result<()> {
        let n = c.nb * c.m(g);
        let col = im2col(x, g, c);
        let mut tmp = vec![0f64; g.c_out * n];
        f64::product(w, Mat::row_major(&col, g.k(), n), &mut tmp, Product::default())?;
        for (i, row) in tmp.chunks_exact(n.max(1)).enumerate() {
            y[i * ld..i * ld + n].copy_from_slice(row);
        }
        Ok(())
    }
}

impl ConvElement for f32 {
    /// Stride 1: `depthkit_kernels::conv` (B read straight from the padded input), with
    /// `epi` applied to each output tile; 1×1 convolutions with at most 4 outputs as sums of
    /// planes (`epi` applied after).
    fn direct_s1(
        x: &[f32],
        w: &[f32],
        g: &ConvGeometry,
        epi: &Epilogue<'_>,
    ) -> candle::Result<Option<Vec<f32>>> {
        if g.kh == 1 && g.kw == 1 && g.stride == 1 && g.padding == 0 && g.c_out <= 4 {
            let mut y = planes_sum(x, w, g);
            apply_epilogue(&mut y, g, epi);
            return Ok(Some(y));
        }
        // Tiles run along output rows (32 pixels wide on AVX-512, 16 on AVX2): narrow outputs
        // (the deep layers of a small image) would waste most of each tile, and go to the
        // implicit GEMM instead, whose tiles run across rows and images.
        let nr = depthkit_kernels::conv::tile_width();
        let tiles = g.wo.div_ceil(nr) * nr;
        // The direct kernel streams all the weights once per output row and reuses each
        // weight over one tile: weights that do not stay in the last-level cache (the
        // tutorial decoder's 1024- and 512-channel stages: 113 and 28 MB) go to the implicit
        // GEMM, which blocks them. ResNet50 /1 step on Zen 2 (16 MiB L3): no limit 5953 ms,
        // 2 MiB 5876, 8 MiB 5584–5637, 16 MiB 5476, 32 MiB 5521.
        const DIRECT_MAX_WEIGHT_BYTES: usize = 16 << 20;
        // 3×3 at stride 1 with AVX-512 or AVX2, under the same weight limit (its transformed
        // weights are 4× as large): Winograd F(4×4, 3×3), for rows of at least 4 tiles (13
        // pixels) that fill at least a quarter of its groups of tiles (16 or 8), and with the
        // AVX2 family at least 8 output channels (32→1 and 32→3 at 256² were slower than the
        // direct kernel there; with AVX-512 it won on every shape tried). Zen 4,
        // kernel bench (ms, direct -> Winograd): DPT fusion 64→64 @148×196 12.0 -> 4.7-5.9,
        // head 32→32 @518×686 51-64 -> 33, R50 decoder 320→128 @128² b2 128-131 -> 38-41,
        // 768→256 @64² b2 143-169 -> 74-87, U-Net 64→64 @32² b32 12.1 -> 5.0, 384→128 @16²
        // b32 68-73 -> 30 (the model runs that one as an implicit GEMM otherwise).
        if g.kh == 3
            && g.kw == 3
            && g.stride == 1
            && 4 * g.c_out * g.k() <= DIRECT_MAX_WEIGHT_BYTES
            && winograd_allowed()
        {
            use depthkit_kernels::winograd;
            let d = g.stride1();
            let (tiles, lanes) = (g.wo.div_ceil(4), winograd::group_tiles_for(g.wo));
            if winograd::supports(&d)
                && tiles >= 4
                && 4 * tiles >= tiles.div_ceil(lanes) * lanes
                && (lanes == 16 || g.c_out >= 8)
            {
                return winograd::conv3x3_winograd(&d, x, w, epi).map(Some).map_err(kernel_error);
            }
        }
        if g.stride != 1
            || g.kh != g.kw
            || 4 * g.wo < 3 * tiles
            || 4 * g.c_out * g.k() > DIRECT_MAX_WEIGHT_BYTES
        {
            return Ok(None);
        }
        // (At bf16 precision too: for these shapes the f32 direct kernel is faster than
        // packing bf16 panels for the tiles, and exact in f32.)
        let d = g.stride1();
        depthkit_kernels::conv::conv2d_s1_fused(&d, x, w, epi).map(Some).map_err(kernel_error)
    }

    /// Stride 1 with output rows of at least 16 pixels: `depthkit_kernels::conv_grad`
    /// (vectorised along output rows, no im2col). On AVX-512 up to 32 output channels: on the
    /// U-Net decoder's last stages (16 and 32 channels at 64² and 128², batch 32) it is 2–8×
    /// faster than `g · colᵀ` on an Intel Xeon, and from 64 channels on the product is as fast
    /// or faster. On AVX2 up to 128 channels (76–113 GFLOP/s against about 50 for im2col +
    /// product on Zen 2). On Zen 4, which splits 512-bit operations in two, the AVX2 kernel
    /// up to 128 channels: 1.0–3.5× faster than the AVX-512 kernel or the product on the
    /// ResNet18 /4 U-Net's layers (R18/4 step: weight gradient 554 -> 396 ms).
    /// `DEPTHKIT_CONV_WGRAD=im2col|direct` overrides the choice (for measurements).
    fn weight_grad_s1(x: &[f32], gy: &[f32], g: &ConvGeometry) -> candle::Result<Option<Vec<f32>>> {
        use depthkit_kernels::cpu::{self, Isa};
        let isa = match cpu::isa() {
            Isa::Avx512 if cpu::splits_512() => Isa::Avx2Fma,
            isa => isa,
        };
        let auto = match isa {
            Isa::Avx512 => g.c_out <= 32,
            // Zen 2, ResNet U-Net steps: up to 128 channels 2-4 % faster than up to 64; with
            // every width (1024 at batch 2) the step took 1.6× as long.
            Isa::Avx2Fma => g.c_out <= 128,
            Isa::Portable => false,
        };
        let direct = match wgrad_choice() {
            WgradChoice::Auto => auto,
            WgradChoice::Im2col => false,
            WgradChoice::Direct => isa != Isa::Portable,
        };
        if g.stride != 1 || g.wo < 16 || !direct {
            return Ok(None);
        }
        let d = g.stride1();
        depthkit_kernels::conv_grad::conv2d_s1_weight_grad_with(isa, &d, x, gy)
            .map(Some)
            .map_err(kernel_error)
    }

    /// With `colᵀ` packed panel by panel: from a zero-padded copy of the chunk at strides 1
    /// and 2, straight from the input ([`ImplicitColT`]) at other strides where the kernel has
    /// at most 64 taps; otherwise written out.
    fn weight_grad_chunk(
        rows: Mat<'_, f32>,
        x: &[f32],
        g: &ConvGeometry,
        c: Chunk,
        gw: &mut [f32],
        accumulate: bool,
    ) -> candle::Result<()> {
        let err = kernel_error;
        let a = MatRef::new(rows.data, rows.rows, rows.cols, rows.rs, rows.cs).map_err(err)?;
        let isa = depthkit_kernels::cpu::isa();
        let product = Gemm::new(a).isa(isa);
        let product = if accumulate { product.accumulate() } else { product };
        if padded_packing(g) {
            // Strides 1 and 2: `colᵀ` from a zero-padded copy of the chunk's images, packed by
            // the kernels (no masks, eight pixels a step). R18/4 U-Net step on Zen 2: the
            // weight gradient of the 8² and 4² layers 223 -> 187 ms.
            let out = MatMut::row_major(gw, g.c_out, g.k()).map_err(err)?;
            let pd = Padded::new(x, g, c);
            let colt = pd.operand(g, c)?;
            return product.run(&colt, out).map_err(err);
        }
        let Some(ok) = TapMasks::new(g) else {
            return weight_grad_explicit(rows, x, g, c, gw, accumulate);
        };
        let out = MatMut::row_major(gw, g.c_out, g.k()).map_err(err)?;
        let colt = ImplicitColT { x, g: *g, c, ok };
        product.run(&colt, out).map_err(err)
    }

    /// Implicit GEMM: the kernels pack panels of the im2col matrix from a zero-padded copy of
    /// the chunk (strides 1 and 2) or straight from the input ([`ImplicitCol`]), so it never
    /// exists in memory.
    fn conv_chunk(
        w: Mat<'_, f32>,
        x: &[f32],
        g: &ConvGeometry,
        c: Chunk,
        y: &mut [f32],
        ld: usize,
    ) -> candle::Result<()> {
        let err = kernel_error;
        let n = c.nb * c.m(g);
        let wm = MatRef::new(w.data, w.rows, w.cols, w.rs, w.cs).map_err(err)?;
        let len = if g.c_out == 0 { 0 } else { (g.c_out - 1) * ld + n };
        let ym = MatMut::new(&mut y[..len], g.c_out, n, ld).map_err(err)?;
        // f32 on the best family: bf16 is for the matrix products (see `ops::Precision`).
        let product = Gemm::new(wm).isa(depthkit_kernels::cpu::isa());
        // Strides 1 and 2: pad the chunk's images once, so that every panel row is a few
        // whole-row copies with no border tests, packed by the kernels (tap offsets advanced
        // step by step, no division per tap). R18/4 U-Net step on Zen 2, the 8² and 4²
        // layers: forward 118 -> 116 ms, input gradient 206 -> 199 ms.
        if padded_packing(g) {
            let pd = Padded::new(x, g, c);
            let col = pd.operand(g, c)?.im2col();
            return product.run(&col, ym).map_err(err);
        }
        let col = ImplicitCol { x, g: *g, c, ok: TapMasks::new(g) };
        product.run(&col, ym).map_err(err)
    }
}

/// Whether the implicit GEMM packs its panels from a zero-padded copy of the chunk
/// (`depthkit_kernels::im2col`): strides 1 and 2, whose gathers with border tests cost more
/// than the product on Zen 2 for the narrow layers and the stem, and 10 % of the weight
/// gradient of the tutorial decoder's wide 3×3 layers (ResNet50 /1 step 5067 -> 4847 ms).
/// Other strides (DINOv2's 14×14/14 patch embedding) gather from the input.
fn padded_packing(g: &ConvGeometry) -> bool {
    g.stride == 1 || g.stride == 2
}

/// A chunk's images zero-padded by the convolution's padding: `[nb, c_in, hp, wp]`, image
/// `n0 + i` at `i`, the input at `(padding, padding)`.
struct Padded {
    data: Vec<f32>,
    hp: usize,
    wp: usize,
}

impl Padded {
    fn new(x: &[f32], g: &ConvGeometry, c: Chunk) -> Self {
        let (hp, wp, p) = (g.h + 2 * g.padding, g.w + 2 * g.padding, g.padding);
        let img = g.c_in * g.h * g.w;
        let planes = &x[c.n0 * img..(c.n0 + c.nb) * img];
        let data = depthkit_kernels::conv::zero_pad(planes, c.nb * g.c_in, g.h, g.w, p, wp, 0);
        Padded { data, hp, wp }
    }

    /// The chunk's `colᵀ` over the padded images (`.im2col()` for the im2col matrix).
    fn operand(&self, g: &ConvGeometry, c: Chunk) -> candle::Result<PaddedColT<'_>> {
        let (hw, k, rows) = ((self.hp, self.wp), (g.kh, g.kw), (c.oy0, c.oy1));
        PaddedColT::new(&self.data, c.nb, g.c_in, hw, k, g.stride, rows, g.wo).map_err(kernel_error)
    }
}

/// A 1×1 convolution (stride 1, no padding) with at most 4 output channels (a depth head's
/// last layer) as a weighted sum of input planes, which streams the input once.
fn planes_sum(x: &[f32], w: &[f32], g: &ConvGeometry) -> Vec<f32> {
    let (plane, ci, co) = (g.h * g.w, g.c_in, g.c_out);
    let mut out = vec![0f32; g.b * co * plane];
    if out.is_empty() || ci == 0 {
        return out;
    }
    const CHUNK: usize = 4096;
    for (img, dst) in out.chunks_mut(co * plane).enumerate() {
        let src = &x[img * ci * plane..(img + 1) * ci * plane];
        for (o, row) in dst.chunks_mut(plane).enumerate() {
            let wo = &w[o * ci..(o + 1) * ci];
            row.par_chunks_mut(CHUNK).enumerate().for_each(|(c, d)| {
                let p0 = c * CHUNK;
                for (i, &wv) in wo.iter().enumerate() {
                    let s = &src[i * plane + p0..i * plane + p0 + d.len()];
                    d.iter_mut().zip(s).for_each(|(d, s)| *d += wv * s);
                }
            });
        }
    }
    out
}

/// Applies a per-channel bias and activation to an NCHW output in place (for the paths whose
/// kernels do not apply it themselves).
fn apply_epilogue(y: &mut [f32], g: &ConvGeometry, epi: &Epilogue<'_>) {
    let plane = g.m().max(1);
    let bias = match epi.bias {
        Bias::Rows(b) => Some(b),
        _ => None,
    };
    if bias.is_none() && epi.act == Act::None {
        return;
    }
    y.par_chunks_mut(plane).enumerate().for_each(|(r, p)| {
        if let Some(b) = bias {
            let b = b[r % g.c_out];
            p.iter_mut().for_each(|v| *v += b);
        }
        match epi.act {
            Act::None => {}
            Act::Relu => p.iter_mut().for_each(|v| *v = v.max(0.0)),
            Act::GeluErf => depthkit_kernels::activation::gelu_erf_in_place(p),
        }
    });
}

/// The im2col matrix of one chunk (`[k, nb·mc]`, as [`im2col`] would write it), packed panel
/// by panel straight from the input.
struct ImplicitCol<'a> {
    x: &'a [f32],
    g: ConvGeometry,
    c: Chunk,
    /// Which taps land inside the image, for panels that span several output rows (at most
    /// 64 taps).
    ok: Option<TapMasks>,
}

impl depthkit_kernels::PackB for ImplicitCol<'_> {
    fn rows(&self) -> usize {
        self.g.k()
    }

    fn cols(&self) -> usize {
        self.c.nb * self.c.m(&self.g)
    }

    fn pack_panel(&self, p0: usize, kc: usize, j0: usize, live: usize, nr: usize, dst: &mut [f32]) {
        let (g, c) = (&self.g, self.c);
        let (mc, plane) = (c.m(g), g.h * g.w);
        // The panel's columns as runs along output rows: (image, oy, ox0, len, offset).
        let mut runs = [(0usize, 0usize, 0usize, 0usize, 0usize); 64];
        let mut count = 0;
        let mut j = 0;
        while j < live {
            let col = j0 + j;
            let (img, rem) = (col / mc, col % mc);
            let (oy, ox) = (c.oy0 + rem / g.wo, rem % g.wo);
            let len = (g.wo - ox).min(live - j);
            runs[count] = (c.n0 + img, oy, ox, len, j);
            count += 1;
            j += len;
        }
        let taps = g.kh * g.kw;
        if let Some(ok) = self.ok.as_ref().filter(|_| count > 1 && nr <= 32) {
            // Short runs (output rows narrower than a panel): a copy and two fills per run
            // and step cost more than the values they move. Gather instead: column `j`
            // reads `x[base[j] + ci·plane + ky·w + kx − pad·(w + 1)]` when tap `ky·kw + kx`
            // lands inside the image (bit of `valid[j]`).
            let (mut base, mut valid) = ([0usize; 32], [0u64; 32]);
            for &(img, oy, ox0, len, off) in &runs[..count] {
                for t in 0..len {
                    let ox = ox0 + t;
                    base[off + t] = img * g.c_in * plane + oy * g.stride * g.w + ox * g.stride;
                    valid[off + t] = ok.at(oy, ox);
                }
            }
            let shift = g.padding * (g.w + 1);
            for p in 0..kc {
                let r = p0 + p;
                let (ci, t) = (r / taps, r % taps);
                let delta = ci * plane + (t / g.kw) * g.w + t % g.kw;
                let out = &mut dst[p * nr..(p + 1) * nr];
                for ((o, &b), &v) in out[..live].iter_mut().zip(&base).zip(&valid) {
                    // A valid tap has iy, ix ≥ 0: the index is at least 0.
                    *o = if v >> t & 1 != 0 { self.x[b + delta - shift] } else { 0.0 };
                }
                out[live..].fill(0.0);
            }
            return;
        }
        for p in 0..kc {
            let r = p0 + p;
            let (ci, ky, kx) = (r / (g.kh * g.kw), (r / g.kw) % g.kh, r % g.kw);
            let out = &mut dst[p * nr..(p + 1) * nr];
            out[live..].fill(0.0);
            let (xlo, xhi) = g.valid(kx, g.w, g.wo);
            for &(img, oy, ox0, len, off) in &runs[..count] {
                let seg = &mut out[off..off + len];
                let iy = (oy * g.stride + ky).checked_sub(g.padding).filter(|&iy| iy < g.h);
                let Some(iy) = iy else {
                    seg.fill(0.0);
                    continue;
                };
                let srow = &self.x[(img * g.c_in + ci) * plane + iy * g.w..][..g.w];
                // Output columns ox0..ox0+len; inputs exist for xlo..xhi.
                let (lo, hi) = (xlo.clamp(ox0, ox0 + len), xhi.clamp(ox0, ox0 + len));
                seg[..lo - ox0].fill(0.0);
                seg[hi.max(lo) - ox0..].fill(0.0);
                if hi > lo {
                    if g.stride == 1 {
                        let ix0 = lo + kx - g.padding;
                        copy_short(&mut seg[lo - ox0..hi - ox0], &srow[ix0..]);
                    } else {
                        for (t, d) in seg[lo - ox0..hi - ox0].iter_mut().enumerate() {
                            *d = srow[(lo + t) * g.stride + kx - g.padding];
                        }
                    }
                }
            }
        }
    }
}

/// Which kernel taps of each output pixel land inside the image (for at most 64 taps): bit
/// `ky·kw + kx` of `rows[oy] & cols[ox]`.
struct TapMasks {
    /// Per output row: the taps whose input row exists.
    rows: Vec<u64>,
    /// Per output column: the taps whose input column exists.
    cols: Vec<u64>,
}

impl TapMasks {
    /// `None` for kernels of more than 64 taps.
    fn new(g: &ConvGeometry) -> Option<Self> {
        if g.kh * g.kw > 64 {
            return None;
        }
        let mask = |out: usize, len: usize, along_y: bool| -> u64 {
            let mut bits = 0u64;
            for ky in 0..g.kh {
                for kx in 0..g.kw {
                    let tap = if along_y { ky } else { kx };
                    let i = (out * g.stride + tap).checked_sub(g.padding);
                    if i.is_some_and(|i| i < len) {
                        bits |= 1 << (ky * g.kw + kx);
                    }
                }
            }
            bits
        };
        let rows = (0..g.ho).map(|oy| mask(oy, g.h, true)).collect();
        let cols = (0..g.wo).map(|ox| mask(ox, g.w, false)).collect();
        Some(TapMasks { rows, cols })
    }

    /// The taps of output pixel `(oy, ox)` that land inside the image.
    fn at(&self, oy: usize, ox: usize) -> u64 {
        self.rows[oy] & self.cols[ox]
    }
}

/// The transpose of one chunk's im2col matrix (`[nb·mc, k]`: a row per output pixel, a column
/// per `(ci, ky, kx)`), packed panel by panel straight from the input for the weight gradient
/// `g · colᵀ`. Column `j` of pixel `p` is `x[base[p] + delta[j] − pad·(w + 1)]` when tap
/// `ky·kw + kx` of `j` lands inside the image, else 0.
struct ImplicitColT<'a> {
    x: &'a [f32],
    g: ConvGeometry,
    c: Chunk,
    ok: TapMasks,
}

impl depthkit_kernels::PackB for ImplicitColT<'_> {
    fn rows(&self) -> usize {
        self.c.nb * self.c.m(&self.g)
    }

    fn cols(&self) -> usize {
        self.g.k()
    }

    fn pack_panel(&self, p0: usize, kc: usize, j0: usize, live: usize, nr: usize, dst: &mut [f32]) {
        let (g, c) = (&self.g, self.c);
        let (mc, plane, taps) = (c.m(g), g.h * g.w, g.kh * g.kw);
        let (mut delta, mut tap) = ([0usize; 32], [0u32; 32]);
        for j in 0..live {
            let r = j0 + j;
            let (ci, t) = (r / taps, r % taps);
            delta[j] = ci * plane + (t / g.kw) * g.w + t % g.kw;
            tap[j] = t as u32;
        }
        let shift = g.padding * (g.w + 1);
        for (p, out) in dst.chunks_exact_mut(nr).take(kc).enumerate() {
            let pixel = p0 + p;
            let (img, rem) = (pixel / mc, pixel % mc);
            let (oy, ox) = (c.oy0 + rem / g.wo, rem % g.wo);
            let ok = self.ok.at(oy, ox);
            let base = (c.n0 + img) * g.c_in * plane + oy * g.stride * g.w + ox * g.stride;
            for ((o, &d), &t) in out[..live].iter_mut().zip(&delta).zip(&tap) {
                // A valid tap has iy, ix ≥ 0: the index is at least 0.
                *o = if ok >> t & 1 != 0 { self.x[base + d - shift] } else { 0.0 };
            }
            out[live..].fill(0.0);
        }
    }
}

impl CustomOp2 for Conv2dIm2col {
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
        let g = &self.0;
        check_shape(l1, &Shape::from((g.b, g.c_in, g.h, g.w)), "input")?;
        check_shape(l2, &Shape::from((g.c_out, g.c_in, g.kh, g.kw)), "weight")?;
        let _s = profile::scope(g.section("conv.fwd"), 2.0 * g.macs() as f64);
        let out = dispatch2!("conv2d", s1, l1, s2, l2, self.forward);
        Ok((out, g.out_shape()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>)> {
        let g = self.0;
        let grad = grad.contiguous()?;
        let gx = if x.track_op() {
            Some(grad.apply_op2_no_bwd(&w.contiguous()?, &Conv2dBackwardInput(g))?)
        } else {
            None
        };
        let gw = if w.track_op() {
            Some(x.contiguous()?.apply_op2_no_bwd(&grad, &Conv2dBackwardWeight(g))?)
        } else {
            None
        };
        Ok((gx, gw))
    }
}

/// `W'[ci, co, ky, kx] = W[co, ci, kh − 1 − ky, kw − 1 − kx]` (both spatial axes flipped: each
/// filter's taps reversed).
///
/// In blocks of 32 × 32 channels, the input-channel blocks in parallel: element by element,
/// the writes of the decoder's 1024-channel weights (28 M values) landed 36 KB apart, and the
/// copy took ~1.4 % of a ResNet50 /1 step.
fn flip_transpose<T: WithDType>(w: &[T], g: &ConvGeometry) -> Vec<T> {
    const BLOCK: usize = 32;
    let (taps, c_out, c_in) = (g.kh * g.kw, g.c_out, g.c_in);
    let mut out = vec![T::zero(); w.len()];
    if out.is_empty() {
        return out;
    }
    out.par_chunks_mut(BLOCK * c_out * taps).enumerate().for_each(|(blk, dst)| {
        let ci0 = blk * BLOCK;
        for co0 in (0..c_out).step_by(BLOCK) {
            for (i, row) in dst.chunks_exact_mut(c_out * taps).enumerate() {
                let ci = ci0 + i;
                for co in co0..(co0 + BLOCK).min(c_out) {
                    let src = &w[(co * c_in + ci) * taps..][..taps];
                    let d = &mut row[co * taps..][..taps];
                    d.iter_mut().zip(src.iter().rev()).for_each(|(d, s)| *d = *s);
                }
            }
        }
    });
    out
}

/// `(grad_y, weight) -> grad_x` of a convolution: `col2im(Wᵀ · g)`.
#[derive(Debug, Clone, Copy)]
pub struct Conv2dBackwardInput(pub ConvGeometry);

impl Conv2dBackwardInput {
    fn run<T: ConvElement>(&self, gy: &[T], w: &[T]) -> candle::Result<Vec<T>> {
        let g = &self.0;
        let (k, m, plane) = (g.k(), g.m(), g.h * g.w);
        if g.b * g.c_in * plane == 0 || m == 0 || g.c_out == 0 {
            return Ok(vec![T::zero(); g.b * g.c_in * plane]);
        }
        if g.stride == 1 && g.padding < g.kh && g.kh == g.kw {
            // The input gradient of a stride-1 convolution is a stride-1 convolution of the
            // output gradient with the flipped, transposed weights and padding k − 1 − p: the
            // forward's kernels (direct, or the implicit GEMM for narrow rows and large
            // weights), with no `Wᵀ·g` matrix written out and scattered back by col2im.
            let flipped = {
                let _s = profile::scope("conv.bwd_input: flip weights (inside)", 0.0);
                flip_transpose(w, g)
            };
            let t = ConvGeometry::new(
                (g.b, g.c_out, g.ho, g.wo),
                (g.c_in, g.c_out, g.kh, g.kw),
                1,
                g.kh - 1 - g.padding,
            )?;
            if (t.ho, t.wo) == (g.h, g.w) {
                return Conv2dIm2col(t).forward::<T>(gy, &flipped);
            }
        }
        let mut gx = vec![T::zero(); g.b * g.c_in * plane];
        let wt = Mat::row_major(w, g.c_out, k).t();
        let mut gcol = Vec::new();
        for c in g.chunks() {
            let n = c.nb * c.m(g);
            let rows = images_to_rows(gy, g.c_out, g, c, n);
            gcol.resize(k * n, T::zero());
            T::product(wt, Mat::row_major(&rows, g.c_out, n), &mut gcol, Product::default())?;
            let gx_images = &mut gx[c.n0 * g.c_in * plane..(c.n0 + c.nb) * g.c_in * plane];
            col2im(&gcol, g, c, gx_images);
        }
        Ok(gx)
    }
}

impl CustomOp2 for Conv2dBackwardInput {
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
        let g = &self.0;
        check_shape(l1, &g.out_shape(), "output gradient")?;
        check_shape(l2, &Shape::from((g.c_out, g.c_in, g.kh, g.kw)), "weight")?;
        let _s = profile::scope(g.section("conv.bwd_input"), 2.0 * g.macs() as f64);
        let out = dispatch2!("conv2d backward", s1, l1, s2, l2, self.run);
        Ok((out, Shape::from((g.b, g.c_in, g.h, g.w))))
    }
}

/// `(x, grad_y) -> grad_weight` of a convolution: `g · im2col(x)ᵀ`, summed over the batch.
#[derive(Debug, Clone, Copy)]
pub struct Conv2dBackwardWeight(pub ConvGeometry);

impl Conv2dBackwardWeight {
    fn run<T: ConvElement>(&self, x: &[T], gy: &[T]) -> candle::Result<Vec<T>> {
        let g = &self.0;
        let (k, m) = (g.k(), g.m());
        if g.b == 0 || m == 0 || k == 0 || g.c_out == 0 {
            return Ok(vec![T::zero(); g.c_out * k]);
        }
        if let Some(gw) = T::weight_grad_s1(x, gy, g)? {
            return Ok(gw);
        }
        let mut gw = vec![T::zero(); g.c_out * k];
        for (i, c) in g.chunks().into_iter().enumerate() {
            let n = c.nb * c.m(g);
            let ld = a_row_stride(n);
            let rows = images_to_rows(gy, g.c_out, g, c, ld);
            let a = Mat { data: &rows, rows: g.c_out, cols: n, rs: ld, cs: 1 };
            T::weight_grad_chunk(a, x, g, c, &mut gw, i > 0)?;
        }
        Ok(gw)
    }
}

impl CustomOp2 for Conv2dBackwardWeight {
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
        let g = &self.0;
        check_shape(l1, &Shape::from((g.b, g.c_in, g.h, g.w)), "input")?;
        check_shape(l2, &g.out_shape(), "output gradient")?;
        let _s = profile::scope(g.section("conv.bwd_weight"), 2.0 * g.macs() as f64);
        let out = dispatch2!("conv2d backward", s1, l1, s2, l2, self.run);
        Ok((out, Shape::from((g.c_out, g.c_in, g.kh, g.kw))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::Var;

    /// The blocked copy against the definition, with channel counts across and inside the
    /// 32-channel blocks and non-square kernels.
    #[test]
    fn flip_transpose_matches_the_definition() {
        for (co, ci, kh, kw) in [(37, 70, 3, 3), (5, 3, 1, 1), (64, 32, 3, 2), (1, 33, 7, 7)] {
            let g = ConvGeometry::new((1, ci, 9, 9), (co, ci, kh, kw), 1, 0).unwrap();
            let w: Vec<f32> = (0..co * ci * kh * kw).map(|i| i as f32).collect();
            let got = flip_transpose(&w, &g);
            for (o, i, y, x) in indices4(co, ci, kh, kw) {
                let want = w[((o * ci + i) * kh + (kh - 1 - y)) * kw + (kw - 1 - x)];
                assert_eq!(got[((i * co + o) * kh + y) * kw + x], want, "{co} {ci} {kh}×{kw}");
            }
        }
    }

    fn indices4(
        a: usize,
        b: usize,
        c: usize,
        d: usize,
    ) -> impl Iterator<Item = (usize, usize, usize, usize)> {
        (0..a).flat_map(move |i| {
            (0..b).flat_map(move |j| (0..c).flat_map(move |k| (0..d).map(move |l| (i, j, k, l))))
        })
    }

    fn rand(shape: &[usize], seed: u64, dtype: DType) -> Tensor {
        // A small deterministic generator: tests must not depend on candle's RNG.
        let n: usize = shape.iter().product();
        let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let data: Vec<f64> = (0..n)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
            })
            .collect();
        Tensor::from_vec(data, shape, &Device::Cpu).unwrap().to_dtype(dtype).unwrap()
    }

    fn max_rel(a: &Tensor, b: &Tensor) -> f64 {
        let d = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_dtype(DType::F64).unwrap();
        let s = b.abs().unwrap().max_all().unwrap().to_dtype(DType::F64).unwrap();
        d.to_scalar::<f64>().unwrap() / s.to_scalar::<f64>().unwrap().max(1e-30)
    }

    /// (b, c_in, h, w, c_out, k, stride, padding, bias)
    type Case = (usize, usize, usize, usize, usize, usize, usize, usize, bool);
    const CASES: &[Case] = &[
        (2, 3, 9, 7, 4, 3, 1, 1, true),
        (1, 5, 11, 13, 3, 3, 2, 1, false),
        (3, 3, 15, 10, 5, 7, 2, 3, false),
        (2, 4, 6, 5, 6, 1, 1, 0, true),
        (2, 6, 7, 9, 3, 1, 2, 0, false),
        (1, 2, 5, 5, 2, 3, 1, 0, true),
        (2, 3, 8, 8, 4, 3, 2, 0, false),
        (1, 2, 4, 6, 3, 7, 1, 3, true),
        (2, 3, 10, 9, 2, 2, 2, 0, false),
    ];

    /// Forward and both gradients against candle's own conv2d (in f64, so that differences are
    /// summation order only).
    #[test]
    fn matches_candle_forward_and_gradients() {
        for (i, &(b, ci, h, w, co, k, s, p, bias)) in CASES.iter().enumerate() {
            let seed = i as u64 * 10;
            let x = Var::from_tensor(&rand(&[b, ci, h, w], seed, DType::F64)).unwrap();
            let wt = Var::from_tensor(&rand(&[co, ci, k, k], seed + 1, DType::F64)).unwrap();
            let bt = Var::from_tensor(&rand(&[co], seed + 2, DType::F64)).unwrap();
            let bias_t = bias.then(|| bt.as_tensor());
            let ours = conv2d(&x, &wt, bias_t, s, p).unwrap();
            let mut theirs = x.conv2d(&wt, p, s, 1, 1).unwrap();
            if bias {
                theirs = theirs.broadcast_add(&bt.reshape((1, co, 1, 1)).unwrap()).unwrap();
            }
            assert_eq!(ours.dims(), theirs.dims(), "case {i}");
            let e = max_rel(&ours, &theirs);
            assert!(e < 1e-12, "case {i}: forward relative error {e}");
            let up = rand(ours.dims(), seed + 3, DType::F64);
            let g1 = (&ours * &up).unwrap().sum_all().unwrap().backward().unwrap();
            // candle's own backward derives the transposed conv's output padding from the height
            // alone, so it fails when height and width need different ones (15×10 with k7 s2 p3,
            // 10×9 with k2 s2); finite differences cover those cases.
            let (ho, wo) = (ours.dim(2).unwrap(), ours.dim(3).unwrap());
            let pad_h = h + 2 * p - ((ho - 1) * s + k);
            let pad_w = w + 2 * p - ((wo - 1) * s + k);
            let Ok(g2) = (&theirs * &up).unwrap().sum_all().unwrap().backward() else {
                assert_ne!(pad_h, pad_w, "candle's backward failed on case {i}");
                continue;
            };
            for (what, v) in [("x", &x), ("w", &wt)] {
                let (a, b) = (g1.get(v).unwrap(), g2.get(v).unwrap());
                let e = max_rel(a, b);
                assert!(e < 1e-12, "case {i}: d{what} relative error {e}");
            }
            if bias {
                let e = max_rel(g1.get(&bt).unwrap(), g2.get(&bt).unwrap());
                assert!(e < 1e-12, "case {i}: dbias relative error {e}");
            }
        }
    }

    /// Both gradients against central finite differences of the loss `Σ y · u` (f64).
    #[test]
    fn gradients_match_finite_differences() {
        for (i, &(b, ci, h, w, co, k, s, p, _)) in CASES.iter().enumerate() {
            let seed = 100 + i as u64 * 10;
            let x = Var::from_tensor(&rand(&[b, ci, h, w], seed, DType::F64)).unwrap();
            let wt = Var::from_tensor(&rand(&[co, ci, k, k], seed + 1, DType::F64)).unwrap();
            let y = conv2d(&x, &wt, None, s, p).unwrap();
            let up = rand(y.dims(), seed + 3, DType::F64);
            let loss = |x: &Tensor, w: &Tensor| -> f64 {
                let y = conv2d(x, w, None, s, p).unwrap();
                (y * &up).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
            };
            let grads = (&y * &up).unwrap().sum_all().unwrap().backward().unwrap();
            let eps = 1e-6;
            for (what, v) in [("x", &x), ("w", &wt)] {
                let analytic: Vec<f64> =
                    grads.get(v).unwrap().flatten_all().unwrap().to_vec1().unwrap();
                let base: Vec<f64> = v.flatten_all().unwrap().to_vec1().unwrap();
                // A spread of entries, including the first and the last (borders).
                let n = base.len();
                for idx in [0, n / 3, n / 2, n - 1, (7 * n) / 11] {
                    let probe = |d: f64| {
                        let mut p = base.clone();
                        p[idx] += d;
                        Tensor::from_vec(p, v.dims(), &Device::Cpu).unwrap()
                    };
                    let (plus, minus) = (probe(eps), probe(-eps));
                    let fd = if what == "x" {
                        (loss(&plus, &wt) - loss(&minus, &wt)) / (2.0 * eps)
                    } else {
                        (loss(&x, &plus) - loss(&x, &minus)) / (2.0 * eps)
                    };
                    let err = (fd - analytic[idx]).abs() / analytic[idx].abs().max(1.0);
                    assert!(err < 1e-7, "case {i}: d{what}[{idx}] fd {fd} vs {}", analytic[idx]);
                }
            }
        }
    }

    #[test]
    fn f32_matches_candle_and_chunks_split_the_batch() {
        // Large enough that COL_BUDGET splits the batch into several chunks.
        let (b, ci, h, w, co) = (5, 8, 200, 190, 4);
        let g = ConvGeometry::new((b, ci, h, w), (co, ci, 3, 3), 1, 1).unwrap();
        assert!(g.chunks().len() > 1 && g.chunks().iter().all(|c| c.nb < b));
        let x = Var::from_tensor(&rand(&[b, ci, h, w], 7, DType::F32)).unwrap();
        let wt = Var::from_tensor(&rand(&[co, ci, 3, 3], 8, DType::F32)).unwrap();
        let ours = conv2d(&x, &wt, None, 1, 1).unwrap();
        let theirs = x.conv2d(&wt, 1, 1, 1, 1).unwrap();
        assert!(max_rel(&ours, &theirs) < 1e-5);
        let up = rand(ours.dims(), 9, DType::F32);
        let g1 = (&ours * &up).unwrap().sum_all().unwrap().backward().unwrap();
        let x64 = x.to_dtype(DType::F64).unwrap();
        let w64 = wt.to_dtype(DType::F64).unwrap();
        let (xv, wv) = (Var::from_tensor(&x64).unwrap(), Var::from_tensor(&w64).unwrap());
        let y64 = conv2d(&xv, &wv, None, 1, 1).unwrap();
        let up64 = up.to_dtype(DType::F64).unwrap();
        let g2 = (&y64 * &up64).unwrap().sum_all().unwrap().backward().unwrap();
        let dx = g1.get(&x).unwrap().to_dtype(DType::F64).unwrap();
        let dw = g1.get(&wt).unwrap().to_dtype(DType::F64).unwrap();
        assert!(max_rel(&dx, g2.get(&xv).unwrap()) < 1e-5);
        assert!(max_rel(&dw, g2.get(&wv).unwrap()) < 1e-5);
    }

    /// The f32 kernels' gradients (the implicit GEMMs on narrow rows and strides: the input
    /// gradient as a convolution, the weight gradient with `colᵀ` packed from the input)
    /// against the f64 path, on every case above and on 8×8 and 4×4 maps with more channels.
    #[test]
    fn f32_gradients_match_f64_on_narrow_and_strided_convolutions() {
        // Narrow rows, wide rows with more than 128 output channels (`g·colᵀ` from the
        // padded copy on AVX2; 32² pixels: the gradient's rows padded to 1040 floats apart)
        // and stride 3 (the masked-gather packers).
        let extra: &[Case] = &[
            (4, 16, 8, 8, 24, 3, 1, 1, true),
            (3, 32, 4, 4, 20, 3, 1, 1, false),
            (1, 8, 6, 40, 160, 3, 1, 1, false),
            (1, 8, 32, 32, 136, 3, 1, 1, false),
            (2, 4, 11, 10, 5, 3, 3, 1, true),
        ];
        for (i, &(b, ci, h, w, co, k, s, p, bias)) in CASES.iter().chain(extra).enumerate() {
            let seed = 300 + i as u64 * 10;
            let grads = |dtype: DType| {
                let x = Var::from_tensor(&rand(&[b, ci, h, w], seed, dtype)).unwrap();
                let wt = Var::from_tensor(&rand(&[co, ci, k, k], seed + 1, dtype)).unwrap();
                let bt = Var::from_tensor(&rand(&[co], seed + 2, dtype)).unwrap();
                let y = conv2d(&x, &wt, bias.then(|| bt.as_tensor()), s, p).unwrap();
                let up = rand(y.dims(), seed + 3, dtype);
                let g = (&y * &up).unwrap().sum_all().unwrap().backward().unwrap();
                let get = |v: &Var| g.get(v).unwrap().to_dtype(DType::F64).unwrap();
                (get(&x), get(&wt))
            };
            let ((dx, dw), (dx64, dw64)) = (grads(DType::F32), grads(DType::F64));
            let (ex, ew) = (max_rel(&dx, &dx64), max_rel(&dw, &dw64));
            assert!(ex < 1e-5 && ew < 1e-5, "case {i}: dx {ex:e}, dw {ew:e}");
        }
    }

    /// One image alone exceeds COL_BUDGET: the work is split into bands of output rows.
    #[test]
    fn implicit_f32_forward_matches_candle_on_strides_paddings_and_bands() {
        // (b, c_in, h, w, c_out, k, stride, padding): 3×3, 1×1, the 14×14/14 patch embedding,
        // a 7×7/2 stem, stride 2 with odd sizes, one image big enough to be cut in bands, and
        // pointwise convolutions with one and with many output channels.
        let cases = [
            (3, 5, 17, 23, 7, 3, 1, 1),
            (2, 4, 9, 11, 33, 1, 1, 0),
            (1, 3, 28, 42, 16, 14, 14, 0),
            (2, 3, 31, 29, 8, 7, 2, 3),
            (1, 6, 15, 16, 5, 3, 2, 1),
            (1, 64, 256, 256, 3, 3, 1, 1),
            (2, 32, 37, 49, 1, 1, 1, 0),
            (1, 19, 70, 90, 40, 1, 1, 0),
        ];
        for (i, &(b, ci, h, w, co, k, s, p)) in cases.iter().enumerate() {
            let g = ConvGeometry::new((b, ci, h, w), (co, ci, k, k), s, p).unwrap();
            let x = rand(&[b, ci, h, w], 40 + i as u64, DType::F32);
            let wt = rand(&[co, ci, k, k], 50 + i as u64, DType::F32);
            let ours = conv2d(&x, &wt, None, s, p).unwrap();
            let (x64, w64) = (x.to_dtype(DType::F64).unwrap(), wt.to_dtype(DType::F64).unwrap());
            let theirs = x64.conv2d(&w64, p, s, 1, 1).unwrap();
            let e = max_rel(&ours.to_dtype(DType::F64).unwrap(), &theirs);
            assert!(e < 1e-5, "case {i} ({} chunks): relative error {e}", g.chunks().len());
        }
    }

    #[test]
    fn row_bands_match_candle() {
        for (i, &(b, ci, h, w, co, s)) in
            [(2, 64, 128, 128, 3, 1), (1, 128, 255, 255, 2, 2)].iter().enumerate()
        {
            let g = ConvGeometry::new((b, ci, h, w), (co, ci, 3, 3), s, 1).unwrap();
            let plan = g.chunks();
            assert!(plan.len() > b && plan.iter().all(|c| c.nb == 1), "case {i}: {plan:?}");
            let x = Var::from_tensor(&rand(&[b, ci, h, w], 80 + i as u64, DType::F64)).unwrap();
            let wt = Var::from_tensor(&rand(&[co, ci, 3, 3], 90 + i as u64, DType::F64)).unwrap();
            let ours = conv2d(&x, &wt, None, s, 1).unwrap();
            let theirs = x.conv2d(&wt, 1, s, 1, 1).unwrap();
            assert!(max_rel(&ours, &theirs) < 1e-12, "case {i}: forward");
            let up = rand(ours.dims(), 7, DType::F64);
            let g1 = (&ours * &up).unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = (&theirs * &up).unwrap().sum_all().unwrap().backward().unwrap();
            for v in [&x, &wt] {
                let e = max_rel(g1.get(v).unwrap(), g2.get(v).unwrap());
                assert!(e < 1e-12, "case {i}: gradient relative error {e}");
            }
        }
    }

    #[test]
    fn transposed_conv_kernel_equals_stride_matches_candle() {
        for (i, &(b, ci, h, w, co, s)) in
            [(1, 3, 5, 7, 4, 4), (2, 5, 3, 2, 3, 2), (1, 2, 1, 1, 2, 3)].iter().enumerate()
        {
            let x = rand(&[b, ci, h, w], 50 + i as u64, DType::F32);
            let wt = rand(&[ci, co, s, s], 60 + i as u64, DType::F32);
            let bias = rand(&[co], 70 + i as u64, DType::F32);
            let ours = conv_transpose2d_k_eq_s(&x, &wt, Some(&bias), Precision::F32).unwrap();
            let theirs = x
                .conv_transpose2d(&wt, 0, 0, s, 1)
                .unwrap()
                .broadcast_add(&bias.reshape((1, co, 1, 1)).unwrap())
                .unwrap();
            assert_eq!(ours.dims(), &[b, co, h * s, w * s]);
            let e = max_rel(&ours, &theirs);
            assert!(e < 1e-6, "case {i}: relative error {e}");
        }
        let x = rand(&[1, 3, 2, 2], 1, DType::F32);
        let w = rand(&[4, 2, 2, 2], 2, DType::F32);
        assert!(conv_transpose2d_k_eq_s(&x, &w, None, Precision::F32).is_err());
    }

    #[test]
    fn no_gradient_for_a_constant_input_and_bad_shapes_are_errors() {
        let x = rand(&[1, 2, 5, 5], 1, DType::F32);
        let w = Var::from_tensor(&rand(&[3, 2, 3, 3], 2, DType::F32)).unwrap();
        let grads = conv2d(&x, &w, None, 1, 1).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(grads.get(&x).is_none());
        assert!(grads.get(&w).is_some());
        let bad = rand(&[3, 4, 3, 3], 3, DType::F32);
        assert!(conv2d(&x, &bad, None, 1, 1).is_err());
        assert!(conv2d(&x, &w, None, 0, 1).is_err());
        let big = rand(&[3, 2, 9, 9], 4, DType::F32);
        assert!(conv2d(&x, &big, None, 1, 1).is_err());
    }

    #[test]
    fn fused_bias_and_relu_equal_the_separate_ops() {
        // (x shape, weight shape, stride, padding): direct 3×3 with 32 and 64 outputs, 1×1
        // with many and with 3 outputs (plane sums), and a strided conv (implicit GEMM).
        let cases = [
            ([1, 16, 9, 40], [32, 16, 3, 3], 1, 1),
            ([2, 8, 7, 33], [64, 8, 3, 3], 1, 1),
            ([1, 24, 5, 48], [20, 24, 1, 1], 1, 0),
            ([1, 24, 5, 48], [3, 24, 1, 1], 1, 0),
            ([1, 6, 11, 13], [10, 6, 3, 3], 2, 1),
        ];
        for (s, (xs, ws, stride, pad)) in cases.into_iter().enumerate() {
            let x = rand(&xs, s as u64, DType::F32);
            let w = rand(&ws, s as u64 + 10, DType::F32);
            let b = rand(&[ws[0]], s as u64 + 20, DType::F32);
            for relu in [false, true] {
                let want = conv2d(&x, &w, Some(&b), stride, pad).unwrap();
                let want = if relu { want.relu().unwrap() } else { want };
                let got = conv2d_fused(&x, &w, Some(&b), stride, pad, relu).unwrap();
                assert_eq!(got.dims(), want.dims());
                assert!(max_rel(&got, &want) < 1e-6, "case {s} relu {relu}");
            }
            let got = conv2d_fused(&x, &w, None, stride, pad, true).unwrap();
            let want = conv2d(&x, &w, None, stride, pad).unwrap().relu().unwrap();
            assert!(max_rel(&got, &want) < 1e-6, "case {s} without bias");
        }
        let x = rand(&[1, 4, 5, 5], 1, DType::F32);
        let w = rand(&[6, 4, 3, 3], 2, DType::F32);
        assert!(conv2d_fused(&x, &w, Some(&rand(&[5], 3, DType::F32)), 1, 1, false).is_err());
    }

    /// The fused op's gradients (ReLU mask, bias sums, both convolution gradients) against
    /// conv2d + bias + ReLU in f64, with and without bias and ReLU; only what tracks gradients
    /// gets one.
    #[test]
    fn fused_gradients_equal_the_separate_ops_in_f64() {
        let cases = [
            ([2, 16, 9, 40], [12, 16, 3, 3], 1, 1),
            ([2, 8, 7, 33], [40, 8, 3, 3], 1, 1),
            ([3, 5, 20, 17], [4, 5, 3, 3], 1, 1),
            ([1, 24, 5, 48], [20, 24, 1, 1], 1, 0),
            ([1, 6, 11, 13], [10, 6, 3, 3], 2, 1),
        ];
        for (s, (xs, ws, stride, pad)) in cases.into_iter().enumerate() {
            let x = Var::from_tensor(&rand(&xs, s as u64, DType::F32)).unwrap();
            let w = Var::from_tensor(&rand(&ws, s as u64 + 10, DType::F32)).unwrap();
            let b = Var::from_tensor(&rand(&[ws[0]], s as u64 + 20, DType::F32)).unwrap();
            let to64 = |t: &Tensor| Var::from_tensor(&t.to_dtype(DType::F64).unwrap()).unwrap();
            let (x64, w64, b64) = (to64(&x), to64(&w), to64(&b));
            for (relu, bias) in [(true, true), (false, true), (true, false)] {
                let y =
                    conv2d_fused(&x, &w, bias.then_some(b.as_tensor()), stride, pad, relu).unwrap();
                let y64 = conv2d(&x64, &w64, bias.then_some(b64.as_tensor()), stride, pad).unwrap();
                let y64 = if relu { y64.relu().unwrap() } else { y64 };
                let up = rand(y.dims(), s as u64 + 30, DType::F32);
                let g = (&y * &up).unwrap().sum_all().unwrap().backward().unwrap();
                let up64 = up.to_dtype(DType::F64).unwrap();
                let g64 = (&y64 * &up64).unwrap().sum_all().unwrap().backward().unwrap();
                let y32 = y64.to_dtype(DType::F32).unwrap();
                assert!(max_rel(&y, &y32) < 1e-5, "case {s}: forward");
                let mut pairs = vec![("x", &x, &x64), ("w", &w, &w64)];
                if bias {
                    pairs.push(("bias", &b, &b64));
                } else {
                    assert!(g.get(&b).is_none());
                }
                for (what, v, v64) in pairs {
                    let ours = g.get(v).unwrap().to_dtype(DType::F64).unwrap();
                    let e = max_rel(&ours, g64.get(v64).unwrap());
                    assert!(
                        e < 1e-5,
                        "case {s} relu {relu} bias {bias}: d{what} relative error {e}"
                    );
                }
            }
            // A constant input gets no gradient; the weight still does.
            let xc = x.as_tensor().detach();
            let y = conv2d_fused(&xc, &w, Some(b.as_tensor()), stride, pad, true).unwrap();
            let g = y.sum_all().unwrap().backward().unwrap();
            assert!(g.get(&xc).is_none() && g.get(&w).is_some());
        }
    }
}
