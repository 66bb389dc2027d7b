//! Matrix products on depthkit's own CPU kernels (`depthkit-kernels`: packed AVX-512 / AVX2
//! GEMM, chosen at run time), with gradients.
//!
//! - [`matmul`]: `a · b` over the last two dimensions, batch dimensions equal; strided
//!   operands (a `.t()` view) are read in place, not copied.
//! - [`linear`]: `x · Wᵀ + b` (PyTorch's `nn.Linear`), the bias added in the product's output.
//!
//! Both take the kernels for f32 tensors on the CPU (f64 goes through a plain loop, for the
//! gradient tests) and fall back to candle's ops on other devices and dtypes, or everywhere
//! when `DEPTHKIT_MATMUL=candle` is set (read once; for before/after comparisons). They run in
//! f32; [`matmul_at`] and [`Linear::with_precision`] take a [`Precision`] (bf16 products where
//! the CPU has a bf16 engine).

use std::sync::OnceLock;

use candle::{CpuStorage, CustomOp2, CustomOp3, DType, Device, Layout, Shape, Tensor, WithDType};
use std::sync::Arc;

use depthkit_kernels::{Act, Bias, Epilogue, Gemm, MatMut, MatRef, PackedB, Precision};

use super::custom::kernel_error;
use rayon::prelude::*;

/// A strided matrix view over a slice: element `(i, j)` is `data[i·rs + j·cs]`.
#[derive(Clone, Copy)]
pub(crate) struct Mat<'a, T> {
    pub data: &'a [T],
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

impl<'a, T> Mat<'a, T> {
    /// A contiguous row-major matrix.
    pub fn row_major(data: &'a [T], rows: usize, cols: usize) -> Self {
        Mat { data, rows, cols, rs: cols, cs: 1 }
    }

    /// The transpose (a view).
    pub fn t(self) -> Self {
        Mat { data: self.data, rows: self.cols, cols: self.rows, rs: self.cs, cs: self.rs }
    }
}

/// How [`Element::product`] runs: `c = a · b` by default.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Product {
    /// `c += a · b` instead.
    pub accumulate: bool,
    /// On the calling thread only.
    pub serial: bool,
    /// The arithmetic of f32 products (f64 ignores it).
    pub precision: Precision,
}

/// Element types with a matrix product into a row-major output.
pub(crate) trait Element: WithDType {
    /// `c (+)= a · b` as `how` says, `c` row-major `a.rows × b.cols`.
    fn product(
        a: Mat<'_, Self>,
        b: Mat<'_, Self>,
        c: &mut [Self],
        how: Product,
    ) -> candle::Result<()>;
}

impl Element for f32 {
    fn product(
        a: Mat<'_, f32>,
        b: Mat<'_, f32>,
        c: &mut [f32],
        how: Product,
    ) -> candle::Result<()> {
        let am = MatRef::new(a.data, a.rows, a.cols, a.rs, a.cs).map_err(kernel_error)?;
        let bm = MatRef::new(b.data, b.rows, b.cols, b.rs, b.cs).map_err(kernel_error)?;
        let cm = MatMut::row_major(c, a.rows, b.cols).map_err(kernel_error)?;
        let mut g = Gemm::new(am).precision(how.precision);
        if how.accumulate {
            g = g.accumulate();
        }
        if how.serial {
            g = g.serial();
        }
        g.run(&bm, cm).map_err(kernel_error)
    }
}

impl Element for f64 {
    fn product(
        a: Mat<'_, f64>,
        b: Mat<'_, f64>,
        c: &mut [f64],
        how: Product,
    ) -> candle::Result<()> {
        let accumulate = how.accumulate;
        if a.cols != b.rows || c.len() < a.rows * b.cols {
            candle::bail!("matmul: {}×{} · {}×{} does not fit", a.rows, a.cols, b.rows, b.cols)
        }
        let n = b.cols;
        for i in 0..a.rows {
            let row = &mut c[i * n..(i + 1) * n];
            if !accumulate {
                row.fill(0.0);
            }
            for p in 0..a.cols {
                let x = a.data[i * a.rs + p * a.cs];
                for (j, o) in row.iter_mut().enumerate() {
                    *o += x * b.data[p * b.rs + j * b.cs];
                }
            }
        }
        Ok(())
    }
}

