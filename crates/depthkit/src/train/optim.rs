//! Adam exactly as Keras 3 implements it (`keras/src/optimizers/adam.py`), AdamW exactly as
//! PyTorch implements it ([`AdamW`], with parameter groups), and learning-rate schedules.
//!
//! For step `t = iterations + 1`, learning rate `lr`, each variable `w` with gradient `g`:
//! ```text
//! w     -= w * weight_decay * lr                      (only when weight_decay > 0, first)
//! alpha  = lr * sqrt(1 - β2^t) / (1 - β1^t)
//! m     += (g - m) * (1 - β1)
//! v     += (g² - v) * (1 - β2)
//! w     -= (m * alpha) / (sqrt(v) + ε)
//! ```
//! The bias corrections are folded into `alpha` and ε is added to `sqrt(v)` (not to
//! `sqrt(v̂)` as in PyTorch's `Adam`), so results differ slightly from `torch.optim.Adam` when
//! gradients are small. Weight decay is decoupled (AdamW-like), applied to every variable, as
//! Keras's base optimizer does. The scalars (`alpha`) are computed in f64.
//!
//! Variables without a gradient in a step are left untouched (their moments do not move), as
//! Keras skips `None` gradients; the step counter is global.

use std::collections::HashMap;

use candle::backprop::GradStore;
use candle::{Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Adam hyper-parameters; the defaults are Keras's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AdamConfig {
    /// Base learning rate (1e-3).
    pub lr: f64,
    /// First-moment decay (0.9).
    pub beta1: f64,
    /// Second-moment decay (0.999).
    pub beta2: f64,
    /// Added to `sqrt(v)` (1e-7).
    pub eps: f64,
    /// Decoupled weight decay (0 = off).
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-7, weight_decay: 0.0 }
    }
}

/// A learning-rate schedule, as a function of the step (0-based, before the update).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LrSchedule {
    /// The base rate throughout.
    #[default]
    Constant,
    /// Keras `CosineDecay`: `lr · ((1 - alpha) · ½(1 + cos(π · min(step, decay_steps) /
    /// decay_steps)) + alpha)`.
    Cosine {
        /// Steps over which the rate decays.
        decay_steps: u64,
        /// Final rate as a fraction of the base rate.
        alpha: f64,
    },
    /// Polynomial decay to 0, as the official Depth Anything V2 metric fine-tuning sets it
    /// after every step: `lr · (1 − min(step, total_steps) / total_steps)^power`. A
    /// `total_steps` of 0 decays over the whole run (resolved when training starts).
    Poly {
        /// Steps over which the rate decays to 0.
        total_steps: u64,
        /// The exponent (0.9 upstream).
        power: f64,
    },
    /// Multiply by `gamma` every `every` steps.
    Step {
        /// Period in steps.
        every: u64,
        /// Factor per period.
        gamma: f64,
    },
}

impl LrSchedule {
    /// The learning rate at `step` for base rate `base`.
    pub fn lr(&self, base: f64, step: u64) -> f64 {
        match *self {
            LrSchedule::Constant => base,
            LrSchedule::Cosine { decay_steps, alpha } => {
                if decay_steps == 0 {
                    return base * alpha;
                }
                let p = step.min(decay_steps) as f64 / decay_steps as f64;
                base * ((1.0 - alpha) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos()) + alpha)
            }
            LrSchedule::Poly { total_steps, power } => {
                if total_steps == 0 {
                    return base;
                }
                let p = step.min(total_steps) as f64 / total_steps as f64;
                base * (1.0 - p).powf(power)
            }
            LrSchedule::Step { every, gamma } => {
                if every == 0 {
                    return base;
                }
                base * gamma.powi((step / every).min(i32::MAX as u64) as i32)
            }
        }
    }
}

/// One trainable variable and its moments.
#[derive(Debug)]
struct Slot {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
}

/// The Keras Adam optimiser over named variables.
#[derive(Debug)]
pub struct Adam {
    config: AdamConfig,
    lr: f64,
    iterations: u64,
    slots: Vec<Slot>,
}

