//! Self-supervised training from rectified stereo pairs (`depthkit train --supervision
//! stereo`), after Monodepth: the [`Parts`] (the U-Net with disparity heads,
//! [`DisparityUNet`], and [`stereo_loss`]), the rig read from the dataset's `stereo.json`, and
//! the pairing of each left view with its right view.
//!
//! Only the image pairs reach the loss. The training loader opens no depth file
//! ([`TargetKind::Stereo`](crate::data::TargetKind) without depth); the validation loader
//! reads the left view's depth for the reported metrics only ([`Scoring::StereoDisparity`]:
//! disparity to metres through the rig, no alignment). The best checkpoint is the one with the
//! lowest validation *loss*, the self-supervised one, so depth does not choose the model
//! either.

use std::path::{Path, PathBuf};

use candle::{DType, Device, Tensor};
use candle_nn::VarMap;

use super::checkpoint::Extras;
use super::config::{StereoTrainConfig, TrainConfig};
use super::init::trainable_var_builder;
use super::loss::{ModelOutput, Objective};
use super::metrics::Scoring;
use super::optim::Adam;
use super::parts::{check_all_used, Parts, TrainModel};
use super::progress::Progress;
use super::trainable_vars;
use crate::data::synth::{RIGHT_DIR, STEREO_FILE};
use crate::data::{Batch, Sample, StereoRig};
use crate::models::disparity::DisparityUNet;
use crate::stereo::{stereo_loss, SelfSupWeights};
use crate::{Error, Result};

/// The disparity network as a [`TrainModel`]: the prediction is the left view's disparity at
/// full resolution, the extra outputs every scale's `[b, 2, h / r, w / r]` (left, right).
struct StereoNet {
    model: DisparityUNet,
}

impl TrainModel for StereoNet {
    fn forward_t(&self, images: &Tensor, train: bool) -> Result<Tensor> {
        self.model.left_disparity(images, train)
    }

    fn forward_output(&self, images: &Tensor, train: bool) -> Result<ModelOutput> {
        let extra = self.model.forward_t(images, train)?;
        let pred = extra[0].narrow(1, 0, 1)?;
        Ok(ModelOutput { pred, extra })
    }
}

/// Monodepth's loss ([`stereo_loss`]) on a batch of stereo pairs.
#[derive(Debug, Clone, Copy)]
pub struct StereoObjective {
    /// The loss's weights.
    pub weights: SelfSupWeights,
}

impl Objective for StereoObjective {
    fn loss(&self, _pred: &Tensor, _target: &Tensor, _mask: &Tensor) -> Result<Tensor> {
        Err(Error::bad_input(
            "the stereo loss reads the image pairs, not a depth target (Objective::batch_loss)",
        ))
    }

    fn batch_loss(&self, out: &ModelOutput, batch: &Batch) -> Result<Tensor> {
        let right = batch
            .right
            .as_ref()
            .ok_or_else(|| Error::bad_input("the stereo loss needs batches with right views"))?;
        let left_disp =
            out.extra.iter().map(|d| Ok(d.narrow(1, 0, 1)?)).collect::<Result<Vec<_>>>()?;
        let right_disp =
            out.extra.iter().map(|d| Ok(d.narrow(1, 1, 1)?)).collect::<Result<Vec<_>>>()?;
        Ok(stereo_loss(&batch.images, right, &left_disp, &right_disp, &self.weights)?.total)
    }
}

/// The parts of a stereo run: the disparity U-Net (its encoder from `config.pretrained` on a
/// fresh run, as the depth U-Net's), Monodepth's loss and Keras Adam.
///
/// # Errors
/// As [`Parts::build`]; a configuration whose rig has not been read
/// ([`with_rig`]).
pub fn build_parts(
    config: &TrainConfig,
    st: &StereoTrainConfig,
    device: &Device,
    fresh: bool,
    pretrained_file: Option<PathBuf>,
    progress: &mut dyn Progress,
) -> Result<Parts> {
    let k = st.depth_per_inverse_disparity().ok_or_else(|| {
        Error::bad_input("the stereo rig (baseline, focal length) has not been read")
    })?;
    let (source, pretrained_file) =
        Parts::encoder_source(config, fresh, pretrained_file, progress)?;
    let varmap = VarMap::new();
    let (vb, report) = trainable_var_builder(&varmap, source.clone(), DType::F32, device);
    let model = DisparityUNet::new(config.model, st.scales, st.max_disp, vb)?
        .with_decoder_elu(st.decoder_elu);
    check_all_used(config, &source, &report, pretrained_file.as_deref())?;
    let optimizer = Adam::new(trainable_vars(&varmap)?, config.adam)?;
    Ok(Parts {
        varmap,
        model: Box::new(StereoNet { model }),
        objective: Box::new(StereoObjective { weights: st.weights() }),
        optimizer: Box::new(optimizer),
        pretrained_file,
        scoring: Scoring::StereoDisparity { depth_per_inverse_disparity: k },
        extras: Extras::default(),
    })
}

