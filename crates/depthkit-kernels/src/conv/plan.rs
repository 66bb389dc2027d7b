//! Which algorithm computes each pass of a convolution on this CPU, chosen once per geometry
//! from the kernel families the CPU runs (`cpu::isa`, `cpu::splits_512`), the shapes, and the
//! switches (`DEPTHKIT_CONV_WINOGRAD`, `DEPTHKIT_CONV_WGRAD`).

use super::geometry::ConvGeometry;
use super::{direct, winograd};
use crate::cpu::{self, Isa};
use crate::switches::{switches, ConvWgrad};

/// How the forward pass (and a stride-1 input gradient, which is a convolution too) runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ForwardAlgorithm {
    /// No output or no inputs: zeros, then the epilogue.
    Empty,
    /// A 1×1 convolution with at most 4 outputs (a depth head's last layer) as weighted sums
    /// of input planes, which streams the input once.
    PlaneSum,
    /// 3×3 stride 1 by Winograd F(4×4, 3×3) ([`super::winograd`]).
    Winograd,
    /// Stride 1 by the direct kernel, B read straight from the input ([`super::direct`]).
    Direct,
    /// `W · col` with the im2col matrix packed panel by panel (`implicit`).
    ImplicitGemm,
}

/// How the input gradient runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputGradAlgorithm {
    /// No input, output or weight: zeros.
    Empty,
    /// Stride 1, square kernel: the forward of the output gradient with the flipped,
    /// transposed weights and padding `k − 1 − p`, by this algorithm (no `Wᵀ·g` written out
    /// and scattered back).
    Flipped(ForwardAlgorithm),
    /// `col2im(Wᵀ · g)`.
    Col2im,
}

/// How the weight gradient runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightGradAlgorithm {
    /// No input, output or weight: zeros.
    Empty,
    /// Stride 1, vectorised along output rows straight from the input and the output gradient
    /// ([`super::weight_grad`]), with this kernel family.
    Direct(Isa),
    /// `g · colᵀ` with `colᵀ` packed panel by panel (`implicit`).
    ImplicitGemm,
}

/// The direct kernel streams all the weights once per output row and reuses each weight over
/// one tile: weights that do not stay in the last-level cache (the tutorial decoder's 1024-
/// and 512-channel stages: 113 and 28 MB) go to the implicit GEMM, which blocks them.
/// ResNet50 /1 step on Zen 2 (16 MiB L3): no limit 5953 ms, 2 MiB 5876, 8 MiB 5584–5637,
/// 16 MiB 5476, 32 MiB 5521.
const DIRECT_MAX_WEIGHT_BYTES: usize = 16 << 20;

/// Whether 3×3 stride-1 convolutions may take the Winograd kernel (`DEPTHKIT_CONV_WINOGRAD=0`
/// turns it off, for measurements and comparisons).
fn winograd_allowed() -> bool {
    switches().winograd && winograd::available()
}

/// The forward algorithm for `g`.
pub(crate) fn forward(g: &ConvGeometry) -> ForwardAlgorithm {
    if g.output_len() == 0 || g.k() == 0 {
        return ForwardAlgorithm::Empty;
    }
    if g.kh == 1 && g.kw == 1 && g.stride == 1 && g.padding == 0 && g.c_out <= 4 {
        return ForwardAlgorithm::PlaneSum;
    }
    // Tiles run along output rows (32 pixels wide on AVX-512, 16 on AVX2): narrow outputs
    // (the deep layers of a small image) would waste most of each tile, and go to the
    // implicit GEMM instead, whose tiles run across rows and images.
    let nr = direct::tile_width();
    let tiles = g.wo.div_ceil(nr) * nr;
    let weights_fit = 4 * g.c_out * g.k() <= DIRECT_MAX_WEIGHT_BYTES;
    // 3×3 at stride 1 with AVX-512 or AVX2, under the same weight limit (its transformed
    // weights are 4× as large): Winograd F(4×4, 3×3), for rows of at least 4 tiles (13
    // pixels) that fill at least a quarter of its groups of tiles (16 or 8), and with the
    // AVX2 family at least 8 output channels (32→1 and 32→3 at 256² were slower than the
    // direct kernel there; with AVX-512 it won on every shape tried). Zen 4, kernel bench
    // (ms, direct -> Winograd): DPT fusion 64→64 @148×196 12.0 -> 4.7-5.9, head 32→32
    // @518×686 51-64 -> 33, R50 decoder 320→128 @128² b2 128-131 -> 38-41, 768→256 @64² b2
    // 143-169 -> 74-87, U-Net 64→64 @32² b32 12.1 -> 5.0, 384→128 @16² b32 68-73 -> 30 (the
    // model runs that one as an implicit GEMM otherwise).
    if g.kh == 3 && g.kw == 3 && g.stride == 1 && weights_fit && winograd_allowed() {
        let (tiles, lanes) = (g.wo.div_ceil(4), winograd::group_tiles_for(g.wo));
        if winograd::supports(g)
            && tiles >= 4
            && 4 * tiles >= tiles.div_ceil(lanes) * lanes
            && (lanes == 16 || g.c_out >= 8)
        {
            return ForwardAlgorithm::Winograd;
        }
    }
    if g.stride != 1 || g.kh != g.kw || 4 * g.wo < 3 * tiles || !weights_fit {
        return ForwardAlgorithm::ImplicitGemm;
    }
    // (At bf16 precision too: for these shapes the f32 direct kernel is faster than packing
    // bf16 panels for the tiles, and exact in f32.)
    ForwardAlgorithm::Direct
}

/// The input-gradient algorithm for `g`.
pub(crate) fn input_grad(g: &ConvGeometry) -> InputGradAlgorithm {
    if g.input_len() == 0 || g.m() == 0 || g.c_out == 0 {
        return InputGradAlgorithm::Empty;
    }
    match g.transposed_s1() {
        Some(t) => InputGradAlgorithm::Flipped(forward(&t)),
        None => InputGradAlgorithm::Col2im,
    }
}

/// The weight-gradient algorithm for `g`: stride 1 with output rows of at least 16 pixels by
/// the direct kernel on AVX-512 up to 32 output channels (on the U-Net decoder's last stages,
/// 16 and 32 channels at 64² and 128², batch 32, it is 2–8× faster than `g · colᵀ` on an
/// Intel Xeon, and from 64 channels on the product is as fast or faster), on AVX2 up to 128
/// (76–113 GFLOP/s against about 50 for im2col + product on Zen 2). On Zen 4, which splits
/// 512-bit operations in two, the AVX2 kernel up to 128 channels: 1.0–3.5× faster than the
/// AVX-512 kernel or the product on the ResNet18 /4 U-Net's layers (R18/4 step: weight
/// gradient 554 -> 396 ms). `DEPTHKIT_CONV_WGRAD=im2col|direct` overrides the choice (for
/// measurements).
pub(crate) fn weight_grad(g: &ConvGeometry) -> WeightGradAlgorithm {
    if g.b == 0 || g.m() == 0 || g.k() == 0 || g.c_out == 0 {
        return WeightGradAlgorithm::Empty;
    }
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
    let direct = match switches().conv_wgrad {
        ConvWgrad::Auto => auto,
        ConvWgrad::Im2col => false,
        ConvWgrad::Direct => isa != Isa::Portable,
    };
    if g.stride != 1 || g.wo < 16 || !direct {
        return WeightGradAlgorithm::ImplicitGemm;
    }
    WeightGradAlgorithm::Direct(isa)
}
