//! Scaled dot-product attention without materialising the whole score matrix.
//!
//! The straightforward `softmax(q·kᵀ · scale)·v` writes `B·h·T·T` scores (6 × 1815² × 4 bytes
//! = 79 MB per ViT-S layer at 518×686) three times (the product, the scaled copy, the softmax)
//! into freshly allocated, page-faulting memory; on the CPU that costs more than the matrix
//! products. [`attention`] computes the same thing one block of query rows at a time, per batch
//! element and head, so each score block stays in cache. The arithmetic per row is unchanged
//! (the same matmul, scale, softmax and matmul in the same order), so results agree with the
//! straightforward form to f32 rounding.

use candle::{DType, Device, Tensor};
use rayon::prelude::*;

use depthkit_kernels::{Gemm, MatMut, MatRef, PackedB, Precision};

use super::custom::kernel_error;
use super::matmul::with_cpu_slice;

/// Query rows per block on the candle path: a `ROWS × T` block of scores is about 1.9 MB for
/// `T = 1815`.
pub const ROWS: usize = 256;

/// Query rows per block of the f32 kernel path for `t` keys. A block's `rows × t` scores are
/// written by `Q·Kᵀ`, exponentiated in place and read back by `P·V`; they get a third of the
/// L2 the CPU reports (the rest: the packed keys and values streaming through, the queries
/// and the output rows), so they stay there across the three passes. Rounded to the nearest
/// whole panels of the micro-kernel's rows, and at most a quarter of the rows per thread, so
/// that short sequences still give every thread blocks. With 512 KiB of L2 and `t = 1814`:
/// 24 rows (the best of 12–72 measured on Zen 2), with 2 MiB: 98.
fn fused_rows(t: usize) -> usize {
    use depthkit_kernels::{cpu, gemm};
    let mr = gemm::blocking(cpu::isa()).mr;
    let by_cache = cpu::caches().l2 / 3 / (4 * t.max(1));
    let per_thread = t.div_ceil(4 * rayon::current_num_threads().max(1));
    let rows = by_cache.min(per_thread);
    ((rows + mr / 2) / mr).max(1) * mr
}

/// Query rows per block of the backward for `t` keys. Two of its five products accumulate
/// over the block's rows (`dV += Pᵀ·dO`, `dK += dSᵀ·Q`), so short blocks load and store
/// those outputs' tiles every few steps; a block of one GEMM slab (`kc` of the f32 family)
/// makes them full-length products like the others. Its probabilities and their gradient
/// (`2 · rows · t` values, 1.8 MB at `t = 1370` and kc 170) live in L3. At most a quarter of
/// the rows per thread, as in [`fused_rows`].
fn grad_rows(t: usize) -> usize {
    use depthkit_kernels::{cpu, gemm};
    let b = gemm::blocking(cpu::isa());
    let per_thread = t.div_ceil(4 * rayon::current_num_threads().max(1));
    let rows = b.kc.min(per_thread);
    (rows / b.mr).max(1) * b.mr
}

/// Both passes' blocks for `t` keys.
fn blocks(t: usize) -> super::attention_grad::Blocks {
    super::attention_grad::Blocks { forward: fused_rows(t), backward: grad_rows(t) }
}

