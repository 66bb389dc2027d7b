//! Attention with a backward pass, flash-attention style: the forward keeps each query row's
//! score maximum and inverse sum (`2·B·h·T` numbers, not the `B·h·T·S` probabilities), and the
//! backward recomputes the probabilities of one block of query rows at a time from them.
//!
//! Per batch element and head, with `P = softmax(scale · Q·Kᵀ)`, `O = P·V` and the output
//! gradient `dO`: `Dᵢ = Σ_c dOᵢc·Oᵢc`; then per block of query rows
//! `S = Q_blk·Kᵀ`, `P = exp(scale·(S − maxᵢ))·invᵢ`, `dV += Pᵀ·dO_blk`, `dP = dO_blk·Vᵀ`,
//! `dS = scale · P ∘ (dP − Dᵢ)`, `dQ_blk = dS·K`, `dK += dSᵀ·Q_blk`. Every product runs on
//! the GEMM kernels (f32) or the plain f64 loop (the gradient tests), through
//! [`Element::product`]. Heads run in parallel (each head's `dK`, `dV` are summed over its
//! blocks in order, so the result does not depend on the thread count); with fewer heads than
//! threads the heads run one after the other and each product uses every thread.
//!
//! Used by [`super::attention()`] and [`super::attention_qkv`] whenever an input needs a
//! gradient on the CPU (f32 or f64); inference keeps its own fused path.

use std::sync::OnceLock;

use candle::{CpuStorage, CustomOp1, CustomOp3, DType, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use super::custom::{contiguous, kernel_error, with_cpu_slice};
use super::matmul::{Element, Mat, Product};
use depthkit_kernels::{Gemm, MatMut, MatRef, PackedB, Precision};

/// Element types of the attention passes: the GEMM product plus the row exponentials.
pub(crate) trait AttnElem: Element + Copy + Send + Sync {
    /// A right-hand operand made ready once for every block of a head (packed for the kernels
    /// in f32, so that a head's keys and values are not packed again per block).
    type Prepared<'a>: Sync
    where
        Self: 'a;
    /// `b`, ready for [`AttnElem::product_with`] at `how`'s precision.
    fn prepare<'a>(b: Mat<'a, Self>, how: Product) -> candle::Result<Self::Prepared<'a>>;
    /// `c (+)= a · b` as [`Element::product`], with `b` prepared.
    fn product_with(
        a: Mat<'_, Self>,
        b: &Self::Prepared<'_>,
        c: &mut [Self],
        how: Product,
    ) -> candle::Result<()>;
    /// `row ← exp(scale·(row − max))` for each `cols`-long row; its max and inverse sum saved.
    fn exp_stats(s: &mut [Self], cols: usize, scale: f64, inv: &mut [Self], max: &mut [Self]);
    /// `row ← exp(scale·(row − maxᵢ))·invᵢ`, the probabilities again.
    fn exp_given(s: &mut [Self], cols: usize, scale: f64, max: &[Self], inv: &[Self]);
    /// `dp ← scale · p ∘ (dp − d)` for one row (the score gradient).
    fn score_grad(p: &[Self], dp: &mut [Self], d: f64, scale: f64) {
        for (pv, dv) in p.iter().zip(dp.iter_mut()) {
            *dv = Self::from_f64(scale * pv.to_f64() * (dv.to_f64() - d));
        }
    }
}