impl Adam {
    /// An optimiser for `vars` (e.g. the trainable variables of a `VarMap`, without the
    /// BatchNorm running statistics). Moments start at zero.
    pub fn new(vars: Vec<(String, Var)>, config: AdamConfig) -> Result<Self> {
        let mut slots = Vec::with_capacity(vars.len());
        for (name, var) in vars {
            let m = var.as_tensor().zeros_like()?;
            let v = var.as_tensor().zeros_like()?;
            slots.push(Slot { name, var, m, v });
        }
        slots.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(Self { config, lr: config.lr, iterations: 0, slots })
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &AdamConfig {
        &self.config
    }

    /// Steps taken so far (Keras's `iterations`).
    pub fn iterations(&self) -> u64 {
        self.iterations
    }

    /// The learning rate of the next step.
    pub fn learning_rate(&self) -> f64 {
        self.lr
    }

    /// Sets the learning rate of the next steps (a schedule calls this before each step).
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.lr = lr;
    }

    /// Names of the optimised variables, sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.slots.iter().map(|s| s.name.as_str())
    }

    /// One Adam step from the gradients in `grads`.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        let c = self.config;
        let lr = self.lr;
        let t = (self.iterations + 1) as f64;
        let alpha = lr * (1.0 - c.beta2.powf(t)).sqrt() / (1.0 - c.beta1.powf(t));
        for slot in &mut self.slots {
            let Some(g) = grads.get(slot.var.as_tensor()) else { continue };
            let g = g.detach();
            if fused_f32(slot, &g, c, lr, alpha)? {
                continue;
            }
            let mut w = slot.var.as_detached_tensor();
            if c.weight_decay > 0.0 {
                w = (&w - (&w * (c.weight_decay * lr))?)?;
            }
            let m = (&slot.m + ((&g - &slot.m)? * (1.0 - c.beta1))?)?;
            let v = (&slot.v + ((g.sqr()? - &slot.v)? * (1.0 - c.beta2))?)?;
            let update = (&m * alpha)?.div(&(v.sqrt()? + c.eps)?)?;
            let w = (w - update)?;
            slot.var.set(&w)?;
            slot.m = m;
            slot.v = v;
        }
        self.iterations += 1;
        Ok(())
    }

    /// The optimiser state as named tensors (`adam.m.<name>`, `adam.v.<name>`), for a
    /// checkpoint; the step count is [`Adam::iterations`].
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        moment_tensors(self.slots.iter(), "adam")
    }

    /// Restores a state saved by [`Adam::state_tensors`] and the step count.
    ///
    /// # Errors
    /// If a moment is missing or has the wrong shape.
    pub fn load_state(&mut self, tensors: &HashMap<String, Tensor>, iterations: u64) -> Result<()> {
        restore_moments(self.slots.iter_mut(), tensors, "adam")?;
        self.iterations = iterations;
        Ok(())
    }
}

/// What a [`Trainer`](super::Trainer) needs of an optimiser: a step at the scheduled learning
/// rate, and a state that a checkpoint holds and a resume restores. Keras [`Adam`] is one; AdamW
/// with parameter groups (an encoder rate and a decoder rate a multiple of it) would be another,
/// scaling the scheduled rate per group.
pub trait Optimizer {
    /// Steps taken so far (the schedule's position).
    fn iterations(&self) -> u64;
    /// The (base) learning rate of the next step.
    fn learning_rate(&self) -> f64;
    /// Sets the (base) learning rate of the next steps; the schedule calls this before each.
    fn set_learning_rate(&mut self, lr: f64);
    /// One step from the gradients in `grads`.
    fn step(&mut self, grads: &GradStore) -> Result<()>;
    /// The state as named tensors, for a checkpoint (the step count is [`Self::iterations`]).
    /// They share storage with the optimiser's moments, which the CPU's f32 steps update in
    /// place: write them out before the next step.
    fn state_tensors(&self) -> HashMap<String, Tensor>;
    /// Restores a state saved by [`Self::state_tensors`] and the step count.
    fn load_state(&mut self, tensors: &HashMap<String, Tensor>, iterations: u64) -> Result<()>;
}

