//! Interpolation weights that reproduce PyTorch's CPU kernels, as dense matrices.
//!
//! A separable resize along one axis is a matrix product with an `[out, in]` weight matrix; the
//! model uses that form so that the resize runs on whatever device holds the tensor.

/// Dense `[n_out, n_in]` matrix (row-major) of a bicubic resize along one axis, with the same
/// weights as [`crate::transform::resize_bicubic`].
pub fn bicubic_matrix(n_in: usize, n_out: usize) -> Vec<f32> {
    taps_matrix(n_in, &crate::transform::bicubic::axis_taps(n_in, n_out))
}

/// [`bicubic_matrix`] for `F.interpolate(scale_factor=..)`: torch then steps through the
/// source by `1 / scale_factor` (computed in f64, used in f32), not by `n_in / n_out`.
pub fn bicubic_matrix_scale_factor(n_in: usize, n_out: usize, scale_factor: f64) -> Vec<f32> {
    let step = (1.0 / scale_factor) as f32;
    taps_matrix(n_in, &crate::transform::bicubic::axis_taps_scaled(n_in, n_out, step))
}

fn taps_matrix(n_in: usize, taps: &[crate::transform::bicubic::Tap]) -> Vec<f32> {
    let mut m = vec![0f32; taps.len() * n_in];
    for (dst, tap) in taps.iter().enumerate() {
        for (i, wi) in tap.idx.iter().zip(tap.w) {
            m[dst * n_in + i] += wi;
        }
    }
    m
}

/// [`bicubic_matrix`] in f64 arithmetic, as torch computes it for float64 tensors (A = −0.75,
/// align_corners = False, size-based scale, indices clamped at the borders): the f64 model of
/// the gradient tests then matches torch's float64 model to summation order.
pub fn bicubic_matrix_f64(n_in: usize, n_out: usize) -> Vec<f64> {
    const A: f64 = -0.75;
    let near = |x: f64| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0; // |x| ≤ 1
    let far = |x: f64| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A; // 1 < |x| < 2
    let mut m = vec![0f64; n_out * n_in];
    let scale = n_in as f64 / n_out as f64;
    let last = n_in as i64 - 1;
    for dst in 0..n_out {
        let src = scale * (dst as f64 + 0.5) - 0.5;
        let x0 = (src.floor() as i64).min(last);
        let t = (src - x0 as f64).clamp(0.0, 1.0);
        let w = [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)];
        for (k, wk) in (-1i64..=2).zip(w) {
            m[dst * n_in + (x0 + k).clamp(0, last) as usize] += wk;
        }
    }
    m
}

/// One output coordinate of a bilinear `align_corners = True` resize: the two taps and the
/// weight of the second, with PyTorch's f32 arithmetic.
fn bilinear_ac_tap(n_in: usize, n_out: usize, dst: usize) -> (usize, usize, f32) {
    let scale = if n_out > 1 { (n_in as f32 - 1.0) / (n_out as f32 - 1.0) } else { 0.0 };
    let src = scale * dst as f32;
    let x0 = (src.floor() as usize).min(n_in - 1);
    let x1 = if x0 + 1 < n_in { x0 + 1 } else { x0 };
    let l1 = (src - x0 as f32).clamp(0.0, 1.0);
    (x0, x1, l1)
}

