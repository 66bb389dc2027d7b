//! The self-supervised stereo losses of Monodepth (C. Godard, O. Mac Aodha, G. J. Brostow,
//! "Unsupervised Monocular Depth Estimation with Left-Right Consistency", CVPR 2017; the
//! released code, `mrharicot/monodepth` at b76bee4, `monodepth_model.py` and
//! `bilinear_sampler.py`, was read for the details): a network predicts the disparity of both
//! views from the left image alone, and is trained by how well each view, warped by it, rebuilds
//! the other. Where this follows or departs from the paper and the code: `docs/self-supervised.md`.
//!
//! # Units
//! Disparities are **fractions of the image width** at their own scale (Monodepth's: its
//! sampler shifts by `d · w` pixels), so one map means the same at every scale and resolution.
//! The left view's pixel `x` is seen in the right view at `x − d_L · w`; the right view's pixel
//! `x` in the left at `x + d_R · w`. Depth in metres: `Z = (f_x / W) · B / d`, with `f_x` in
//! pixels of a `W`-wide image (`data::StereoRig::depth_from_width_disparity`).
//!
//! # The loss, per scale `s` (downscaling factor `r`), summed over scales
//! `C_s = w_ap (C_ap^l + C_ap^r) + w_ds (C_ds^l + C_ds^r) / r + w_lr (C_lr^l + C_lr^r)` with
//! - appearance `C_ap^l = α · mean((1 − SSIM(I^l, Ĩ^l)) / 2) + (1 − α) · mean|I^l − Ĩ^l|`,
//!   `Ĩ^l = warp(I^r, −d^l)` (the right image sampled at `x − d^l w`), SSIM over 3 × 3 windows
//!   (the valid ones: `(h − 2)(w − 2)` per channel), clamped to `[0, 1]`, `C1 = 0.01²`,
//!   `C2 = 0.03²`, α = 0.85;
//! - smoothness `C_ds^l = mean|∂x d^l| e^{−mean_c |∂x I^l|} + mean|∂y d^l| e^{−mean_c |∂y I^l|}`
//!   (forward differences; each mean over its own map);
//! - left-right consistency `C_lr^l = mean|d^l − warp(d^r, −d^l)|`;
//! - and the same for the right view with `+d^r`. Weights: `w_ap = 1`, `w_ds = 0.1`, `w_lr = 1`.
//!
//! Images (in `[0, 1]`) are area-averaged to each disparity's size (integer factors). With
//! [`SelfSupWeights::full_res_scales`] (Monodepth2's multi-scale estimation) the appearance and
//! left-right terms of every scale are computed instead at the images' size, on the scale's
//! disparities resized bilinearly to it; the smoothness term stays at the scale's own size.
//! [`warp_horizontal`] is [`grid_sample`] with zeros outside the image and `align_corners`
//! (pixel centres at −1 and 1): exactly Monodepth's sampler, which pads the image with one
//! pixel of zeros and clamps the coordinate into that pad.

use candle::{DType, Tensor, D};

use crate::models::interp::resize_bilinear_half_pixel;
use crate::ops::{dssim3, grid_sample, GridPadding};
use crate::{Error, Result};

/// The loss's weights (defaults: the paper's).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SelfSupWeights {
    /// SSIM's share of the appearance term, α (0.85).
    pub alpha: f64,
    /// Weight of the appearance term, `α_ap` (1).
    pub appearance: f64,
    /// Weight of the smoothness term at full resolution, `α_ds` (0.1; divided by each scale's
    /// downscaling factor).
    pub smoothness: f64,
    /// Weight of the left-right consistency term, `α_lr` (1).
    pub left_right: f64,
    /// Smooth along y as well as x (true, the paper's Eq. 3); false reproduces the released
    /// code, whose loss averages only the x terms.
    pub smooth_y: bool,
    /// What the warps read outside the other image: zeros (Monodepth's sampler, the default)
    /// or the nearest border pixel (Monodepth2's `padding_mode="border"`). With zeros, a pixel
    /// whose match lies outside the other view is rebuilt best by a disparity of 0, which pulls
    /// the border bands of both views towards infinite depth (`docs/self-supervised.md`).
    pub padding: GridPadding,
    /// Score every scale at the input's size (false: each at its own, Monodepth's). True is
    /// Monodepth2's multi-scale estimation (Godard et al., ICCV 2019, §3.3): each coarser
    /// disparity is resized bilinearly (`align_corners = False`) to the images' size before the
    /// warps, so its appearance and left-right terms compare full-resolution images and maps;
    /// its smoothness stays at its own scale (also Monodepth2's).
    pub full_res_scales: bool,
}

