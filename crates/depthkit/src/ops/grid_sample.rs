//! Bilinear grid sampling (`torch.nn.functional.grid_sample(mode="bilinear")`) as one op with
//! both gradients: the sampled image's and the grid's, so that a warp by predicted disparity
//! or flow trains the network that predicted it.
//!
//! The arithmetic is PyTorch's CPU kernel's (`aten/src/ATen/native/cpu/GridSamplerKernel.cpp`):
//! a grid coordinate `g ∈ [−1, 1]` becomes the pixel coordinate `(g + 1)·s − o` with
//! `s = (size − 1)/2, o = 0` (`align_corners = true`: −1 and 1 are the centres of the first and
//! last pixels) or `s = size/2, o = ½` (`false`: their outer edges); `Border` then clamps it to
//! `[0, size − 1]` (no gradient where clamped), `Zeros` reads 0 outside the image. The four
//! neighbours are weighted by the fractional parts; the grid's gradient is the derivative of
//! that sum times `s`. Stereo warping with its disparity units: `stereo::selfsup`.

use candle::backend::BackendStorage;
use candle::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use super::custom::{contiguous, with_cpu_slice};

/// What [`grid_sample`] reads outside the image (PyTorch's `padding_mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GridPadding {
    /// Zeros outside the image (`"zeros"`).
    Zeros,
    /// The nearest border pixel: coordinates clamped into the image (`"border"`).
    Border,
}

/// Samples `input` bilinearly at the normalised coordinates `grid`, as
/// `F.grid_sample(input, grid, mode="bilinear", padding_mode, align_corners)`;
/// differentiable in both.
///
/// # Shapes
/// `input` `[n, c, h, w]`, `grid` `[n, ho, wo, 2]` (`x` then `y`, each in `[−1, 1]` across the
/// image); the result is `[n, c, ho, wo]`.
///
/// # Errors
/// Other ranks, batch sizes that differ, a last grid dimension other than 2, dtypes other than
/// f32/f64 or differing, tensors off the CPU.
pub fn grid_sample(
    input: &Tensor,
    grid: &Tensor,
    padding: GridPadding,
    align_corners: bool,
) -> candle::Result<Tensor> {
    let shapes = || format!("input {:?}, grid {:?}", input.dims(), grid.dims());
    let (Ok((n, _, h, w)), Ok((gn, _, _, two))) = (input.dims4(), grid.dims4()) else {
        candle::bail!(
            "grid_sample: expected input [n, c, h, w] and grid [n, ho, wo, 2], got {}",
            shapes()
        )
    };
    if gn != n || two != 2 {
        candle::bail!(
            "grid_sample: expected input [n, c, h, w] and grid [n, ho, wo, 2], got {}",
            shapes()
        )
    }
    if h == 0 || w == 0 {
        candle::bail!("grid_sample: empty input image, {}", shapes())
    }
    if input.dtype() != grid.dtype() || !matches!(input.dtype(), DType::F32 | DType::F64) {
        candle::bail!(
            "grid_sample: input and grid must both be f32 or both f64, got {:?} and {:?}",
            input.dtype(),
            grid.dtype()
        )
    }
    if !input.device().is_cpu() || !grid.device().is_cpu() {
        candle::bail!("grid_sample: CPU tensors only")
    }
    input.contiguous()?.apply_op2(&grid.contiguous()?, GridSample { padding, align_corners })
}

/// The float types the op runs in.
trait Real: WithDType {
    fn floor(self) -> Self;
    fn is_nan(self) -> bool;
}

impl Real for f32 {
    fn floor(self) -> Self {
        f32::floor(self)
    }
    fn is_nan(self) -> bool {
        f32::is_nan(self)
    }
}

impl Real for f64 {
    fn floor(self) -> Self {
        f64::floor(self)
    }
    fn is_nan(self) -> bool {
        f64::is_nan(self)
    }
}