/// `F.interpolate(x, size, mode="bilinear", align_corners=True)` for a [B, C, H, W] tensor.
///
/// On the CPU in f32 it reproduces PyTorch's f32 coordinates exactly (candle's own kernel
/// computes them in f64, which differs from PyTorch by up to ~1e-4); elsewhere it falls back to
/// candle's `upsample_bilinear2d`. With gradients (f32 or f64 on the CPU) it is a custom op
/// with the same forward and the transposed map as its backward (candle has none for its
/// bilinear resize).
pub fn upsample_bilinear_ac(
    x: &candle::Tensor,
    out_h: usize,
    out_w: usize,
) -> candle::Result<candle::Tensor> {
    let (b, c, h, w) = x.dims4()?;
    if out_h == 0 || out_w == 0 {
        candle::bail!("upsample_bilinear_ac: output size {out_h}×{out_w} is empty")
    }
    let f64_cpu = x.device().is_cpu() && x.dtype() == candle::DType::F64;
    if x.track_op() && (f64_cpu || x.device().is_cpu() && x.dtype() == candle::DType::F32) {
        if (h, w) == (out_h, out_w) {
            return Ok(x.clone());
        }
        if h == 0 || w == 0 {
            candle::bail!("upsample_bilinear_ac: empty input {:?}", x.dims())
        }
        return x.contiguous()?.apply_op1(BilinearAc { out_h, out_w });
    }
    if x.track_op() {
        // candle's `upsample_bilinear2d` has no backward; products with the two axes' weight
        // matrices have one on every device.
        return upsample_bilinear_ac_by_matrices(x, out_h, out_w);
    }
    if !x.device().is_cpu() || x.dtype() != candle::DType::F32 || h == 0 || w == 0 {
        return x.upsample_bilinear2d(out_h, out_w, true);
    }
    if (h, w) == (out_h, out_w) {
        return Ok(x.clone());
    }
    let src = x.flatten_all()?.to_vec1::<f32>()?;
    let out = bilinear_f32(&src, h, w, out_h, out_w);
    candle::Tensor::from_vec(out, (b, c, out_h, out_w), x.device())
}

/// [`upsample_bilinear_ac`] as `My · x · Mxᵀ` per plane, with the two axes' dense weight
/// matrices (PyTorch's f32 coordinates; f64 ones for f64 tensors): candle's matmuls, so it runs
/// and differentiates on any device. The path of tracked tensors off the CPU; on the CPU the
/// custom op is faster and used instead.
///
/// # Errors
/// On an empty input or output, or a dtype other than f16, bf16, f32 or f64.
pub(crate) fn upsample_bilinear_ac_by_matrices(
    x: &candle::Tensor,
    out_h: usize,
    out_w: usize,
) -> candle::Result<candle::Tensor> {
    use candle::{DType, Tensor};
    let (h, w) = resize_dims("upsample_bilinear_ac", x, out_h, out_w)?;
    let dev = x.device();
    let matrix = |n_in: usize, n_out: usize| -> candle::Result<Tensor> {
        match x.dtype() {
            DType::F64 => Tensor::from_vec(dense_matrix::<f64>(n_in, n_out), (n_out, n_in), dev),
            DType::F32 | DType::F16 | DType::BF16 => {
                Tensor::from_vec(dense_matrix::<f32>(n_in, n_out), (n_out, n_in), dev)?
                    .to_dtype(x.dtype())
            }
            dt => candle::bail!("upsample_bilinear_ac: no resize for {dt:?}"),
        }
    };
    separable(x, &matrix(h, out_h)?, &matrix(w, out_w)?)
}

/// The input's `(h, w)` for a resize of `x` `[b, c, h, w]` to `out_h × out_w`; an error
/// naming `op` when either size is empty.
fn resize_dims(
    op: &str,
    x: &candle::Tensor,
    out_h: usize,
    out_w: usize,
) -> candle::Result<(usize, usize)> {
    let (_, _, h, w) = x.dims4()?;
    if h == 0 || w == 0 || out_h == 0 || out_w == 0 {
        candle::bail!("{op}: {:?} to {out_h}×{out_w}", x.dims())
    }
    Ok((h, w))
}

/// `My · x · Mxᵀ` per plane of `x` `[b, c, h, w]`, with `my` `[h', h]` and `mx` `[w', w]`:
/// candle's matmuls, so it differentiates on any device.
fn separable(
    x: &candle::Tensor,
    my: &candle::Tensor,
    mx: &candle::Tensor,
) -> candle::Result<candle::Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let (out_h, out_w) = (my.dim(0)?, mx.dim(0)?);
    // Along x: [B·C·H, W] · Mxᵀ → [B·C, H, W']; along y on the transposed planes.
    let y = x.contiguous()?.reshape((b * c * h, w))?.matmul(&mx.t()?)?;
    let y = y.reshape((b * c, h, out_w))?.transpose(1, 2)?.contiguous()?;
    let y = y.reshape((b * c * out_w, h))?.matmul(&my.t()?)?;
    y.reshape((b, c, out_w, out_h))?.transpose(2, 3)?.contiguous()
}