impl Default for SelfSupWeights {
    fn default() -> Self {
        Self {
            alpha: 0.85,
            appearance: 1.0,
            smoothness: 0.1,
            left_right: 1.0,
            smooth_y: true,
            padding: GridPadding::Zeros,
            full_res_scales: false,
        }
    }
}

/// The loss and its terms, each a scalar tensor; `total` is the one to differentiate.
#[derive(Debug, Clone)]
pub struct StereoLoss {
    /// `w_ap · appearance + w_ds · smoothness + w_lr · left_right`.
    pub total: Tensor,
    /// `Σ_s (C_ap^l + C_ap^r)`, unweighted.
    pub appearance: Tensor,
    /// `Σ_s (C_ds^l + C_ds^r) / r_s`, unweighted.
    pub smoothness: Tensor,
    /// `Σ_s (C_lr^l + C_lr^r)`, unweighted.
    pub left_right: Tensor,
}

impl StereoLoss {
    /// The four values as f64, `[total, appearance, smoothness, left_right]`, for logging.
    ///
    /// # Errors
    /// On a failed copy from the device.
    pub fn values(&self) -> Result<[f64; 4]> {
        let v = |t: &Tensor| -> Result<f64> { Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?) };
        Ok([v(&self.total)?, v(&self.appearance)?, v(&self.smoothness)?, v(&self.left_right)?])
    }
}

/// `image` sampled along its rows at `x + shift · w` (bilinear, zeros outside): the other view
/// seen through a disparity (`shift = −d^l` rebuilds the left view from the right image).
///
/// # Shapes
/// `image` `[b, c, h, w]`, `shift` `[b, 1, h, w]` (fractions of the width); result
/// `[b, c, h, w]`.
///
/// # Errors
/// Shapes other than these (named in the error), sides below 2, dtypes other than f32/f64.
pub fn warp_horizontal(image: &Tensor, shift: &Tensor) -> Result<Tensor> {
    warp_horizontal_with(image, shift, GridPadding::Zeros)
}

/// [`warp_horizontal`] with `padding` outside the image (zeros: Monodepth's; border: the
/// nearest pixel of the row, Monodepth2's).
///
/// # Shapes
/// As [`warp_horizontal`].
///
/// # Errors
/// As [`warp_horizontal`].
pub fn warp_horizontal_with(
    image: &Tensor,
    shift: &Tensor,
    padding: GridPadding,
) -> Result<Tensor> {
    let op = "warp_horizontal";
    let (b, _, h, w) = image
        .dims4()
        .map_err(|_| Error::shape(op, "image [b, c, h, w]", format!("{:?}", image.dims())))?;
    if shift.dims() != [b, 1, h, w] || h < 2 || w < 2 {
        return Err(Error::shape(
            op,
            format!("shift [{b}, 1, {h}, {w}] for image {:?}, sides of at least 2", image.dims()),
            format!("{:?}", shift.dims()),
        ));
    }
    let dt = image.dtype();
    let dev = image.device();
    // Pixel x at 2x/(w − 1) − 1 (align_corners), made in f64 and rounded once.
    let base_x: Vec<f64> = (0..w).map(|x| 2.0 * x as f64 / (w - 1) as f64 - 1.0).collect();
    let base_y: Vec<f64> = (0..h).map(|y| 2.0 * y as f64 / (h - 1) as f64 - 1.0).collect();
    let base_x = Tensor::from_vec(base_x, (1, 1, w), dev)?.to_dtype(dt)?;
    let base_y = Tensor::from_vec(base_y, (1, h, 1), dev)?.to_dtype(dt)?;
    let gx =
        shift.squeeze(1)?.affine(2.0 * w as f64 / (w - 1) as f64, 0.0)?.broadcast_add(&base_x)?;
    let gy = base_y.broadcast_as((b, h, w))?;
    let grid = Tensor::stack(&[gx, gy.contiguous()?], D::Minus1)?;
    Ok(grid_sample(image, &grid, padding, true)?)
}