impl AttnElem for f32 {
    type Prepared<'a> = PackedB;
    fn prepare<'a>(b: Mat<'a, f32>, how: Product) -> candle::Result<PackedB> {
        let bm = MatRef::new(b.data, b.rows, b.cols, b.rs, b.cs).map_err(kernel_error)?;
        Ok(if how.serial {
            PackedB::new_serial(bm, how.precision)
        } else {
            PackedB::new(bm, how.precision)
        })
    }
    fn product_with(
        a: Mat<'_, f32>,
        b: &PackedB,
        c: &mut [f32],
        how: Product,
    ) -> candle::Result<()> {
        let am = MatRef::new(a.data, a.rows, a.cols, a.rs, a.cs).map_err(kernel_error)?;
        let cm = MatMut::row_major(c, a.rows, b.cols()).map_err(kernel_error)?;
        let mut g = Gemm::new(am).precision(how.precision);
        if how.accumulate {
            g = g.accumulate();
        }
        if how.serial {
            g = g.serial();
        }
        g.run_packed(b, cm).map_err(kernel_error)
    }
    fn exp_stats(s: &mut [f32], cols: usize, scale: f64, inv: &mut [f32], max: &mut [f32]) {
        depthkit_kernels::softmax::exp_rows_stats(s, cols, scale as f32, inv, max)
    }
    fn exp_given(s: &mut [f32], cols: usize, scale: f64, max: &[f32], inv: &[f32]) {
        depthkit_kernels::softmax::exp_rows_given(s, cols, scale as f32, max, inv)
    }
    fn score_grad(p: &[f32], dp: &mut [f32], d: f64, scale: f64) {
        // In f32 (vectorised by the compiler); `d` and `scale` rounded once.
        let (d, scale) = (d as f32, scale as f32);
        for (pv, dv) in p.iter().zip(dp.iter_mut()) {
            *dv = scale * pv * (*dv - d);
        }
    }
}

impl AttnElem for f64 {
    type Prepared<'a> = Mat<'a, f64>;
    fn prepare<'a>(b: Mat<'a, f64>, _: Product) -> candle::Result<Mat<'a, f64>> {
        Ok(b)
    }
    fn product_with(
        a: Mat<'_, f64>,
        b: &Mat<'_, f64>,
        c: &mut [f64],
        how: Product,
    ) -> candle::Result<()> {
        f64::product(a, *b, c, how)
    }
    fn exp_stats(s: &mut [f64], cols: usize, scale: f64, inv: &mut [f64], max: &mut [f64]) {
        for ((row, i), m) in s.chunks_exact_mut(cols).zip(inv).zip(max) {
            *m = row.iter().fold(f64::NEG_INFINITY, |a, &v| a.max(v));
            let mut sum = 0.0;
            for v in row.iter_mut() {
                *v = (scale * (*v - *m)).exp();
                sum += *v;
            }
            *i = 1.0 / sum;
        }
    }
    fn exp_given(s: &mut [f64], cols: usize, scale: f64, max: &[f64], inv: &[f64]) {
        for ((row, i), m) in s.chunks_exact_mut(cols).zip(inv).zip(max) {
            row.iter_mut().for_each(|v| *v = (scale * (*v - m)).exp() * i);
        }
    }
}

/// Where one operand's head `bh` lives in its slice: element `(i, c)` of head `bh` is at
/// `start + (bh / heads)·batch + (bh % heads)·head + i·row + c`.
#[derive(Debug, Clone, Copy)]
struct Operand {
    start: usize,
    batch: usize,
    head: usize,
    row: usize,
}

impl Operand {
    fn at(&self, bh: usize, heads: usize) -> usize {
        self.start + (bh / heads) * self.batch + (bh % heads) * self.head
    }
}

/// The sizes and operand layouts of one attention: `b·heads` heads, `t` queries of width `d`,
/// `s` keys of width `d`, values of width `e`.
#[derive(Debug, Clone, Copy)]
struct Geometry {
    b: usize,
    heads: usize,
    t: usize,
    s: usize,
    d: usize,
    e: usize,
    q: Operand,
    k: Operand,
    v: Operand,
    /// The output and its gradient (same layout).
    o: Operand,
    precision: Precision,
    /// Query rows per block of each pass (the caller's choice).
    blocks: Blocks,
}

/// Query rows per block of the forward and of the backward.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Blocks {
    pub forward: usize,
    pub backward: usize,
}

impl Geometry {
    /// The layout of a fused `[B, T, 3·D]` projection and its `[B, T, D]` output.
    fn qkv(
        b: usize,
        t: usize,
        d3: usize,
        heads: usize,
        precision: Precision,
        blocks: Blocks,
    ) -> Self {
        let (d, hd) = (d3 / 3, d3 / 3 / heads);
        let part = |i: usize| Operand { start: i * d, batch: t * d3, head: hd, row: d3 };
        let o = Operand { start: 0, batch: t * d, head: hd, row: d };
        Geometry {
            b,
            heads,
            t,
            s: t,
            d: hd,
            e: hd,
            q: part(0),
            k: part(1),
            v: part(2),
            o,
            precision,
            blocks,
        }
    }