/// One output coordinate of a bilinear `align_corners = False` resize (half-pixel centres:
/// output pixel `j` at input coordinate `(j + ½) · n_in / n_out − ½`, clamped to the first
/// pixel, as PyTorch's), in f64: the two inputs and their weights.
fn bilinear_half_pixel_tap(n_in: usize, n_out: usize, dst: usize) -> Tap<f64> {
    let src = (n_in as f64 / n_out as f64 * (dst as f64 + 0.5) - 0.5).max(0.0);
    let x0 = (src.floor() as usize).min(n_in - 1);
    let x1 = if x0 + 1 < n_in { x0 + 1 } else { x0 };
    let l1 = (src - x0 as f64).clamp(0.0, 1.0);
    (x0, x1, 1.0 - l1, l1)
}

/// `F.interpolate(x, size, mode="bilinear", align_corners=False)` for a `[b, c, h, w]` tensor,
/// differentiable on any device (the two axes' dense weight matrices and candle's matmuls):
/// Monodepth2's upsampling of each scale's disparity to the input size. The weights are
/// computed in f64 (for the integer factors of a disparity pyramid they are exact in f32 too).
///
/// # Errors
/// On an empty input or output, or a dtype other than f16, bf16, f32 or f64.
pub fn resize_bilinear_half_pixel(
    x: &candle::Tensor,
    out_h: usize,
    out_w: usize,
) -> candle::Result<candle::Tensor> {
    use candle::{DType, Tensor};
    let (h, w) = resize_dims("resize_bilinear_half_pixel", x, out_h, out_w)?;
    if !matches!(x.dtype(), DType::F16 | DType::BF16 | DType::F32 | DType::F64) {
        candle::bail!("resize_bilinear_half_pixel: no resize for {:?}", x.dtype())
    }
    let matrix = |n_in: usize, n_out: usize| -> candle::Result<Tensor> {
        let mut m = vec![0f64; n_out * n_in];
        for o in 0..n_out {
            let (x0, x1, w0, w1) = bilinear_half_pixel_tap(n_in, n_out, o);
            m[o * n_in + x0] += w0;
            m[o * n_in + x1] += w1;
        }
        Tensor::from_vec(m, (n_out, n_in), x.device())?.to_dtype(x.dtype())
    };
    separable(x, &matrix(h, out_h)?, &matrix(w, out_w)?)
}

/// The dense `[n_out, n_in]` matrix (row-major) of one axis of the resize, from `T`'s taps.
fn dense_matrix<T: Sample>(n_in: usize, n_out: usize) -> Vec<T> {
    let mut m = vec![T::zero(); n_out * n_in];
    for o in 0..n_out {
        let (x0, x1, w0, w1) = T::tap(n_in, n_out, o);
        m[o * n_in + x0] += w0;
        m[o * n_in + x1] += w1;
    }
    m
}

/// The taps of every output column and row.
type Taps = (Vec<(usize, usize, f32)>, Vec<(usize, usize, f32)>);

fn taps(h: usize, w: usize, out_h: usize, out_w: usize) -> Taps {
    let cols = (0..out_w).map(|j| bilinear_ac_tap(w, out_w, j)).collect();
    let rows = (0..out_h).map(|i| bilinear_ac_tap(h, out_h, i)).collect();
    (cols, rows)
}

/// One tap of the differentiable resize: the two inputs and their weights.
type Tap<T> = (usize, usize, T, T);

