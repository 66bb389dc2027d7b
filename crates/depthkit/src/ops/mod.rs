//! Tensor operations that candle 0.11 lacks or runs slowly on the CPU, written as custom ops
//! with their own gradients.
//!
//! - [`max_pool2d`]: 2-D max-pooling with padding and any stride, with a backward pass that
//!   matches PyTorch (ResNet's stem pool is 3×3, stride 2, padding 1; candle's own max-pool has
//!   neither padding nor a backward for kernel ≠ stride).
//! - [`conv2d`], [`Conv2d`]: convolution on `depthkit_kernels::conv` (Winograd, direct or
//!   implicit GEMM, chosen per geometry), forward and both gradients (candle's CPU backward is
//!   a naive transposed convolution); candle's op on other devices.
//! - [`conv_transpose2d_k_eq_s`]: a transposed convolution whose kernel equals its stride (DPT's
//!   reassemble upsampling) as one matmul and a reshuffle.
//! - [`matmul()`], [`linear()`]: matrix products on `depthkit-kernels` (AVX-512 / AVX2 GEMM).
//! - [`Precision`]: f32 or bf16 (AMX or AVX512-BF16) arithmetic for a matrix product, like
//!   PyTorch's `set_float32_matmul_precision` but carried by each call: [`matmul_at`],
//!   [`Linear::with_precision`], [`attention()`], [`ConvTranspose2d::forward_at`] (the other
//!   convolutions stay f32).
//! - [`attention()`]: softmax(q·kᵀ)·v in blocks of query rows, never holding all the scores;
//!   [`attention_qkv`] the same straight from a fused q/k/v projection, heads merged. With
//!   gradients, a flash-attention-style backward (`attention_grad`).
//! - [`batch_norm_train`]: BatchNorm with batch statistics as one op (two reading passes and
//!   one writing pass forward, one of each backward) instead of candle's dozen.
//! - [`upsample2x_cat`]: the U-Net decoder's nearest ×2 upsampling and skip concatenation in one
//!   op (candle's upsampling backward is a grouped convolution, one per channel).
//! - [`add_relu`]: a residual block's `relu(y + shortcut)` as one op (one pass forward, one
//!   backward, instead of candle's two and about ten); [`scaled_residual`]: a transformer's
//!   LayerScale join `residual + scale ⊙ y` likewise; [`relu`] with PyTorch's gradient at 0.
//! - [`gelu_erf`]: the exact GELU with an exact derivative (candle's rounds `1/√(2π)`).
//! - [`layer_norm()`]: two-pass LayerNorm as one op with its backward.
//! - [`box_mean3`]: the mean of every 3 × 3 window (`avg_pool2d(x, 3, stride=1)`) with its
//!   backward (candle's average pool has none at stride 1): SSIM's local statistics.
//! - [`dssim3`]: Monodepth's `clamp((1 − SSIM) / 2, 0, 1)` over 3 × 3 windows as one op with
//!   both images' gradients (instead of five box means and twenty element-wise ops).
//! - [`grid_sample()`]: PyTorch's bilinear `grid_sample` (zeros or border padding, either
//!   corner alignment) with the gradients of the image and of the grid (candle has none).
//! - [`recompute`]: activation recomputation per block (a block's backward runs its forward
//!   again instead of keeping its activations).
//! - [`profile`]: opt-in wall time and FLOPs per named section (`DEPTHKIT_PROFILE=1`).

pub(crate) mod attention;
mod attention_grad;
pub(crate) mod batchnorm;
mod box_mean;
pub(crate) mod conv;
pub(crate) mod custom;
mod gelu;
pub(crate) mod grid_sample;
pub(crate) mod layer_norm;
pub(crate) mod matmul;
pub(crate) mod maxpool;
pub mod profile;
pub mod recompute;
pub(crate) mod residual;
mod ssim;
#[cfg(test)]
mod test_rand;
pub(crate) mod upsample;

pub use attention::{attention, attention_qkv};
pub use batchnorm::{batch_norm_train, BatchStats};
pub use box_mean::box_mean3;
pub use conv::{conv2d, conv2d_fused, conv_transpose2d_k_eq_s, Conv2d, ConvTranspose2d};
pub use depthkit_kernels::Precision;
pub use gelu::gelu_erf;
pub use grid_sample::{grid_sample, GridPadding};
pub use layer_norm::layer_norm;
pub use matmul::{linear, matmul, matmul_at, Activation, Linear};
pub use maxpool::{max_pool2d, MaxPool2d};
pub use residual::{add_relu, relu, scaled_residual};
pub use ssim::dssim3;
pub use upsample::upsample2x_cat;
