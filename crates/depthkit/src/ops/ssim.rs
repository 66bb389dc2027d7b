//! Monodepth's structural dissimilarity, `clamp((1 − SSIM(x, y)) / 2, 0, 1)` over every 3 × 3
//! window that fits, as one op with the gradients of both images.
//!
//! As candle ops it is five box means and about twenty element-wise ops, each with its own
//! backward; here the forward makes the five box sums and the window values in one pass per
//! plane, and the backward the window partials and three transposed box sums. With
//! `E` the window means of `x`, `y`, `x²`, `y²`, `xy`: `N = (2μxμy + C1)(2σxy + C2)`,
//! `D = (μx² + μy² + C1)(σx + σy + C2)`, `S = N / D`, and for each statistic `q`,
//! `∂S/∂q = (∂N/∂q − S·∂D/∂q) / D`.

use candle::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use super::box_mean::box_mean3;
use super::custom::{contiguous, with_cpu_slice};

const C1: f64 = 0.01 * 0.01;
const C2: f64 = 0.03 * 0.03;

/// `clamp((1 − SSIM) / 2, 0, 1)` per 3 × 3 window of two images in `[0, 1]` (SSIM with a box
/// window, `C1 = 0.01²`, `C2 = 0.03²`), differentiable in both.
///
/// # Shapes
/// `x`, `y` `[n, c, h, w]` → `[n, c, h − 2, w − 2]`.
///
/// # Errors
/// Shapes that differ or are not 4-D with sides of at least 3; off the CPU or outside f32/f64,
/// candle's composition is used instead.
pub fn dssim3(x: &Tensor, y: &Tensor) -> candle::Result<Tensor> {
    let Ok((_, _, h, w)) = x.dims4() else {
        candle::bail!("dssim3: expected [n, c, h, w], got {:?} and {:?}", x.dims(), y.dims())
    };
    if x.dims() != y.dims() || h < 3 || w < 3 {
        candle::bail!(
            "dssim3: two images of one shape with sides of at least 3 needed, got {:?} and {:?}",
            x.dims(),
            y.dims()
        )
    }
    let fused = x.device().is_cpu()
        && x.dtype() == y.dtype()
        && matches!(x.dtype(), DType::F32 | DType::F64);
    if fused {
        x.contiguous()?.apply_op2(&y.contiguous()?, Dssim3)
    } else {
        composed(x, y)
    }
}

/// The same from candle ops (other devices; the tests' reference).
fn composed(x: &Tensor, y: &Tensor) -> candle::Result<Tensor> {
    let (mx, my) = (box_mean3(x)?, box_mean3(y)?);
    let sx = (box_mean3(&x.sqr()?)? - mx.sqr()?)?;
    let sy = (box_mean3(&y.sqr()?)? - my.sqr()?)?;
    let sxy = (box_mean3(&(x * y)?)? - (&mx * &my)?)?;
    let num = ((&mx * &my)?.affine(2.0, C1)? * sxy.affine(2.0, C2)?)?;
    let den = ((mx.sqr()? + my.sqr()?)?.affine(1.0, C1)? * (sx + sy)?.affine(1.0, C2)?)?;
    (num / den)?.affine(-0.5, 0.5)?.clamp(0.0, 1.0)
}

struct Dssim3;

/// The five window means of one plane pair, each `[(h − 2)·(w − 2)]`:
/// `[μx, μy, E[x²], E[y²], E[xy]]`.
fn window_means<T: WithDType>(x: &[T], y: &[T], h: usize, w: usize) -> [Vec<T>; 5] {
    let (oh, ow) = (h - 2, w - 2);
    let ninth = T::from_f64(1.0 / 9.0);
    let f: [&dyn Fn(T, T) -> T; 5] =
        [&|a, _| a, &|_, b| b, &|a, _| a * a, &|_, b| b * b, &|a, b| a * b];
    f.map(|f| {
        let mut rows = vec![T::zero(); h * ow];
        for i in 0..h {
            for j in 0..ow {
                let k = i * w + j;
                rows[i * ow + j] = f(x[k], y[k]) + f(x[k + 1], y[k + 1]) + f(x[k + 2], y[k + 2]);
            }
        }
        let mut out = vec![T::zero(); oh * ow];
        for i in 0..oh {
            for j in 0..ow {
                let k = i * ow + j;
                out[k] = (rows[k] + rows[k + ow] + rows[k + 2 * ow]) * ninth;
            }
        }
        out
    })
}