/// The taps of every output column and row, in `T`'s arithmetic.
fn taps_in<T: Sample>(h: usize, w: usize, oh: usize, ow: usize) -> (Vec<Tap<T>>, Vec<Tap<T>>) {
    ((0..ow).map(|j| T::tap(w, ow, j)).collect(), (0..oh).map(|i| T::tap(h, oh, i)).collect())
}

/// The f32 resize of `src` (planes of `h × w`), PyTorch's arithmetic.
fn bilinear_f32(src: &[f32], h: usize, w: usize, out_h: usize, out_w: usize) -> Vec<f32> {
    use rayon::prelude::*;

    let (cols, rows) = taps(h, w, out_h, out_w);
    let mut out = vec![0f32; src.len() / (h * w) * out_h * out_w];
    // Separable: each input row is interpolated along x once (into a cache of the last two
    // rows used), then each output row is a blend of two cached rows. The arithmetic per
    // value is the gather form's, `ly0·(lx0·a + lx1·b) + ly1·(lx0·c + lx1·d)`, term by term.
    let horizontal = |row: &[f32], dst: &mut Vec<f32>| {
        dst.clear();
        dst.extend(cols.iter().map(|&(x0, x1, lx1)| (1.0 - lx1) * row[x0] + lx1 * row[x1]));
    };
    out.par_chunks_mut(out_h * out_w).zip(src.par_chunks(h * w)).for_each(|(o, plane)| {
        // cache[k] holds input row `held[k]` interpolated along x.
        let mut cache = [Vec::with_capacity(out_w), Vec::with_capacity(out_w)];
        let mut held = [usize::MAX; 2];
        for (orow, &(y0, y1, ly1)) in o.chunks_exact_mut(out_w).zip(&rows) {
            for y in [y0, y1] {
                if !held.contains(&y) {
                    // Replace the row that is not the other one needed now.
                    let k = if held[0] == y0 || held[0] == y1 { 1 } else { 0 };
                    horizontal(&plane[y * w..(y + 1) * w], &mut cache[k]);
                    held[k] = y;
                }
            }
            let h0 = &cache[if held[0] == y0 { 0 } else { 1 }];
            let h1 = &cache[if held[0] == y1 { 0 } else { 1 }];
            let ly0 = 1.0 - ly1;
            for ((v, a), b) in orow.iter_mut().zip(h0).zip(h1) {
                *v = ly0 * a + ly1 * b;
            }
        }
    });
    out
}

/// Element types of the differentiable resize: f32 (the model, PyTorch's f32 coordinates) and
/// f64 (the gradient tests, torch's float64 coordinates).
trait Sample:
    candle::WithDType + std::ops::Mul<Output = Self> + std::ops::AddAssign + Send + Sync
{
    /// Output coordinate `dst` of `n_in → n_out`: inputs `x0`, `x1` and their weights.
    fn tap(n_in: usize, n_out: usize, dst: usize) -> Tap<Self>;
}

impl Sample for f32 {
    fn tap(n_in: usize, n_out: usize, dst: usize) -> Tap<f32> {
        let (x0, x1, l1) = bilinear_ac_tap(n_in, n_out, dst);
        (x0, x1, 1.0 - l1, l1)
    }
}

impl Sample for f64 {
    fn tap(n_in: usize, n_out: usize, dst: usize) -> Tap<f64> {
        let scale = if n_out > 1 { (n_in as f64 - 1.0) / (n_out as f64 - 1.0) } else { 0.0 };
        let src = scale * dst as f64;
        let x0 = (src.floor() as usize).min(n_in - 1);
        let x1 = if x0 + 1 < n_in { x0 + 1 } else { x0 };
        let l1 = (src - x0 as f64).clamp(0.0, 1.0);
        (x0, x1, 1.0 - l1, l1)
    }
}