    /// The layout of separate contiguous `[B, h, T, d]`, `[B, h, S, d]`, `[B, h, S, e]` inputs
    /// and the `[B, h, T, e]` output.
    fn split(dims: [usize; 6], precision: Precision, blocks: Blocks) -> Self {
        let [b, heads, t, s, d, e] = dims;
        let op = |rows: usize, w: usize| Operand {
            start: 0,
            batch: heads * rows * w,
            head: rows * w,
            row: w,
        };
        Geometry {
            b,
            heads,
            t,
            s,
            d,
            e,
            q: op(t, d),
            k: op(s, d),
            v: op(s, e),
            o: op(t, e),
            precision,
            blocks,
        }
    }

    fn count(&self) -> usize {
        self.b * self.heads
    }

    /// Query rows per block.
    fn rows(&self) -> usize {
        self.blocks.forward.clamp(1, self.t.max(1))
    }

    /// Query rows per block of the backward.
    fn grad_rows(&self) -> usize {
        self.blocks.backward.clamp(1, self.t.max(1))
    }

    /// Whether heads run in parallel (each product serial) or one after another.
    fn par_heads(&self) -> bool {
        self.count() >= rayon::current_num_threads()
    }
}

/// The saved statistics of a forward: per head and query row, the score maximum and the
/// inverse sum of the exponentials, `[b·heads, t]` each.
#[derive(Debug)]
enum Stats {
    F32(Vec<f32>, Vec<f32>),
    F64(Vec<f64>, Vec<f64>),
}

/// One of a [`Stats`]' two rows of statistics, borrowed.
enum StatsRef<'a> {
    F32(&'a [f32]),
    F64(&'a [f64]),
}

fn mat<T>(data: &[T], start: usize, rows: usize, cols: usize, rs: usize) -> Mat<'_, T> {
    Mat { data: &data[start..], rows, cols, rs, cs: 1 }
}

/// Runs `f(head, chunk)` over the `b·heads` chunks of `out` (each `per` long), in parallel or
/// in order as the geometry says, each with `serial` for its products.
fn for_heads<T: Send>(
    g: &Geometry,
    out: &mut [T],
    per: usize,
    f: impl Fn(usize, &mut [T], bool) -> candle::Result<()> + Sync,
) -> candle::Result<()> {
    if per == 0 {
        return Ok(());
    }
    if g.par_heads() {
        out.par_chunks_mut(per).enumerate().try_for_each(|(bh, c)| f(bh, c, true))
    } else {
        out.chunks_mut(per).enumerate().try_for_each(|(bh, c)| f(bh, c, false))
    }
}

/// The forward: per head `[t, e]` outputs (heads one after another) and the statistics.
fn forward<T: AttnElem>(
    g: &Geometry,
    q: &[T],
    k: &[T],
    v: &[T],
    scale: f64,
) -> candle::Result<(Vec<T>, Vec<T>, Vec<T>)> {
    let (t, s, d, e) = (g.t, g.s, g.d, g.e);
    let fr = g.rows();
    // One chunk per head: its output rows followed by its maxima and inverse sums.
    let mut joined = vec![T::zero(); g.count() * (t * e + 2 * t)];
    for_heads(g, &mut joined, t * e + 2 * t, |bh, chunk, serial| {
        let how = Product { serial, precision: g.precision, ..Product::default() };
        let (o, st) = chunk.split_at_mut(t * e);
        let (max, inv) = st.split_at_mut(t);
        let (q0, k0, v0) = (g.q.at(bh, g.heads), g.k.at(bh, g.heads), g.v.at(bh, g.heads));
        let kt = T::prepare(mat(k, k0, s, d, g.k.row).t(), how)?;
        let vm = T::prepare(mat(v, v0, s, e, g.v.row), how)?;
        let mut scores = vec![T::zero(); fr * s];
        let mut r0 = 0;
        while r0 < t {
            let n = fr.min(t - r0);
            let sc = &mut scores[..n * s];
            T::product_with(mat(q, q0 + r0 * g.q.row, n, d, g.q.row), &kt, sc, how)?;
            T::exp_stats(sc, s, scale, &mut inv[r0..r0 + n], &mut max[r0..r0 + n]);
            let ob = &mut o[r0 * e..(r0 + n) * e];
            T::product_with(Mat::row_major(sc, n, s), &vm, ob, how)?;
            for (row, &i) in ob.chunks_exact_mut(e.max(1)).zip(&inv[r0..r0 + n]) {
                row.iter_mut().for_each(|x| *x = T::from_f64(x.to_f64() * i.to_f64()));
            }
            r0 += n;
        }
        Ok(())
    })?;
    let (mut out, mut max, mut inv) = (Vec::new(), Vec::new(), Vec::new());
    for chunk in joined.chunks_exact((t * e + 2 * t).max(1)) {
        out.extend_from_slice(&chunk[..t * e]);
        max.extend_from_slice(&chunk[t * e..t * e + t]);
        inv.extend_from_slice(&chunk[t * e + t..]);
    }
    Ok((out, max, inv))
}

