//! [`EvalOptions`]: what an evaluation scores and how; copied into its report.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::align::{AlignMode, Alignment, PredKind};
use crate::metrics::DepthRange;

/// Options of an evaluation. They are copied into the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalOptions {
    /// The scored ground-truth depth range (default DIODE's 0.6 m to 350 m).
    pub range: DepthRange,
    /// The requested alignment (default `auto`).
    pub align: AlignMode,
    /// What the predictions hold (default depth).
    pub pred_kind: PredKind,
    /// Whether the model predicts metric depth; `None` when unknown (saved predictions), in
    /// which case `auto` decides by [`EvalOptions::pred_kind`] (see [`AlignMode::resolve`]).
    pub metric_model: Option<bool>,
    /// The model id (hub id, directory or run directory), if a model is run.
    pub model: Option<String>,
    /// The dataset path given by the user.
    pub dataset: PathBuf,
    /// The folder of saved `<stem>.npy` predictions, if scoring saved predictions.
    pub pred_dir: Option<PathBuf>,
    /// The subset scored: `all`, `train` or `val`.
    pub subset: String,
    /// The domains scored (empty: all).
    pub domains: Vec<String>,
    /// The validation fraction of the seeded split, when `subset` is not `all`.
    pub val_split: Option<f64>,
    /// The seed of the split, when `subset` is not `all`.
    pub seed: Option<u64>,
    /// A prediction at another size than the ground truth is resized (bilinear); it is rejected
    /// as a likely mismatch (wrong or transposed file) when its aspect ratio `h/w` differs from
    /// the ground truth's by more than this fraction. Default 0.1; `None` accepts any.
    pub max_aspect_change: Option<f64>,
    /// What a NaN or infinite predicted value does (default: it is an error).
    #[serde(default)]
    pub nonfinite: NonFinite,
}

/// What [`evaluate`](super::evaluate) does with NaN or infinite predictions.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NonFinite {
    /// The image is an error naming the prediction and how many values are not finite.
    #[default]
    Error,
    /// Those pixels are left out of the score and counted per image
    /// ([`ImageResult::nonfinite_pixels`](super::ImageResult::nonfinite_pixels)).
    Mask,
}

impl EvalOptions {
    /// The default options for a dataset at `dataset`.
    pub fn new(dataset: impl Into<PathBuf>) -> Self {
        EvalOptions {
            range: DepthRange::DIODE,
            align: AlignMode::Auto,
            pred_kind: PredKind::Depth,
            metric_model: None,
            model: None,
            dataset: dataset.into(),
            pred_dir: None,
            subset: "all".into(),
            domains: Vec::new(),
            val_split: None,
            seed: None,
            max_aspect_change: Some(0.1),
            nonfinite: NonFinite::Error,
        }
    }

    /// The alignment `auto` resolves to with these options.
    pub fn alignment(&self) -> Alignment {
        self.align.resolve(self.pred_kind, self.metric_model)
    }
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions::new(PathBuf::new())
    }
}
