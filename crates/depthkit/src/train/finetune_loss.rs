//! The losses of Depth Anything fine-tuning: the scale-invariant log loss of the official metric
//! recipe ([`SiLog`]) and the scale-and-shift-invariant disparity loss of MiDaS for relative
//! models ([`Ssi`]). Both score the pixels that are valid and whose depth lies in
//! `[min_depth, max_depth]`; targets are depth in metres.
//!
//! Upstream: `metric_depth/util/loss.py` and `metric_depth/train.py` of Depth-Anything-V2
//! (a561b84) for SiLog and its mask; Ranftl et al., "Towards Robust Monocular Depth Estimation"
//! (MiDaS, TPAMI 2020), §5–6 and the training loss its authors published, for SSI. Where depthkit
//! departs is in `docs/fine-tuning.md`.

use candle::{DType, Tensor, D};
use serde::{Deserialize, Serialize};

use super::loss::Objective;
use crate::{Error, Result};

/// The pixels a loss scores: `mask > 0.5` and `min ≤ target ≤ max` (NaN targets fail both), as
/// 0/1 in the prediction's dtype.
fn scored(pred: &Tensor, target: &Tensor, mask: &Tensor, min: f64, max: f64) -> Result<Tensor> {
    if pred.dims() != target.dims() || pred.dims() != mask.dims() {
        return Err(Error::shape(
            "fine-tuning loss",
            format!("target and mask of the prediction's shape {:?}", pred.dims()),
            format!("target {:?} and mask {:?}", target.dims(), mask.dims()),
        ));
    }
    let t = target.to_dtype(pred.dtype())?;
    let m = mask.to_dtype(pred.dtype())?.gt(0.5)?;
    let in_range = t.ge(min)?.mul(&t.le(max)?)?;
    Ok(m.mul(&in_range)?.to_dtype(pred.dtype())?)
}

/// The scale-invariant log loss of the official metric recipe:
/// `sqrt(mean(d²) − λ·mean(d)²)`, `d = ln(target) − ln(pred)`, over the scored pixels of the
/// whole batch (not per image).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SiLog {
    /// λ (0.5 upstream).
    pub lambda: f64,
    /// Smallest scored depth (0.001 upstream).
    pub min_depth: f64,
    /// Largest scored depth (the model's `max_depth`, 20 upstream for Hypersim).
    pub max_depth: f64,
}

impl Objective for SiLog {
    /// # Shapes
    /// `pred` (metres, positive), `target` (metres), `mask`: the same shape → scalar. A batch
    /// without a scored pixel gives 0.
    fn loss(&self, pred: &Tensor, target: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let m = scored(pred, target, mask, self.min_depth, self.max_depth)?;
        let ones = pred.ones_like()?;
        let keep = m.gt(0.5)?;
        // Unscored pixels take ln 1 − ln 1 = 0 and no gradient, whatever their values.
        let t = keep.where_cond(&target.to_dtype(pred.dtype())?, &ones)?;
        let p = keep.where_cond(pred, &ones)?;
        let d = (t.log()? - p.log()?)?;
        let n = m.sum_all()?;
        if n.to_dtype(DType::F64)?.to_scalar::<f64>()? == 0.0 {
            return Ok(pred.zeros_like()?.sum_all()?);
        }
        let mean_sq = d.sqr()?.sum_all()?.div(&n)?;
        let mean = d.sum_all()?.div(&n)?;
        Ok((mean_sq - (mean.sqr()? * self.lambda)?)?.sqrt()?)
    }
}

/// The scale-and-shift-invariant loss of MiDaS for relative (disparity) models: per image, the
/// least-squares scale `s` and shift `t` that bring the prediction onto the target disparity
/// `1 / depth` on the scored pixels (closed form, differentiated through), then the absolute
/// residuals `|s·pred + t − 1/depth|`, optionally without each image's largest `trim` fraction,
/// summed over the batch and divided by the batch's scored pixels; plus, with
/// `gradient_weight > 0`, MiDaS's multi-scale gradient matching term on the aligned residual
/// (4 scales, each halving the resolution by taking every other pixel).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Ssi {
    /// Fraction of each image's largest residuals left out (0 = plain; MiDaS trims 0.2).
    pub trim: f64,
    /// Weight α of the gradient matching term (0 = off; MiDaS uses 0.5).
    pub gradient_weight: f64,
    /// Smallest scored depth.
    pub min_depth: f64,
    /// Largest scored depth.
    pub max_depth: f64,
}