// Re-exported where the crate has always found it.
pub(crate) use super::custom::with_cpu_slice;

fn forced_candle() -> bool {
    depthkit_kernels::switches::switches().candle_matmul
}

/// Whether the own kernels take tensors of this device and dtype.
pub fn fast_path(t: &Tensor) -> bool {
    matches!(t.device(), Device::Cpu)
        && matches!(t.dtype(), DType::F32 | DType::F64)
        && !forced_candle()
}

/// `a · b` over the last two dimensions, in f32 ([`matmul_at`] with [`Precision::F32`]).
///
/// # Shapes
/// `a`: `[.., m, k]`, `b`: `[.., k, n]` with the same leading dimensions → `[.., m, n]`. On
/// the fallback path candle's broadcasting rules apply.
///
/// # Errors
/// On mismatched shapes or dtypes.
pub fn matmul(a: &Tensor, b: &Tensor) -> candle::Result<Tensor> {
    matmul_at(a, b, Precision::F32)
}

/// [`matmul`] with f32 tensors multiplied at `precision` on the kernel path (f64 and the
/// fallback path ignore it).
///
/// # Errors
/// On mismatched shapes or dtypes.
pub fn matmul_at(a: &Tensor, b: &Tensor, precision: Precision) -> candle::Result<Tensor> {
    let (ra, rb) = (a.rank(), b.rank());
    if !fast_path(a)
        || a.dtype() != b.dtype()
        || ra < 2
        || ra != rb
        || a.dims()[..ra - 2] != b.dims()[..rb - 2]
    {
        return a.matmul(b);
    }
    a.apply_op2(b, MatMulOp { precision })
}

/// `x · weightᵀ + bias`, PyTorch's `nn.Linear`.
///
/// # Shapes
/// `x`: `[.., in]`, `weight`: `[out, in]`, `bias`: `[out]` → `[.., out]`.
///
/// # Errors
/// On mismatched shapes or dtypes.
pub fn linear(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> candle::Result<Tensor> {
    linear_at(x, weight, bias, Precision::F32)
}

/// [`linear`] with the f32 products at `precision`.
fn linear_at(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    precision: Precision,
) -> candle::Result<Tensor> {
    let (out, inp) = weight.dims2()?;
    let fast =
        fast_path(x) && x.dtype() == weight.dtype() && bias.is_none_or(|b| b.dtype() == x.dtype());
    if !fast || x.dim(candle::D::Minus1)? != inp {
        let y = x.broadcast_matmul(&weight.t()?)?;
        return match bias {
            Some(b) => y.broadcast_add(b),
            None => Ok(y),
        };
    }
    let mut dims = x.dims().to_vec();
    let rows = x.elem_count() / inp.max(1);
    let x2 = x.reshape((rows, inp))?;
    let y = match bias {
        Some(b) => {
            if b.dims() != [out] {
                candle::bail!("linear: bias {:?} for {out} outputs", b.dims())
            }
            x2.apply_op3(weight, b, LinearOp::plain(precision))?
        }
        None => x2.apply_op2(&weight.t()?, MatMulOp { precision })?,
    };
    *dims.last_mut().expect("rank ≥ 1") = out;
    y.reshape(dims)
}

/// An `nn.Linear` layer whose weight is packed for the GEMM kernels once, on first use (only
/// for constant weights: a trainable `Var` is read afresh every time), for the layer's
/// precision (f32 unless [`Linear::with_precision`] says otherwise).
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
    precision: Precision,
    /// The packed weight, per precision (index: `Precision as usize`), shared by the clones
    /// of a layer whatever their precision.
    packed: Arc<[OnceLock<Option<Arc<PackedB>>>; 2]>,
}

/// What [`Linear::forward_act`] applies to the output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// Nothing.
    None,
    /// The exact (erf) GELU, fused into the product's output at inference; with gradients
    /// its own op ([`super::gelu_erf`]).
    GeluErf,
}

