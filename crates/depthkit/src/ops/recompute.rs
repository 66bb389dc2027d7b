//! Activation recomputation ("gradient checkpointing"): a block's forward runs without
//! recording its intermediate tensors, and its backward runs the block again, with gradients,
//! from the saved input. Memory per block falls from every activation of the block to its
//! input; the price is one more forward of the block per step.
//!
//! candle's graph has no such node, so [`recompute`] is a custom op on the block's input
//! whose output is the block's (computed beforehand on detached weights) and whose backward
//! recomputes the block on tracked weights and back-propagates the output gradient through
//! it. That inner backward yields the gradient of the input, which the op returns, and those
//! of the block's weights, which an op cannot return; they go to a [`GradSink`] that the
//! caller adds to the outer [`GradStore`] once the whole backward is done
//! ([`GradSink::merge_into`]).

use std::sync::{Arc, Mutex};

use candle::backprop::GradStore;
use candle::{CpuStorage, CustomOp1, Layout, Shape, Tensor, Var};

use super::custom::contiguous;

/// A block to recompute: `f(x, tracked)` runs it on `x`, with tracked (trainable) weights when
/// `tracked`, on detached copies of them otherwise.
pub type Block = Arc<dyn Fn(&Tensor, bool) -> candle::Result<Tensor> + Send + Sync>;

/// Where recomputed blocks leave their weights' gradients until the backward is over.
#[derive(Debug, Clone, Default)]
pub struct GradSink(Arc<Mutex<Vec<GradStore>>>);

impl GradSink {
    /// An empty sink.
    pub fn new() -> Self {
        GradSink::default()
    }

    fn push(&self, g: GradStore) {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).push(g);
    }

    /// Adds every gradient left since the last merge to `grads` (summed where both have one).
    ///
    /// # Errors
    /// If two gradients of one tensor cannot be added.
    pub fn merge_into(&self, grads: &mut GradStore) -> candle::Result<()> {
        let left = std::mem::take(&mut *self.0.lock().unwrap_or_else(|e| e.into_inner()));
        for g in left {
            grads.extend(g)?;
        }
        Ok(())
    }

    /// Drops what is left (a forward whose backward never ran).
    pub fn clear(&self) {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).clear();
    }
}

/// `block(x)` with its activations recomputed in the backward (see the module docs). candle
/// records an op only when its input is tracked, so an untracked `x` (a first block fed
/// constants) runs the block directly, on tracked weights.
///
/// # Errors
/// From the block, or off the CPU (the op is CPU-only; call the block directly there).
pub fn recompute(x: &Tensor, block: Block, sink: &GradSink) -> candle::Result<Tensor> {
    if !x.track_op() {
        return block(x, true);
    }
    if !x.device().is_cpu() {
        candle::bail!("recompute: CPU tensors only")
    }
    let y = block(&x.detach(), false)?;
    let op = Recompute { block, sink: sink.clone(), out: Mutex::new(Some(y)) };
    x.apply_op1(op)
}

struct Recompute {
    block: Block,
    sink: GradSink,
    /// The block's output, handed over once by the forward (so the op does not keep it).
    out: Mutex<Option<Tensor>>,
}

