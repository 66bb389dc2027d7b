//! The transposed convolution whose kernel equals its stride (DPT's reassemble upsampling): one
//! matrix product and a reshuffle.

use candle::{Device, Module, Tensor};
use candle_nn::{ConvTranspose2dConfig, Init, VarBuilder};
use depthkit_kernels::Precision;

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
/// `[b, c_out, h·s, w·s]`. The product runs at `precision` (f32 where the CPU has no bf16
/// engine).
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
    let y = if matches!(x.device(), Device::Cpu) && !super::forced_candle() {
        let wm = weight.reshape((ci, co * s * s))?.t()?; // [co·s·s, ci]
        let xm = x.transpose(0, 1)?.reshape((ci, b * h * w))?; // [ci, b·h·w]
        let y = crate::ops::matmul::matmul_at(&wm, &xm, precision)?; // [co·s·s, b·h·w], rows (co, ky, kx), columns (b, i, j)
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

/// A transposed convolution layer (PyTorch's `nn.ConvTranspose2d`, candle-nn's
/// `ConvTranspose2d`): `weight` `[c_in, c_out, k, k]` and `bias` `[c_out]` under those names.
/// Kernel = stride, no padding, no dilation (DPT's ×4 and ×2 upsampling) takes
/// [`conv_transpose2d_k_eq_s`]; other configurations candle's op.
#[derive(Debug, Clone)]
pub struct ConvTranspose2d {
    weight: Tensor,
    bias: Option<Tensor>,
    config: ConvTranspose2dConfig,
}

impl ConvTranspose2d {
    /// `weight` (`[c_in, c_out, k, k]`) and `bias` (`[c_out]`) from `vb`, with candle-nn's
    /// initialisation for fresh weights (both uniform in `±1/(√c_out · k)`).
    ///
    /// # Errors
    /// If `vb` holds a tensor of another shape, or none.
    pub fn load(
        vb: VarBuilder,
        c_in: usize,
        c_out: usize,
        k: usize,
        config: ConvTranspose2dConfig,
    ) -> candle::Result<Self> {
        let bound = 1. / (c_out as f64).sqrt() / k as f64;
        let init = Init::Uniform { lo: -bound, up: bound };
        let weight = vb.get_with_hints((c_in, c_out, k, k), "weight", init)?;
        let bias = vb.get_with_hints(c_out, "bias", init)?;
        Ok(Self { weight, bias: Some(bias), config })
    }

    /// The weight, `[c_in, c_out, kh, kw]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The configuration.
    pub fn config(&self) -> &ConvTranspose2dConfig {
        &self.config
    }

    /// Multiply-adds of one forward over `x` (for profiling).
    ///
    /// # Errors
    /// If `x` or the weight is not 4-dimensional.
    pub fn macs(&self, x: &Tensor) -> candle::Result<usize> {
        let (b, _, h, w) = x.dims4()?;
        let (ci, co, kh, kw) = self.weight.dims4()?;
        Ok(b * h * w * ci * co * kh * kw)
    }

    /// # Shapes
    /// `x`: `[b, c_in, h, w]` → `[b, c_out, (h − 1)·s − 2p + k + output_padding, …]`.
    ///
    /// # Errors
    /// On an input whose channels do not fit the layer.
    pub fn forward(&self, x: &Tensor) -> candle::Result<Tensor> {
        self.forward_at(x, Precision::F32)
    }

    /// [`ConvTranspose2d::forward`] with the k = s product at `precision`.
    ///
    /// # Errors
    /// On an input whose channels do not fit the layer.
    pub fn forward_at(&self, x: &Tensor, precision: Precision) -> candle::Result<Tensor> {
        let k = self.weight.dim(2)?;
        let cfg = &self.config;
        if cfg.stride == k && cfg.padding == 0 && cfg.output_padding == 0 && cfg.dilation == 1 {
            return conv_transpose2d_k_eq_s(x, &self.weight, self.bias.as_ref(), precision);
        }
        let nn = candle_nn::ConvTranspose2d::new(self.weight.clone(), self.bias.clone(), *cfg);
        nn.forward(x)
    }
}

impl Module for ConvTranspose2d {
    fn forward(&self, x: &Tensor) -> candle::Result<Tensor> {
        ConvTranspose2d::forward(self, x)
    }
}
