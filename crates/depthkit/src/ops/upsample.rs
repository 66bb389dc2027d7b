//! The U-Net decoder's "upsample ×2 (nearest), then concatenate the skip" as one op with its own
//! gradient.
//!
//! candle does it in two ops and two copies, and its backward of `upsample_nearest2d` is a
//! grouped convolution with a ones kernel, which its CPU backend runs as one convolution per
//! channel. Here the forward writes the output once; the backward reads the gradient once:
//! `∂x` is the sum of each 2×2 block of the first `c_x` channels, `∂skip` the remaining
//! channels as they are.

use candle::{CpuStorage, CustomOp1, CustomOp2, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use super::matmul::with_cpu_slice;
use super::profile;

/// `cat([upsample_nearest2d(x, 2h, 2w), skip], 1)`, or the upsampling alone without a skip.
///
/// # Shapes
/// `x`: `[b, c_x, h, w]`, `skip`: `[b, c_s, 2h, 2w]` → `[b, c_x + c_s, 2h, 2w]`.
///
/// # Errors
/// If `x` is not 4-D or the skip does not have the batch size and the size `2h × 2w`, or their
/// dtypes differ.
pub fn upsample2x_cat(x: &Tensor, skip: Option<&Tensor>) -> candle::Result<Tensor> {
    let (b, cx, h, w) = x.dims4()?;
    let cs = match skip {
        Some(s) => {
            let (sb, cs, sh, sw) = s.dims4()?;
            if (sb, sh, sw) != (b, 2 * h, 2 * w) || s.dtype() != x.dtype() {
                candle::bail!(
                    "upsample2x_cat: skip {:?} ({:?}) for input {:?} ({:?})",
                    s.dims(),
                    s.dtype(),
                    x.dims(),
                    x.dtype()
                );
            }
            cs
        }
        None => 0,
    };
    let kernel =
        x.device().is_cpu() && matches!(x.dtype(), candle::DType::F32 | candle::DType::F64);
    if !kernel {
        let up = x.upsample_nearest2d(2 * h, 2 * w)?;
        return match skip {
            Some(s) => Tensor::cat(&[&up, s], 1),
            None => Ok(up),
        };
    }
    let op = Upsample2xCat { b, cx, cs, h, w };
    let x = x.contiguous()?;
    match skip {
        Some(s) => x.apply_op2(&s.contiguous()?, op),
        None => x.apply_op1(op),
    }
}

/// The op of [`upsample2x_cat`].
#[derive(Debug, Clone, Copy)]
struct Upsample2xCat {
    b: usize,
    cx: usize,
    cs: usize,
    h: usize,
    w: usize,
}

fn slice<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle::Result<&'a [T]> {
    super::custom::contiguous(T::cpu_storage_as_slice(s)?, l, "upsample2x_cat", what)
}

impl Upsample2xCat {
    fn out_shape(&self) -> Shape {
        Shape::from((self.b, self.cx + self.cs, 2 * self.h, 2 * self.w))
    }

    fn forward<T: WithDType>(&self, x: &[T], skip: &[T]) -> Vec<T> {
        let _s = profile::scope("unet.upsample2x+cat (fwd)", 0.0);
        let (h, w) = (self.h, self.w);
        let (plane, big) = (h * w, 4 * h * w);
        let c = self.cx + self.cs;
        let mut out = vec![T::zero(); self.b * c * big];
        out.par_chunks_mut(big.max(1)).enumerate().for_each(|(i, o)| {
            let (img, ch) = (i / c, i % c);
            if ch < self.cx {
                let src = &x[(img * self.cx + ch) * plane..][..plane];
                for (y, row) in src.chunks_exact(w).enumerate() {
                    let (top, bottom) = o[2 * y * 2 * w..(2 * y + 2) * 2 * w].split_at_mut(2 * w);
                    for (j, &v) in row.iter().enumerate() {
                        top[2 * j] = v;
                        top[2 * j + 1] = v;
                    }
                    bottom.copy_from_slice(top);
                }
            } else {
                o.copy_from_slice(&skip[(img * self.cs + ch - self.cx) * big..][..big]);
            }
        });
        out
    }

    /// `(∂x, ∂skip)` from the output gradient.
    fn backward<T: WithDType>(&self, g: &[T]) -> (Vec<T>, Vec<T>) {
        let _s = profile::scope("unet.upsample2x+cat (bwd)", 0.0);
        let (h, w) = (self.h, self.w);
        let (plane, big) = (h * w, 4 * h * w);
        let c = self.cx + self.cs;
        let mut gx = vec![T::zero(); self.b * self.cx * plane];
        gx.par_chunks_mut(plane.max(1)).enumerate().for_each(|(i, o)| {
            let (img, ch) = (i / self.cx, i % self.cx);
            let src = &g[(img * c + ch) * big..][..big];
            for (y, orow) in o.chunks_exact_mut(w).enumerate() {
                let (top, bottom) =
                    (&src[2 * y * 2 * w..][..2 * w], &src[(2 * y + 1) * 2 * w..][..2 * w]);
                for (j, v) in orow.iter_mut().enumerate() {
                    *v = (top[2 * j] + top[2 * j + 1]) + (bottom[2 * j] + bottom[2 * j + 1]);
                }
            }
        });
        let mut gs = vec![T::zero(); self.b * self.cs * big];
        gs.par_chunks_mut(big.max(1)).enumerate().for_each(|(i, o)| {
            let (img, ch) = (i / self.cs, i % self.cs);
            o.copy_from_slice(&g[(img * c + self.cx + ch) * big..][..big]);
        });
        (gx, gs)
    }

