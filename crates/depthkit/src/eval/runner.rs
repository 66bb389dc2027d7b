//! Running an evaluation over a DIODE tree: which images (the subset and domains), where the
//! predictions come from (a model or saved `.npy` files), and the stream of [`EvalSample`]s that
//! [`evaluate`] scores. This is `depthkit eval` minus the printing.
//!
//! ```no_run
//! use depthkit::eval::runner::{self, Selection, SourceSpec, Subset};
//! use depthkit::eval::{EvalOptions, PredKind};
//!
//! # fn main() -> depthkit::Result<()> {
//! let spec = SourceSpec::PredDir { dir: "preds".into(), kind: PredKind::Disparity };
//! let source = runner::open_source(&spec)?;
//! let selection = Selection { subset: Subset::Val, ..Selection::default() };
//! let (samples, _warnings) = runner::select_samples("data/diode".as_ref(), &selection)?;
//! let report = runner::evaluate_source(&samples, source.as_ref(), &EvalOptions::new("data/diode"), |_| {})?;
//! println!("{}", report.format_table());
//! # Ok(())
//! # }
//! ```
//!
//! # Which images
//! [`select_samples`] scans the tree exactly as training does: [`DiodeIndex::scan_with`] with
//! the seed (all domains, each domain sorted and shuffled), then for `train`/`val` the seeded
//! [`split`](crate::data::diode::split) of the whole index with `val_split` and the seed, and only then the `--domains`
//! filter. So `--subset val` is the very set a training run with the same data, `val_split` and
//! seed validated on, whatever domains are scored.
//!
//! # Where the predictions come from
//! A [`DepthSource`]: [`ModelSource`] runs a [`Predictor`] (a Depth Anything V2 model through
//! the `predict` pipeline, same preprocessing, prediction resized back to the image's size,
//! which is the ground truth's in DIODE; or a depthkit training run); [`PredDirSource`] reads
//! `<stem>.npy` files saved by `predict` or by any other tool. [`open_source`] picks one from a
//! [`SourceSpec`].

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use image::RgbImage;

use super::{evaluate, EvalOptions, EvalReport, EvalSample, PredKind};
use crate::data::diode::{self, load_raw, DiodeIndex, Domain, Sample, ScanOptions, Warning};
use crate::models::DepthKind;
use crate::pipeline::LoadOptions;
use crate::predictor::Predictor;
use crate::{Error, Result};

/// The marker file of a depthkit training run directory (`depthkit train --out RUN_DIR`).
pub const RUN_MARKER: &str = crate::run_dir::RUN_FILE;

/// How deep [`PredDirSource::open`] looks for `.npy` files below the prediction folder.
const MAX_PRED_DEPTH: usize = 8;

/// A prediction as a [`DepthSource`] returns it: one plane, at any size (it is resized to the
/// ground truth by [`evaluate`]).
///
/// # Shapes
/// `values` is `height × width`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct SourcePrediction {
    /// Depth or disparity (see [`DepthSource::kind`]).
    pub values: Vec<f32>,
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
}

/// Something that gives a depth (or disparity) prediction for a dataset image.
pub trait DepthSource {
    /// The prediction for `sample`, whose decoded image is `image`.
    ///
    /// # Errors
    /// Whatever the source cannot do for this image, naming the file concerned.
    fn predict(&self, sample: &Sample, image: &RgbImage) -> Result<SourcePrediction>;

    /// What the predictions hold: depth (larger = farther) or disparity (larger = nearer).
    fn kind(&self) -> PredKind;

    /// Whether the predictions are metric (`Some(true)`: scored as they are with `--align
    /// auto`), relative (`Some(false)`) or unknown (`None`: `auto` decides by
    /// [`kind`](Self::kind), see [`AlignMode::resolve`](super::AlignMode::resolve)).
    fn is_metric(&self) -> Option<bool>;

    /// The id the report names: the model spec, or the prediction folder.
    fn id(&self) -> String;

    /// The folder of saved predictions, for a source that reads them (it goes into
    /// [`EvalOptions::pred_dir`] instead of [`EvalOptions::model`]).
    fn pred_dir(&self) -> Option<&Path> {
        None
    }