impl Optimizer for Adam {
    fn iterations(&self) -> u64 {
        Adam::iterations(self)
    }

    fn learning_rate(&self) -> f64 {
        Adam::learning_rate(self)
    }

    fn set_learning_rate(&mut self, lr: f64) {
        Adam::set_learning_rate(self, lr);
    }

    fn step(&mut self, grads: &GradStore) -> Result<()> {
        Adam::step(self, grads)
    }

    fn state_tensors(&self) -> HashMap<String, Tensor> {
        Adam::state_tensors(self)
    }

    fn load_state(&mut self, tensors: &HashMap<String, Tensor>, iterations: u64) -> Result<()> {
        Adam::load_state(self, tensors, iterations)
    }
}

/// AdamW exactly as PyTorch implements it (`torch.optim.AdamW`, the single-tensor path the
/// CPU takes), with parameter groups: each variable's rate is the base rate times its group's
/// multiplier (the official Depth Anything V2 recipe: the encoder at `lr`, the rest at 10 × lr).
///
/// For step `t`, rate `lr` of the variable's group:
/// ```text
/// w  *= 1 − lr · weight_decay
/// m  += (g − m) · (1 − β1)
/// v   = β2 · v + (1 − β2) · g²
/// w  −= (lr / (1 − β1^t)) · m / (sqrt(v) / sqrt(1 − β2^t) + ε)
/// ```
/// Unlike Keras's [`Adam`], ε is added to the bias-corrected `sqrt(v̂)`. Variables without a
/// gradient in a step are left untouched (torch skips `grad is None`); the step count is global.
#[derive(Debug)]
pub struct AdamW {
    config: AdamConfig,
    lr: f64,
    iterations: u64,
    /// Slots and their rate multipliers, sorted by name.
    slots: Vec<(Slot, f64)>,
}

impl AdamW {
    /// An optimiser over `vars`, each with its rate multiplier (1 for the base rate).
    pub fn new(vars: Vec<(String, Var, f64)>, config: AdamConfig) -> Result<Self> {
        let mut slots = Vec::with_capacity(vars.len());
        for (name, var, mult) in vars {
            if !(mult.is_finite() && mult > 0.0) {
                return Err(Error::bad_input(format!(
                    "learning-rate multiplier of {name} must be positive, got {mult}"
                )));
            }
            let m = var.as_tensor().zeros_like()?;
            let v = var.as_tensor().zeros_like()?;
            slots.push((Slot { name, var, m, v }, mult));
        }
        slots.sort_by(|a, b| a.0.name.cmp(&b.0.name));
        Ok(Self { config, lr: config.lr, iterations: 0, slots })
    }

    /// The rate multiplier of `name`, if it is optimised.
    pub fn multiplier(&self, name: &str) -> Option<f64> {
        self.slots.iter().find(|(s, _)| s.name == name).map(|(_, m)| *m)
    }

    /// Names of the optimised variables, sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.slots.iter().map(|(s, _)| s.name.as_str())
    }
}

impl Optimizer for AdamW {
    fn iterations(&self) -> u64 {
        self.iterations
    }

    fn learning_rate(&self) -> f64 {
        self.lr
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.lr = lr;
    }

    fn step(&mut self, grads: &GradStore) -> Result<()> {
        let c = self.config;
        let t = (self.iterations + 1) as i32;
        let bc1 = 1.0 - c.beta1.powi(t);
        let bc2_sqrt = (1.0 - c.beta2.powi(t)).sqrt();
        for (slot, mult) in &mut self.slots {
            let Some(g) = grads.get(slot.var.as_tensor()) else { continue };
            let g = g.detach();
            let lr = self.lr * *mult;
            let k = StepConstants {
                decay: 1.0 - lr * c.weight_decay,
                b1: 1.0 - c.beta1,
                beta2: c.beta2,
                b2: 1.0 - c.beta2,
                step_size: lr / bc1,
                bc2_sqrt,
                eps: c.eps,
            };
            if adamw_fused_f32(slot, &g, k)? {
                continue;
            }
            let w = (slot.var.as_detached_tensor() * k.decay)?;
            let m = (&slot.m + ((&g - &slot.m)? * k.b1)?)?;
            let v = ((&slot.v * k.beta2)? + (g.sqr()? * k.b2)?)?;
            let denom = ((v.sqrt()? / k.bc2_sqrt)? + k.eps)?;
            let w = (w - ((&m * k.step_size)?.div(&denom))?)?;
            slot.var.set(&w)?;
            slot.m = m;
            slot.v = v;
        }
        self.iterations += 1;
        Ok(())
    }