/// The loss of one batch (see the module docs).
///
/// # Shapes
/// `left`, `right`: `[b, c, h, w]` in `[0, 1]`. `disp_left[s]`, `disp_right[s]`:
/// `[b, 1, h / r_s, w / r_s]` for integer factors `r_s` (Monodepth: 1, 2, 4, 8), any order, at
/// least 3 × 3.
///
/// # Errors
/// An [`Error::Shape`] naming the shapes for anything else (no scales, left and right lists of
/// different lengths or shapes, a size that does not divide the image's), dtypes that differ or
/// are not f32/f64.
pub fn stereo_loss(
    left: &Tensor,
    right: &Tensor,
    disp_left: &[Tensor],
    disp_right: &[Tensor],
    weights: &SelfSupWeights,
) -> Result<StereoLoss> {
    let op = "stereo_loss";
    let (b, _, h, w) = left
        .dims4()
        .map_err(|_| Error::shape(op, "left image [b, c, h, w]", format!("{:?}", left.dims())))?;
    if right.dims() != left.dims() {
        return Err(Error::shape(
            op,
            format!("right image {:?} like the left", left.dims()),
            format!("{:?}", right.dims()),
        ));
    }
    if disp_left.is_empty() || disp_left.len() != disp_right.len() {
        return Err(Error::shape(
            op,
            "as many right disparities as left ones, at least one scale",
            format!("{} left, {} right", disp_left.len(), disp_right.len()),
        ));
    }
    let dt = left.dtype();
    let mut factors = Vec::with_capacity(disp_left.len());
    for (dl, dr) in disp_left.iter().zip(disp_right) {
        let bad = || {
            Error::shape(
                op,
                format!(
                    "left and right disparities [{b}, 1, {h}/r, {w}/r] for images {:?}, an \
                     integer r and sides of at least 3",
                    left.dims()
                ),
                format!("{:?} and {:?}", dl.dims(), dr.dims()),
            )
        };
        let &[db, 1, hs, ws] = dl.dims() else { return Err(bad()) };
        if dr.dims() != dl.dims() || db != b || hs < 3 || ws < 3 || h % hs != 0 {
            return Err(bad());
        }
        let r = h / hs;
        if ws * r != w {
            return Err(bad());
        }
        factors.push(r);
    }
    for t in [right].into_iter().chain(disp_left).chain(disp_right) {
        if t.dtype() != dt || !matches!(dt, DType::F32 | DType::F64) {
            return Err(Error::bad_input(format!(
                "{op}: images and disparities must all be f32 or all f64, got {:?} and {:?}",
                dt,
                t.dtype()
            )));
        }
    }
    let mut appearance = Vec::new();
    let mut smoothness = Vec::new();
    let mut left_right = Vec::new();
    for ((dl_s, dr_s), &r) in disp_left.iter().zip(disp_right).zip(&factors) {
        let (il_s, ir_s) = (area_downsample(left, r)?, area_downsample(right, r)?);
        // The maps and images the warps compare: the scale's own, or all at the input's size.
        let (dl, dr, il, ir) = if weights.full_res_scales && r > 1 {
            let up = |d: &Tensor| resize_bilinear_half_pixel(d, h, w);
            (up(dl_s)?, up(dr_s)?, left.clone(), right.clone())
        } else {
            (dl_s.clone(), dr_s.clone(), il_s.clone(), ir_s.clone())
        };
        let warp = |t: &Tensor, s: &Tensor| warp_horizontal_with(t, s, weights.padding);
        let left_est = warp(&ir, &dl.neg()?)?;
        let right_est = warp(&il, &dr)?;
        appearance.push(photometric(&left_est, &il, weights.alpha)?);
        appearance.push(photometric(&right_est, &ir, weights.alpha)?);
        let rs = 1.0 / r as f64;
        let smooth = |d: &Tensor, i: &Tensor| edge_aware_smoothness(d, i, weights.smooth_y);
        smoothness.push(smooth(dl_s, &il_s)?.affine(rs, 0.0)?);
        smoothness.push(smooth(dr_s, &ir_s)?.affine(rs, 0.0)?);
        let r_to_l = warp(&dr, &dl.neg()?)?;
        let l_to_r = warp(&dl, &dr)?;
        left_right.push((r_to_l - &dl)?.abs()?.mean_all()?);
        left_right.push((l_to_r - &dr)?.abs()?.mean_all()?);
    }
    let sum = |v: Vec<Tensor>| -> Result<Tensor> { Ok(Tensor::stack(&v, 0)?.sum_all()?) };
    let (appearance, smoothness, left_right) =
        (sum(appearance)?, sum(smoothness)?, sum(left_right)?);
    let total = ((appearance.affine(weights.appearance, 0.0)?
        + smoothness.affine(weights.smoothness, 0.0)?)?
        + left_right.affine(weights.left_right, 0.0)?)?;
    Ok(StereoLoss { total, appearance, smoothness, left_right })
}

/// The mean of each `r × r` block (TensorFlow's `resize_area` for an integer factor).
fn area_downsample(x: &Tensor, r: usize) -> Result<Tensor> {
    Ok(if r == 1 { x.clone() } else { x.avg_pool2d(r)? })
}