/// One window's `S`, `N`'s and `D`'s factors: `(S, A1, A2, B1, B2)`.
fn window<T: WithDType>(m: &[Vec<T>; 5], k: usize) -> (T, T, T, T, T) {
    let (mx, my) = (m[0][k], m[1][k]);
    let (sx, sy, sxy) = (m[2][k] - mx * mx, m[3][k] - my * my, m[4][k] - mx * my);
    let two = T::from_f64(2.0);
    let a1 = two * mx * my + T::from_f64(C1);
    let a2 = two * sxy + T::from_f64(C2);
    let b1 = mx * mx + my * my + T::from_f64(C1);
    let b2 = sx + sy + T::from_f64(C2);
    ((a1 * a2) / (b1 * b2), a1, a2, b1, b2)
}

fn forward<T: WithDType>(x: &[T], y: &[T], h: usize, w: usize) -> Vec<T> {
    let plane = (h - 2) * (w - 2);
    let half = T::from_f64(0.5);
    let mut out = vec![T::zero(); x.len() / (h * w) * plane];
    out.par_chunks_mut(plane).zip(x.par_chunks(h * w).zip(y.par_chunks(h * w))).for_each(
        |(o, (xp, yp))| {
            let m = window_means(xp, yp, h, w);
            for (k, v) in o.iter_mut().enumerate() {
                let d = (T::one() - window(&m, k).0) * half;
                *v = if d < T::zero() {
                    T::zero()
                } else if d > T::one() {
                    T::one()
                } else {
                    d
                };
            }
        },
    );
    out
}

/// Adds `Σ_{windows ∋ p} g[window] / 9` to `dst[p]` for every pixel `p` of a plane.
fn box_transpose_add<T: WithDType>(g: &[T], dst: &mut [T], h: usize, w: usize) {
    let ow = w - 2;
    let ninth = T::from_f64(1.0 / 9.0);
    let mut rows = vec![T::zero(); h * ow];
    for (i, grow) in g.chunks(ow).enumerate() {
        for k in 0..3 {
            for (v, &d) in rows[(i + k) * ow..(i + k + 1) * ow].iter_mut().zip(grow) {
                *v += d;
            }
        }
    }
    for (d, r) in dst.chunks_mut(w).zip(rows.chunks(ow)) {
        for (j, &v) in r.iter().enumerate() {
            let v = v * ninth;
            d[j] += v;
            d[j + 1] += v;
            d[j + 2] += v;
        }
    }
}

/// Both images' gradients, `(gx, gy)`, from the output gradient `g`.
fn backward<T: WithDType>(x: &[T], y: &[T], g: &[T], h: usize, w: usize) -> (Vec<T>, Vec<T>) {
    let (plane_in, plane) = (h * w, (h - 2) * (w - 2));
    let mut gx = vec![T::zero(); x.len()];
    let mut gy = vec![T::zero(); y.len()];
    gx.par_chunks_mut(plane_in)
        .zip(gy.par_chunks_mut(plane_in))
        .zip(x.par_chunks(plane_in).zip(y.par_chunks(plane_in)).zip(g.par_chunks(plane)))
        .for_each(|((gxp, gyp), ((xp, yp), gp))| {
            let m = window_means(xp, yp, h, w);
            let two = T::from_f64(2.0);
            let minus_half = T::from_f64(-0.5);
            // The gradients of the five window statistics: μx, μy, E[x²], E[y²], E[xy].
            let mut gq: [Vec<T>; 5] = std::array::from_fn(|_| vec![T::zero(); plane]);
            for (k, &gk) in gp.iter().enumerate() {
                let (s, a1, a2, b1, b2) = window(&m, k);
                let d = (T::one() - s) * T::from_f64(0.5);
                // clamp's gradient: through where the value is inside [0, 1], as torch's.
                if d < T::zero() || d > T::one() {
                    continue;
                }
                let (mx, my) = (m[0][k], m[1][k]);
                let den = b1 * b2;
                let ds = |dn: T, dd: T| gk * minus_half * (dn - s * dd) / den;
                gq[0][k] = ds(two * my * (a2 - a1), two * mx * (b2 - b1));
                gq[1][k] = ds(two * mx * (a2 - a1), two * my * (b2 - b1));
                gq[2][k] = ds(T::zero(), b1);
                gq[3][k] = ds(T::zero(), b1);
                gq[4][k] = ds(two * a1, T::zero());
            }
            // Spread each statistic's gradient back over its windows, then apply ∂q/∂pixel.
            let spread = |v: &[T]| {
                let mut out = vec![T::zero(); plane_in];
                box_transpose_add(v, &mut out, h, w);
                out
            };
            let [mux, muy, exx, eyy, exy] = gq.each_ref().map(|v| spread(v));
            for p in 0..plane_in {
                gxp[p] = mux[p] + two * xp[p] * exx[p] + yp[p] * exy[p];
                gyp[p] = muy[p] + two * yp[p] * eyy[p] + xp[p] * exy[p];
            }
        });
    (gx, gy)
}

