//! depthkit's CPU kernels.
//!
//! This crate holds the code that needs `unsafe`: SIMD intrinsics behind run-time CPU feature
//! detection and the raw pointers that let threads write disjoint tiles of one output. The
//! `depthkit` library itself stays free of `unsafe`; it calls the safe functions exported here.
//!
//! - [`mat`]: the floor the drivers share: strided matrix views, self-packing operands, the
//!   epilogue a product applies to its output, and [`KernelError`], the kernels' one error.
//! - [`gemm`]: `C (+)= A · B` for f32 matrices with arbitrary row and column strides (so
//!   transposed operands need no copy), one builder for every use ([`Gemm`]). Operands are
//!   packed into cache-sized panels and multiplied by a register-blocked micro-kernel: AVX-512F
//!   (14 × 32) where the CPU has it, AVX2 + FMA (6 × 16) next, portable Rust (4 × 8) everywhere
//!   else (and on aarch64). The work is split over rayon's current thread pool.
//! - [`conv`]: 2-D convolution, forward and both gradients, through a [`conv::ConvPlan`] that
//!   chooses the algorithm once per geometry: Winograd F(4 × 4, 3 × 3), the direct stride-1
//!   kernel (the GEMM micro-kernel reading the input through a table of tap offsets), or the
//!   implicit GEMM (im2col panels packed straight from the input); the stride-1 weight
//!   gradient vectorised along output rows.
//! - [`activation`]: the exact (erf) GELU, vectorised.
//! - [`norm`]: two-pass LayerNorm over rows.
//! - [`softmax`]: row softmax with a vectorised exponential.
//! - [`pool`]: 3 × 3 / stride-2 max-pooling (ResNet's stem) with the winner of each window.
//! - [`sgm`]: semi-global stereo matching: census transform and costs, path aggregation
//!   (AVX-512BW / AVX2), winner-take-all.
//! - [`peak`]: the measured FMA peak, for reporting efficiency.
//! - [`bf16`]: the bf16 engines (f32 accumulation): AMX tiles, or AVX512-BF16 dot products on
//!   CPUs without AMX; a product takes them when it asks for [`Precision::Bf16`] and the CPU
//!   has either.
//! - [`cpu`]: which kernel family this process uses.
//! - [`alloc`]: malloc settings that keep freed tensor memory for reuse.
//! - [`switches`]: every `DEPTHKIT_*` environment switch, read once into one typed struct.
//!
//! Every kernel is checked against a straightforward triple loop on random shapes, odd sizes
//! and tails included (`tests/gemm.rs`).

#![warn(missing_docs)]

pub mod activation;
pub mod alloc;
pub mod bf16;
pub mod conv;
pub mod cpu;
pub mod gemm;
pub mod mat;
pub mod norm;
pub mod peak;
pub mod pool;
pub mod sgm;
pub mod softmax;
pub mod switches;
mod tile;

pub use gemm::{Gemm, PackedB, Precision};
pub use mat::{Act, Bias, Epilogue, KernelError, MatMut, MatRef, PackB};