    fn state_tensors(&self) -> HashMap<String, Tensor> {
        moment_tensors(self.slots.iter().map(|(s, _)| s), "adamw")
    }

    fn load_state(&mut self, tensors: &HashMap<String, Tensor>, iterations: u64) -> Result<()> {
        restore_moments(self.slots.iter_mut().map(|(s, _)| s), tensors, "adamw")?;
        self.iterations = iterations;
        Ok(())
    }
}

/// The scalars of one AdamW step of one variable, in f64.
#[derive(Debug, Clone, Copy)]
struct StepConstants {
    decay: f64,
    b1: f64,
    beta2: f64,
    b2: f64,
    step_size: f64,
    bc2_sqrt: f64,
    eps: f64,
}

/// [`AdamW::step`]'s update element by element in one pass for f32 tensors on the CPU, in
/// torch's order of operations (`None` elsewhere).
fn adamw_fused_f32(slot: &Slot, g: &Tensor, k: StepConstants) -> Result<bool> {
    let (decay, b1, beta2, b2) = (k.decay as f32, k.b1 as f32, k.beta2 as f32, k.b2 as f32);
    let (step_size, bc2_sqrt, eps) = (k.step_size as f32, k.bc2_sqrt as f32, k.eps as f32);
    fused_update(slot, g, |w, g, m, v| {
        let m = m + (g - m) * b1;
        let v = v * beta2 + g * g * b2;
        let denom = v.sqrt() / bc2_sqrt + eps;
        (w * decay - step_size * (m / denom), m, v)
    })
}

/// The same update as [`Adam::step`]'s tensor ops, element by element in one pass, for f32
/// tensors on the CPU (`None` elsewhere): three allocations per parameter instead of a dozen.
fn fused_f32(slot: &Slot, g: &Tensor, c: AdamConfig, lr: f64, alpha: f64) -> Result<bool> {
    let (b1, b2) = ((1.0 - c.beta1) as f32, (1.0 - c.beta2) as f32);
    let (decay, alpha, eps) = ((c.weight_decay * lr) as f32, alpha as f32, c.eps as f32);
    fused_update(slot, g, |w, g, m, v| {
        let m = m + (g - m) * b1;
        let v = v + (g * g - v) * b2;
        let w = if decay > 0.0 { w - w * decay } else { w };
        (w - (m * alpha) / (v.sqrt() + eps), m, v)
    })
}

