//! 2-D convolution on the CPU (f32, NCHW, `dilation = 1`, `groups = 1`): forward and both
//! gradients, each by the algorithm that suits the geometry on this CPU.
//!
//! [`ConvPlan::new`] takes a [`ConvGeometry`] and chooses, once, how each pass runs
//! ([`plan`]): Winograd F(4×4, 3×3) for 3×3 stride-1 layers with rows wide enough to fill its
//! groups of tiles ([`winograd`]), the direct stride-1 kernel that reads the input in place
//! ([`direct`]), sums of planes for 1×1 layers with a few outputs, and otherwise the implicit
//! GEMM (`W · col` with the im2col matrix packed panel by panel, `implicit`). The input
//! gradient of a stride-1 layer is the forward of the output gradient with flipped weights;
//! the weight gradient runs on the direct kernel of [`weight_grad`] or as `g · colᵀ`.
//!
//! - [`geometry`]: [`ConvGeometry`], the one description of a convolution's shapes, and its
//!   chunks (bounded im2col matrices).
//! - [`plan`]: the choice of algorithm.
//! - [`direct`], [`winograd`], [`weight_grad`]: the stride-1 kernels.
//! - `implicit`: the im2col formulation on the GEMM, chunk by chunk.
//! - [`im2col`] (`PaddedCol`, `PaddedColT`, from a zero-padded copy made by [`pad`]) and
//!   `gather` (straight from the input): the GEMM operands that pack themselves.
//! - [`layout`]: im2col, col2im, flipped weights and the other moves between maps and
//!   matrices, for any element type (the library's f64 reference path uses them too).
//! - `pointwise`: plane sums and the epilogue over a whole output.

pub mod direct;
mod gather;
pub mod geometry;
pub mod im2col;
pub(crate) mod implicit;
pub mod layout;
pub mod pad;
pub mod plan;
mod pointwise;
pub mod weight_grad;
pub mod winograd;

pub use geometry::{Chunk, ConvGeometry, COL_BUDGET};
pub use plan::{ForwardAlgorithm, InputGradAlgorithm, WeightGradAlgorithm};

use crate::mat::{Act, Bias, Epilogue, KernelError};

/// A convolution with its algorithms chosen: build one per geometry ([`ConvPlan::new`] is
/// cheap: a few comparisons), then run any of its passes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvPlan {
    g: ConvGeometry,
    forward: ForwardAlgorithm,
    input_grad: InputGradAlgorithm,
    weight_grad: WeightGradAlgorithm,
}

impl ConvPlan {
    /// The algorithms for `g` on this CPU.
    pub fn new(g: ConvGeometry) -> Self {
        Self {
            g,
            forward: plan::forward(&g),
            input_grad: plan::input_grad(&g),
            weight_grad: plan::weight_grad(&g),
        }
    }

    /// The geometry.
    pub fn geometry(&self) -> &ConvGeometry {
        &self.g
    }

    /// How [`ConvPlan::forward`] runs.
    pub fn forward_algorithm(&self) -> ForwardAlgorithm {
        self.forward
    }

    /// How [`ConvPlan::backward_input`] runs.
    pub fn input_grad_algorithm(&self) -> InputGradAlgorithm {
        self.input_grad
    }

    /// How [`ConvPlan::backward_weight`] runs.
    pub fn weight_grad_algorithm(&self) -> WeightGradAlgorithm {
        self.weight_grad
    }

    /// `y = act(conv(x, weight) + bias)` with `act` a ReLU if `relu` (else the identity),
    /// `[b, c_out, ho, wo]`; the bias and ReLU are applied per output tile where the kernel
    /// allows (Winograd, direct), over the output after the product otherwise.
    ///
    /// # Shapes
    /// `x`: `[b, c_in, h, w]`, `weight`: `[c_out, c_in, kh, kw]`, `bias`: `[c_out]`.
    ///
    /// # Errors
    /// If a slice does not have the size the geometry gives.
    pub fn forward(
        &self,
        x: &[f32],
        weight: &[f32],
        bias: Option<&[f32]>,
        relu: bool,
    ) -> Result<Vec<f32>, KernelError> {
        let g = &self.g;
        check("conv2d forward", "input", x.len(), g.input_len())?;
        check("conv2d forward", "weight", weight.len(), g.weight_len())?;
        if let Some(b) = bias {
            check("conv2d forward", "bias", b.len(), g.c_out)?;
        }
        let epi = Epilogue {
            bias: bias.map_or(Bias::None, Bias::Rows),
            act: if relu { Act::Relu } else { Act::None },
            ..Epilogue::NONE
        };
        run_forward(self.forward, g, x, weight, &epi)
    }