    /// The `(val_split, seed)` the source was trained with, if it knows them (a training run
    /// does); `depthkit eval --subset` uses them unless `--val-split` / `--seed` are given.
    fn split_defaults(&self) -> Option<(f64, u64)> {
        None
    }

    /// Checks, before any image is scored, that the source can serve all of `samples`
    /// (e.g. that every prediction file exists). The default accepts everything.
    ///
    /// # Errors
    /// One error that lists every problem.
    fn check(&self, samples: &[Sample]) -> Result<()> {
        let _ = samples;
        Ok(())
    }
}

/// A model as a [`DepthSource`]: a [`Predictor`] (Depth Anything V2 through the `predict`
/// pipeline, or a depthkit training run).
///
/// Relative models give disparity-like values ([`PredKind::Disparity`], not metric, so `auto`
/// aligns them with `lsq-disparity`); metric models and training runs give depth in metres
/// ([`PredKind::Depth`], metric, `auto` = `none`).
#[derive(Debug)]
pub struct ModelSource {
    model: Predictor,
    id: String,
}

impl ModelSource {
    /// Opens the model named by `spec` (hub id, local folder, original checkpoint or training
    /// run folder), as `depthkit predict --model` does.
    pub fn load(spec: &str, opts: &LoadOptions) -> Result<Self> {
        Ok(Self::new(Predictor::open(spec, opts)?, spec))
    }

    /// Wraps a loaded model; `id` is what the report calls it.
    pub fn new(model: impl Into<Predictor>, id: impl Into<String>) -> Self {
        ModelSource { model: model.into(), id: id.into() }
    }

    /// The model.
    pub fn model(&self) -> &Predictor {
        &self.model
    }
}

impl DepthSource for ModelSource {
    fn predict(&self, _sample: &Sample, image: &RgbImage) -> Result<SourcePrediction> {
        let depth = self.model.predict(image)?;
        Ok(SourcePrediction { values: depth.data, height: depth.height, width: depth.width })
    }

    fn kind(&self) -> PredKind {
        match self.model.kind() {
            DepthKind::Relative => PredKind::Disparity,
            DepthKind::Metric => PredKind::Depth,
        }
    }

    fn is_metric(&self) -> Option<bool> {
        Some(self.model.kind() == DepthKind::Metric)
    }

    fn id(&self) -> String {
        self.id.clone()
    }

    fn split_defaults(&self) -> Option<(f64, u64)> {
        let c = self.model.run()?.config();
        Some((c.val_split, c.seed))
    }
}

/// Saved predictions as a [`DepthSource`]: one `<stem>.npy` per image, anywhere below a folder.
///
/// The folder is indexed once, recursively (hidden entries skipped), so both a flat folder and
/// the nested tree `depthkit predict --out DIR <dataset>` writes work. A stem that occurs twice
/// is ambiguous and an error when it is needed. Arrays are `[H, W]` or `[1, H, W]` of any
/// numeric dtype (converted to `f32`), at any size with the ground truth's aspect ratio.
#[derive(Debug, Clone)]
pub struct PredDirSource {
    dir: PathBuf,
    kind: PredKind,
    files: BTreeMap<String, Vec<PathBuf>>,
}

impl PredDirSource {
    /// Indexes the `.npy` files below `dir`; `kind` says what they hold.
    ///
    /// # Errors
    /// `dir` missing or not a folder.
    pub fn open(dir: impl Into<PathBuf>, kind: PredKind) -> Result<Self> {
        let dir = dir.into();
        let meta = std::fs::metadata(&dir).map_err(|e| Error::io(&dir, e))?;
        if !meta.is_dir() {
            return Err(Error::dataset(&dir, "prediction folder is not a directory"));
        }
        let mut files = BTreeMap::new();
        index_npy(&dir, 0, &mut files)?;
        Ok(PredDirSource { dir, kind, files })
    }

    /// The prediction folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The file holding `stem`'s prediction.
    ///
    /// # Errors
    /// No such file, or more than one.
    pub fn path_of(&self, stem: &str) -> Result<&Path> {
        match self.files.get(stem).map(Vec::as_slice) {
            Some([one]) => Ok(one),
            Some(many) if !many.is_empty() => Err(Error::dataset(
                &self.dir,
                format!(
                    "ambiguous prediction for image {stem}: {} files named {stem}.npy ({})",
                    many.len(),
                    many.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
                ),
            )),
            _ => {
                Err(Error::dataset(&self.dir, format!("no prediction {stem}.npy for image {stem}")))
            }
        }
    }
}