impl Linear {
    /// A layer from `weight` `[out, in]` and an optional `bias` `[out]`.
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Linear {
            weight,
            bias,
            precision: Precision::F32,
            packed: Arc::new([OnceLock::new(), OnceLock::new()]),
        }
    }

    /// The layer with its f32 products at `precision` (resolved: f32 where the CPU has no
    /// bf16 engine).
    pub fn with_precision(self, precision: Precision) -> Self {
        Linear { precision: precision.resolved(), ..self }
    }

    /// The same layer on detached copies of its weights (nothing recorded for gradients), with
    /// a packed-weight cache of its own: weights that an optimiser changes between steps must
    /// not be served from the trained layer's cache.
    pub fn detached(&self) -> Linear {
        Linear::new(self.weight.detach(), self.bias.as_ref().map(Tensor::detach))
            .with_precision(self.precision)
    }

    /// The precision of the layer's products.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// The weight, `[out, in]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// `x · Wᵀ + b`.
    ///
    /// # Shapes
    /// `[.., in]` → `[.., out]`.
    ///
    /// # Errors
    /// On mismatched shapes or dtypes.
    pub fn forward(&self, x: &Tensor) -> candle::Result<Tensor> {
        self.forward_act(x, Activation::None)
    }

    /// `act(x · Wᵀ + b)`; the activation is fused on the kernel path when nothing needs a
    /// gradient, and a separate op otherwise.
    ///
    /// # Errors
    /// On mismatched shapes or dtypes.
    pub fn forward_act(&self, x: &Tensor, act: Activation) -> candle::Result<Tensor> {
        self.forward_fused(x, act, None)
    }

    /// `residual + scale ⊙ (x · Wᵀ + b)` (a transformer's LayerScale and residual add), applied
    /// to each output tile on the kernel path when nothing needs a gradient, as separate ops
    /// otherwise.
    ///
    /// # Shapes
    /// `x`: `[.., in]`, `scale`: `[out]`, `residual`: `[.., out]` (the output's shape).
    ///
    /// # Errors
    /// On mismatched shapes or dtypes.
    pub fn forward_scaled_residual(
        &self,
        x: &Tensor,
        scale: &Tensor,
        residual: &Tensor,
    ) -> candle::Result<Tensor> {
        self.forward_fused(x, Activation::None, Some((scale, residual)))
    }

    fn forward_fused(
        &self,
        x: &Tensor,
        act: Activation,
        post: Option<(&Tensor, &Tensor)>,
    ) -> candle::Result<Tensor> {
        let w = &self.weight;
        let tracked =
            x.track_op() || w.track_op() || self.bias.as_ref().is_some_and(|b| b.track_op());
        let fusable = !tracked
            && !w.is_variable()
            && x.dtype() == DType::F32
            && w.dtype() == DType::F32
            && self.bias.as_ref().is_none_or(|b| b.dtype() == DType::F32)
            && post.is_none_or(|(s, r)| {
                s.dtype() == DType::F32 && r.dtype() == DType::F32 && !s.track_op() && !r.track_op()
            })
            && fast_path(x);
        if !fusable {
            let y = linear_at(x, w, self.bias.as_ref(), self.precision)?;
            let y = match act {
                Activation::None => y,
                Activation::GeluErf if tracked => super::gelu::gelu_erf(&y)?,
                Activation::GeluErf => y.gelu_erf()?,
            };
            return match post {
                Some((s, r)) => super::residual::scaled_residual(&y, s, r),
                None => Ok(y),
            };
        }
        let precision = self.precision;
        let packed = self.packed[precision as usize]
            .get_or_init(|| {
                let (out, inp) = w.dims2().ok()?;
                let w = w.contiguous().ok()?;
                with_cpu_slice(&w, |d: &[f32]| {
                    let m = MatRef::row_major(d, out, inp).ok()?;
                    Some(Arc::new(PackedB::new(m.t(), precision)))
                })
                .ok()
                .flatten()
            })
            .clone();
        let (out, inp) = w.dims2()?;
        if x.dim(candle::D::Minus1)? != inp {
            candle::bail!("linear: input {:?} for a weight {:?}", x.dims(), w.dims())
        }
        let mut dims = x.dims().to_vec();
        let rows = x.elem_count() / inp.max(1);
        let x2 = x.reshape((rows, inp))?;
        let zeros;
        let bias = match &self.bias {
            Some(b) => b,
            None => {
                zeros = Tensor::zeros(out, DType::F32, x.device())?;
                &zeros
            }
        };
        *dims.last_mut().expect("rank ≥ 1") = out;
        let post = match post {
            Some((s, r)) => {
                if s.dims() != [out] || r.dims() != dims.as_slice() {
                    candle::bail!(
                        "linear: scale {:?} and residual {:?} for an output {dims:?}",
                        s.dims(),
                        r.dims()
                    )
                }
                Some((s.contiguous()?, r.reshape((rows, out))?.contiguous()?))
            }
            None => None,
        };
        let y = x2.apply_op3_no_bwd(w, bias, &LinearOp { packed, precision, act, post })?;
        y.reshape(dims)
    }
}