/// Where one output pixel reads: the top-left neighbour, the fractional offsets, and the
/// factors of the coordinates' derivatives (the unnormalisation scale, 0 where clamped).
#[derive(Clone, Copy)]
struct Tap<T> {
    x0: isize,
    y0: isize,
    fx: T,
    fy: T,
    dx: T,
    dy: T,
}

#[derive(Debug, Clone, Copy)]
struct Geometry {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
}

struct GridSample {
    padding: GridPadding,
    align_corners: bool,
}

impl GridSample {
    /// Pixel coordinate of a grid coordinate along an axis of `size` pixels, and its
    /// derivative.
    fn source<T: Real>(&self, g: T, size: usize) -> (T, T) {
        let one = T::one();
        let two = one + one;
        let (scale, shift) = if self.align_corners {
            (T::from_f64((size - 1) as f64) / two, T::zero())
        } else {
            (T::from_f64(size as f64) / two, one / two)
        };
        let x = (g + one) * scale - shift;
        match self.padding {
            GridPadding::Zeros => (x, scale),
            GridPadding::Border => {
                let hi = T::from_f64((size - 1) as f64);
                if x <= T::zero() {
                    (T::zero(), T::zero())
                } else if x >= hi {
                    (hi, T::zero())
                } else {
                    (x, scale)
                }
            }
        }
    }

    /// The taps of every output pixel, `[n, ho, wo]`; `None` for a NaN coordinate (reads 0).
    fn taps<T: Real>(&self, grid: &[T], g: Geometry) -> Vec<Option<Tap<T>>> {
        grid.par_chunks(2)
            .map(|xy| {
                let (x, dx) = self.source(xy[0], g.w);
                let (y, dy) = self.source(xy[1], g.h);
                if x.is_nan() || y.is_nan() {
                    return None;
                }
                let (xf, yf) = (x.floor(), y.floor());
                // A coordinate far outside (a diverged network) must not overflow isize.
                let lim = T::from_f64(1e9);
                let clampi = |v: T| {
                    if v > lim {
                        lim
                    } else if v < T::zero() - lim {
                        T::zero() - lim
                    } else {
                        v
                    }
                };
                Some(Tap {
                    x0: clampi(xf).to_f64() as isize,
                    y0: clampi(yf).to_f64() as isize,
                    fx: x - xf,
                    fy: y - yf,
                    dx,
                    dy,
                })
            })
            .collect()
    }
}

/// The four neighbours of a tap: (index in the plane, weight), `None` outside the image.
fn corners<T: Real>(t: &Tap<T>, h: usize, w: usize) -> [Option<(usize, T)>; 4] {
    let one = T::one();
    let at = |x: isize, y: isize, wt: T| {
        (x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h)
            .then(|| (y as usize * w + x as usize, wt))
    };
    [
        at(t.x0, t.y0, (one - t.fx) * (one - t.fy)),
        at(t.x0 + 1, t.y0, t.fx * (one - t.fy)),
        at(t.x0, t.y0 + 1, (one - t.fx) * t.fy),
        at(t.x0 + 1, t.y0 + 1, t.fx * t.fy),
    ]
}

fn forward<T: Real>(op: &GridSample, input: &[T], grid: &[T], g: Geometry) -> Vec<T> {
    let taps = op.taps(grid, g);
    let (plane_in, plane_out) = (g.h * g.w, g.ho * g.wo);
    let mut out = vec![T::zero(); g.n * g.c * plane_out];
    out.par_chunks_mut(plane_out).enumerate().for_each(|(nc, o)| {
        let src = &input[nc * plane_in..(nc + 1) * plane_in];
        let taps = &taps[(nc / g.c) * plane_out..(nc / g.c + 1) * plane_out];
        for (o, t) in o.iter_mut().zip(taps) {
            if let Some(t) = t {
                let mut acc = T::zero();
                for (i, wt) in corners(t, g.h, g.w).into_iter().flatten() {
                    acc += src[i] * wt;
                }
                *o = acc;
            }
        }
    });
    out
}