/// `config` with its stereo rig from `<data>/stereo.json` (a configuration without `stereo`
/// unchanged). A rig already recorded (a resumed run) must be the file's.
///
/// # Errors
/// No `stereo.json` or no `right/` folder in the dataset root, an unreadable rig, or one that
/// differs from the recorded rig: each naming the file.
pub fn with_rig(config: &TrainConfig) -> Result<TrainConfig> {
    let Some(st) = &config.stereo else { return Ok(config.clone()) };
    let root = &config.data;
    let file = root.join(STEREO_FILE);
    if !file.is_file() {
        return Err(Error::dataset(
            &file,
            format!(
                "--supervision stereo needs a stereo dataset: {} has no {STEREO_FILE} (the \
                 rig's baseline and focal length) at its root; make one with `depthkit synth \
                 --stereo BASELINE_M` and pass its root folder",
                root.display()
            ),
        ));
    }
    let right = root.join(RIGHT_DIR);
    if !right.is_dir() {
        return Err(Error::dataset(
            &right,
            format!(
                "--supervision stereo needs the right views in {} (the same relative paths and \
                 names as the left views)",
                right.display()
            ),
        ));
    }
    let rig = StereoRig::read(&file)?;
    // The file's decimal values (f32 in the rig), not their binary widening: 0.1, not 0.10000000149.
    let widen = |v: f32| v.to_string().parse::<f64>().unwrap_or(f64::from(v));
    let read = StereoTrainConfig {
        baseline_m: widen(rig.baseline_m),
        fx: widen(rig.fx),
        rig_width: rig.width,
        ..st.clone()
    };
    let recorded = st.baseline_m > 0.0 || st.fx > 0.0 || st.rig_width > 0;
    if recorded
        && (st.baseline_m, st.fx, st.rig_width) != (read.baseline_m, read.fx, read.rig_width)
    {
        return Err(Error::dataset(
            &file,
            format!(
                "the rig is baseline {} m, fx {} px at width {}, the run's is {} m, {} px at {}",
                read.baseline_m, read.fx, read.rig_width, st.baseline_m, st.fx, st.rig_width
            ),
        ));
    }
    Ok(TrainConfig { stereo: Some(read), ..config.clone() })
}

/// The right view of each sample: `<root>/right/<the left image's path below root>`.
///
/// # Errors
/// A sample outside `root`, or missing right views (how many, and the first).
pub fn right_views(root: &Path, samples: &[Sample]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::with_capacity(samples.len());
    let mut missing = Vec::new();
    for s in samples {
        let rel = s.image.strip_prefix(root).map_err(|_| {
            Error::dataset(
                &s.image,
                format!("the image is not below the dataset {}", root.display()),
            )
        })?;
        let right = root.join(RIGHT_DIR).join(rel);
        if !right.is_file() {
            missing.push(right.clone());
        }
        out.push(right);
    }
    if let Some(first) = missing.first() {
        return Err(Error::dataset(
            first,
            format!(
                "{} of the {} left views have no right view (the first is missing: {}); every \
                 left image needs its pair at the same path below right/",
                missing.len(),
                samples.len(),
                first.display()
            ),
        ));
    }
    Ok(out)
}

/// Checks every pair's size from the file headers: the left and right views equal, and the
/// rig's (its focal length is in pixels of those images).
///
/// # Errors
/// The first pair that differs, or an unreadable header, naming the file.
pub fn check_pair_sizes(
    samples: &[Sample],
    right: &[PathBuf],
    rig: &StereoTrainConfig,
) -> Result<()> {
    let dims = |p: &Path| {
        image::image_dimensions(p)
            .map_err(|e| Error::dataset(p, format!("cannot read the image: {e}")))
    };
    for (s, r) in samples.iter().zip(right) {
        let (lw, lh) = dims(&s.image)?;
        let (rw, rh) = dims(r)?;
        if (lw, lh) != (rw, rh) {
            return Err(Error::dataset(
                r,
                format!(
                    "the right view is {rw}×{rh} but its left view {} is {lw}×{lh}; a rectified \
                     pair has one size",
                    s.image.display()
                ),
            ));
        }
        if lw as usize != rig.rig_width {
            return Err(Error::dataset(
                &s.image,
                format!(
                    "the image is {lw} pixels wide but {STEREO_FILE}'s focal length is for {}-pixel \
                     images",
                    rig.rig_width
                ),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{
        generate_stereo, DiodeIndex, Domain, Loader, LoaderConfig, PreprocessConfig, SynthConfig,
        TargetKind,
    };

    /// The training loader of a stereo run opens no depth file: with every depth file made
    /// unreadable it still delivers every pair, while the validation loader (which reads depth
    /// for the metrics) skips them all.
    #[test]
    fn the_training_pairs_are_loaded_without_depth() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("data");
        let cfg = SynthConfig {
            out: root.clone(),
            split: "train".into(),
            domains: vec![Domain::Indoors],
            scenes: 1,
            scans_per_scene: 1,
            images_per_scan: 3,
            width: 32,
            height: 24,
            seed: 5,
        };
        generate_stereo(&cfg, 0.1).unwrap();
        let (index, _) = DiodeIndex::scan(&root).unwrap();
        let samples = index.samples().to_vec();
        for s in &samples {
            std::fs::write(&s.depth, b"not a depth map").unwrap();
        }
        let right = right_views(&root, &samples).unwrap();
        let base = LoaderConfig {
            batch_size: 3,
            preprocess: PreprocessConfig { height: 32, width: 32 },
            workers: 1,
            flip: true,
            target: TargetKind::Stereo { depth: false },
            ..LoaderConfig::default()
        };
        let train =
            Loader::with_right_views(samples.clone(), right.clone(), base.clone(), &Device::Cpu)
                .unwrap();
        let mut it = train.epoch(0);
        let batch = it.next().unwrap().unwrap();
        assert!(it.skipped().is_empty(), "{:?}", it.skipped());
        assert_eq!(batch.right.as_ref().unwrap().dims(), &[3, 3, 32, 32]);
        assert_eq!(batch.masks.sum_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
        drop(it);
        let val_cfg = LoaderConfig { target: TargetKind::Stereo { depth: true }, ..base };
        let val = Loader::with_right_views(samples, right, val_cfg, &Device::Cpu).unwrap();
        let mut it = val.epoch(0);
        assert!(it.next().is_none());
        assert_eq!(it.skipped().len(), 3, "the depth files are read for validation");
    }
}
