//! Small building blocks shared by the models.

use crate::Result;
use candle::{DType, Module, Tensor, D};
use candle_nn::VarBuilder;

/// LayerNorm over the last dimension with a two-pass (mean, then centred variance) computation.
///
/// candle-nn's fused `layer_norm` computes the variance as `E[x²] − E[x]²` in f32, which loses
/// precision when the mean is large against the spread (as in a ViT's residual stream); PyTorch
/// does not. This version matches PyTorch to f32 rounding. Names: `weight`, `bias`. f32 on the
/// CPU without gradients runs `depthkit_kernels::norm` (the same arithmetic, one pass per row);
/// f32 and f64 on the CPU with gradients [`crate::ops::layer_norm`], with its own backward.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// Loads `weight` and `bias` of size `dim` under `vb`.
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self { weight: vb.get(dim, "weight")?, bias: vb.get(dim, "bias")?, eps })
    }

    /// The same layer on detached copies of its weights.
    pub fn detached(&self) -> Self {
        Self { weight: self.weight.detach(), bias: self.bias.detach(), eps: self.eps }
    }
}

impl LayerNorm {
    /// The f32 CPU path without gradients: one pass of `depthkit_kernels::norm` per block of
    /// rows, in parallel (the same two-pass arithmetic).
    fn forward_kernel(&self, x: &Tensor) -> candle::Result<Option<Tensor>> {
        use rayon::prelude::*;
        let tracked = x.track_op() || self.weight.track_op() || self.bias.track_op();
        if tracked
            || !matches!(x.device(), candle::Device::Cpu)
            || x.dtype() != DType::F32
            || self.weight.dtype() != DType::F32
            || self.bias.dtype() != DType::F32
        {
            return Ok(None);
        }
        let n = x.dim(D::Minus1)?;
        if n == 0 || self.weight.dims() != [n] || self.bias.dims() != [n] {
            return Ok(None);
        }
        let (x, g, b) = (x.contiguous()?, self.weight.contiguous()?, self.bias.contiguous()?);
        use crate::ops::matmul::with_cpu_slice;
        let gamma = with_cpu_slice(&g, |v: &[f32]| v.to_vec())?;
        let beta = with_cpu_slice(&b, |v: &[f32]| v.to_vec())?;
        let eps = self.eps as f32;
        let out = with_cpu_slice(&x, |xs: &[f32]| {
            let mut out = vec![0f32; xs.len()];
            out.par_chunks_mut(n * 64).zip(xs.par_chunks(n * 64)).for_each(|(o, xi)| {
                depthkit_kernels::norm::layer_norm_rows(xi, o, &gamma, &beta, eps)
            });
            out
        })?;
        Tensor::from_vec(out, x.dims(), x.device()).map(Some)
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> candle::Result<Tensor> {
        if let Some(y) = self.forward_kernel(x)? {
            return Ok(y);
        }
        let (w, b) = (&self.weight, &self.bias);
        let cpu = |t: &Tensor| matches!(t.device(), candle::Device::Cpu);
        let tracked = x.track_op() || w.track_op() || b.track_op();
        if tracked && cpu(x) && matches!(x.dtype(), DType::F32 | DType::F64) {
            // With gradients: one op with its own backward (candle's composition below keeps
            // eight intermediates of the input's size for its backward).
            if w.dtype() == x.dtype() && b.dtype() == x.dtype() && cpu(w) && cpu(b) {
                return crate::ops::layer_norm(x, w, b, self.eps);
            }
        }
        let dtype = x.dtype();
        let x = match dtype {
            DType::F16 | DType::BF16 => x.to_dtype(DType::F32)?,
            _ => x.clone(),
        };
        let mean = x.mean_keepdim(D::Minus1)?;
        let centred = x.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = centred.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        normed.to_dtype(dtype)?.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)
    }
}