/// The input's gradient: each output gradient spread back over its four neighbours.
fn backward_input<T: Real>(op: &GridSample, grid: &[T], grad: &[T], g: Geometry) -> Vec<T> {
    let taps = op.taps(grid, g);
    let (plane_in, plane_out) = (g.h * g.w, g.ho * g.wo);
    let mut gin = vec![T::zero(); g.n * g.c * plane_in];
    gin.par_chunks_mut(plane_in).enumerate().for_each(|(nc, gi)| {
        let go = &grad[nc * plane_out..(nc + 1) * plane_out];
        let taps = &taps[(nc / g.c) * plane_out..(nc / g.c + 1) * plane_out];
        for (&d, t) in go.iter().zip(taps) {
            if let Some(t) = t {
                for (i, wt) in corners(t, g.h, g.w).into_iter().flatten() {
                    gi[i] += d * wt;
                }
            }
        }
    });
    gin
}

/// The grid's gradient, `[n, ho, wo, 2]`: the derivative of the bilinear sum along x and y,
/// summed over channels, times the unnormalisation scale.
fn backward_grid<T: Real>(
    op: &GridSample,
    input: &[T],
    grid: &[T],
    grad: &[T],
    g: Geometry,
) -> Vec<T> {
    let taps = op.taps(grid, g);
    let (plane_in, plane_out) = (g.h * g.w, g.ho * g.wo);
    let mut ggrid = vec![T::zero(); g.n * plane_out * 2];
    ggrid.par_chunks_mut(2).zip(taps.par_iter()).enumerate().for_each(|(p, (gg, t))| {
        let Some(t) = t else { return };
        let (b, q) = (p / plane_out, p % plane_out);
        let one = T::one();
        let [nw, ne, sw, se] = corners(t, g.h, g.w);
        let (mut sx, mut sy) = (T::zero(), T::zero());
        for ch in 0..g.c {
            let src = &input[(b * g.c + ch) * plane_in..(b * g.c + ch + 1) * plane_in];
            let d = grad[(b * g.c + ch) * plane_out + q];
            let v = |c: Option<(usize, T)>| c.map_or(T::zero(), |(i, _)| src[i]);
            let (vnw, vne, vsw, vse) = (v(nw), v(ne), v(sw), v(se));
            sx += d * ((vne - vnw) * (one - t.fy) + (vse - vsw) * t.fy);
            sy += d * ((vsw - vnw) * (one - t.fx) + (vse - vne) * t.fx);
        }
        gg[0] = sx * t.dx;
        gg[1] = sy * t.dy;
    });
    ggrid
}

fn geometry(input: &[usize], grid: &[usize]) -> candle::Result<Geometry> {
    match (input, grid) {
        (&[n, c, h, w], &[gn, ho, wo, 2]) if gn == n => Ok(Geometry { n, c, h, w, ho, wo }),
        _ => candle::bail!("grid_sample: input {input:?} and grid {grid:?} do not match"),
    }
}