/// The backward: per head `[dq (t×d) | dk (s×d) | dv (s×e)]`.
#[allow(clippy::too_many_arguments)]
fn backward<T: AttnElem>(
    g: &Geometry,
    q: &[T],
    k: &[T],
    v: &[T],
    o: &[T],
    go: &[T],
    max: &[T],
    inv: &[T],
    scale: f64,
) -> candle::Result<Vec<T>> {
    let (t, s, d, e) = (g.t, g.s, g.d, g.e);
    let per = t * d + s * d + s * e;
    let mut grads = vec![T::zero(); g.count() * per];
    let fr = g.grad_rows();
    for_heads(g, &mut grads, per, |bh, chunk, serial| {
        let how = Product { serial, precision: g.precision, ..Product::default() };
        let acc = Product { accumulate: true, ..how };
        let (gq, rest) = chunk.split_at_mut(t * d);
        let (gk, gv) = rest.split_at_mut(s * d);
        let (q0, k0, v0, o0) =
            (g.q.at(bh, g.heads), g.k.at(bh, g.heads), g.v.at(bh, g.heads), g.o.at(bh, g.heads));
        // The three operands every block multiplies by, made ready once per head.
        let km = mat(k, k0, s, d, g.k.row);
        let (kt, kp) = (T::prepare(km.t(), how)?, T::prepare(km, how)?);
        let vt = T::prepare(mat(v, v0, s, e, g.v.row).t(), how)?;
        let (max, inv) = (&max[bh * t..(bh + 1) * t], &inv[bh * t..(bh + 1) * t]);
        // Dᵢ = Σ_c dOᵢc·Oᵢc, in f64.
        let dsum: Vec<f64> = (0..t)
            .map(|i| {
                let (a, b) = (&o[o0 + i * g.o.row..][..e], &go[o0 + i * g.o.row..][..e]);
                a.iter().zip(b).map(|(x, y)| x.to_f64() * y.to_f64()).sum()
            })
            .collect();
        let mut p = vec![T::zero(); fr * s];
        let mut dp = vec![T::zero(); fr * s];
        let mut r0 = 0;
        while r0 < t {
            let n = fr.min(t - r0);
            let (p, dp) = (&mut p[..n * s], &mut dp[..n * s]);
            let qb = mat(q, q0 + r0 * g.q.row, n, d, g.q.row);
            let gob = mat(go, o0 + r0 * g.o.row, n, e, g.o.row);
            T::product_with(qb, &kt, p, how)?;
            T::exp_given(p, s, scale, &max[r0..r0 + n], &inv[r0..r0 + n]);
            T::product(Mat::row_major(p, n, s).t(), gob, gv, acc)?;
            T::product_with(gob, &vt, dp, how)?;
            for ((pr, dr), &di) in p.chunks_exact(s).zip(dp.chunks_exact_mut(s)).zip(&dsum[r0..]) {
                T::score_grad(pr, dr, di, scale);
            }
            let ds = Mat::row_major(dp, n, s);
            T::product_with(ds, &kp, &mut gq[r0 * d..(r0 + n) * d], how)?;
            T::product(ds.t(), qb, gk, acc)?;
            r0 += n;
        }
        Ok(())
    })?;
    Ok(grads)
}

