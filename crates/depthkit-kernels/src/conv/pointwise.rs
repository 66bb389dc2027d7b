//! A 1×1 convolution with a few outputs as sums of input planes, and a convolution's
//! epilogue (per-channel bias, activation) over a whole NCHW output, for the paths whose
//! kernels do not apply it per tile.

use rayon::prelude::*;

use super::geometry::ConvGeometry;
use crate::mat::{Act, Bias, Epilogue};

/// A 1×1 convolution (stride 1, no padding) with at most 4 output channels (a depth head's
/// last layer) as a weighted sum of input planes, which streams the input once.
pub(crate) fn planes_sum(x: &[f32], w: &[f32], g: &ConvGeometry) -> Vec<f32> {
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
pub(crate) fn apply_epilogue(y: &mut [f32], g: &ConvGeometry, epi: &Epilogue<'_>) {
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
            Act::GeluErf => crate::activation::gelu_erf_in_place(p),
        }
    });
}