/// Scales of the gradient matching term.
pub const GRADIENT_SCALES: usize = 4;

impl Ssi {
    /// The per-image aligned prediction `s·pred + t`, the target disparity (0 where unscored)
    /// and the scored mask.
    ///
    /// # Shapes
    /// `[b, 1, h, w]` (or any `[b, …]`) in, the same shapes out.
    pub fn align(
        &self,
        pred: &Tensor,
        target: &Tensor,
        mask: &Tensor,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let m = scored(pred, target, mask, self.min_depth, self.max_depth)?;
        let keep = m.gt(0.5)?;
        let ones = pred.ones_like()?;
        let disp = keep.where_cond(&target.to_dtype(pred.dtype())?, &ones)?.recip()?.mul(&m)?;
        let b = pred.dim(0)?;
        let flat = |t: &Tensor| t.reshape((b, ()));
        let (p, y, mf) = (flat(pred)?, flat(&disp)?, flat(&m)?);
        let pm = p.mul(&mf)?;
        let a00 = pm.mul(&p)?.sum_keepdim(1)?;
        let a01 = pm.sum_keepdim(1)?;
        let a11 = mf.sum_keepdim(1)?;
        let b0 = pm.mul(&y)?.sum_keepdim(1)?;
        let b1 = y.sum_keepdim(1)?;
        let det = (a00.mul(&a11)? - a01.sqr()?)?;
        // A constant prediction (or fewer than two scored pixels) has no fit: s = t = 0, as
        // MiDaS leaves them.
        let ok = det.gt(0.0)?;
        let det_safe = ok.where_cond(&det, &det.ones_like()?)?;
        let zero = det.zeros_like()?;
        let s = ok.where_cond(&((a11.mul(&b0)? - a01.mul(&b1)?)?.div(&det_safe))?, &zero)?;
        let t = ok.where_cond(&((a00.mul(&b1)? - a01.mul(&b0)?)?.div(&det_safe))?, &zero)?;
        let aligned = p.broadcast_mul(&s)?.broadcast_add(&t)?.reshape(pred.shape())?;
        Ok((aligned, disp, m))
    }
}

impl Objective for Ssi {
    /// # Shapes
    /// `pred` (disparity-like), `target` (metres), `mask`: `[b, 1, h, w]` → scalar.
    fn loss(&self, pred: &Tensor, target: &Tensor, mask: &Tensor) -> Result<Tensor> {
        if pred.rank() != 4 {
            return Err(Error::shape("SSI loss", "[b, 1, h, w]", format!("{:?}", pred.dims())));
        }
        let (aligned, disp, m) = self.align(pred, target, mask)?;
        let residual = (aligned - &disp)?.mul(&m)?;
        let abs = residual.abs()?;
        let kept = if self.trim > 0.0 { trimmed_mask(&abs, &m, self.trim)? } else { m.clone() };
        let count = kept.sum_all()?.maximum(1.0)?;
        let data = abs.mul(&kept)?.sum_all()?.div(&count)?;
        if self.gradient_weight <= 0.0 {
            return Ok(data);
        }
        let reg = gradient_matching(&residual, &m)?;
        Ok((data + (reg * self.gradient_weight)?)?)
    }
}

/// 0/1 of the scored pixels kept after leaving out each image's largest `trim` fraction of
/// `abs` (computed on values, so the choice carries no gradient).
fn trimmed_mask(abs: &Tensor, m: &Tensor, trim: f64) -> Result<Tensor> {
    let (b, shape) = (abs.dim(0)?, abs.shape().clone());
    let a = abs.to_dtype(DType::F32)?.reshape((b, ()))?.to_vec2::<f32>()?;
    let mv = m.to_dtype(DType::F32)?.reshape((b, ()))?.to_vec2::<f32>()?;
    let mut out = Vec::with_capacity(a.len() * a.first().map_or(0, Vec::len));
    for (row, mrow) in a.iter().zip(&mv) {
        let mut vals: Vec<f32> =
            row.iter().zip(mrow).filter(|(_, &k)| k > 0.5).map(|(&v, _)| v).collect();
        let n = vals.len();
        let keep = n - ((n as f64 * trim).floor() as usize).min(n);
        // The kept residuals are those below the keep-th smallest, ties broken by position.
        let threshold = if keep == 0 {
            f32::NEG_INFINITY
        } else {
            let (_, t, _) = vals.select_nth_unstable_by(keep - 1, f32::total_cmp);
            *t
        };
        let mut left = keep;
        for (&v, &k) in row.iter().zip(mrow) {
            let take = k > 0.5 && left > 0 && v.total_cmp(&threshold).is_le();
            if take {
                left -= 1;
            }
            out.push(if take { 1f32 } else { 0.0 });
        }
    }
    Ok(Tensor::from_vec(out, shape, abs.device())?.to_dtype(abs.dtype())?)
}