/// The strided matrices of a `[.., r, c]` layout: (count, rows, cols, row stride, col stride,
/// offset of each matrix).
fn matrices(l: &Layout) -> candle::Result<(usize, usize, usize, usize, usize, Vec<usize>)> {
    let (dims, stride) = (l.dims(), l.stride());
    let r = dims.len();
    if r < 2 {
        candle::bail!("matmul: operand of rank {r}")
    }
    let batch = &dims[..r - 2];
    let count: usize = batch.iter().product();
    let mut offsets = Vec::with_capacity(count);
    for i in 0..count {
        let (mut rem, mut off) = (i, l.start_offset());
        for d in (0..batch.len()).rev() {
            off += (rem % batch[d]) * stride[d];
            rem /= batch[d];
        }
        offsets.push(off);
    }
    Ok((count, dims[r - 2], dims[r - 1], stride[r - 2], stride[r - 1], offsets))
}

/// Batched `a · b` into a fresh contiguous buffer.
fn batched<T: Element>(
    a: &[T],
    la: &Layout,
    b: &[T],
    lb: &Layout,
    precision: Precision,
) -> candle::Result<(Vec<T>, Shape)> {
    let (count, m, k, ars, acs, aoff) = matrices(la)?;
    let (count_b, kb, n, brs, bcs, boff) = matrices(lb)?;
    if count != count_b || k != kb {
        candle::bail!("matmul: {:?} · {:?}", la.dims(), lb.dims())
    }
    let mut out = vec![T::zero(); count * m * n];
    let one = |i: usize, c: &mut [T], serial: bool| -> candle::Result<()> {
        let am = Mat { data: &a[aoff[i]..], rows: m, cols: k, rs: ars, cs: acs };
        let bm = Mat { data: &b[boff[i]..], rows: k, cols: n, rs: brs, cs: bcs };
        T::product(am, bm, c, Product { serial, precision, ..Product::default() })
    };
    if m * n > 0 {
        if count >= rayon::current_num_threads() * 2 {
            out.par_chunks_mut(m * n).enumerate().try_for_each(|(i, c)| one(i, c, true))?;
        } else {
            for (i, c) in out.chunks_mut(m * n).enumerate() {
                one(i, c, false)?;
            }
        }
    }
    let mut dims = la.dims().to_vec();
    let r = dims.len();
    dims[r - 1] = n;
    Ok((out, Shape::from(dims)))
}

/// `(a, b) -> a · b` over the last two dimensions (see [`matmul_at`]).
struct MatMulOp {
    precision: Precision,
}

impl CustomOp2 for MatMulOp {
    fn name(&self) -> &'static str {
        "depthkit-matmul"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        match (s1, s2) {
            (CpuStorage::F32(a), CpuStorage::F32(b)) => {
                let (out, shape) = batched(a, l1, b, l2, self.precision)?;
                Ok((CpuStorage::F32(out), shape))
            }
            (CpuStorage::F64(a), CpuStorage::F64(b)) => {
                let (out, shape) = batched(a, l1, b, l2, self.precision)?;
                Ok((CpuStorage::F64(out), shape))
            }
            _ => candle::bail!("matmul: unsupported dtypes"),
        }
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>)> {
        let _s = crate::ops::profile::scope("bwd: matmul", 0.0);
        let p = self.precision;
        let ga = if a.track_op() { Some(matmul_at(grad, &b.t()?, p)?) } else { None };
        let gb = if b.track_op() { Some(matmul_at(&a.t()?, grad, p)?) } else { None };
        Ok((ga, gb))
    }
}