/// Collects `<stem>.npy` files below `dir` by stem.
fn index_npy(dir: &Path, depth: usize, out: &mut BTreeMap<String, Vec<PathBuf>>) -> Result<()> {
    let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut entries = Vec::new();
    for entry in rd {
        entries.push(entry.map_err(|e| Error::io(dir, e))?.path());
    }
    entries.sort();
    for path in entries {
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        if name.starts_with('.') {
            continue; // hidden, including atomic-write temporaries
        }
        if path.is_dir() {
            if depth < MAX_PRED_DEPTH {
                index_npy(&path, depth + 1, out)?;
            }
        } else if let Some(stem) = name.strip_suffix(".npy") {
            out.entry(stem.to_string()).or_default().push(path.clone());
        }
    }
    Ok(())
}

impl DepthSource for PredDirSource {
    fn predict(&self, sample: &Sample, _image: &RgbImage) -> Result<SourcePrediction> {
        let path = self.path_of(&sample.stem)?;
        let arr = crate::npy::read_npy(path)?;
        let (height, width) = match arr.shape.as_slice() {
            [h, w] | [1, h, w] => (*h, *w),
            other => {
                return Err(Error::npy(
                    path,
                    format!(
                    "prediction for image {} must have shape [H, W] or [1, H, W], found {other:?}",
                    sample.stem
                ),
                ))
            }
        };
        if height == 0 || width == 0 {
            return Err(Error::npy(path, format!("prediction is empty ({height}×{width})")));
        }
        Ok(SourcePrediction { values: arr.data, height, width })
    }

    fn kind(&self) -> PredKind {
        self.kind
    }

    fn is_metric(&self) -> Option<bool> {
        None
    }

    fn id(&self) -> String {
        self.dir.display().to_string()
    }

    fn pred_dir(&self) -> Option<&Path> {
        Some(&self.dir)
    }

    /// Every sample needs exactly one `<stem>.npy`; all missing and ambiguous stems are listed
    /// in one error.
    fn check(&self, samples: &[Sample]) -> Result<()> {
        let mut missing = Vec::new();
        let mut ambiguous = Vec::new();
        for s in samples {
            match self.files.get(&s.stem).map(Vec::len) {
                Some(1) => {}
                Some(n) if n > 1 => ambiguous.push(format!("{} ({n} files)", s.stem)),
                _ => missing.push(s.stem.as_str()),
            }
        }
        if missing.is_empty() && ambiguous.is_empty() {
            return Ok(());
        }
        let mut message = String::new();
        if !missing.is_empty() {
            message.push_str(&format!(
                "{} of {} image(s) have no prediction <stem>.npy: {}",
                missing.len(),
                samples.len(),
                missing.join(", ")
            ));
        }
        if !ambiguous.is_empty() {
            if !message.is_empty() {
                message.push_str("; ");
            }
            message.push_str(&format!(
                "{} image(s) have several predictions: {}",
                ambiguous.len(),
                ambiguous.join(", ")
            ));
        }
        Err(Error::dataset(&self.dir, message))
    }
}

/// Where predictions come from, as the command line names it.
#[derive(Debug, Clone)]
pub enum SourceSpec {
    /// Run a model: a Depth Anything hub id, model folder or checkpoint, or (later) a depthkit
    /// training run directory.
    Model {
        /// `--model`.
        spec: String,
        /// Device and dtype.
        load: LoadOptions,
        /// Monodepth's post-processing of a stereo-trained run
        /// ([`Predictor::with_post_process`]).
        post_process: bool,
    },
    /// Read saved `<stem>.npy` predictions.
    PredDir {
        /// `--pred-dir`.
        dir: PathBuf,
        /// `--pred-kind`.
        kind: PredKind,
    },
}

pub use crate::run_dir::is_run_dir;