/// `softmax(q · kᵀ · scale) · v` over the last two dimensions, the two products of the f32
/// kernel path at `precision` (candle's path, taken on other devices and dtypes and for short
/// sequences, ignores it).
///
/// On the CPU the scores are computed in blocks of `ROWS` query rows; elsewhere (or for
/// short sequences) in one piece, as before. With gradients on the CPU (f32, f64) it is the
/// blocked op of `attention_grad`, which keeps row statistics instead of scores for its
/// backward; on other devices candle's composition.
///
/// # Shapes
/// `q`: `[B, h, T, d]`, `k`: `[B, h, S, d]`, `v`: `[B, h, S, e]` → `[B, h, T, e]`.
///
/// # Errors
/// On mismatched shapes.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    precision: Precision,
) -> candle::Result<Tensor> {
    let (b, h, t, d) = q.dims4()?;
    let (bk, hk, s, dk) = k.dims4()?;
    let (bv, hv, sv, e) = v.dims4()?;
    if (bk, hk, dk) != (b, h, d) || (bv, hv, sv) != (b, h, s) {
        candle::bail!(
            "attention: q {:?}, k {:?} and v {:?} do not fit together",
            q.dims(),
            k.dims(),
            v.dims()
        )
    }
    let tracked = q.track_op() || k.track_op() || v.track_op();
    let kernels = super::matmul::fast_path(q); // not with DEPTHKIT_MATMUL=candle
    if tracked && kernels && q.dtype() == k.dtype() && q.dtype() == v.dtype() {
        // With gradients: the blocked op that saves row statistics, not the scores.
        let op = super::attention_grad::SplitAttention::new(scale, precision, blocks(s));
        return q.contiguous()?.apply_op3(&k.contiguous()?, &v.contiguous()?, op);
    }
    let naive = |q: &Tensor, k: &Tensor, v: &Tensor| -> candle::Result<Tensor> {
        let scores = (q.matmul(&k.t()?)? * scale)?;
        if tracked {
            // candle's fused softmax has no backward; its composition of primitives has.
            return candle_nn::ops::softmax(&scores, candle::D::Minus1)?.matmul(v);
        }
        candle_nn::ops::softmax_last_dim(&scores)?.matmul(v)
    };
    if !matches!(q.device(), Device::Cpu) || t <= ROWS || tracked {
        return naive(q, k, v);
    }
    if kernels
        && q.dtype() == DType::F32
        && k.dtype() == DType::F32
        && v.dtype() == DType::F32
        && !tracked
    {
        return fused_f32(q, k, v, scale, precision);
    }
    let (q, k, v) = (
        q.reshape((b * h, t, d))?.contiguous()?,
        k.reshape((b * h, s, d))?.contiguous()?,
        v.reshape((b * h, s, e))?.contiguous()?,
    );
    let mut heads = Vec::with_capacity(b * h);
    for i in 0..b * h {
        let (qi, ki, vi) = (q.get(i)?, k.get(i)?, v.get(i)?);
        let kt = ki.t()?;
        let mut blocks = Vec::with_capacity(t.div_ceil(ROWS));
        let mut r0 = 0;
        while r0 < t {
            let n = ROWS.min(t - r0);
            let scores = (qi.narrow(0, r0, n)?.matmul(&kt)? * scale)?; // [n, S]
            blocks.push(candle_nn::ops::softmax_last_dim(&scores)?.matmul(&vi)?); // [n, e]
            r0 += n;
        }
        heads.push(Tensor::cat(&blocks, 0)?);
    }
    Tensor::stack(&heads, 0)?.reshape((b, h, t, e))
}