/// The sums of a `[rows, cols]` tensor's columns (a bias's gradient). f32 on the CPU adds each
/// column in f64, in row order, columns in parallel: candle's `sum(0)` reduces along the
/// strided axis and took as long as the layer's weight gradient.
fn column_sums(g: &Tensor) -> candle::Result<Tensor> {
    let (rows, cols) = g.dims2()?;
    if g.dtype() != DType::F32 || !matches!(g.device(), Device::Cpu) || cols == 0 {
        return g.sum(0);
    }
    let g = g.contiguous()?;
    let sums = super::custom::with_cpu_slice(&g, |v: &[f32]| {
        const COLS: usize = 256;
        let mut out = vec![0f32; cols];
        out.par_chunks_mut(COLS).enumerate().for_each(|(k, chunk)| {
            let c0 = k * COLS;
            let mut acc = vec![0f64; chunk.len()];
            for r in 0..rows {
                let row = &v[r * cols + c0..r * cols + c0 + chunk.len()];
                for (a, &x) in acc.iter_mut().zip(row) {
                    *a += f64::from(x);
                }
            }
            for (o, a) in chunk.iter_mut().zip(acc) {
                *o = a as f32;
            }
        });
        out
    })?;
    Tensor::from_vec(sums, cols, g.device())
}

/// `(x [rows, in], weight [out, in], bias [out]) -> act(x · weightᵀ + bias)` (see [`linear`],
/// [`Linear`]); `packed` is the weight already packed (f32 only).
struct LinearOp {
    packed: Option<Arc<PackedB>>,
    /// The arithmetic of the unpacked path (a packed weight carries its own).
    precision: Precision,
    act: Activation,
    /// LayerScale `[out]` and residual `[rows, out]` (contiguous), for the packed path.
    post: Option<(Tensor, Tensor)>,
}

impl LinearOp {
    fn plain(precision: Precision) -> Self {
        LinearOp { packed: None, precision, act: Activation::None, post: None }
    }
}

#[allow(clippy::too_many_arguments)]
fn linear_fwd<T: Element>(
    x: &[T],
    lx: &Layout,
    w: &[T],
    lw: &Layout,
    b: &[T],
    lb: &Layout,
    precision: Precision,
) -> candle::Result<(Vec<T>, Shape)> {
    let (rows, inp) = lx.shape().dims2()?;
    let (out, inp_w) = lw.shape().dims2()?;
    if inp != inp_w || lb.dims() != [out] {
        candle::bail!("linear: x {:?}, weight {:?}, bias {:?}", lx.dims(), lw.dims(), lb.dims())
    }
    let (xs, ws) = (lx.stride(), lw.stride());
    let xm = Mat { data: &x[lx.start_offset()..], rows, cols: inp, rs: xs[0], cs: xs[1] };
    let wt = Mat { data: &w[lw.start_offset()..], rows: out, cols: inp, rs: ws[0], cs: ws[1] }.t();
    let mut y = bias_rows(b, lb, rows, out);
    T::product(xm, wt, &mut y, Product { accumulate: true, precision, ..Product::default() })?;
    Ok((y, Shape::from((rows, out))))
}

/// A `rows × out` output whose every row starts as the bias (the product is then added).
fn bias_rows<T: WithDType>(b: &[T], lb: &Layout, rows: usize, out: usize) -> Vec<T> {
    let bs = lb.stride()[0];
    let bias: Vec<T> = (0..out).map(|j| b[lb.start_offset() + j * bs]).collect();
    let mut y = vec![T::zero(); rows * out];
    if out > 0 {
        y.par_chunks_exact_mut(out).for_each(|row| row.copy_from_slice(&bias));
    }
    y
}

