//! The im2col formulation on the f32 GEMM, chunk by chunk ([`ConvGeometry::chunks`]): the
//! forward as `W · col` with `col` packed panel by panel and never written out (implicit
//! GEMM), the input gradient as `col2im(Wᵀ · g)`, the weight gradient as `g · colᵀ` with
//! `colᵀ` packed likewise.
//!
//! The panels come from a zero-padded copy of the chunk's images at strides 1 and 2
//! ([`super::im2col`]: no border tests, eight pixels a step), straight from the input at other
//! strides ([`super::gather`]), or, for the weight gradient of kernels of more than 64 taps,
//! from `col` written out.

use super::gather::{ImplicitCol, ImplicitColT, TapMasks};
use super::geometry::{Chunk, ConvGeometry};
use super::im2col::PaddedColT;
use super::layout::{a_row_stride, col2im, im2col, images_to_rows, rows_to_images};
use super::pad::zero_pad;
use crate::cpu;
use crate::gemm::Gemm;
use crate::mat::{KernelError, MatMut, MatRef};

/// Whether the panels are packed from a zero-padded copy of the chunk: strides 1 and 2,
/// whose gathers with border tests cost more than the product on Zen 2 for the narrow layers
/// and the stem, and 10 % of the weight gradient of the tutorial decoder's wide 3×3 layers
/// (ResNet50 /1 step 5067 -> 4847 ms). Other strides gather from the input.
pub(crate) fn padded_packing(g: &ConvGeometry) -> bool {
    g.stride == 1 || g.stride == 2
}

/// `y = W · col(x)`, the whole output `[b, c_out, ho, wo]` (no bias).
pub(crate) fn forward(g: &ConvGeometry, x: &[f32], w: &[f32]) -> Result<Vec<f32>, KernelError> {
    let m = g.m();
    let mut out = vec![0f32; g.output_len()];
    let wm = MatRef::row_major(w, g.c_out, g.k())?;
    let mut y = Vec::new();
    for c in g.chunks() {
        let n = c.nb * c.m(g);
        if c.nb == 1 {
            // One image (or a band of its rows): `[c_out, band]` is already its place in
            // the output, rows m apart.
            let dst = &mut out[c.n0 * g.c_out * m + c.oy0 * g.wo..];
            chunk_product(wm, x, g, c, dst, m)?;
        } else {
            y.resize(g.c_out * n, 0.0);
            chunk_product(wm, x, g, c, &mut y, n)?;
            rows_to_images(&y, g.c_out, g, c, &mut out);
        }
    }
    Ok(out)
}

/// Writes the chunk's `W · col` into `y`, rows `ld` apart. Always f32: bf16 is for the
/// matrix products of layers that ask for it (`Gemm::precision`).
fn chunk_product(
    wm: MatRef<'_>,
    x: &[f32],
    g: &ConvGeometry,
    c: Chunk,
    y: &mut [f32],
    ld: usize,
) -> Result<(), KernelError> {
    let n = c.nb * c.m(g);
    let len = if g.c_out == 0 { 0 } else { (g.c_out - 1) * ld + n };
    let ym = MatMut::new(&mut y[..len], g.c_out, n, ld)?;
    let isa = cpu::isa();
    // Strides 1 and 2: pad the chunk's images once, so that every panel row is a few
    // whole-row copies with no border tests, packed with the tap offsets advanced step by
    // step (no division per tap). R18/4 U-Net step on Zen 2, the 8² and 4² layers: forward
    // 118 -> 116 ms, input gradient 206 -> 199 ms.
    if padded_packing(g) {
        let pd = Padded::new(x, g, c);
        let col = pd.operand(g, c)?.im2col();
        return Gemm::new(wm).isa(isa).run(&col, ym);
    }
    let col = ImplicitCol { x, g: *g, c, ok: TapMasks::new(g) };
    Gemm::new(wm).isa(isa).run(&col, ym)
}