/// The slices of a CPU op's f32 or f64 storages, or an error.
macro_rules! dispatch {
    ($s:expr, $l:expr, $op:literal, |$x:ident| $f32:expr, |$y:ident| $f64:expr) => {
        match $s {
            CpuStorage::F32(v) => {
                let $x = contiguous(v, $l, $op, "input")?;
                $f32
            }
            CpuStorage::F64(v) => {
                let $y = contiguous(v, $l, $op, "input")?;
                $f64
            }
            _ => candle::bail!("{}: f32 or f64 only", $op),
        }
    };
}

/// `attention_qkv` on a fused `[B, T, 3·D]` projection, with a backward into it.
pub(crate) struct QkvAttention {
    heads: usize,
    scale: f64,
    precision: Precision,
    blocks: Blocks,
    stats: OnceLock<Stats>,
}

impl QkvAttention {
    /// `heads` heads scaled by `scale`, products at `precision`, `blocks` query rows a block.
    pub fn new(heads: usize, scale: f64, precision: Precision, blocks: Blocks) -> Self {
        QkvAttention { heads, scale, precision, blocks, stats: OnceLock::new() }
    }

    fn geometry(&self, dims: &[usize]) -> candle::Result<Geometry> {
        let [b, t, d3] = dims else { candle::bail!("attention_qkv: {dims:?} is not [B, T, 3·D]") };
        if self.heads == 0 || *d3 == 0 || *t == 0 || !d3.is_multiple_of(3 * self.heads) {
            candle::bail!(
                "attention_qkv: {d3} columns are not 3 × {} heads × a head size",
                self.heads
            )
        }
        Ok(Geometry::qkv(*b, *t, *d3, self.heads, self.precision, self.blocks))
    }
}

/// Per head `[t, e]` rows into a `[B, T, heads·e]` output.
fn merge_heads<T: Copy>(g: &Geometry, per_head: &[T], out: &mut [T]) {
    let (t, e) = (g.t, g.e);
    for bh in 0..g.count() {
        let o0 = g.o.at(bh, g.heads);
        for i in 0..t {
            out[o0 + i * g.o.row..][..e].copy_from_slice(&per_head[(bh * t + i) * e..][..e]);
        }
    }
}

impl CustomOp1 for QkvAttention {
    fn name(&self) -> &'static str {
        "depthkit-attention-qkv"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle::Result<(CpuStorage, Shape)> {
        let g = self.geometry(l.dims())?;
        let shape = Shape::from((g.b, g.t, g.heads * g.e));
        fn run<T: AttnElem>(
            g: &Geometry,
            x: &[T],
            scale: f64,
        ) -> candle::Result<(Vec<T>, Vec<T>, Vec<T>)> {
            let (per_head, max, inv) = forward(g, x, x, x, scale)?;
            let mut out = vec![T::zero(); g.b * g.t * g.heads * g.e];
            merge_heads(g, &per_head, &mut out);
            Ok((out, max, inv))
        }
        let (storage, stats) = dispatch!(
            s,
            l,
            "attention_qkv",
            |x| {
                let (o, m, i) = run(&g, x, self.scale)?;
                (CpuStorage::F32(o), Stats::F32(m, i))
            },
            |x| {
                let (o, m, i) = run(&g, x, self.scale)?;
                (CpuStorage::F64(o), Stats::F64(m, i))
            }
        );
        // Each op value is applied once; a second forward would only recompute the same.
        let _ = self.stats.set(stats);
        Ok((storage, shape))
    }