/// The gather form in `T` (f64 forward of the tests): each output from its four inputs.
fn bilinear_gather<T: Sample>(src: &[T], h: usize, w: usize, oh: usize, ow: usize) -> Vec<T> {
    use rayon::prelude::*;

    let (cols, rows) = taps_in::<T>(h, w, oh, ow);
    let mut out = vec![T::zero(); src.len() / (h * w) * oh * ow];
    out.par_chunks_mut(oh * ow).zip(src.par_chunks(h * w)).for_each(|(o, plane)| {
        for (orow, &(y0, y1, ly0, ly1)) in o.chunks_exact_mut(ow).zip(&rows) {
            for (v, &(x0, x1, lx0, lx1)) in orow.iter_mut().zip(&cols) {
                let (a, b) = (plane[y0 * w + x0], plane[y0 * w + x1]);
                let (c, d) = (plane[y1 * w + x0], plane[y1 * w + x1]);
                let mut top = lx0 * a;
                top += lx1 * b;
                let mut bottom = lx0 * c;
                bottom += lx1 * d;
                let mut s = ly0 * top;
                s += ly1 * bottom;
                *v = s;
            }
        }
    });
    out
}

/// The backward of the resize (its transpose), separable like the forward: each output row
/// gradient is spread over its two input rows (at the output's width), then each of those rows
/// over its input columns.
fn bilinear_backward<T: Sample>(g: &[T], h: usize, w: usize, oh: usize, ow: usize) -> Vec<T> {
    use rayon::prelude::*;

    let (cols, rows) = taps_in::<T>(h, w, oh, ow);
    let mut gx = vec![T::zero(); g.len() / (oh * ow) * h * w];
    gx.par_chunks_mut(h * w).zip(g.par_chunks(oh * ow)).for_each(|(gp, go)| {
        let mut tmp = vec![T::zero(); h * ow];
        for (grow, &(y0, y1, ly0, ly1)) in go.chunks_exact(ow).zip(&rows) {
            for (j, &v) in grow.iter().enumerate() {
                tmp[y0 * ow + j] += ly0 * v;
                tmp[y1 * ow + j] += ly1 * v;
            }
        }
        for (trow, grow) in tmp.chunks_exact(ow).zip(gp.chunks_exact_mut(w)) {
            for (&v, &(x0, x1, lx0, lx1)) in trow.iter().zip(&cols) {
                grow[x0] += lx0 * v;
                grow[x1] += lx1 * v;
            }
        }
    });
    gx
}

/// [`upsample_bilinear_ac`] as a custom op with a backward (f32 and f64 on the CPU).
struct BilinearAc {
    out_h: usize,
    out_w: usize,
}