impl CustomOp2 for Dssim3 {
    fn name(&self) -> &'static str {
        "depthkit-dssim3"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        if l1.dims() != l2.dims() {
            candle::bail!("dssim3: shapes {:?} and {:?} differ", l1.dims(), l2.dims())
        }
        let (n, c, h, w) = l1.shape().dims4()?;
        let out = match (s1, s2) {
            (CpuStorage::F32(a), CpuStorage::F32(b)) => CpuStorage::F32(forward(
                contiguous(a, l1, "dssim3", "x")?,
                contiguous(b, l2, "dssim3", "y")?,
                h,
                w,
            )),
            (CpuStorage::F64(a), CpuStorage::F64(b)) => CpuStorage::F64(forward(
                contiguous(a, l1, "dssim3", "x")?,
                contiguous(b, l2, "dssim3", "y")?,
                h,
                w,
            )),
            _ => candle::bail!("dssim3: two f32 or two f64 images only"),
        };
        Ok((out, Shape::from((n, c, h - 2, w - 2))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        y: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>)> {
        if !x.track_op() && !y.track_op() {
            return Ok((None, None));
        }
        let (_, _, h, w) = x.dims4()?;
        let (xc, yc, g) = (x.contiguous()?, y.contiguous()?, grad.contiguous()?);
        macro_rules! grads {
            ($t:ty) => {{
                let (a, b) = with_cpu_slice(&xc, |xs: &[$t]| {
                    with_cpu_slice(&yc, |ys: &[$t]| {
                        with_cpu_slice(&g, |gs: &[$t]| backward(xs, ys, gs, h, w))
                    })
                })???;
                (
                    Tensor::from_vec(a, x.dims(), x.device())?,
                    Tensor::from_vec(b, y.dims(), y.device())?,
                )
            }};
        }
        let (gx, gy) = match x.dtype() {
            DType::F32 => grads!(f32),
            DType::F64 => grads!(f64),
            dt => candle::bail!("dssim3: no gradient for {dt:?}"),
        };
        Ok((x.track_op().then_some(gx), y.track_op().then_some(gy)))
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_rand::uniform;
    use super::*;
    use candle::Var;

    /// The fused op against the candle composition, forward and both gradients, in f64 on odd
    /// shapes (images in [0, 1]: a nearly equal pair, near the clamp at 0, and an unrelated one),
    /// and in f32.
    #[test]
    fn equals_the_composition() {
        let (n, c, h, w) = (2, 3, 6, 9);
        let x = uniform(&[n, c, h, w], 7, DType::F64, |u| u);
        let near = (&x + uniform(&[n, c, h, w], 8, DType::F64, |u| 0.02 * u - 0.01)).unwrap();
        let far = uniform(&[n, c, h, w], 9, DType::F64, |u| u);
        let wts = uniform(&[n, c, h - 2, w - 2], 10, DType::F64, |u| u - 0.25);
        for (y, name) in [(near, "near"), (far, "far")] {
            for dt in [DType::F64, DType::F32] {
                let vx = Var::from_tensor(&x.to_dtype(dt).unwrap()).unwrap();
                let vy = Var::from_tensor(&y.to_dtype(dt).unwrap()).unwrap();
                let w = wts.to_dtype(dt).unwrap();
                let ours = dssim3(&vx, &vy).unwrap();
                let theirs = composed(&vx, &vy).unwrap();
                let g1 = (&ours * &w).unwrap().sum_all().unwrap().backward().unwrap();
                let g2 = (&theirs * &w).unwrap().sum_all().unwrap().backward().unwrap();
                let tol = if dt == DType::F64 { 1e-12 } else { 2e-5 };
                let diff = |a: &Tensor, b: &Tensor| {
                    let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
                    d.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
                };
                let errs = [
                    diff(&ours, &theirs),
                    diff(g1.get(&vx).unwrap(), g2.get(&vx).unwrap()),
                    diff(g1.get(&vy).unwrap(), g2.get(&vy).unwrap()),
                ];
                assert!(errs.iter().all(|&e| e < tol), "{name} {dt:?}: {errs:?}");
            }
        }
        let bad = x.narrow(3, 0, 8).unwrap();
        assert!(dssim3(&x, &bad).is_err());
    }
}
