//! The tutorial's loss: mean squared error + 0.1 × Huber (δ = 1) on log-depth.
//!
//! The tutorial (Keras `MeanSquaredError()` + `0.1 * Huber()`) averages over **all** pixels,
//! including pixels whose depth is invalid (masked garbage in DIODE). depthkit's default,
//! [`masked_loss`], averages each term over the valid pixels only; [`unmasked_loss`] is the
//! tutorial's variant, kept for comparison ([`LossMode`] picks one).
//!
//! Huber with δ = 1: `h(d) = d²/2` for `|d| ≤ 1`, else `|d| - 1/2` (Keras and PyTorch agree; at
//! `|d| = 1` both branches meet and the quadratic one is used).

use candle::{DType, Tensor};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Weight of the Huber term.
pub const HUBER_WEIGHT: f64 = 0.1;
/// Huber's δ.
pub const HUBER_DELTA: f64 = 1.0;

/// How the loss is averaged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LossMode {
    /// Over valid pixels only (default).
    #[default]
    ValidPixels,
    /// Over all pixels, as the tutorial does (the mask is ignored).
    AllPixels,
}

/// The loss in the given mode; see [`masked_loss`] and [`unmasked_loss`].
///
/// # Shapes
/// `pred`, `target`, `mask`: the same shape, e.g. `[b, 1, h, w]` → scalar.
pub fn depth_loss(pred: &Tensor, target: &Tensor, mask: &Tensor, mode: LossMode) -> Result<Tensor> {
    match mode {
        LossMode::ValidPixels => masked_loss(pred, target, mask),
        LossMode::AllPixels => {
            check_same_shape(pred, target, mask)?;
            unmasked_loss(pred, target)
        }
    }
}

/// What a network gives a loss: the prediction that validation scores, and any further
/// outputs the loss needs (a stereo network's disparities of both views at every scale).
#[derive(Debug, Clone)]
pub struct ModelOutput {
    /// The prediction of the target's shape, `[b, 1, h, w]`.
    pub pred: Tensor,
    /// Further outputs, in the order the network documents (empty for most).
    pub extra: Vec<Tensor>,
}

impl ModelOutput {
    /// A prediction with nothing else.
    pub fn single(pred: Tensor) -> Self {
        ModelOutput { pred, extra: Vec::new() }
    }
}

/// The loss a [`Trainer`](super::Trainer) minimises on a batch: a scalar from the prediction,
/// the target and the validity mask. The tutorial's loss ([`LossMode`]) is one; SiLog and the
/// scale-and-shift-invariant loss of a Depth Anything fine-tuning are others; the
/// self-supervised stereo loss reads the batch's images instead ([`Objective::batch_loss`]).
pub trait Objective {
    /// The batch's loss.
    ///
    /// # Shapes
    /// `pred`, `target`, `mask`: the same shape, e.g. `[b, 1, h, w]` → scalar.
    fn loss(&self, pred: &Tensor, target: &Tensor, mask: &Tensor) -> Result<Tensor>;

    /// The loss of `batch` from everything the network gave: by default
    /// [`loss`](Objective::loss) of the prediction against the batch's target and mask.
    fn batch_loss(&self, out: &ModelOutput, batch: &crate::data::Batch) -> Result<Tensor> {
        self.loss(&out.pred, &batch.targets, &batch.masks)
    }
}

impl Objective for LossMode {
    fn loss(&self, pred: &Tensor, target: &Tensor, mask: &Tensor) -> Result<Tensor> {
        depth_loss(pred, target, mask, *self)
    }
}

fn check_same_shape(pred: &Tensor, target: &Tensor, mask: &Tensor) -> Result<()> {
    if pred.dims() != target.dims() || pred.dims() != mask.dims() {
        return Err(Error::shape(
            "loss",
            format!("target and mask of the prediction's shape {:?}", pred.dims()),
            format!("target {:?} and mask {:?}", target.dims(), mask.dims()),
        ));
    }
    Ok(())
}

/// Huber (δ = 1) of a difference, elementwise.
fn huber(d: &Tensor) -> Result<Tensor> {
    let a = d.abs()?;
    let quadratic = (d.sqr()? * 0.5)?;
    let linear = ((&a * HUBER_DELTA)? - 0.5 * HUBER_DELTA * HUBER_DELTA)?;
    Ok(a.le(HUBER_DELTA)?.where_cond(&quadratic, &linear)?)
}