/// [`linear_fwd`] with the weight packed beforehand, the bias and activation applied to each
/// output tile while it is in cache.
fn linear_fwd_packed(
    x: &[f32],
    lx: &Layout,
    w: &PackedB,
    b: &[f32],
    lb: &Layout,
    act: Activation,
    post: Option<(&[f32], &[f32])>,
) -> candle::Result<(Vec<f32>, Shape)> {
    let (rows, inp) = lx.shape().dims2()?;
    let out = w.cols();
    if inp != w.rows() || lb.dims() != [out] {
        candle::bail!(
            "linear: x {:?}, weight {}×{}, bias {:?}",
            lx.dims(),
            out,
            w.rows(),
            lb.dims()
        )
    }
    let xs = lx.stride();
    let xm = MatRef::new(&x[lx.start_offset()..], rows, inp, xs[0], xs[1]).map_err(kernel_error)?;
    let bs = lb.stride()[0];
    let bias: Vec<f32> = (0..out).map(|j| b[lb.start_offset() + j * bs]).collect();
    let act = match act {
        Activation::None => Act::None,
        Activation::GeluErf => Act::GeluErf,
    };
    let epi = Epilogue {
        bias: Bias::Columns(&bias),
        act,
        scale: post.map(|(s, _)| s),
        residual: post.map(|(_, r)| (r, out)),
    };
    let y = Gemm::new(xm).epilogue(&epi).run_new(w).map_err(kernel_error)?;
    Ok((y, Shape::from((rows, out))))
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "depthkit-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(w), CpuStorage::F32(b)) => {
                if let Some(p) = &self.packed {
                    let (y, shape) = match &self.post {
                        Some((s, r)) => with_cpu_slice(s, |s: &[f32]| {
                            with_cpu_slice(r, |r: &[f32]| {
                                linear_fwd_packed(x, l1, p, b, l3, self.act, Some((s, r)))
                            })
                        })???,
                        None => linear_fwd_packed(x, l1, p, b, l3, self.act, None)?,
                    };
                    return Ok((CpuStorage::F32(y), shape));
                }
                let (mut y, shape) = linear_fwd(x, l1, w, l2, b, l3, self.precision)?;
                if self.act == Activation::GeluErf {
                    let chunk = shape.dims()[1].max(1) * 16;
                    y.par_chunks_mut(chunk)
                        .for_each(depthkit_kernels::activation::gelu_erf_in_place);
                }
                if let Some((s, r)) = &self.post {
                    let out = shape.dims()[1];
                    with_cpu_slice(s, |s: &[f32]| {
                        with_cpu_slice(r, |r: &[f32]| {
                            for (y, r) in y.chunks_mut(out.max(1)).zip(r.chunks(out.max(1))) {
                                for ((y, r), s) in y.iter_mut().zip(r).zip(s) {
                                    *y = *y * s + r;
                                }
                            }
                        })
                    })??;
                }
                Ok((CpuStorage::F32(y), shape))
            }
            (CpuStorage::F64(x), CpuStorage::F64(w), CpuStorage::F64(b))
                if self.act == Activation::None =>
            {
                let (y, shape) = linear_fwd(x, l1, w, l2, b, l3, self.precision)?;
                Ok((CpuStorage::F64(y), shape))
            }
            _ => candle::bail!("linear: unsupported dtypes"),
        }
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let p = self.precision;
        let flops = 2.0 * grad.elem_count() as f64 * w.dim(1)? as f64;
        let gx = if x.track_op() {
            let _s = crate::ops::profile::scope("bwd: linear dx", flops);
            Some(matmul_at(grad, w, p)?)
        } else {
            None
        };
        let gw = if w.track_op() {
            let _s = crate::ops::profile::scope("bwd: linear dw", flops);
            Some(matmul_at(&grad.t()?, x, p)?)
        } else {
            None
        };
        let gb = if b.track_op() {
            let _s = crate::ops::profile::scope("bwd: linear db", 0.0);
            Some(column_sums(grad)?)
        } else {
            None
        };
        Ok((gx, gw, gb))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::Var;

    fn rand(shape: &[usize], seed: u64, dtype: DType) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n)
            .map(|i| (((i as u64 + 1) * (seed * 2 + 7919)) % 1000) as f64 / 500.0 - 1.0)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap().to_dtype(dtype).unwrap()
    }

    fn max_rel(a: &Tensor, b: &Tensor) -> f64 {
        let a = a.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let b = b.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let scale = b.iter().fold(0f64, |m, v| m.max(v.abs())).max(1e-30);
        a.iter().zip(&b).fold(0f64, |m, (x, y)| m.max((x - y).abs())) / scale
    }

    #[test]
    fn fused_layer_scale_and_residual_equal_the_separate_ops() {
        let x = rand(&[2, 37, 24], 1, DType::F32);
        let w = rand(&[40, 24], 2, DType::F32);
        let b = rand(&[40], 3, DType::F32);
        let scale = rand(&[40], 4, DType::F32);
        let residual = rand(&[2, 37, 40], 5, DType::F32);
        let layer = Linear::new(w.clone(), Some(b.clone()));
        let got = layer.forward_scaled_residual(&x, &scale, &residual).unwrap();
        let plain = candle_nn::Linear::new(w, Some(b));
        let y = candle::Module::forward(&plain, &x).unwrap();
        let want = (&residual + y.broadcast_mul(&scale).unwrap()).unwrap();
        assert!(max_rel(&got, &want) < 1e-6, "{}", max_rel(&got, &want));
        let gelu = layer.forward_act(&x, Activation::GeluErf).unwrap();
        let want = candle::Module::forward(&plain, &x).unwrap().gelu_erf().unwrap();
        assert!(max_rel(&gelu, &want) < 1e-6, "{}", max_rel(&gelu, &want));
        let wrong = rand(&[2, 37, 39], 6, DType::F32);
        assert!(layer.forward_scaled_residual(&x, &scale, &wrong).is_err());
    }

    #[test]
    fn matmul_matches_candle_for_batched_and_transposed_operands() {
        for dtype in [DType::F32, DType::F64] {
            let a = rand(&[2, 3, 37, 19], 1, dtype);
            let b = rand(&[2, 3, 45, 19], 2, dtype); // used as bᵀ: [2, 3, 19, 45]
            let ours = matmul(&a, &b.transpose(2, 3).unwrap()).unwrap();
            let theirs = a.matmul(&b.transpose(2, 3).unwrap().contiguous().unwrap()).unwrap();
            let tol = if dtype == DType::F32 { 1e-6 } else { 1e-12 };
            assert!(max_rel(&ours, &theirs) < tol, "{dtype:?}");
            // A narrowed (offset) operand.
            let a2 = a.narrow(2, 5, 20).unwrap();
            let ours = matmul(&a2, &b.transpose(2, 3).unwrap()).unwrap();
            let theirs = a2
                .contiguous()
                .unwrap()
                .matmul(&b.transpose(2, 3).unwrap().contiguous().unwrap())
                .unwrap();
            assert!(max_rel(&ours, &theirs) < tol, "{dtype:?} narrowed");
        }
    }

    #[test]
    fn linear_and_matmul_gradients_match_candle() {
        let x = Var::from_tensor(&rand(&[4, 5, 33], 3, DType::F64)).unwrap();
        let w = Var::from_tensor(&rand(&[17, 33], 4, DType::F64)).unwrap();
        let b = Var::from_tensor(&rand(&[17], 5, DType::F64)).unwrap();
        let g = rand(&[4, 5, 17], 6, DType::F64);
        let loss = |y: Tensor| (y * &g).unwrap().sum_all().unwrap();
        let ours = loss(linear(&x, &w, Some(&b)).unwrap()).backward().unwrap();
        let theirs = loss(x.broadcast_matmul(&w.t().unwrap()).unwrap().broadcast_add(&b).unwrap())
            .backward()
            .unwrap();
        for (name, v) in [("x", &x), ("w", &w), ("b", &b)] {
            let (o, t) = (ours.get(v.as_tensor()).unwrap(), theirs.get(v.as_tensor()).unwrap());
            assert!(max_rel(o, t) < 1e-12, "gradient of {name}");
        }
        let y = linear(&x, &w, Some(&b)).unwrap();
        let want = x.broadcast_matmul(&w.t().unwrap()).unwrap().broadcast_add(&b).unwrap();
        assert!(max_rel(&y, &want) < 1e-12);
        let y32 = linear(&x.to_dtype(DType::F32).unwrap(), &w.to_dtype(DType::F32).unwrap(), None)
            .unwrap();
        let want32 = x.broadcast_matmul(&w.t().unwrap()).unwrap();
        assert!(max_rel(&y32, &want32) < 1e-6);
    }

    #[test]
    fn mismatched_shapes_are_errors() {
        let a = rand(&[3, 4], 1, DType::F32);
        assert!(matmul(&a, &a).is_err());
        assert!(linear(&a, &rand(&[2, 5], 2, DType::F32), None).is_err());
        assert!(
            linear(&a, &rand(&[2, 4], 2, DType::F32), Some(&rand(&[3], 3, DType::F32))).is_err()
        );
    }
}