    fn bwd(&self, arg: &Tensor, res: &Tensor, grad: &Tensor) -> candle::Result<Option<Tensor>> {
        let _s = crate::ops::profile::scope("bwd: attention (fused qkv)", 0.0);
        let g = self.geometry(arg.dims())?;
        let Some(stats) = self.stats.get() else {
            candle::bail!("attention_qkv: backward before forward")
        };
        let (x, o, go) = (arg.contiguous()?, res.contiguous()?, grad.contiguous()?);
        let (t, s, d, e) = (g.t, g.s, g.d, g.e);
        fn scatter<T: Copy + WithDType>(
            g: &Geometry,
            grads: &[T],
            t: usize,
            d: usize,
            e: usize,
            s: usize,
        ) -> Vec<T> {
            // Per head [dq | dk | dv] back into the [B, T, 3·D] layout of q, k and v.
            let d3 = 3 * g.heads * d;
            let mut out = vec![T::zero(); g.b * t * d3];
            let per = t * d + s * d + s * e;
            for bh in 0..g.count() {
                let chunk = &grads[bh * per..(bh + 1) * per];
                for (p, op) in [g.q, g.k, g.v].into_iter().enumerate() {
                    let base = op.at(bh, g.heads);
                    let part = &chunk[p * t * d..(p + 1) * t * d];
                    for i in 0..t {
                        out[base + i * op.row..][..d].copy_from_slice(&part[i * d..(i + 1) * d]);
                    }
                }
            }
            out
        }
        let grad = match (stats, x.dtype()) {
            (Stats::F32(max, inv), DType::F32) => {
                let gr = with3(&x, &o, &go, |x: &[f32], o: &[f32], go: &[f32]| {
                    backward(&g, x, x, x, o, go, max, inv, self.scale)
                })??;
                Tensor::from_vec(scatter(&g, &gr, t, d, e, s), x.dims(), x.device())?
            }
            (Stats::F64(max, inv), DType::F64) => {
                let gr = with3(&x, &o, &go, |x: &[f64], o: &[f64], go: &[f64]| {
                    backward(&g, x, x, x, o, go, max, inv, self.scale)
                })??;
                Tensor::from_vec(scatter(&g, &gr, t, d, e, s), x.dims(), x.device())?
            }
            _ => candle::bail!("attention_qkv: gradient of another dtype than the forward"),
        };
        Ok(Some(grad))
    }
}

/// `f` on the contiguous CPU slices of three tensors of one dtype.
fn with3<T: WithDType, R>(
    a: &Tensor,
    b: &Tensor,
    c: &Tensor,
    f: impl FnOnce(&[T], &[T], &[T]) -> R,
) -> candle::Result<R> {
    with_cpu_slice(a, |a: &[T]| {
        with_cpu_slice(b, |b: &[T]| with_cpu_slice(c, |c: &[T]| f(a, b, c)))
    })??
}

/// [`super::attention()`] on separate `[B, h, T, d]`, `[B, h, S, d]`, `[B, h, S, e]` inputs,
/// with a backward into each.
pub(crate) struct SplitAttention {
    scale: f64,
    precision: Precision,
    blocks: Blocks,
    stats: OnceLock<Stats>,
}

impl SplitAttention {
    /// Scaled by `scale`, products at `precision`, `blocks` query rows a block.
    pub fn new(scale: f64, precision: Precision, blocks: Blocks) -> Self {
        SplitAttention { scale, precision, blocks, stats: OnceLock::new() }
    }

    fn geometry(&self, q: &[usize], k: &[usize], v: &[usize]) -> candle::Result<Geometry> {
        match (q, k, v) {
            ([b, h, t, d], [bk, hk, s, dk], [bv, hv, sv, e])
                if (bk, hk, dk) == (b, h, d) && (bv, hv, sv) == (b, h, s) && *s > 0 =>
            {
                Ok(Geometry::split([*b, *h, *t, *s, *d, *e], self.precision, self.blocks))
            }
            _ => candle::bail!(
                "attention: q {q:?}, k {k:?} and v {v:?} do not fit together (or there are no keys)"
            ),
        }
    }
}