/// `slot`'s weight and moments updated in place from its gradient `g`, one `update(w, g, m,
/// v)` per element in parallel chunks, for contiguous f32 tensors on the CPU; `false`
/// elsewhere (the caller's tensor ops). In place, the step reads four arrays and writes three
/// once; new tensors would be zero-filled, fault in fresh pages for every parameter each step,
/// and `Var::set` would copy the weights once more.
fn fused_update(
    slot: &Slot,
    g: &Tensor,
    update: impl Fn(f32, f32, f32, f32) -> (f32, f32, f32) + Sync,
) -> Result<bool> {
    use crate::ops::matmul::with_cpu_slice;
    use candle::DType;
    use rayon::prelude::*;
    let w = slot.var.as_tensor();
    let plain = |t: &Tensor| {
        t.dtype() == DType::F32
            && matches!(t.device(), candle::Device::Cpu)
            && t.is_contiguous()
            && t.shape() == w.shape()
    };
    if ![w, g, &slot.m, &slot.v].into_iter().all(plain) {
        return Ok(false);
    }
    let g = g.contiguous()?;
    with_cpu_slice(&g, |g: &[f32]| {
        in_place(&slot.m, &mut |m: &mut [f32]| {
            in_place(&slot.v, &mut |v: &mut [f32]| {
                in_place(w, &mut |w: &mut [f32]| {
                    const CHUNK: usize = 1 << 14;
                    w.par_chunks_mut(CHUNK)
                        .zip(m.par_chunks_mut(CHUNK))
                        .zip(v.par_chunks_mut(CHUNK))
                        .zip(g.par_chunks(CHUNK))
                        .for_each(|(((w, m), v), g)| {
                            for j in 0..w.len() {
                                (w[j], m[j], v[j]) = update(w[j], g[j], m[j], v[j]);
                            }
                        });
                    Ok(())
                })
            })
        })
    })??;
    Ok(true)
}

/// What [`in_place`] runs on a tensor's values.
type SliceFn<'a> = dyn FnMut(&mut [f32]) -> candle::Result<()> + 'a;

/// Runs `f` on the values of a contiguous f32 CPU tensor, mutably and in its own storage
/// (candle's in-place op: the storage is locked for writing, so nothing reads it meanwhile).
fn in_place(t: &Tensor, f: &mut SliceFn<'_>) -> candle::Result<()> {
    struct Op<'a, 'b>(std::cell::RefCell<&'a mut SliceFn<'b>>);
    impl candle::InplaceOp1 for Op<'_, '_> {
        fn name(&self) -> &'static str {
            "optimiser-step"
        }
        fn cpu_fwd(&self, s: &mut candle::CpuStorage, l: &candle::Layout) -> candle::Result<()> {
            let (candle::CpuStorage::F32(data), Some((a, b))) = (s, l.contiguous_offsets()) else {
                candle::bail!("optimiser step: a contiguous f32 tensor expected")
            };
            (self.0.borrow_mut())(&mut data[a..b])
        }
    }
    t.inplace_op1(&Op(std::cell::RefCell::new(f)))
}

/// The moments of `slots` as named tensors (`<prefix>.m.<name>`, `<prefix>.v.<name>`).
fn moment_tensors<'a>(
    slots: impl Iterator<Item = &'a Slot>,
    prefix: &str,
) -> HashMap<String, Tensor> {
    let mut out = HashMap::new();
    for s in slots {
        out.insert(format!("{prefix}.m.{}", s.name), s.m.clone());
        out.insert(format!("{prefix}.v.{}", s.name), s.v.clone());
    }
    out
}