impl CustomOp1 for Recompute {
    fn name(&self) -> &'static str {
        "depthkit-recompute"
    }

    fn cpu_fwd(&self, _: &CpuStorage, _: &Layout) -> candle::Result<(CpuStorage, Shape)> {
        let Some(y) = self.out.lock().unwrap_or_else(|e| e.into_inner()).take() else {
            candle::bail!("recompute: applied twice")
        };
        let y = y.contiguous()?;
        let (storage, layout) = y.storage_and_layout();
        let candle::Storage::Cpu(cpu) = &*storage else {
            candle::bail!("recompute: not on the CPU")
        };
        let data = match cpu {
            CpuStorage::F32(v) => {
                CpuStorage::F32(contiguous(v, layout, "recompute", "output")?.to_vec())
            }
            CpuStorage::F64(v) => {
                CpuStorage::F64(contiguous(v, layout, "recompute", "output")?.to_vec())
            }
            _ => candle::bail!("recompute: f32 or f64 only"),
        };
        Ok((data, y.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> candle::Result<Option<Tensor>> {
        let _s = super::profile::scope("bwd: recompute (forward again)", 0.0);
        let x = Var::from_tensor(&arg.detach())?;
        let y = (self.block)(x.as_tensor(), true)?;
        let mut grads = (y * grad.detach())?.sum_all()?.backward()?;
        let gx = grads.remove(x.as_tensor()).map(|g| g.detach());
        // Detached: a gradient candle returns can still record the op that made it, and with it
        // every recomputed activation that op read; kept in the sink, that graph would outlive
        // this backward and bring back the memory recomputation is meant to save.
        let mut kept = GradStore::default();
        for &id in grads.get_ids() {
            if let Some(g) = grads.get_id(id) {
                kept.insert_id(id, g.detach());
            }
        }
        drop(grads);
        self.sink.push(kept);
        Ok(if arg.track_op() { gx } else { None })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::{DType, Device};

    /// `tanh(x · w) · w2`: two weights, an activation in between; `[n, 4]` → `[n, 4]`.
    fn block(w: &Var, w2: &Var) -> Block {
        let (w, w2) = (w.as_tensor().clone(), w2.as_tensor().clone());
        Arc::new(move |x: &Tensor, tracked: bool| {
            let (w, w2) = if tracked { (w.clone(), w2.clone()) } else { (w.detach(), w2.detach()) };
            x.matmul(&w)?.tanh()?.matmul(&w2)
        })
    }

    #[test]
    fn gradients_equal_the_plain_backward() {
        for dtype in [DType::F64, DType::F32] {
            let r = |s: &[usize], seed: u64| {
                crate::ops::test_rand::uniform(s, seed, dtype, |u| u * 2.0 - 1.0)
            };
            let x = Var::from_tensor(&r(&[5, 4], 1)).unwrap();
            let w = Var::from_tensor(&r(&[4, 6], 2)).unwrap();
            let w2 = Var::from_tensor(&r(&[6, 4], 3)).unwrap();
            let up = r(&[5, 4], 4);
            let f = block(&w, &w2);
            let plain = f(x.as_tensor(), true).unwrap();
            let sink = GradSink::new();
            // Twice in a row, as two blocks would, sharing one sink.
            let y = recompute(x.as_tensor(), f.clone(), &sink).unwrap();
            let y = recompute(&y.tanh().unwrap(), f, &sink).unwrap();
            let plain2 = block(&w, &w2)(&plain.tanh().unwrap(), true).unwrap();
            assert_eq!(
                y.to_dtype(DType::F64).unwrap().to_vec2::<f64>().unwrap(),
                plain2.to_dtype(DType::F64).unwrap().to_vec2::<f64>().unwrap()
            );
            let want2 = (&plain2 * &up).unwrap().sum_all().unwrap().backward().unwrap();
            let mut got = (&y * &up).unwrap().sum_all().unwrap().backward().unwrap();
            sink.merge_into(&mut got).unwrap();
            for (name, v) in [("x", &x), ("w", &w), ("w2", &w2)] {
                let a = got.get(v.as_tensor()).unwrap().to_dtype(DType::F64).unwrap();
                let b = want2.get(v.as_tensor()).unwrap().to_dtype(DType::F64).unwrap();
                let d = (&a - &b)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f64>()
                    .unwrap();
                let s = b.abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
                let tol = if dtype == DType::F64 { 1e-14 } else { 1e-6 };
                assert!(d <= tol * s, "{dtype:?} d{name}: {d:e} of {s:e}");
            }
            // The sink is empty after a merge.
            let mut again = GradStore::default();
            sink.merge_into(&mut again).unwrap();
            assert_eq!(again.get_ids().count(), 0);
        }
    }

    #[test]
    fn an_untracked_input_runs_the_block_directly() {
        let dev = Device::Cpu;
        let x = Tensor::ones((2, 4), DType::F64, &dev).unwrap();
        let w = Var::from_tensor(&Tensor::ones((4, 6), DType::F64, &dev).unwrap()).unwrap();
        let w2 = Var::from_tensor(&Tensor::ones((6, 4), DType::F64, &dev).unwrap()).unwrap();
        let sink = GradSink::new();
        let y = recompute(&x, block(&w, &w2), &sink).unwrap();
        let mut g = y.sum_all().unwrap().backward().unwrap();
        sink.merge_into(&mut g).unwrap();
        assert!(g.get(w.as_tensor()).is_some() && g.get(w2.as_tensor()).is_some());
    }
}