    /// `gx = ∂L/∂x`, `[b, c_in, h, w]`, from the output gradient and the weight.
    ///
    /// # Shapes
    /// `gy`: `[b, c_out, ho, wo]`, `weight`: `[c_out, c_in, kh, kw]`.
    ///
    /// # Errors
    /// If a slice does not have the size the geometry gives.
    pub fn backward_input(&self, gy: &[f32], weight: &[f32]) -> Result<Vec<f32>, KernelError> {
        let g = &self.g;
        check("conv2d backward_input", "output gradient", gy.len(), g.output_len())?;
        check("conv2d backward_input", "weight", weight.len(), g.weight_len())?;
        match self.input_grad {
            InputGradAlgorithm::Empty => Ok(vec![0f32; g.input_len()]),
            InputGradAlgorithm::Flipped(alg) => {
                let t = g.transposed_s1().ok_or_else(|| {
                    KernelError::unsupported(format!("conv2d: a stride-1 transpose of {g:?}"))
                })?;
                let flipped = layout::flip_transpose(weight, g);
                run_forward(alg, &t, gy, &flipped, &Epilogue::NONE)
            }
            InputGradAlgorithm::Col2im => implicit::backward_input(g, gy, weight),
        }
    }

    /// `gw = ∂L/∂weight`, `[c_out, c_in, kh, kw]`, from the input and the output gradient
    /// (summed over the batch).
    ///
    /// # Shapes
    /// `x`: `[b, c_in, h, w]`, `gy`: `[b, c_out, ho, wo]`.
    ///
    /// # Errors
    /// If a slice does not have the size the geometry gives.
    pub fn backward_weight(&self, x: &[f32], gy: &[f32]) -> Result<Vec<f32>, KernelError> {
        let g = &self.g;
        check("conv2d backward_weight", "input", x.len(), g.input_len())?;
        check("conv2d backward_weight", "output gradient", gy.len(), g.output_len())?;
        match self.weight_grad {
            WeightGradAlgorithm::Empty => Ok(vec![0f32; g.weight_len()]),
            WeightGradAlgorithm::Direct(isa) => {
                weight_grad::conv2d_s1_weight_grad_with(isa, g, x, gy)
            }
            WeightGradAlgorithm::ImplicitGemm => implicit::backward_weight(g, x, gy),
        }
    }
}

/// The forward of `g` by `alg`, `epi` a row bias and a ReLU at most (checked by the callers).
fn run_forward(
    alg: ForwardAlgorithm,
    g: &ConvGeometry,
    x: &[f32],
    w: &[f32],
    epi: &Epilogue<'_>,
) -> Result<Vec<f32>, KernelError> {
    let mut y = match alg {
        ForwardAlgorithm::Winograd => return winograd::conv3x3_winograd(g, x, w, epi),
        ForwardAlgorithm::Direct => return direct::conv2d_s1_fused(g, x, w, epi),
        ForwardAlgorithm::Empty => vec![0f32; g.output_len()],
        ForwardAlgorithm::PlaneSum => pointwise::planes_sum(x, w, g),
        ForwardAlgorithm::ImplicitGemm => implicit::forward(g, x, w)?,
    };
    pointwise::apply_epilogue(&mut y, g, epi);
    Ok(y)
}

fn check(pass: &'static str, what: &str, got: usize, want: usize) -> Result<(), KernelError> {
    if got != want {
        return Err(KernelError::shape(
            pass,
            format!("{want} values of {what} (the geometry's)"),
            format!("{got}"),
        ));
    }
    Ok(())
}