/// MiDaS's gradient matching: at each of [`GRADIENT_SCALES`] scales (every `2^k`-th pixel),
/// `Σ |∂x r| + |∂y r|` over neighbour pairs that are both scored, summed over the batch and
/// the scales' terms each divided by the scale's scored pixels.
///
/// # Shapes
/// `residual`, `m`: `[b, 1, h, w]` → scalar.
fn gradient_matching(residual: &Tensor, m: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = residual.dims4()?;
    let dev = residual.device();
    let mut total: Option<Tensor> = None;
    for k in 0..GRADIENT_SCALES {
        let step = 1usize << k;
        let (r, mk) = if step == 1 {
            (residual.clone(), m.clone())
        } else {
            let rows = Tensor::arange_step(0u32, h as u32, step as u32, dev)?;
            let cols = Tensor::arange_step(0u32, w as u32, step as u32, dev)?;
            let pick = |t: &Tensor| -> Result<Tensor> {
                Ok(t.index_select(&rows, 2)?.index_select(&cols, 3)?)
            };
            (pick(residual)?, pick(m)?)
        };
        let (_, _, hs, ws) = r.dims4()?;
        let n = mk.sum_all()?.maximum(1.0)?;
        let mut term = r.zeros_like()?.sum_all()?;
        if ws > 1 {
            let gx = (r.narrow(D::Minus1, 1, ws - 1)? - r.narrow(D::Minus1, 0, ws - 1)?)?.abs()?;
            let mx = mk.narrow(D::Minus1, 1, ws - 1)?.mul(&mk.narrow(D::Minus1, 0, ws - 1)?)?;
            term = (term + gx.mul(&mx)?.sum_all()?)?;
        }
        if hs > 1 {
            let gy = (r.narrow(2, 1, hs - 1)? - r.narrow(2, 0, hs - 1)?)?.abs()?;
            let my = mk.narrow(2, 1, hs - 1)?.mul(&mk.narrow(2, 0, hs - 1)?)?;
            term = (term + gy.mul(&my)?.sum_all()?)?;
        }
        let term = term.div(&n)?;
        total = Some(match total {
            Some(t) => (t + term)?,
            None => term,
        });
    }
    total.ok_or_else(|| Error::bad_input("gradient matching: no scale"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::{Device, Var};

    fn t(v: &[f64], w: usize) -> Tensor {
        Tensor::from_slice(v, (1, 1, v.len() / w, w), &Device::Cpu).unwrap()
    }

    #[test]
    fn silog_by_hand_and_its_mask() {
        // Scored: target 2, 4 (pred 1, 4); out of range: 30 > max 20; masked: 7.
        let pred = t(&[1.0, 4.0, 5.0, 3.0], 4);
        let target = t(&[2.0, 4.0, 30.0, 7.0], 4);
        let mask = t(&[1.0, 1.0, 1.0, 0.0], 4);
        let l = SiLog { lambda: 0.5, min_depth: 0.001, max_depth: 20.0 };
        let got = l.loss(&pred, &target, &mask).unwrap().to_scalar::<f64>().unwrap();
        let d = [2f64.ln(), 0.0];
        let want = ((d[0] * d[0] + d[1] * d[1]) / 2.0 - 0.5 * ((d[0] + d[1]) / 2.0).powi(2)).sqrt();
        assert!((got - want).abs() < 1e-15, "{got} vs {want}");
        // No scored pixel: 0, not NaN.
        let none = l.loss(&pred, &target, &pred.zeros_like().unwrap()).unwrap();
        assert_eq!(none.to_scalar::<f64>().unwrap(), 0.0);
        assert!(l.loss(&pred, &t(&[1.0, 2.0], 2), &mask).is_err());
    }

    #[test]
    fn ssi_is_invariant_to_scale_and_shift_and_fits_by_least_squares() {
        let depth = [1.0, 2.0, 4.0, 5.0, 8.0, 10.0];
        let target = t(&depth, 3);
        let mask = t(&[1.0; 6], 3);
        let disp: Vec<f64> = depth.iter().map(|d| 1.0 / d).collect();
        let l = Ssi { trim: 0.0, gradient_weight: 0.5, min_depth: 0.001, max_depth: 20.0 };
        // An affine map of the true disparity scores 0.
        let pred = t(&disp.iter().map(|d| 3.0 * d - 7.0).collect::<Vec<_>>(), 3);
        let got = l.loss(&pred, &target, &mask).unwrap().to_scalar::<f64>().unwrap();
        assert!(got.abs() < 1e-14, "{got}");
        // Otherwise: the residual of the normal equations' solution, by hand.
        let p = [0.3, 0.1, 0.5, 0.2, 0.9, 0.4];
        let (n, sp, spp) = (6.0, p.iter().sum::<f64>(), p.iter().map(|x| x * x).sum::<f64>());
        let (sy, spy) =
            (disp.iter().sum::<f64>(), p.iter().zip(&disp).map(|(a, b)| a * b).sum::<f64>());
        let det = spp * n - sp * sp;
        let (s, sh) = ((n * spy - sp * sy) / det, (spp * sy - sp * spy) / det);
        let r: Vec<f64> = p.iter().zip(&disp).map(|(x, y)| s * x + sh - y).collect();
        let plain = Ssi { gradient_weight: 0.0, ..l };
        let got = plain.loss(&t(&p, 3), &target, &mask).unwrap().to_scalar::<f64>().unwrap();
        let want = r.iter().map(|v| v.abs()).sum::<f64>() / 6.0;
        assert!((got - want).abs() < 1e-15, "{got} vs {want}");
        // Trimmed by a third: the two largest residuals are left out.
        let trimmed = Ssi { trim: 1.0 / 3.0, ..plain };
        let got = trimmed.loss(&t(&p, 3), &target, &mask).unwrap().to_scalar::<f64>().unwrap();
        let mut a: Vec<f64> = r.iter().map(|v| v.abs()).collect();
        a.sort_by(f64::total_cmp);
        let want = a[..4].iter().sum::<f64>() / 4.0;
        assert!((got - want).abs() < 1e-15, "{got} vs {want}");
        // With gradient matching, at scale 1 on a 2×3 grid: 4 horizontal and 3 vertical pairs.
        let got = l.loss(&t(&p, 3), &target, &mask).unwrap().to_scalar::<f64>().unwrap();
        let g1: f64 = [(0, 1), (1, 2), (3, 4), (4, 5), (0, 3), (1, 4), (2, 5)]
            .iter()
            .map(|&(i, j)| (r[j] - r[i]).abs())
            .sum::<f64>()
            / 6.0;
        // Scale 2 keeps pixels 0 and 2 (one row): one horizontal pair; scales 4, 8 one pixel.
        let g2 = (r[2] - r[0]).abs() / 2.0;
        let want = r.iter().map(|v| v.abs()).sum::<f64>() / 6.0 + 0.5 * (g1 + g2);
        assert!((got - want).abs() < 1e-14, "{got} vs {want}");
    }

    #[test]
    fn ssi_gradient_matches_central_differences() {
        let p0 = [0.3, 0.1, 0.5, 0.2, 0.9, 0.4, 0.7, 0.6, 0.05, 0.8, 0.35, 0.15];
        let depth = [1.0, 2.0, 4.0, 5.0, 8.0, 10.0, 3.0, 30.0, 2.5, 1.5, 6.0, 9.0];
        let mask = [1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0];
        let l = Ssi { trim: 0.0, gradient_weight: 0.5, min_depth: 0.001, max_depth: 20.0 };
        let f = |p: &[f64]| -> f64 {
            l.loss(&t(p, 4), &t(&depth, 4), &t(&mask, 4)).unwrap().to_scalar::<f64>().unwrap()
        };
        let var = Var::from_tensor(&t(&p0, 4)).unwrap();
        let loss = l.loss(var.as_tensor(), &t(&depth, 4), &t(&mask, 4)).unwrap();
        let g = loss.backward().unwrap();
        let g = g.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        for i in 0..p0.len() {
            let (mut a, mut b) = (p0, p0);
            a[i] += 1e-6;
            b[i] -= 1e-6;
            let num = (f(&a) - f(&b)) / 2e-6;
            assert!((num - g[i]).abs() < 1e-7, "pixel {i}: {num} vs {}", g[i]);
        }
        // Unscored pixels (masked, out of range) get no gradient.
        assert_eq!((g[4], g[7]), (0.0, 0.0));
    }
}