/// The f32 CPU path: each head's `kᵀ` and `v` are packed once for the GEMM kernels; then per
/// head and block of query rows, `scores = q·kᵀ` into a per-thread buffer,
/// `softmax(scale · scores)` in place (vectorised exponential), and `scores · v` straight into
/// the output. Blocks run in parallel, each product on one thread. No gradient (inference
/// only; tracked inputs take `attention_grad`).
fn fused_f32(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    precision: Precision,
) -> candle::Result<Tensor> {
    let (b, h, t, d) = q.dims4()?;
    let (s, e) = (k.dim(2)?, v.dim(3)?);
    let (q, k, v) = (q.contiguous()?, k.contiguous()?, v.contiguous()?);
    let err = kernel_error;
    let mut out = vec![0f32; b * h * t * e];
    let fr = fused_rows(s);
    with_cpu_slice(&q, |q: &[f32]| {
        with_cpu_slice(&k, |k: &[f32]| {
            with_cpu_slice(&v, |v: &[f32]| -> candle::Result<()> {
                let packed: Vec<(PackedB, PackedB)> = (0..b * h)
                    .into_par_iter()
                    .map(|head| -> candle::Result<(PackedB, PackedB)> {
                        let kh =
                            MatRef::row_major(&k[head * s * d..][..s * d], s, d).map_err(err)?;
                        let vh =
                            MatRef::row_major(&v[head * s * e..][..s * e], s, e).map_err(err)?;
                        Ok((
                            PackedB::new_serial(kh.t(), precision),
                            PackedB::new_serial(vh, precision),
                        ))
                    })
                    .collect::<candle::Result<_>>()?;
                out.par_chunks_mut(t * e)
                    .enumerate()
                    .flat_map(|(head, oh)| {
                        oh.par_chunks_mut(fr * e).enumerate().map(move |(blk, o)| (head, blk, o))
                    })
                    .try_for_each_init(Vec::new, |scores: &mut Vec<f32>, (head, blk, o)| {
                        let r0 = blk * fr;
                        let n = fr.min(t - r0);
                        let (kt, vh) = &packed[head];
                        let qb = &q[(head * t + r0) * d..(head * t + r0 + n) * d];
                        scores.resize(n * s, 0.0);
                        let qm = MatRef::row_major(qb, n, d).map_err(err)?;
                        let sm = MatMut::row_major(scores, n, s).map_err(err)?;
                        Gemm::new(qm).serial().run_packed(kt, sm).map_err(err)?;
                        depthkit_kernels::softmax::softmax_rows(scores, s, scale as f32);
                        let pm = MatRef::row_major(scores, n, s).map_err(err)?;
                        let om = MatMut::row_major(o, n, e).map_err(err)?;
                        Gemm::new(pm).serial().run_packed(vh, om).map_err(err)
                    })
            })
        })
    })????;
    Tensor::from_vec(out, (b, h, t, e), q.device())
}

/// Multi-head self-attention straight from a fused projection, heads merged on output.
///
/// `qkv` holds the queries, keys and values side by side (columns `0..D`, `D..2D`, `2D..3D`;
/// head `i` in columns `i·D/h..(i+1)·D/h` of each), as one linear layer with the three weights
/// stacked produces them. The result is what [`attention`] gives on the split heads, merged
/// back (`transpose(1, 2).reshape(B, T, D)`). On the f32 kernel path nothing is split, copied
/// or merged: each head's keys and values are packed straight from `qkv`, query rows are read
/// in place, and each block of output rows is written in its final layout. Each row of the
/// exponentiated scores is normalised after `P·V` (64 values a row) instead of before (T).
///
/// The products run at `precision`, as in [`attention`]. With gradients (CPU, f32 or f64) the
/// op of `attention_grad`: the same blocks, and a backward into `qkv` itself.
///
/// # Shapes
/// `qkv`: `[B, T, 3·D]` → `[B, T, D]`, with `D` a multiple of `heads`.
///
/// # Errors
/// If the last dimension is not `3 · heads · head_dim`.
pub fn attention_qkv(
    qkv: &Tensor,
    heads: usize,
    scale: f64,
    precision: Precision,
) -> candle::Result<Tensor> {
    let (b, t, d3) = qkv.dims3()?;
    if heads == 0 || d3 == 0 || !d3.is_multiple_of(3 * heads) {
        candle::bail!("attention_qkv: {d3} columns are not 3 × {heads} heads × a head size")
    }
    let (d, hd) = (d3 / 3, d3 / 3 / heads);
    if qkv.track_op() && super::matmul::fast_path(qkv) {
        // With gradients: into the fused projection, statistics saved per row.
        let op = super::attention_grad::QkvAttention::new(heads, scale, precision, blocks(t));
        return qkv.contiguous()?.apply_op1(op);
    }
    let fused = matches!(qkv.device(), Device::Cpu)
        && qkv.dtype() == DType::F32
        && !qkv.track_op()
        && super::matmul::fast_path(qkv);
    if fused {
        return fused_qkv_f32(qkv, heads, scale, precision);
    }
    let part = |i: usize| -> candle::Result<Tensor> {
        qkv.narrow(2, i * d, d)?.reshape((b, t, heads, hd))?.transpose(1, 2)?.contiguous()
    };
    let o = attention(&part(0)?, &part(1)?, &part(2)?, scale, precision)?; // [B, h, T, hd]
    o.transpose(1, 2)?.reshape((b, t, d))
}