impl candle::CustomOp1 for BilinearAc {
    fn name(&self) -> &'static str {
        "depthkit-upsample-bilinear-ac"
    }

    fn cpu_fwd(
        &self,
        s: &candle::CpuStorage,
        l: &candle::Layout,
    ) -> candle::Result<(candle::CpuStorage, candle::Shape)> {
        use candle::CpuStorage;
        let (b, c, h, w) = l.shape().dims4()?;
        let (oh, ow) = (self.out_h, self.out_w);
        let what = "upsample_bilinear_ac";
        let out = match s {
            CpuStorage::F32(v) => {
                let x = crate::ops::custom::contiguous(v, l, what, "input")?;
                CpuStorage::F32(bilinear_f32(x, h, w, oh, ow))
            }
            CpuStorage::F64(v) => {
                let x = crate::ops::custom::contiguous(v, l, what, "input")?;
                CpuStorage::F64(bilinear_gather(x, h, w, oh, ow))
            }
            _ => candle::bail!("{what}: f32 or f64 only"),
        };
        Ok((out, candle::Shape::from((b, c, oh, ow))))
    }

    fn bwd(
        &self,
        arg: &candle::Tensor,
        _res: &candle::Tensor,
        grad: &candle::Tensor,
    ) -> candle::Result<Option<candle::Tensor>> {
        let _s = crate::ops::profile::scope("bwd: bilinear upsampling", 0.0);
        use crate::ops::custom::with_cpu_slice;
        let (_, _, h, w) = arg.dims4()?;
        let (oh, ow) = (self.out_h, self.out_w);
        let g = grad.contiguous()?;
        let gx = match g.dtype() {
            candle::DType::F32 => {
                let v = with_cpu_slice(&g, |g: &[f32]| bilinear_backward(g, h, w, oh, ow))?;
                candle::Tensor::from_vec(v, arg.dims(), arg.device())?
            }
            candle::DType::F64 => {
                let v = with_cpu_slice(&g, |g: &[f64]| bilinear_backward(g, h, w, oh, ow))?;
                candle::Tensor::from_vec(v, arg.dims(), arg.device())?
            }
            dt => candle::bail!("upsample_bilinear_ac: no gradient for {dt:?}"),
        };
        Ok(Some(gx))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The gather form the separable code replaced: each output value from its four inputs.
    fn gather_reference(x: &[f32], h: usize, w: usize, oh: usize, ow: usize) -> Vec<f32> {
        let mut out = Vec::new();
        for plane in x.chunks(h * w) {
            for i in 0..oh {
                let (y0, y1, ly1) = bilinear_ac_tap(h, oh, i);
                for j in 0..ow {
                    let (x0, x1, lx1) = bilinear_ac_tap(w, ow, j);
                    let (ly0, lx0) = (1.0 - ly1, 1.0 - lx1);
                    let (r0, r1) = (&plane[y0 * w..], &plane[y1 * w..]);
                    out.push(
                        ly0 * (lx0 * r0[x0] + lx1 * r0[x1]) + ly1 * (lx0 * r1[x0] + lx1 * r1[x1]),
                    );
                }
            }
        }
        out
    }

    #[test]
    fn separable_bilinear_equals_the_gather_form_and_candle() {
        let dev = candle::Device::Cpu;
        for (h, w, oh, ow) in [(7, 9, 14, 18), (37, 49, 74, 98), (5, 4, 3, 11), (1, 6, 4, 12)] {
            let n = 2 * 3 * h * w;
            let data: Vec<f32> = (0..n).map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0).collect();
            let x = candle::Tensor::from_vec(data.clone(), (2, 3, h, w), &dev).unwrap();
            let ours = upsample_bilinear_ac(&x, oh, ow).unwrap().flatten_all().unwrap();
            // Bit for bit the arithmetic of the gather form.
            let want = gather_reference(&data, h, w, oh, ow);
            assert_eq!(ours.to_vec1::<f32>().unwrap(), want, "{h}x{w} -> {oh}x{ow}");
            // And candle's own (which computes its weights differently) to f32 rounding.
            let theirs = x.upsample_bilinear2d(oh, ow, true).unwrap().flatten_all().unwrap();
            let worst = (ours - theirs).unwrap().abs().unwrap().max(0).unwrap();
            let worst = worst.to_scalar::<f32>().unwrap();
            assert!(worst < 1e-5, "{h}x{w} -> {oh}x{ow}: {worst} from candle");
        }
    }

    /// The dense `[n_out, n_in]` matrix of one axis, from `T`'s taps, in f64.
    fn dense<T: Sample>(n_in: usize, n_out: usize) -> Vec<f64> {
        dense_matrix::<T>(n_in, n_out).iter().map(|v| v.to_f64()).collect()
    }

    #[test]
    fn bilinear_gradient_is_the_transposed_map() {
        use candle::{DType, Device, Tensor, Var};
        let dev = Device::Cpu;
        // Odd sizes up and down, a single row, and the head's ×14-ish factor.
        for (h, w, oh, ow) in [(5, 7, 11, 13), (9, 4, 4, 9), (1, 6, 3, 12), (3, 3, 43, 41)] {
            let (b, c) = (2, 3);
            let n = b * c * h * w;
            let data: Vec<f64> = (0..n).map(|i| ((i * 7919) % 101) as f64 / 50.0 - 1.0).collect();
            let x = Tensor::from_vec(data, (b, c, h, w), &dev).unwrap();
            let m = b * c * oh * ow;
            let up: Vec<f64> = (0..m).map(|i| ((i * 104729) % 97) as f64 / 48.0 - 1.0).collect();
            let up = Tensor::from_vec(up, (b, c, oh, ow), &dev).unwrap();
            // y = My · x · Mxᵀ per plane in f64, with candle's matmul gradients, from the
            // weights of each dtype's coordinates (f32: PyTorch's float32 arithmetic).
            let reference = |my: Vec<f64>, mx: Vec<f64>| {
                let xv = Var::from_tensor(&x).unwrap();
                let my = Tensor::from_vec(my, (oh, h), &dev).unwrap();
                let mx = Tensor::from_vec(mx, (ow, w), &dev).unwrap();
                let planes = xv.reshape((b * c, h, w)).unwrap();
                let y = my.broadcast_left(b * c).unwrap().matmul(&planes).unwrap();
                let y = y.matmul(&mx.t().unwrap().broadcast_left(b * c).unwrap()).unwrap();
                let y = y.reshape((b, c, oh, ow)).unwrap();
                let grads = (&y * &up).unwrap().sum_all().unwrap().backward().unwrap();
                (y, grads.get(&xv).unwrap().clone())
            };
            for dtype in [DType::F64, DType::F32] {
                let (want_y, want) = if dtype == DType::F64 {
                    reference(dense::<f64>(h, oh), dense::<f64>(w, ow))
                } else {
                    reference(dense::<f32>(h, oh), dense::<f32>(w, ow))
                };
                let want = &want;
                let v = Var::from_tensor(&x.to_dtype(dtype).unwrap()).unwrap();
                let y = upsample_bilinear_ac(&v, oh, ow).unwrap();
                let g = (&y * up.to_dtype(dtype).unwrap()).unwrap().sum_all().unwrap();
                let g = g.backward().unwrap();
                let got = g.get(&v).unwrap().to_dtype(DType::F64).unwrap();
                let rel = |a: &Tensor, b: &Tensor| {
                    let a = a.to_dtype(DType::F64).unwrap();
                    let d = (&a - b).unwrap().abs().unwrap().max_all().unwrap();
                    let s = b.abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
                    d.to_scalar::<f64>().unwrap() / s
                };
                let tol = if dtype == DType::F64 { 1e-12 } else { 1e-6 };
                let (ey, eg) = (rel(&y, &want_y), rel(&got, want));
                assert!(ey < tol && eg < tol, "{h}x{w}->{oh}x{ow} {dtype:?}: {ey:e}, {eg:e}");
            }
            // The device-independent path (tracked tensors off the CPU), run here on the CPU:
            // the same values and gradients as the custom op, to rounding.
            for dtype in [DType::F64, DType::F32] {
                let run = |matrices: bool| {
                    let v = Var::from_tensor(&x.to_dtype(dtype).unwrap()).unwrap();
                    let y = if matrices {
                        upsample_bilinear_ac_by_matrices(&v, oh, ow).unwrap()
                    } else {
                        upsample_bilinear_ac(&v, oh, ow).unwrap()
                    };
                    let l = (&y * up.to_dtype(dtype).unwrap()).unwrap().sum_all().unwrap();
                    let g = l.backward().unwrap().get(&v).unwrap().clone();
                    let f = |t: &Tensor| {
                        t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>()
                    };
                    (f(&y).unwrap(), f(&g).unwrap())
                };
                let ((y0, g0), (y1, g1)) = (run(false), run(true));
                let tol = if dtype == DType::F64 { 1e-13 } else { 1e-6 };
                let worst = |a: &[f64], b: &[f64]| {
                    let s = b.iter().fold(0f64, |m, v| m.max(v.abs()));
                    a.iter().zip(b).fold(0f64, |m, (p, q)| m.max((p - q).abs())) / s
                };
                let (ey, eg) = (worst(&y1, &y0), worst(&g1, &g0));
                assert!(
                    ey < tol && eg < tol,
                    "matrices {h}x{w}->{oh}x{ow} {dtype:?}: {ey:e} {eg:e}"
                );
            }
            // With gradients the f32 forward is the inference forward, bit for bit.
            let x32 = x.to_dtype(DType::F32).unwrap();
            let tracked = upsample_bilinear_ac(&Var::from_tensor(&x32).unwrap(), oh, ow).unwrap();
            let plain = upsample_bilinear_ac(&x32, oh, ow).unwrap();
            let (a, b) = (tracked.flatten_all().unwrap(), plain.flatten_all().unwrap());
            assert_eq!(a.to_vec1::<f32>().unwrap(), b.to_vec1::<f32>().unwrap());
        }
    }

    /// PyTorch's `align_corners=False` values (`F.interpolate([[0, 1]], size=4)` is
    /// `[0, 0.25, 0.75, 1]`; ×2 of `[a, b, c]` blends in quarters and repeats the ends), a
    /// constant kept, and the gradient the transposed map.
    #[test]
    fn half_pixel_bilinear_is_torchs_default_resize() {
        use candle::{Device, Tensor, Var};
        let dev = Device::Cpu;
        let x = Tensor::new(&[[[[0f64, 1.0]]]], &dev).unwrap();
        let y = resize_bilinear_half_pixel(&x, 1, 4).unwrap().flatten_all().unwrap();
        assert_eq!(y.to_vec1::<f64>().unwrap(), [0.0, 0.25, 0.75, 1.0]);
        let (a, b, c) = (1.0, 3.0, 11.0);
        let x = Tensor::new(&[[[[a, b, c], [a, b, c]]]], &dev).unwrap();
        let y = resize_bilinear_half_pixel(&x, 4, 6).unwrap();
        let want = [a, 0.75 * a + 0.25 * b, 0.25 * a + 0.75 * b, 0.75 * b + 0.25 * c];
        let want = [&want[..], &[0.25 * b + 0.75 * c, c]].concat();
        for row in y.squeeze(0).unwrap().squeeze(0).unwrap().to_vec2::<f64>().unwrap() {
            assert_eq!(row, want);
        }
        let ones = Tensor::ones((2, 1, 3, 4), candle::DType::F32, &dev).unwrap();
        let up = resize_bilinear_half_pixel(&ones, 24, 32).unwrap();
        assert_eq!(up.min_all().unwrap().to_scalar::<f32>().unwrap(), 1.0);
        assert_eq!(up.max_all().unwrap().to_scalar::<f32>().unwrap(), 1.0);
        // d/dx of Σ u·resize(x) is resizeᵀ u: here u = 1 at output 1 of 4 (weights ¾, ¼).
        let v = Var::from_tensor(&Tensor::new(&[[[[0f64, 1.0]]]], &dev).unwrap()).unwrap();
        let u = Tensor::new(&[[[[0f64, 1.0, 0.0, 0.0]]]], &dev).unwrap();
        let l = (resize_bilinear_half_pixel(&v, 1, 4).unwrap() * u).unwrap().sum_all().unwrap();
        let g = l.backward().unwrap().get(&v).unwrap().flatten_all().unwrap();
        assert_eq!(g.to_vec1::<f64>().unwrap(), [0.75, 0.25]);
    }

    #[test]
    fn identity_when_sizes_match() {
        let m = bicubic_matrix(5, 5);
        for r in 0..5 {
            for c in 0..5 {
                let expect = if r == c { 1.0 } else { 0.0 };
                assert!((m[r * 5 + c] - expect).abs() < 1e-7, "{r},{c}: {}", m[r * 5 + c]);
            }
        }
    }

    #[test]
    fn rows_sum_to_one() {
        for (a, b) in [(37, 49), (37, 19), (37, 1), (3, 10)] {
            let m = bicubic_matrix(a, b);
            for r in 0..b {
                let s: f32 = m[r * a..(r + 1) * a].iter().sum();
                assert!((s - 1.0).abs() < 1e-6, "{a}->{b} row {r}: {s}");
            }
        }
    }
}