    fn check_x(&self, l: &Layout) -> candle::Result<()> {
        if l.dims() != [self.b, self.cx, self.h, self.w] {
            candle::bail!(
                "upsample2x_cat: input {:?}, expected {:?}",
                l.dims(),
                (self.b, self.cx, self.h, self.w)
            );
        }
        Ok(())
    }
}

impl CustomOp2 for Upsample2xCat {
    fn name(&self) -> &'static str {
        "upsample2x-cat"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        self.check_x(l1)?;
        if l2.dims() != [self.b, self.cs, 2 * self.h, 2 * self.w] {
            candle::bail!("upsample2x_cat: skip {:?}", l2.dims());
        }
        let out = match (s1, s2) {
            (CpuStorage::F32(_), CpuStorage::F32(_)) => CpuStorage::F32(
                self.forward(slice::<f32>(s1, l1, "input")?, slice::<f32>(s2, l2, "skip")?),
            ),
            (CpuStorage::F64(_), CpuStorage::F64(_)) => CpuStorage::F64(
                self.forward(slice::<f64>(s1, l1, "input")?, slice::<f64>(s2, l2, "skip")?),
            ),
            _ => candle::bail!("upsample2x_cat: f32 or f64 operands of one dtype expected"),
        };
        Ok((out, self.out_shape()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        _skip: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let (xs, ss) =
            ((self.b, self.cx, self.h, self.w), (self.b, self.cs, 2 * self.h, 2 * self.w));
        let dev = x.device();
        let (gx, gs) = match grad.dtype() {
            candle::DType::F32 => {
                let (gx, gs) = with_cpu_slice::<f32, _>(&grad, |g| self.backward(g))?;
                (Tensor::from_vec(gx, xs, dev)?, Tensor::from_vec(gs, ss, dev)?)
            }
            candle::DType::F64 => {
                let (gx, gs) = with_cpu_slice::<f64, _>(&grad, |g| self.backward(g))?;
                (Tensor::from_vec(gx, xs, dev)?, Tensor::from_vec(gs, ss, dev)?)
            }
            d => candle::bail!("upsample2x_cat: f32 or f64 gradient expected, got {d:?}"),
        };
        Ok((Some(gx), Some(gs)))
    }
}

impl CustomOp1 for Upsample2xCat {
    fn name(&self) -> &'static str {
        "upsample2x"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout) -> candle::Result<(CpuStorage, Shape)> {
        self.check_x(l1)?;
        let out = match s1 {
            CpuStorage::F32(_) => {
                CpuStorage::F32(self.forward(slice::<f32>(s1, l1, "input")?, &[]))
            }
            CpuStorage::F64(_) => {
                CpuStorage::F64(self.forward(slice::<f64>(s1, l1, "input")?, &[]))
            }
            _ => candle::bail!("upsample2x: f32 or f64 input expected"),
        };
        Ok((out, self.out_shape()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> candle::Result<Option<Tensor>> {
        let (gx, _) = <Self as CustomOp2>::bwd(self, x, x, x, grad)?;
        Ok(gx)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::{DType, Device, Var};

    fn rand(shape: &[usize], seed: u64) -> Tensor {
        let n: usize = shape.iter().product();
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        let v: Vec<f64> = (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
            })
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn matches_candle_forward_and_gradients() {
        for (xs, cs, seed) in
            [([2, 3, 4, 5], Some(2), 1u64), ([1, 2, 3, 3], None, 2), ([2, 1, 1, 7], Some(3), 3)]
        {
            for dtype in [DType::F64, DType::F32] {
                let x = Var::from_tensor(&rand(&xs, seed).to_dtype(dtype).unwrap()).unwrap();
                let skip = cs.map(|c| {
                    Var::from_tensor(
                        &rand(&[xs[0], c, 2 * xs[2], 2 * xs[3]], seed + 1).to_dtype(dtype).unwrap(),
                    )
                    .unwrap()
                });
                let ours = upsample2x_cat(&x, skip.as_ref().map(|s| s.as_tensor())).unwrap();
                let up = x.upsample_nearest2d(2 * xs[2], 2 * xs[3]).unwrap();
                let theirs = match &skip {
                    Some(s) => Tensor::cat(&[&up, s.as_tensor()], 1).unwrap(),
                    None => up,
                };
                let diff = (&ours - &theirs).unwrap().abs().unwrap().flatten_all().unwrap();
                assert_eq!(
                    diff.max(0).unwrap().to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap(),
                    0.0
                );
                let u = rand(ours.dims(), seed + 2).to_dtype(dtype).unwrap();
                let g1 = (&ours * &u).unwrap().sum_all().unwrap().backward().unwrap();
                let g2 = (&theirs * &u).unwrap().sum_all().unwrap().backward().unwrap();
                let mut vars = vec![&x];
                if let Some(s) = &skip {
                    vars.push(s);
                }
                for v in vars {
                    let d = (g1.get(v).unwrap() - g2.get(v).unwrap()).unwrap().abs().unwrap();
                    let d = d.flatten_all().unwrap().max(0).unwrap().to_dtype(DType::F64).unwrap();
                    assert!(d.to_scalar::<f64>().unwrap() < 1e-6, "{xs:?} {dtype:?}");
                }
            }
        }
        let x = Tensor::zeros((1, 2, 3, 3), DType::F32, &Device::Cpu).unwrap();
        let bad = Tensor::zeros((1, 2, 6, 5), DType::F32, &Device::Cpu).unwrap();
        assert!(upsample2x_cat(&x, Some(&bad)).is_err());
    }
}
