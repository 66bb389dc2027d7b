//! depthkit: monocular depth estimation in Rust, on candle.
//!
//! Depth Anything V2 with the numbers of the transformers `depth-estimation` pipeline:
//!
//! ```
//! use depthkit::pipeline::{DepthAnything, LoadOptions};
//!
//! # fn main() -> depthkit::Result<()> {
//! // A hub id ("depth-anything/Depth-Anything-V2-Small-hf"), a local folder or a .pth file.
//! # let tiny = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/depth_anything/models/tiny-relative");
//! let model = DepthAnything::from_pretrained(tiny, &LoadOptions::default())?;
//! let image = image::DynamicImage::new_rgb8(64, 48);
//! let depth = model.predict_image(&image)?;
//! assert_eq!((depth.width, depth.height), (64, 48)); // at the input's own size
//! let batch = model.predict_batch(&[image.to_rgb8(), image.to_rgb8()])?;
//! assert_eq!(batch[1].data.len(), depth.data.len());
//! # Ok(())
//! # }
//! ```
//!
//! # Layout
//! - [`pipeline`]: the `depth-estimation` pipeline ([`pipeline::DepthAnything`]).
//! - [`image_io`]: image decoding as the pipeline does it (EXIF, RGB, bomb limits).
//! - [`transform`]: the pipeline's preprocessing and post-processing, bit-exact.
//! - [`models`]: the networks (Depth Anything V2, ResNet U-Net).
//! - [`weights`]: checkpoint reading, the rename table, the key audit.
//! - [`hub`]: resolving a hub id, directory or checkpoint file to files.
//! - [`data`]: the DIODE dataset: index, targets, loader, synthetic generator.
//! - [`metrics`]: the standard depth metrics and their accumulation (evaluation and training).
//! - [`eval`]: alignment protocols, evaluation runs and reports.
//! - [`viz`]: colormaps, figures with titles and colour bars, line plots.
//! - [`train`]: the [`Trainer`] (ResNet U-Net, loss, Adam behind small traits), checkpoints,
//!   exact resume.
//! - [`run_dir`]: the names of a training run's folder (below training, prediction, evaluation).
//! - [`ops`]: custom tensor ops with gradients (padded max-pool).
//! - [`output`]: depth maps to `.npy`, 8-bit and 16-bit PNG.
//! - [`npy`]: NumPy `.npy` reading and writing.
//! - [`device`]: CPU / CUDA / Metal choice.
//! - [`fsutil`]: atomic writes; no output is ever half-written.
//! - [`error`]: the typed [`Error`] every fallible function returns.
//! - [`video`]: stable depth for videos: per-frame alignment to a running reference, one
//!   colour range per video, frames in natural order.
//! - [`stereo`]: stereo matching (semi-global matching), calibration, PFM, Middlebury metrics.
//! - [`predictor`]: [`Predictor`], Depth Anything or a training run behind one `predict`.
//! - [`geometry`]: cameras (pixels, FOV, JSON, COLMAP, EXIF), point clouds, PLY, and the robust
//!   fit that gives a relative model's prediction metres.

// SIMD and raw pointers live in depthkit-kernels, behind safe functions (ARCHITECTURE.md).
#![forbid(unsafe_code)]

pub mod align;
pub mod data;
pub mod device;
pub mod error;
pub mod eval;
pub mod fsutil;
pub mod geometry;
pub mod hub;
pub mod image_io;
pub mod metrics;
pub mod models;
pub mod npy;
pub mod ops;
pub mod output;
pub mod pipeline;
pub mod predictor;
pub mod process;
pub mod run_dir;
pub mod stereo;
pub mod train;
pub mod transform;
pub mod video;
pub mod viz;
pub mod weights;

/// Every `DEPTHKIT_*` environment switch (they live with the kernels, the lowest layer).
pub use depthkit_kernels::switches;
pub use error::{Error, Result};
pub use predictor::Predictor;

// The everyday names, flat: `use depthkit::{DepthAnything, DepthMap, LoadOptions};`.
pub use data::{DiodeIndex, Domain, Sample};
pub use eval::{EvalOptions, EvalReport};
pub use image_io::{load_rgb, ImageLimits};
pub use metrics::DepthMetrics;
pub use models::DepthKind;
pub use pipeline::{DepthAnything, DepthMap, LoadOptions};
pub use train::{TrainConfig, TrainedModel, Trainer};
pub use viz::Colormap;