impl CustomOp2 for GridSample {
    fn name(&self) -> &'static str {
        "depthkit-grid-sample"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        let g = geometry(l1.dims(), l2.dims())?;
        let out = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(p)) => CpuStorage::F32(forward(
                self,
                contiguous(x, l1, "grid_sample", "input")?,
                contiguous(p, l2, "grid_sample", "grid")?,
                g,
            )),
            (CpuStorage::F64(x), CpuStorage::F64(p)) => CpuStorage::F64(forward(
                self,
                contiguous(x, l1, "grid_sample", "input")?,
                contiguous(p, l2, "grid_sample", "grid")?,
                g,
            )),
            (a, b) => candle::bail!("grid_sample: dtypes {:?} and {:?}", a.dtype(), b.dtype()),
        };
        Ok((out, Shape::from((g.n, g.c, g.ho, g.wo))))
    }

    fn bwd(
        &self,
        input: &Tensor,
        grid: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>)> {
        let g = geometry(input.dims(), grid.dims())?;
        let (x, p, d) = (input.contiguous()?, grid.contiguous()?, grad.contiguous()?);
        let dev = input.device();
        macro_rules! grads {
            ($t:ty) => {{
                let gi = if input.track_op() {
                    let v = with_cpu_slice(&p, |p: &[$t]| {
                        with_cpu_slice(&d, |d: &[$t]| backward_input(self, p, d, g))
                    })??;
                    Some(Tensor::from_vec(v, input.dims(), dev)?)
                } else {
                    None
                };
                let gg = if grid.track_op() {
                    let v = with_cpu_slice(&x, |x: &[$t]| {
                        with_cpu_slice(&p, |p: &[$t]| {
                            with_cpu_slice(&d, |d: &[$t]| backward_grid(self, x, p, d, g))
                        })
                    })???;
                    Some(Tensor::from_vec(v, grid.dims(), dev)?)
                } else {
                    None
                };
                (gi, gg)
            }};
        }
        Ok(match x.dtype() {
            DType::F32 => grads!(f32),
            DType::F64 => grads!(f64),
            dt => candle::bail!("grid_sample: no gradient for {dt:?}"),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_rand::uniform;
    use super::*;
    use candle::Var;

    const MODES: [(GridPadding, bool); 4] = [
        (GridPadding::Zeros, true),
        (GridPadding::Zeros, false),
        (GridPadding::Border, true),
        (GridPadding::Border, false),
    ];

    /// Grid coordinates in [−1.3, 1.3] (some outside the image, to test the padding), kept
    /// 1e-3 away from pixel centres and borders so that central differences never straddle a
    /// kink of the bilinear interpolant or of the clamp.
    fn grid_away_from_kinks(
        n: usize,
        ho: usize,
        wo: usize,
        h: usize,
        w: usize,
        ac: bool,
        seed: u64,
    ) -> Tensor {
        let raw = uniform(&[n, ho, wo, 2], seed, DType::F64, |u| 2.6 * u - 1.3);
        let mut v = raw.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        for (i, g) in v.iter_mut().enumerate() {
            let size = if i % 2 == 0 { w } else { h } as f64;
            let (s, o) = if ac { ((size - 1.0) / 2.0, 0.0) } else { (size / 2.0, 0.5) };
            let mut x = (*g + 1.0) * s - o;
            let frac = x - x.floor();
            if frac < 2e-3 {
                x += 4e-3;
            } else if frac > 1.0 - 2e-3 {
                x -= 4e-3;
            }
            *g = (x + o) / s - 1.0;
        }
        Tensor::from_vec(v, (n, ho, wo, 2), &candle::Device::Cpu).unwrap()
    }

    /// Every input and grid entry of odd shapes against central differences of the f64 op,
    /// in every padding and alignment; f32 against f64.
    #[test]
    fn gradients_match_central_differences() {
        let (n, c, h, w, ho, wo) = (2, 3, 5, 7, 4, 6);
        for (k, &(padding, ac)) in MODES.iter().enumerate() {
            let x = uniform(&[n, c, h, w], 11 + k as u64, DType::F64, |u| 2.0 * u - 1.0);
            let grid = grid_away_from_kinks(n, ho, wo, h, w, ac, 21 + k as u64);
            let wts = uniform(&[n, c, ho, wo], 31, DType::F64, |u| u - 0.5);
            let loss = |x: &Tensor, p: &Tensor| -> f64 {
                let y = grid_sample(x, p, padding, ac).unwrap();
                (y * &wts).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
            };
            let (vx, vg) = (Var::from_tensor(&x).unwrap(), Var::from_tensor(&grid).unwrap());
            let y = grid_sample(&vx, &vg, padding, ac).unwrap();
            let grads = (y * &wts).unwrap().sum_all().unwrap().backward().unwrap();
            let gx = grads.get(&vx).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
            let gg = grads.get(&vg).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
            let eps = 1e-6;
            let fd = |t: &Tensor, i: usize, f: &dyn Fn(&Tensor) -> f64| {
                let mut v = t.flatten_all().unwrap().to_vec1::<f64>().unwrap();
                v[i] += eps;
                let up = f(&Tensor::from_vec(v.clone(), t.dims(), t.device()).unwrap());
                v[i] -= 2.0 * eps;
                let down = f(&Tensor::from_vec(v, t.dims(), t.device()).unwrap());
                (up - down) / (2.0 * eps)
            };
            for (i, &a) in gx.iter().enumerate() {
                let b = fd(&x, i, &|t| loss(t, &grid));
                assert!((a - b).abs() < 1e-8, "{padding:?} {ac}: input {i}: {a} vs {b}");
            }
            let mut moved = 0;
            for (i, &a) in gg.iter().enumerate() {
                let b = fd(&grid, i, &|t| loss(&x, t));
                assert!(
                    (a - b).abs() < 1e-7 * (1.0 + b.abs()),
                    "{padding:?} {ac}: grid {i}: {a} vs {b}"
                );
                moved += usize::from(a != 0.0);
            }
            assert!(moved > gg.len() / 2, "{padding:?} {ac}: only {moved} non-zero grid gradients");
            // f32: the same op in single precision.
            let (vx32, vg32) = (
                Var::from_tensor(&x.to_dtype(DType::F32).unwrap()).unwrap(),
                Var::from_tensor(&grid.to_dtype(DType::F32).unwrap()).unwrap(),
            );
            let y32 = grid_sample(&vx32, &vg32, padding, ac).unwrap();
            let g32 = (y32 * wts.to_dtype(DType::F32).unwrap()).unwrap().sum_all().unwrap();
            let g32 = g32.backward().unwrap();
            let gx32 = g32.get(&vx32).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let gg32 = g32.get(&vg32).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for (a, b) in gx32.iter().zip(&gx).chain(gg32.iter().zip(&gg)) {
                assert!((f64::from(*a) - b).abs() < 1e-4 * (1.0 + b.abs()), "{a} vs {b}");
            }
        }
    }

    /// Identity grids reproduce the image (align_corners = true: pixel centres; false: the
    /// same through the other normalisation).
    #[test]
    fn identity_grid_is_the_identity() {
        let (h, w) = (3, 5);
        let x = uniform(&[1, 2, h, w], 5, DType::F64, |u| u);
        for ac in [true, false] {
            let mut g = Vec::new();
            for y in 0..h {
                for xx in 0..w {
                    let norm = |p: usize, s: usize| {
                        if ac {
                            2.0 * p as f64 / (s - 1) as f64 - 1.0
                        } else {
                            (2.0 * p as f64 + 1.0) / s as f64 - 1.0
                        }
                    };
                    g.extend([norm(xx, w), norm(y, h)]);
                }
            }
            let grid = Tensor::from_vec(g, (1, h, w, 2), &candle::Device::Cpu).unwrap();
            let y = grid_sample(&x, &grid, GridPadding::Zeros, ac).unwrap();
            let d = (y - &x).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>();
            assert!(d.unwrap() < 1e-12);
        }
    }

    #[test]
    fn bad_shapes_are_errors_naming_them() {
        let x = Tensor::zeros((1, 3, 4, 5), DType::F32, &candle::Device::Cpu).unwrap();
        for dims in [vec![1, 4, 5, 3], vec![2, 4, 5, 2], vec![4, 5, 2]] {
            let g = Tensor::zeros(dims.as_slice(), DType::F32, &candle::Device::Cpu).unwrap();
            let e = grid_sample(&x, &g, GridPadding::Zeros, true).unwrap_err().to_string();
            assert!(e.contains("[1, 3, 4, 5]") && e.contains(&format!("{dims:?}")), "{e}");
        }
        let g = Tensor::zeros((1, 4, 5, 2), DType::F64, &candle::Device::Cpu).unwrap();
        assert!(grid_sample(&x, &g, GridPadding::Zeros, true).is_err());
    }
}