/// Restores the moments [`moment_tensors`] saved, all or none.
///
/// # Errors
/// A moment is missing or has the wrong shape.
fn restore_moments<'a>(
    slots: impl Iterator<Item = &'a mut Slot>,
    tensors: &HashMap<String, Tensor>,
    prefix: &str,
) -> Result<()> {
    let slots: Vec<&mut Slot> = slots.collect();
    let mut restored = Vec::with_capacity(slots.len());
    for s in &slots {
        let get = |k: String| -> Result<Tensor> {
            let t = tensors
                .get(&k)
                .ok_or_else(|| Error::bad_input(format!("optimizer state has no {k}")))?;
            if t.shape() != s.var.shape() {
                return Err(Error::bad_input(format!(
                    "optimizer state {k} has shape {:?}, the variable {:?}",
                    t.shape(),
                    s.var.shape()
                )));
            }
            // A copy of its own: the steps update the moments in place.
            Ok(t.to_device(s.var.device())?.to_dtype(s.var.dtype())?.contiguous()?.copy()?)
        };
        restored
            .push((get(format!("{prefix}.m.{}", s.name))?, get(format!("{prefix}.v.{}", s.name))?));
    }
    for (s, (m, v)) in slots.into_iter().zip(restored) {
        s.m = m;
        s.v = v;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::{DType, Device};

    /// The largest difference between an optimiser's f32 CPU path (one fused pass) and its
    /// generic tensor ops in f64, over three steps of `sum(w³)` on 40 000 weights.
    fn fused_f32_against_f64(make: impl Fn(Var) -> Box<dyn Optimizer>) -> f64 {
        let dev = Device::Cpu;
        let w0: Vec<f64> = (0..40_000).map(|i| ((i * 7919) % 1000) as f64 / 250.0 - 2.0).collect();
        let run = |dtype: DType| -> Vec<f64> {
            let var = Var::from_tensor(
                &Tensor::new(w0.as_slice(), &dev).unwrap().to_dtype(dtype).unwrap(),
            )
            .unwrap();
            let mut opt = make(var.clone());
            for _ in 0..3 {
                let loss = var.as_tensor().powf(3.0).unwrap().sum_all().unwrap();
                opt.step(&loss.backward().unwrap()).unwrap();
            }
            var.as_tensor().to_dtype(DType::F64).unwrap().to_vec1::<f64>().unwrap()
        };
        let (f32_path, f64_path) = (run(DType::F32), run(DType::F64));
        f32_path.iter().zip(&f64_path).map(|(a, b)| (a - b).abs()).fold(0f64, f64::max)
    }

    #[test]
    fn fused_f32_step_matches_the_f64_tensor_ops() {
        let cfg = AdamConfig { weight_decay: 0.01, ..Default::default() };
        let worst =
            fused_f32_against_f64(|v| Box::new(Adam::new(vec![("w".into(), v)], cfg).unwrap()));
        assert!(worst < 1e-6, "max |f32 fused − f64| = {worst:e}");
    }

    #[test]
    fn two_steps_match_the_keras_formula() {
        // Scalar reference computed by hand with the Keras formula, f64.
        let dev = Device::Cpu;
        let w0 = [0.5f64, -1.0, 2.0];
        let var = Var::from_slice(&w0, 3, &dev).unwrap();
        let cfg = AdamConfig { weight_decay: 0.01, ..Default::default() };
        let mut opt = Adam::new(vec![("w".into(), var.clone())], cfg).unwrap();
        let (mut w, mut m, mut v) = (w0, [0f64; 3], [0f64; 3]);
        for step in 1..=2 {
            // loss = sum(w^3) -> g = 3 w^2
            let loss = var.as_tensor().powf(3.0).unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            opt.step(&grads).unwrap();
            let t = step as f64;
            let alpha = 1e-3 * (1.0 - 0.999f64.powf(t)).sqrt() / (1.0 - 0.9f64.powf(t));
            for i in 0..3 {
                let g = 3.0 * w[i] * w[i];
                w[i] -= w[i] * 0.01 * 1e-3;
                m[i] += (g - m[i]) * (1.0 - 0.9);
                v[i] += (g * g - v[i]) * (1.0 - 0.999);
                w[i] -= m[i] * alpha / (v[i].sqrt() + 1e-7);
            }
        }
        let got = var.as_tensor().to_vec1::<f64>().unwrap();
        for i in 0..3 {
            assert!((got[i] - w[i]).abs() < 1e-15, "{got:?} vs {w:?}");
        }
        assert_eq!(opt.iterations(), 2);
    }

    #[test]
    fn state_round_trip_and_missing_grad() {
        let dev = Device::Cpu;
        let a = Var::ones(2, DType::F32, &dev).unwrap();
        let b = Var::ones(2, DType::F32, &dev).unwrap();
        let mut opt = Adam::new(
            vec![("a".into(), a.clone()), ("b".into(), b.clone())],
            AdamConfig::default(),
        )
        .unwrap();
        let grads = a.as_tensor().sum_all().unwrap().backward().unwrap();
        opt.step(&grads).unwrap();
        assert_eq!(b.as_tensor().to_vec1::<f32>().unwrap(), vec![1.0, 1.0]);
        let state = opt.state_tensors();
        assert_eq!(state.len(), 4);
        let mut other =
            Adam::new(vec![("a".into(), a.clone()), ("b".into(), b)], AdamConfig::default())
                .unwrap();
        other.load_state(&state, opt.iterations()).unwrap();
        assert_eq!(other.iterations(), 1);
        let mut bad = state.clone();
        bad.remove("adam.v.b");
        assert!(other.load_state(&bad, 1).is_err());
    }

    #[test]
    fn adamw_matches_torchs_formula_per_group() {
        // torch.optim.AdamW's single-tensor update by hand in f64, two groups.
        let dev = Device::Cpu;
        let cfg = AdamConfig { lr: 1e-2, eps: 1e-8, weight_decay: 0.01, ..Default::default() };
        let a0 = [0.5f64, -1.0, 2.0];
        let a = Var::from_slice(&a0, 3, &dev).unwrap();
        let b = Var::from_slice(&a0, 3, &dev).unwrap();
        let mut opt =
            AdamW::new(vec![("enc".into(), a.clone(), 1.0), ("dec".into(), b.clone(), 10.0)], cfg)
                .unwrap();
        let mut expect = [(a0, [0f64; 3], [0f64; 3], 1e-2), (a0, [0f64; 3], [0f64; 3], 1e-1)];
        for step in 1..=3 {
            let loss = (a.as_tensor().powf(3.0).unwrap().sum_all().unwrap()
                + b.as_tensor().powf(3.0).unwrap().sum_all().unwrap())
            .unwrap();
            opt.step(&loss.backward().unwrap()).unwrap();
            let t = step;
            for (w, m, v, lr) in expect.iter_mut() {
                for i in 0..3 {
                    let g = 3.0 * w[i] * w[i];
                    w[i] *= 1.0 - *lr * 0.01;
                    m[i] += (g - m[i]) * 0.1;
                    v[i] = 0.999 * v[i] + 0.001 * g * g;
                    let denom = v[i].sqrt() / (1.0 - 0.999f64.powi(t)).sqrt() + 1e-8;
                    w[i] -= *lr / (1.0 - 0.9f64.powi(t)) * m[i] / denom;
                }
            }
        }
        for (var, e) in [(&a, &expect[0]), (&b, &expect[1])] {
            let got = var.as_tensor().to_vec1::<f64>().unwrap();
            for i in 0..3 {
                assert!((got[i] - e.0[i]).abs() < 1e-14, "{got:?} vs {:?}", e.0);
            }
        }
        // The fused f32 path agrees with the tensor ops in f64.
        let worst = fused_f32_against_f64(|v| {
            Box::new(AdamW::new(vec![("w".into(), v, 3.0)], cfg).unwrap())
        });
        assert!(worst < 1e-6, "max |f32 fused − f64| = {worst:e}");
        // State round trip.
        let state = opt.state_tensors();
        assert_eq!(state.len(), 4);
        let mut other =
            AdamW::new(vec![("enc".into(), a, 1.0), ("dec".into(), b, 10.0)], cfg).unwrap();
        other.load_state(&state, opt.iterations()).unwrap();
        assert_eq!(other.iterations(), 3);
        assert_eq!(other.multiplier("dec"), Some(10.0));
    }

    #[test]
    fn schedules() {
        assert_eq!(LrSchedule::Constant.lr(1e-3, 100), 1e-3);
        let c = LrSchedule::Cosine { decay_steps: 100, alpha: 0.1 };
        assert!((c.lr(1.0, 0) - 1.0).abs() < 1e-12);
        assert!((c.lr(1.0, 50) - 0.55).abs() < 1e-12);
        assert!((c.lr(1.0, 500) - 0.1).abs() < 1e-12);
        assert!((LrSchedule::Step { every: 10, gamma: 0.5 }.lr(1.0, 25) - 0.25).abs() < 1e-12);
        let p = LrSchedule::Poly { total_steps: 100, power: 0.9 };
        assert_eq!(p.lr(2.0, 0), 2.0);
        assert!((p.lr(2.0, 50) - 2.0 * 0.5f64.powf(0.9)).abs() < 1e-15);
        assert_eq!(p.lr(2.0, 100), 0.0);
    }
}