/// `gx = col2im(Wᵀ · g)`, `[b, c_in, h, w]`, from the output gradient `gy` and the weight.
pub(crate) fn backward_input(
    g: &ConvGeometry,
    gy: &[f32],
    w: &[f32],
) -> Result<Vec<f32>, KernelError> {
    let (k, plane) = (g.k(), g.h * g.w);
    let mut gx = vec![0f32; g.input_len()];
    let wt = MatRef::row_major(w, g.c_out, k)?.t();
    let mut gcol = Vec::new();
    for c in g.chunks() {
        let n = c.nb * c.m(g);
        let rows = images_to_rows(gy, g.c_out, g, c, n);
        gcol.resize(k * n, 0.0);
        let rm = MatRef::row_major(&rows, g.c_out, n)?;
        Gemm::new(wt).run(&rm, MatMut::row_major(&mut gcol, k, n)?)?;
        let gx_images = &mut gx[c.n0 * g.c_in * plane..(c.n0 + c.nb) * g.c_in * plane];
        col2im(&gcol, g, c, gx_images);
    }
    Ok(gx)
}

/// `gw = g · colᵀ` summed over the chunks, `[c_out, c_in, kh, kw]`.
pub(crate) fn backward_weight(
    g: &ConvGeometry,
    x: &[f32],
    gy: &[f32],
) -> Result<Vec<f32>, KernelError> {
    let mut gw = vec![0f32; g.weight_len()];
    for (i, c) in g.chunks().into_iter().enumerate() {
        let n = c.nb * c.m(g);
        let ld = a_row_stride(n);
        let rows = images_to_rows(gy, g.c_out, g, c, ld);
        let a = MatRef::new(&rows, g.c_out, n, ld, 1)?;
        weight_grad_chunk(a, x, g, c, &mut gw, i > 0)?;
    }
    Ok(gw)
}

/// `gw (+)= rows · colᵀ` for one chunk (`rows`: the chunk's output gradient `[c_out, nb·mc]`),
/// with `colᵀ` packed panel by panel: from a zero-padded copy of the chunk at strides 1 and 2,
/// straight from the input ([`ImplicitColT`]) at other strides where the kernel has at most
/// 64 taps; otherwise written out.
fn weight_grad_chunk(
    a: MatRef<'_>,
    x: &[f32],
    g: &ConvGeometry,
    c: Chunk,
    gw: &mut [f32],
    accumulate: bool,
) -> Result<(), KernelError> {
    let product = Gemm::new(a).isa(cpu::isa());
    let product = if accumulate { product.accumulate() } else { product };
    let out = MatMut::row_major(gw, g.c_out, g.k())?;
    if padded_packing(g) {
        // Strides 1 and 2: `colᵀ` from a zero-padded copy of the chunk's images (no masks,
        // eight pixels a step). R18/4 U-Net step on Zen 2: the weight gradient of the 8² and
        // 4² layers 223 -> 187 ms.
        let pd = Padded::new(x, g, c);
        let colt = pd.operand(g, c)?;
        return product.run(&colt, out);
    }
    match TapMasks::new(g) {
        Some(ok) => {
            let colt = ImplicitColT { x, g: *g, c, ok };
            product.run(&colt, out)
        }
        None => {
            let col = im2col(x, g, c);
            let col = MatRef::row_major(&col, g.k(), c.nb * c.m(g))?;
            product.run(&col.t(), out)
        }
    }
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
        let data = zero_pad(planes, c.nb * g.c_in, g.h, g.w, p, wp, 0);
        Padded { data, hp, wp }
    }

    /// The chunk's `colᵀ` over the padded images (`.im2col()` for the im2col matrix).
    fn operand(&self, g: &ConvGeometry, c: Chunk) -> Result<PaddedColT<'_>, KernelError> {
        let (hw, k, rows) = ((self.hp, self.wp), (g.kh, g.kw), (c.oy0, c.oy1));
        PaddedColT::new(&self.data, c.nb, g.c_in, hw, k, g.stride, rows, g.wo)
    }
}