/// Opens the [`DepthSource`] a [`SourceSpec`] names.
///
/// # Errors
/// The model (hub id, folder, checkpoint or training run) cannot be loaded, or the prediction
/// folder cannot be read.
pub fn open_source(spec: &SourceSpec) -> Result<Box<dyn DepthSource>> {
    match spec {
        SourceSpec::PredDir { dir, kind } => Ok(Box::new(PredDirSource::open(dir.clone(), *kind)?)),
        SourceSpec::Model { spec, load, post_process } => {
            let model = Predictor::open(spec, load)?.with_post_process(*post_process)?;
            Ok(Box::new(ModelSource::new(model, spec.as_str())))
        }
    }
}

/// Which part of the dataset to score.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Subset {
    /// Every image.
    #[default]
    All,
    /// The training part of the seeded split.
    Train,
    /// The validation part of the seeded split.
    Val,
}

impl Subset {
    /// `all`, `train` or `val`.
    pub fn as_str(self) -> &'static str {
        match self {
            Subset::All => "all",
            Subset::Train => "train",
            Subset::Val => "val",
        }
    }
}

impl std::str::FromStr for Subset {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "all" => Ok(Subset::All),
            "train" => Ok(Subset::Train),
            "val" => Ok(Subset::Val),
            other => Err(Error::bad_input(format!(
                "unknown subset {other:?}: expected all, train or val"
            ))),
        }
    }
}

/// The images [`select_samples`] picks.
#[derive(Debug, Clone, PartialEq)]
pub struct Selection {
    /// All images, or one part of the seeded split.
    pub subset: Subset,
    /// Keep only these domains (empty: all).
    pub domains: Vec<Domain>,
    /// The validation fraction of the split (default 0.2, the tutorial's 80/20).
    pub val_split: f64,
    /// The seed of the scan order and of the split (default 42).
    pub seed: u64,
}

impl Default for Selection {
    fn default() -> Self {
        Selection {
            subset: Subset::All,
            domains: Vec::new(),
            val_split: 0.2,
            seed: crate::data::DEFAULT_SEED,
        }
    }
}

/// The samples to score under `data` (a DIODE root, split or domain folder), in index order,
/// with the scan's warnings (orphans). See the [module docs](self) for the order of the steps.
///
/// # Errors
/// The scan's errors (not a DIODE folder, no complete sample), a `val_split` outside `[0, 1]`,
/// or no image left after the subset and domain filters.
pub fn select_samples(data: &Path, sel: &Selection) -> Result<(Vec<Sample>, Vec<Warning>)> {
    let opts = ScanOptions { seed: sel.seed, ..ScanOptions::default() };
    let (index, warnings) = DiodeIndex::scan_with(data, &opts)?;
    let total = index.len();
    let samples = match sel.subset {
        Subset::All => index.into_samples(),
        Subset::Train | Subset::Val => {
            let (train, val) = diode::split(index.samples(), sel.val_split, sel.seed)?;
            if sel.subset == Subset::Train {
                train
            } else {
                val
            }
        }
    };
    let samples: Vec<Sample> = if sel.domains.is_empty() {
        samples
    } else {
        samples.into_iter().filter(|s| sel.domains.contains(&s.domain)).collect()
    };
    if samples.is_empty() {
        let domains = if sel.domains.is_empty() {
            String::from("all domains")
        } else {
            sel.domains.iter().map(|d| d.as_str()).collect::<Vec<_>>().join(", ")
        };
        let subset = match sel.subset {
            Subset::All => String::from("all images"),
            s => format!("subset {} (val_split {}, seed {})", s.as_str(), sel.val_split, sel.seed),
        };
        return Err(Error::dataset(
            data,
            format!(
                "nothing to evaluate: {subset}, {domains}: no image out of the dataset's {total}"
            ),
        ));
    }
    Ok((samples, warnings))
}

/// Loads `sample` (validated, full resolution) and asks `source` for its prediction.
///
/// # Errors
/// The sample's files ([`load_raw`]) or the source's prediction.
pub fn eval_sample(sample: &Sample, source: &dyn DepthSource) -> Result<EvalSample> {
    eval_sample_with_image(sample, source).map(|(s, _)| s)
}