fn fused_qkv_f32(
    qkv: &Tensor,
    heads: usize,
    scale: f64,
    precision: Precision,
) -> candle::Result<Tensor> {
    let (b, t, d3) = qkv.dims3()?;
    let (d, hd) = (d3 / 3, d3 / 3 / heads);
    let qkv = qkv.contiguous()?;
    let err = kernel_error;
    let mut out = vec![0f32; b * t * d];
    let fr = fused_rows(t);
    with_cpu_slice(&qkv, |x: &[f32]| -> candle::Result<()> {
        // Kᵀ and V of every (batch element, head), packed once; column offsets into qkv.
        let packed: Vec<(PackedB, PackedB)> = (0..b * heads)
            .into_par_iter()
            .map(|bh| -> candle::Result<(PackedB, PackedB)> {
                let base = (bh / heads) * t * d3 + (bh % heads) * hd;
                let kh = MatRef::new(&x[base + d..], t, hd, d3, 1).map_err(err)?;
                let vh = MatRef::new(&x[base + 2 * d..], t, hd, d3, 1).map_err(err)?;
                Ok((PackedB::new_serial(kh.t(), precision), PackedB::new_serial(vh, precision)))
            })
            .collect::<candle::Result<_>>()?;
        // One task per block of query rows: every head of those rows, written in place.
        out.par_chunks_mut(t * d)
            .enumerate()
            .flat_map(|(bi, ob)| {
                ob.par_chunks_mut(fr * d).enumerate().map(move |(blk, o)| (bi, blk, o))
            })
            .try_for_each_init(
                || (Vec::new(), Vec::new()),
                |(scores, inv): &mut (Vec<f32>, Vec<f32>), (bi, blk, o)| {
                    let r0 = blk * fr;
                    let n = fr.min(t - r0);
                    scores.resize(n * t, 0.0);
                    inv.resize(n, 0.0);
                    for h in 0..heads {
                        let (kt, vh) = &packed[bi * heads + h];
                        let q0 = (bi * t + r0) * d3 + h * hd;
                        let qm = MatRef::new(&x[q0..], n, hd, d3, 1).map_err(err)?;
                        let sm = MatMut::row_major(scores, n, t).map_err(err)?;
                        Gemm::new(qm).serial().run_packed(kt, sm).map_err(err)?;
                        depthkit_kernels::softmax::exp_rows(scores, t, scale as f32, inv);
                        let pm = MatRef::row_major(scores, n, t).map_err(err)?;
                        let om = MatMut::new(&mut o[h * hd..], n, hd, d).map_err(err)?;
                        Gemm::new(pm).serial().run_packed(vh, om).map_err(err)?;
                        for (row, s) in o.chunks_mut(d).zip(inv.iter()) {
                            row[h * hd..(h + 1) * hd].iter_mut().for_each(|v| *v *= s);
                        }
                    }
                    Ok(())
                },
            )
    })??;
    Tensor::from_vec(out, (b, t, d), qkv.device())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::DType;

    #[test]
    fn blocked_equals_straightforward() {
        let dev = Device::Cpu;
        // T not a multiple of ROWS, so the last block is partial.
        let (b, h, t, d) = (2, 3, ROWS * 2 + 37, 16);
        let q = Tensor::randn(0f32, 1.0, (b, h, t, d), &dev).unwrap();
        // Keys longer than queries, values wider than keys.
        let k = Tensor::randn(0f32, 1.0, (b, h, t + 5, d), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (b, h, t + 5, d + 8), &dev).unwrap();
        let scale = (d as f64).powf(-0.5);
        let ours = attention(&q, &k, &v, scale, Precision::F32).unwrap();
        let scores = (q.matmul(&k.t().unwrap()).unwrap() * scale).unwrap();
        let theirs = candle_nn::ops::softmax_last_dim(&scores).unwrap().matmul(&v).unwrap();
        let diff = (&ours - &theirs).unwrap().abs().unwrap().max_all().unwrap();
        let diff = diff.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap();
        assert!(diff < 1e-5, "max abs difference {diff}");
        assert!(attention(&q, &k.narrow(3, 0, 8).unwrap(), &v, scale, Precision::F32).is_err());
    }

    #[test]
    fn fused_projection_equals_split_heads() {
        let dev = Device::Cpu;
        // Several blocks of query rows, the last one partial.
        let t = (150..400).find(|&t| t > fused_rows(t) && t % fused_rows(t) != 0).unwrap();
        let (b, heads, hd) = (2, 3, 16);
        let d = heads * hd;
        let qkv = Tensor::randn(0f32, 1.0, (b, t, 3 * d), &dev).unwrap();
        let scale = (hd as f64).powf(-0.5);
        let ours = attention_qkv(&qkv, heads, scale, Precision::F32).unwrap();
        let part = |i: usize| {
            qkv.narrow(2, i * d, d)
                .unwrap()
                .reshape((b, t, heads, hd))
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .contiguous()
                .unwrap()
        };
        let (q, k, v) = (part(0), part(1), part(2));
        let scores = (q.matmul(&k.t().unwrap()).unwrap() * scale).unwrap();
        let o = candle_nn::ops::softmax_last_dim(&scores).unwrap().matmul(&v).unwrap();
        let theirs = o.transpose(1, 2).unwrap().reshape((b, t, d)).unwrap();
        let diff = (&ours - &theirs).unwrap().abs().unwrap().max_all().unwrap();
        let diff = diff.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap();
        assert!(diff < 1e-5, "max abs difference {diff}");
        let short = qkv.narrow(2, 0, 3 * d - 3).unwrap();
        assert!(attention_qkv(&short, heads, scale, Precision::F32).is_err());
    }
}