/// `α · mean(DSSIM) + (1 − α) · mean|est − target|`.
fn photometric(est: &Tensor, target: &Tensor, alpha: f64) -> Result<Tensor> {
    let d = dssim3(est, target)?.mean_all()?;
    let l1 = (est - target)?.abs()?.mean_all()?;
    Ok((d.affine(alpha, 0.0)? + l1.affine(1.0 - alpha, 0.0)?)?)
}

/// `mean|∂x d| e^{−mean_c |∂x I|}` (+ the same along y), forward differences.
fn edge_aware_smoothness(disp: &Tensor, image: &Tensor, along_y: bool) -> Result<Tensor> {
    let (_, _, h, w) = disp.dims4()?;
    let term = |axis: usize, n: usize| -> Result<Tensor> {
        let grad = |t: &Tensor| -> Result<Tensor> {
            Ok((t.narrow(axis, 0, n - 1)? - t.narrow(axis, 1, n - 1)?)?)
        };
        let edge = grad(image)?.abs()?.mean_keepdim(1)?.neg()?.exp()?;
        Ok((grad(disp)? * edge)?.abs()?.mean_all()?)
    };
    let x = term(3, w)?;
    Ok(if along_y { (x + term(2, h)?)? } else { x })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::Device;

    fn t(shape: &[usize], f: impl Fn(usize) -> f64) -> Tensor {
        let n: usize = shape.iter().product();
        Tensor::from_vec((0..n).map(f).collect::<Vec<_>>(), shape, &Device::Cpu).unwrap()
    }

    /// A right image that is the left one shifted by a constant disparity: the true disparity
    /// rebuilds it (away from the border the shift uncovers), a wrong one does not.
    #[test]
    fn the_true_disparity_rebuilds_the_other_view() {
        let (h, w, shift) = (6, 16, 3usize);
        let tex = |x: usize, y: usize| ((x * 7 + y * 3) % 11) as f64 / 10.0;
        let left = t(&[1, 1, h, w], |i| tex(i % w, i / w));
        let right = t(&[1, 1, h, w], |i| tex(i % w + shift, i / w));
        let d = |px: f64| t(&[1, 1, h, w], move |_| px / w as f64);
        let rebuilt = warp_horizontal(&right, &d(shift as f64).neg().unwrap()).unwrap();
        let err = (rebuilt - &left).unwrap().abs().unwrap().narrow(3, shift, w - shift).unwrap();
        assert!(err.max_all().unwrap().to_scalar::<f64>().unwrap() < 1e-12);
        let good = stereo_loss(&left, &right, &[d(3.0)], &[d(3.0)], &SelfSupWeights::default());
        let bad = stereo_loss(&left, &right, &[d(1.0)], &[d(1.0)], &SelfSupWeights::default());
        let (good, bad) = (good.unwrap().values().unwrap(), bad.unwrap().values().unwrap());
        assert!(bad[1] > 2.0 * good[1], "appearance {} (true) vs {} (wrong)", good[1], bad[1]);
        assert_eq!(good[2], 0.0, "a constant disparity is smooth");
    }

    /// The units and signs against the renderer: on a synthetic pair, the disparities made from
    /// each view's true depth (`fx·B/Z / w`) give a lower appearance term and total than the
    /// same maps scaled by 0.8 or 1.25.
    #[test]
    fn true_disparities_of_a_synthetic_pair_minimise_the_loss() {
        use crate::data::synth::{render_stereo_view, Render, StereoRig};
        use crate::data::Domain;
        let (w, h, b) = (64, 48, 0.3);
        let (l, r) = render_stereo_view(Domain::Indoors, 3, 4, 5, 0, 4, w, h, b).unwrap();
        let rig = StereoRig::new(b, w, h, "val");
        let image = |v: &Render| {
            let planar: Vec<f64> = (0..3)
                .flat_map(|c| (0..w * h).map(move |i| (c, i)))
                .map(|(c, i)| f64::from(v.rgb[i * 3 + c]) / 255.0)
                .collect();
            Tensor::from_vec(planar, (1, 3, h, w), &Device::Cpu).unwrap()
        };
        // Invalid pixels (sky, dropouts) take the median disparity.
        let disp =
            |v: &Render, scale: f64| {
                let mut d: Vec<f64> =
                    v.depth
                        .iter()
                        .zip(&v.mask)
                        .map(|(&z, &m)| {
                            if m > 0.0 {
                                f64::from(rig.disparity_px(z)) / w as f64
                            } else {
                                f64::NAN
                            }
                        })
                        .collect();
                let mut valid: Vec<f64> = d.iter().copied().filter(|x| x.is_finite()).collect();
                valid.sort_by(f64::total_cmp);
                let median = valid[valid.len() / 2];
                d.iter_mut().filter(|x| x.is_nan()).for_each(|x| *x = median);
                Tensor::from_vec(
                    d.iter().map(|x| x * scale).collect::<Vec<_>>(),
                    (1, 1, h, w),
                    &Device::Cpu,
                )
                .unwrap()
            };
        let (il, ir) = (image(&l), image(&r));
        let at = |scale: f64| {
            let (dl, dr) = (disp(&l, scale), disp(&r, scale));
            let loss = stereo_loss(&il, &ir, &[dl], &[dr], &SelfSupWeights::default()).unwrap();
            loss.values().unwrap()
        };
        let (truth, short, long) = (at(1.0), at(0.8), at(1.25));
        // Measured: appearance 0.166 (true), 0.242 (× 0.8), 0.274 (× 1.25); the totals too.
        for k in [0, 1] {
            assert!(truth[k] < short[k] && truth[k] < long[k], "{truth:?} {short:?} {long:?}");
        }
    }

    /// With `full_res_scales` a coarse scale's appearance and left-right terms are those of
    /// its disparities resized to the images' size and scored there; its smoothness is the
    /// coarse map's own.
    #[test]
    fn full_res_scales_score_the_resized_disparities_at_the_images_size() {
        let (h, w) = (8, 12);
        let tex = |i: usize| ((i * 7 + (i / w) * 3) % 11) as f64 / 10.0;
        let left = t(&[1, 3, h, w], tex);
        let right = t(&[1, 3, h, w], |i| tex(i + 2));
        let coarse =
            |k: usize| t(&[1, 1, h / 2, w / 2], move |i| 0.05 + 0.01 * ((i * k) % 5) as f64);
        let (dl, dr) = (coarse(3), coarse(7));
        let full = SelfSupWeights { full_res_scales: true, ..SelfSupWeights::default() };
        let own = SelfSupWeights::default();
        let got =
            stereo_loss(&left, &right, std::slice::from_ref(&dl), std::slice::from_ref(&dr), &full)
                .unwrap();
        let up = |d: &Tensor| resize_bilinear_half_pixel(d, h, w).unwrap();
        let at_full = stereo_loss(&left, &right, &[up(&dl)], &[up(&dr)], &own).unwrap();
        let at_own = stereo_loss(&left, &right, &[dl], &[dr], &own).unwrap();
        let (got, at_full, at_own) =
            (got.values().unwrap(), at_full.values().unwrap(), at_own.values().unwrap());
        assert_eq!((got[1], got[3]), (at_full[1], at_full[3]), "appearance, left-right");
        assert_eq!(got[2], at_own[2], "smoothness at the coarse scale");
        assert_ne!(got[1], at_own[1]);
    }

    #[test]
    fn bad_shapes_are_errors_naming_them() {
        let img = t(&[2, 3, 8, 12], |_| 0.5);
        let d = |s: &[usize]| t(s, |_| 0.1);
        let w = SelfSupWeights::default();
        let cases: Vec<(Tensor, Vec<Tensor>, Vec<Tensor>, &str)> = vec![
            (img.clone(), vec![d(&[2, 1, 8, 12])], vec![], "0 right"),
            (img.clone(), vec![d(&[2, 1, 8, 11])], vec![d(&[2, 1, 8, 11])], "[2, 1, 8, 11]"),
            (img.clone(), vec![d(&[2, 1, 4, 4])], vec![d(&[2, 1, 4, 4])], "[2, 1, 4, 4]"),
            (img.clone(), vec![d(&[2, 2, 8, 12])], vec![d(&[2, 2, 8, 12])], "[2, 2, 8, 12]"),
            (img.clone(), vec![d(&[2, 1, 2, 3])], vec![d(&[2, 1, 2, 3])], "[2, 1, 2, 3]"),
            (d(&[2, 3, 8, 10]), vec![d(&[2, 1, 8, 12])], vec![d(&[2, 1, 8, 12])], "[2, 3, 8, 10]"),
        ];
        for (right, dl, dr, shown) in cases {
            let e = stereo_loss(&img, &right, &dl, &dr, &w).unwrap_err().to_string();
            assert!(e.contains(shown), "{e}");
        }
        let e = warp_horizontal(&img, &d(&[2, 1, 8, 11])).unwrap_err().to_string();
        assert!(e.contains("[2, 1, 8, 11]"), "{e}");
    }
}