/// [`eval_sample`], also returning the decoded image.
///
/// # Errors
/// As [`eval_sample`].
pub fn eval_sample_with_image(
    sample: &Sample,
    source: &dyn DepthSource,
) -> Result<(EvalSample, RgbImage)> {
    let raw = load_raw(sample)?;
    let pred = source.predict(sample, &raw.image)?;
    let eval = EvalSample {
        stem: sample.stem.clone(),
        domain: sample.domain.as_str().to_string(),
        gt: raw.depth,
        valid_mask: raw.mask,
        height: raw.height,
        width: raw.width,
        pred: pred.values,
        pred_height: pred.height,
        pred_width: pred.width,
    };
    Ok((eval, raw.image))
}

/// `opts` with what the source decides filled in: [`EvalOptions::pred_kind`],
/// [`EvalOptions::metric_model`], and [`EvalOptions::model`] or [`EvalOptions::pred_dir`].
pub fn options_for(source: &dyn DepthSource, opts: &EvalOptions) -> EvalOptions {
    let mut opts = opts.clone();
    opts.pred_kind = source.kind();
    opts.metric_model = source.is_metric();
    match source.pred_dir() {
        Some(dir) => {
            opts.pred_dir = Some(dir.to_path_buf());
            opts.model = None;
        }
        None => {
            opts.model = Some(source.id());
            opts.pred_dir = None;
        }
    }
    opts
}

/// Scores `samples` with `source`'s predictions: [`DepthSource::check`] first (so that, e.g.,
/// every missing prediction is reported before any work), then [`evaluate`] over the stream of
/// [`eval_sample`]s, with the options completed by [`options_for`]. `progress` is called after
/// each image with the number done.
///
/// # Errors
/// The check's error, the first sample that cannot be loaded or predicted, and the errors of
/// [`evaluate`] (shape mismatches, no valid pixel anywhere).
pub fn evaluate_source(
    samples: &[Sample],
    source: &dyn DepthSource,
    opts: &EvalOptions,
    progress: impl FnMut(usize),
) -> Result<EvalReport> {
    if samples.is_empty() {
        return Err(Error::dataset(
            &opts.dataset,
            "nothing to evaluate: the dataset (or the selected subset and domains) has no image",
        ));
    }
    source.check(samples)?;
    let opts = options_for(source, opts);
    evaluate(samples.iter().map(|s| eval_sample(s, source)), &opts, progress)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(stem: &str) -> Sample {
        Sample {
            stem: stem.into(),
            split: "val".into(),
            domain: Domain::Indoors,
            image: PathBuf::from(format!("{stem}.png")),
            depth: PathBuf::from(format!("{stem}_depth.npy")),
            mask: PathBuf::from(format!("{stem}_depth_mask.npy")),
        }
    }

    #[test]
    fn pred_dir_lists_every_missing_and_ambiguous_stem() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("a")).unwrap();
        std::fs::create_dir_all(dir.path().join("b")).unwrap();
        for p in ["x.npy", "a/y.npy", "b/y.npy", ".hidden/z.npy"] {
            let path = dir.path().join(p);
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            crate::npy::write_npy_f32(&path, &[1, 1], &[1.0]).unwrap();
        }
        let src = PredDirSource::open(dir.path(), PredKind::Depth).unwrap();
        assert!(src.check(&[sample("x")]).is_ok());
        let err = src.check(&[sample("x"), sample("y"), sample("z"), sample("w")]).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("2 of 4 image(s) have no prediction <stem>.npy: z, w"), "{msg}");
        assert!(msg.contains("y (2 files)"), "{msg}");
        assert!(src.path_of("y").unwrap_err().to_string().contains("ambiguous"));
        assert!(PredDirSource::open(dir.path().join("x.npy"), PredKind::Depth).is_err());
    }

    #[test]
    fn broken_run_dirs_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(RUN_MARKER), "{}").unwrap();
        assert!(is_run_dir(dir.path()));
        let spec = SourceSpec::Model {
            spec: dir.path().display().to_string(),
            load: LoadOptions::default(),
            post_process: false,
        };
        let err = open_source(&spec).err().unwrap().to_string();
        assert!(err.contains("run.json"), "{err}");
    }

    #[test]
    fn subsets_parse() {
        for s in ["all", "train", "val"] {
            assert_eq!(s.parse::<Subset>().unwrap().as_str(), s);
        }
        assert!("test".parse::<Subset>().is_err());
    }
}