#[cfg(test)]
mod gradient_tests {
    use super::{attention, attention_qkv};
    use candle::{DType, Tensor, Var};
    use depthkit_kernels::Precision;

    fn rand(shape: &[usize], seed: u64, dtype: DType) -> Tensor {
        crate::ops::test_rand::uniform(shape, seed, dtype, |u| u * 4.0 - 2.0)
    }

    fn max_rel(a: &Tensor, b: &Tensor) -> f64 {
        let a = a.to_dtype(DType::F64).unwrap();
        let b = b.to_dtype(DType::F64).unwrap();
        let d = (&a - &b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
        let s = b.abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
        d / s.max(1e-30)
    }

    /// `softmax(q·kᵀ·scale)·v` from candle's primitives (their own gradients), in f64.
    fn reference(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64) -> Tensor {
        let s = (q.matmul(&k.t().unwrap()).unwrap() * scale).unwrap();
        let p = candle_nn::ops::softmax(&s, candle::D::Minus1).unwrap();
        p.matmul(v).unwrap()
    }

    #[test]
    fn split_attention_gradients_match_the_f64_composition() {
        // Odd sizes: several blocks of query rows, the last partial; keys longer than queries,
        // values wider than keys.
        let (b, h, t, s, d, e) = (2, 3, 37, 41, 5, 7);
        let scale = (d as f64).powf(-0.5);
        let q = rand(&[b, h, t, d], 1, DType::F64);
        let k = rand(&[b, h, s, d], 2, DType::F64);
        let v = rand(&[b, h, s, e], 3, DType::F64);
        let up = rand(&[b, h, t, e], 4, DType::F64);
        let (qv, kv, vv) = (
            Var::from_tensor(&q).unwrap(),
            Var::from_tensor(&k).unwrap(),
            Var::from_tensor(&v).unwrap(),
        );
        let want_o = reference(&qv, &kv, &vv, scale);
        let want = (&want_o * &up).unwrap().sum_all().unwrap().backward().unwrap();
        for dtype in [DType::F64, DType::F32] {
            let vars = [&q, &k, &v].map(|x| Var::from_tensor(&x.to_dtype(dtype).unwrap()).unwrap());
            let o = attention(&vars[0], &vars[1], &vars[2], scale, Precision::F32).unwrap();
            let grads =
                (&o * up.to_dtype(dtype).unwrap()).unwrap().sum_all().unwrap().backward().unwrap();
            // f64: summation order only; f32: rounding of products over 41 keys.
            let tol = if dtype == DType::F64 { 1e-12 } else { 2e-5 };
            let e = max_rel(&o, &want_o);
            assert!(e < tol, "{dtype:?} forward: {e:e}");
            for (name, ours, theirs) in
                [("q", &vars[0], &qv), ("k", &vars[1], &kv), ("v", &vars[2], &vv)]
            {
                let e = max_rel(grads.get(ours).unwrap(), want.get(theirs).unwrap());
                assert!(e < tol, "{dtype:?} d{name}: relative error {e:e}");
            }
        }
    }

    #[test]
    fn fused_qkv_gradient_goes_back_into_the_projection() {
        let (b, t, heads, hd) = (2, 29, 3, 5);
        let d = heads * hd;
        let scale = (hd as f64).powf(-0.5);
        let x = rand(&[b, t, 3 * d], 5, DType::F64);
        let up = rand(&[b, t, d], 6, DType::F64);
        let xv = Var::from_tensor(&x).unwrap();
        let part = |i: usize| {
            xv.narrow(2, i * d, d)
                .unwrap()
                .reshape((b, t, heads, hd))
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .contiguous()
                .unwrap()
        };
        let o = reference(&part(0), &part(1), &part(2), scale);
        let want_o = o.transpose(1, 2).unwrap().reshape((b, t, d)).unwrap();
        let want = (&want_o * &up).unwrap().sum_all().unwrap().backward().unwrap();
        let want = want.get(&xv).unwrap();
        for dtype in [DType::F64, DType::F32] {
            let ours = Var::from_tensor(&x.to_dtype(dtype).unwrap()).unwrap();
            let o = attention_qkv(&ours, heads, scale, Precision::F32).unwrap();
            let tol = if dtype == DType::F64 { 1e-12 } else { 2e-5 };
            let e = max_rel(&o, &want_o);
            assert!(e < tol, "{dtype:?} forward: {e:e}");
            // And the inference path (no gradient) gives the same output.
            let plain =
                attention_qkv(ours.as_tensor().detach().as_ref(), heads, scale, Precision::F32)
                    .unwrap();
            let e = max_rel(&o, &plain);
            assert!(e < tol, "{dtype:?} against inference: {e:e}");
            let g =
                (&o * up.to_dtype(dtype).unwrap()).unwrap().sum_all().unwrap().backward().unwrap();
            let e = max_rel(g.get(&ours).unwrap(), want);
            assert!(e < tol, "{dtype:?} dqkv: relative error {e:e}");
        }
        // Bad shapes are errors, not panics, with gradients too.
        let v = Var::from_tensor(&x.narrow(2, 0, 3 * d - 3).unwrap()).unwrap();
        assert!(attention_qkv(&v, heads, scale, Precision::F32).is_err());
        let q = Var::from_tensor(&rand(&[1, 2, 3, 4], 7, DType::F32)).unwrap();
        let none = rand(&[1, 2, 0, 4], 8, DType::F32);
        assert!(attention(&q, &none, &none, scale, Precision::F32).is_err());
    }
}