/// MSE + 0.1 × Huber(δ = 1), each averaged over the pixels where `mask > 0.5`.
///
/// Invalid pixels contribute nothing, not even NaN or infinite targets (they are selected away,
/// not multiplied by zero), and receive no gradient. A batch without any valid pixel gives a
/// loss of 0 (the count is clamped to 1).
///
/// # Shapes
/// `pred`, `target`, `mask` (any float or u8 dtype, non-zero = valid): the same shape → scalar.
pub fn masked_loss(pred: &Tensor, target: &Tensor, mask: &Tensor) -> Result<Tensor> {
    check_same_shape(pred, target, mask)?;
    let valid = mask.to_dtype(DType::F32)?.gt(0.5)?; // u8
    let zeros = pred.zeros_like()?;
    let d = valid.where_cond(&(pred - target.to_dtype(pred.dtype())?)?, &zeros)?;
    let count = valid.to_dtype(pred.dtype())?.sum_all()?.maximum(1.0)?;
    let mse = d.sqr()?.sum_all()?.div(&count)?;
    let hub = huber(&d)?.sum_all()?.div(&count)?;
    Ok((mse + (hub * HUBER_WEIGHT)?)?)
}

/// The tutorial's loss: MSE + 0.1 × Huber(δ = 1), each averaged over **all** pixels.
///
/// # Shapes
/// `pred`, `target`: the same shape → scalar.
pub fn unmasked_loss(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    if pred.dims() != target.dims() {
        return Err(Error::shape(
            "loss",
            format!("a target of the prediction's shape {:?}", pred.dims()),
            format!("{:?}", target.dims()),
        ));
    }
    let d = (pred - target.to_dtype(pred.dtype())?)?;
    let mse = d.sqr()?.mean_all()?;
    let hub = huber(&d)?.mean_all()?;
    Ok((mse + (hub * HUBER_WEIGHT)?)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::{Device, Var};

    fn t(v: &[f32]) -> Tensor {
        Tensor::from_slice(v, (1, 1, 1, v.len()), &Device::Cpu).unwrap()
    }

    #[test]
    fn hand_computed_values() {
        // d = [0.5, -2, 3 (masked), 1]: MSE over valid = (0.25 + 4 + 1) / 3 = 1.75;
        // Huber = (0.125 + 1.5 + 0.5) / 3 = 0.708333; loss = 1.75 + 0.0708333.
        let pred = t(&[1.5, 0.0, 3.0, 2.0]);
        let target = t(&[1.0, 2.0, f32::NAN, 1.0]);
        let mask = t(&[1.0, 1.0, 0.0, 1.0]);
        let l = masked_loss(&pred, &target, &mask).unwrap().to_scalar::<f32>().unwrap();
        assert!((l - (1.75 + 0.1 * 2.125 / 3.0)).abs() < 1e-6, "{l}");
        // Unmasked, with a finite garbage target at the invalid pixel.
        let target = t(&[1.0, 2.0, 0.0, 1.0]);
        let l = unmasked_loss(&pred, &target).unwrap().to_scalar::<f32>().unwrap();
        let expected = (0.25 + 4.0 + 9.0 + 1.0) / 4.0 + 0.1 * (0.125 + 1.5 + 2.5 + 0.5) / 4.0;
        assert!((l - expected).abs() < 1e-6, "{l}");
    }

    #[test]
    fn masked_pixels_get_no_gradient_even_with_nan_targets() {
        let pred = Var::from_tensor(&t(&[1.5, 0.0, 3.0])).unwrap();
        let target = t(&[1.0, 2.0, f32::NAN]);
        let mask = t(&[1.0, 1.0, 0.0]);
        let l = masked_loss(pred.as_tensor(), &target, &mask).unwrap();
        let g = l.backward().unwrap();
        let g = g.get(pred.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        // dL/dpred = (2d + 0.1 h'(d)) / n, n = 2: d = 0.5 -> (1 + 0.05)/2; d = -2 -> (-4 - 0.1)/2.
        assert!((g[0] - 0.525).abs() < 1e-6 && (g[1] + 2.05).abs() < 1e-6 && g[2] == 0.0, "{g:?}");
    }

    #[test]
    fn empty_mask_and_bad_shapes() {
        let pred = t(&[1.0, 2.0]);
        let l = masked_loss(&pred, &t(&[0.0, 0.0]), &t(&[0.0, 0.0]))
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(l, 0.0);
        assert!(masked_loss(&pred, &t(&[0.0]), &t(&[0.0])).is_err());
        assert!(depth_loss(&pred, &t(&[0.0, 1.0]), &t(&[1.0]), LossMode::AllPixels).is_err());
    }
}