impl CustomOp3 for SplitAttention {
    fn name(&self) -> &'static str {
        "depthkit-attention"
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
        let g = self.geometry(l1.dims(), l2.dims(), l3.dims())?;
        let shape = Shape::from((g.b, g.heads, g.t, g.e));
        let (storage, stats) = match (s1, s2, s3) {
            (CpuStorage::F32(q), CpuStorage::F32(k), CpuStorage::F32(v)) => {
                let (q, k, v) = (
                    contiguous(q, l1, "attention", "q")?,
                    contiguous(k, l2, "attention", "k")?,
                    contiguous(v, l3, "attention", "v")?,
                );
                let (o, m, i) = forward(&g, q, k, v, self.scale)?;
                (CpuStorage::F32(o), Stats::F32(m, i))
            }
            (CpuStorage::F64(q), CpuStorage::F64(k), CpuStorage::F64(v)) => {
                let (q, k, v) = (
                    contiguous(q, l1, "attention", "q")?,
                    contiguous(k, l2, "attention", "k")?,
                    contiguous(v, l3, "attention", "v")?,
                );
                let (o, m, i) = forward(&g, q, k, v, self.scale)?;
                (CpuStorage::F64(o), Stats::F64(m, i))
            }
            _ => candle::bail!("attention: f32 or f64 operands of one dtype only"),
        };
        let _ = self.stats.set(stats);
        Ok((storage, shape))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let _s = crate::ops::profile::scope("bwd: attention (split heads)", 0.0);
        let g = self.geometry(q.dims(), k.dims(), v.dims())?;
        let Some(stats) = self.stats.get() else {
            candle::bail!("attention: backward before forward")
        };
        let keep = |t: &Tensor, g: Tensor| t.track_op().then_some(g);
        let (q0, k0, v0) = (q, k, v);
        let (q, k, v) = (q.contiguous()?, k.contiguous()?, v.contiguous()?);
        let (o, go) = (res.contiguous()?, grad.contiguous()?);
        fn split<T: Copy>(gr: &[T], per: usize, parts: [usize; 3]) -> [Vec<T>; 3] {
            let mut out = parts.map(|_| Vec::new());
            for chunk in gr.chunks_exact(per.max(1)) {
                let mut off = 0;
                for (o, n) in out.iter_mut().zip(parts) {
                    o.extend_from_slice(&chunk[off..off + n]);
                    off += n;
                }
            }
            out
        }
        // The products in the forward's dtype, then q, k and v split out of each block.
        let grads = |max, inv| -> candle::Result<[Tensor; 3]> {
            fn run<T: AttnElem + WithDType>(
                g: &Geometry,
                [q, k, v, o, go]: [&Tensor; 5],
                (max, inv): (&[T], &[T]),
                scale: f64,
            ) -> candle::Result<[Tensor; 3]> {
                let gr = with3(q, k, v, |q: &[T], k: &[T], v: &[T]| {
                    with_cpu_slice(o, |o: &[T]| {
                        with_cpu_slice(go, |go: &[T]| backward(g, q, k, v, o, go, max, inv, scale))
                    })
                })????;
                let (t, s, d, e) = (g.t, g.s, g.d, g.e);
                let [a, b, c] = split(&gr, t * d + s * d + s * e, [t * d, s * d, s * e]);
                Ok([
                    Tensor::from_vec(a, q.dims(), q.device())?,
                    Tensor::from_vec(b, k.dims(), k.device())?,
                    Tensor::from_vec(c, v.dims(), v.device())?,
                ])
            }
            let operands = [&q, &k, &v, &o, &go];
            match (max, inv) {
                (StatsRef::F32(m), StatsRef::F32(i)) => run(&g, operands, (m, i), self.scale),
                (StatsRef::F64(m), StatsRef::F64(i)) => run(&g, operands, (m, i), self.scale),
                _ => candle::bail!("attention: gradient of another dtype than the forward"),
            }
        };
        let [gq, gk, gv] = match (stats, q.dtype()) {
            (Stats::F32(max, inv), DType::F32) => grads(StatsRef::F32(max), StatsRef::F32(inv))?,
            (Stats::F64(max, inv), DType::F64) => grads(StatsRef::F64(max), StatsRef::F64(inv))?,
            _ => candle::bail!("attention: gradient of another dtype than the forward"),
        };
        Ok((keep(q0, gq), keep(k0, gk), keep(v0, gv)))
    }
}
