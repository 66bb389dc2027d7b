//! The f64 convolution, for the gradient tests: im2col written out and a plain matrix
//! product, chunk by chunk, with the same formulation as the kernels' implicit GEMM (the
//! stride-1 input gradient as a convolution with flipped weights, `col2im(Wᵀ·g)` otherwise,
//! `g · colᵀ` for the weight gradient), so that differences against candle are summation
//! order only.

use depthkit_kernels::conv::layout::{
    a_row_stride, col2im, flip_transpose, im2col, images_to_rows, rows_to_images,
};
use depthkit_kernels::conv::{Chunk, ConvGeometry};

use crate::ops::matmul::{Element, Mat, Product};

/// `y = conv(x, w)`, `[b, c_out, ho, wo]`.
pub(super) fn forward(g: &ConvGeometry, x: &[f64], w: &[f64]) -> candle::Result<Vec<f64>> {
    let (k, m) = (g.k(), g.m());
    let mut out = vec![0f64; g.output_len()];
    if out.is_empty() || k == 0 {
        return Ok(out);
    }
    let wm = Mat::row_major(w, g.c_out, k);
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

/// Writes the chunk's `W · col` into `y`, rows `ld` apart.
fn chunk_product(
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

/// `gx = ∂L/∂x`, `[b, c_in, h, w]`.
pub(super) fn backward_input(g: &ConvGeometry, gy: &[f64], w: &[f64]) -> candle::Result<Vec<f64>> {
    let (k, m, plane) = (g.k(), g.m(), g.h * g.w);
    if g.input_len() == 0 || m == 0 || g.c_out == 0 {
        return Ok(vec![0f64; g.input_len()]);
    }
    if let Some(t) = g.transposed_s1() {
        return forward(&t, gy, &flip_transpose(w, g));
    }
    let mut gx = vec![0f64; g.input_len()];
    let wt = Mat::row_major(w, g.c_out, k).t();
    let mut gcol = Vec::new();
    for c in g.chunks() {
        let n = c.nb * c.m(g);
        let rows = images_to_rows(gy, g.c_out, g, c, n);
        gcol.resize(k * n, 0.0);
        f64::product(wt, Mat::row_major(&rows, g.c_out, n), &mut gcol, Product::default())?;
        let gx_images = &mut gx[c.n0 * g.c_in * plane..(c.n0 + c.nb) * g.c_in * plane];
        col2im(&gcol, g, c, gx_images);
    }
    Ok(gx)
}

/// `gw = ∂L/∂w`, `[c_out, c_in, kh, kw]`, summed over the batch.
pub(super) fn backward_weight(g: &ConvGeometry, x: &[f64], gy: &[f64]) -> candle::Result<Vec<f64>> {
    let k = g.k();
    let mut gw = vec![0f64; g.weight_len()];
    if g.b == 0 || g.m() == 0 || k == 0 || g.c_out == 0 {
        return Ok(gw);
    }
    for (i, c) in g.chunks().into_iter().enumerate() {
        let n = c.nb * c.m(g);
        let ld = a_row_stride(n);
        let rows = images_to_rows(gy, g.c_out, g, c, ld);
        let a = Mat { data: &rows, rows: g.c_out, cols: n, rs: ld, cs: 1 };
        let col = im2col(x, g, c);
        let how = Product { accumulate: i > 0, ..Product::default() };
        f64::product(a, Mat::row_major(&col, k, n).t(), &mut gw, how)?;
    }
    Ok(gw)
}
