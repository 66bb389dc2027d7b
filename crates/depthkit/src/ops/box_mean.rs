//! The mean of every 3 × 3 window that fits (`F.avg_pool2d(x, 3, stride=1)`, TensorFlow's
//! `avg_pool2d(x, 3, 1, 'VALID')`) as one op with its backward: SSIM's local statistics.
//!
//! candle's `avg_pool2d` has no backward for a stride other than the kernel, and as nine
//! shifted views added up the backward of each view pads a full-size copy: the self-supervised
//! loss spent most of its time there.

use candle::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use super::custom::{contiguous, with_cpu_slice};

/// The mean of each 3 × 3 window inside the image, differentiable.
///
/// # Shapes
/// `[n, c, h, w]` → `[n, c, h − 2, w − 2]`.
///
/// # Errors
/// Another rank, a side below 3; off the CPU or outside f32/f64, candle's composition of nine
/// views is used instead.
pub fn box_mean3(x: &Tensor) -> candle::Result<Tensor> {
    let Ok((_, _, h, w)) = x.dims4() else {
        candle::bail!("box_mean3: expected [n, c, h, w], got {:?}", x.dims())
    };
    if h < 3 || w < 3 {
        candle::bail!("box_mean3: sides of at least 3 needed, got {:?}", x.dims())
    }
    if x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64) {
        return x.contiguous()?.apply_op1(BoxMean3);
    }
    let mut acc = x.narrow(2, 0, h - 2)?.narrow(3, 0, w - 2)?;
    for (dy, dx) in (0..3).flat_map(|dy| (0..3).map(move |dx| (dy, dx))).skip(1) {
        acc = (acc + x.narrow(2, dy, h - 2)?.narrow(3, dx, w - 2)?)?;
    }
    acc.affine(1.0 / 9.0, 0.0)
}

struct BoxMean3;

/// Sums of three along rows, then of three of those along columns, over 9, per plane.
fn forward<T: WithDType>(x: &[T], h: usize, w: usize) -> Vec<T> {
    let (oh, ow) = (h - 2, w - 2);
    let ninth = T::from_f64(1.0 / 9.0);
    let mut out = vec![T::zero(); x.len() / (h * w) * oh * ow];
    out.par_chunks_mut(oh * ow).zip(x.par_chunks(h * w)).for_each(|(o, p)| {
        let mut rows = vec![T::zero(); h * ow];
        for (r, src) in rows.chunks_mut(ow).zip(p.chunks(w)) {
            for (j, v) in r.iter_mut().enumerate() {
                *v = src[j] + src[j + 1] + src[j + 2];
            }
        }
        for (i, orow) in o.chunks_mut(ow).enumerate() {
            let (a, b, c) = (&rows[i * ow..], &rows[(i + 1) * ow..], &rows[(i + 2) * ow..]);
            for (j, v) in orow.iter_mut().enumerate() {
                *v = (a[j] + b[j] + c[j]) * ninth;
            }
        }
    });
    out
}

/// Each output gradient over 9 back to its window: the same separable sums, transposed.
fn backward<T: WithDType>(g: &[T], h: usize, w: usize) -> Vec<T> {
    let (oh, ow) = (h - 2, w - 2);
    let ninth = T::from_f64(1.0 / 9.0);
    let mut out = vec![T::zero(); g.len() / (oh * ow) * h * w];
    out.par_chunks_mut(h * w).zip(g.par_chunks(oh * ow)).for_each(|(gi, go)| {
        // Column pass: each input row collects the output rows whose window covers it.
        let mut rows = vec![T::zero(); h * ow];
        for (i, grow) in go.chunks(ow).enumerate() {
            for k in 0..3 {
                for (v, &d) in rows[(i + k) * ow..(i + k + 1) * ow].iter_mut().zip(grow) {
                    *v += d;
                }
            }
        }
        for (dst, r) in gi.chunks_mut(w).zip(rows.chunks(ow)) {
            for (j, &d) in r.iter().enumerate() {
                let d = d * ninth;
                dst[j] += d;
                dst[j + 1] += d;
                dst[j + 2] += d;
            }
        }
    });
    out
}

impl CustomOp1 for BoxMean3 {
    fn name(&self) -> &'static str {
        "depthkit-box-mean3"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle::Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = l.shape().dims4()?;
        let out = match s {
            CpuStorage::F32(v) => {
                CpuStorage::F32(forward(contiguous(v, l, "box_mean3", "input")?, h, w))
            }
            CpuStorage::F64(v) => {
                CpuStorage::F64(forward(contiguous(v, l, "box_mean3", "input")?, h, w))
            }
            _ => candle::bail!("box_mean3: f32 or f64 only"),
        };
        Ok((out, Shape::from((n, c, h - 2, w - 2))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> candle::Result<Option<Tensor>> {
        let (_, _, h, w) = arg.dims4()?;
        let g = grad.contiguous()?;
        let gx = match g.dtype() {
            DType::F32 => Tensor::from_vec(
                with_cpu_slice(&g, |g: &[f32]| backward(g, h, w))?,
                arg.dims(),
                arg.device(),
            )?,
            DType::F64 => Tensor::from_vec(
                with_cpu_slice(&g, |g: &[f64]| backward(g, h, w))?,
                arg.dims(),
                arg.device(),
            )?,
            dt => candle::bail!("box_mean3: no gradient for {dt:?}"),
        };
        Ok(Some(gx))
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_rand::uniform;
    use super::*;
    use candle::Var;

    /// Forward and backward equal the nine-view composition (candle's own backward) on an odd
    /// shape, in f64 to rounding.
    #[test]
    fn equals_the_composition_of_nine_views() {
        let x = uniform(&[2, 3, 5, 8], 3, DType::F64, |u| 2.0 * u - 1.0);
        let wts = uniform(&[2, 3, 3, 6], 4, DType::F64, |u| u - 0.5);
        let v = Var::from_tensor(&x).unwrap();
        let ours = box_mean3(&v).unwrap();
        let mut theirs = v.narrow(2, 0, 3).unwrap().narrow(3, 0, 6).unwrap();
        for (dy, dx) in (0..3).flat_map(|dy| (0..3).map(move |dx| (dy, dx))).skip(1) {
            theirs = (theirs + v.narrow(2, dy, 3).unwrap().narrow(3, dx, 6).unwrap()).unwrap();
        }
        let theirs = theirs.affine(1.0 / 9.0, 0.0).unwrap();
        let d = (&ours - &theirs).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f64>().unwrap() < 1e-15);
        let g1 = (&ours * &wts).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (&theirs * &wts).unwrap().sum_all().unwrap().backward().unwrap();
        let d = (g1.get(&v).unwrap() - g2.get(&v).unwrap()).unwrap().abs().unwrap();
        assert!(d.max_all().unwrap().to_scalar::<f64>().unwrap() < 1e-15);
        assert!(box_mean3(&x.narrow(2, 0, 2).unwrap()).is_err());
    }
}
