//! Neural network models.
//!
//! - `depth_anything_v2`: Depth Anything V2 (`dinov2` backbone + `dpt` neck and head),
//!   built from a `config` (`config.json`), which both parts read.
//! - [`resnet`] + [`unet`]: the tutorial's ResNet encoder with a U-Net decoder.
//! - [`video_depth_anything`]: Video Depth Anything, the same backbone and DPT with motion
//!   modules (temporal attention) in the DPT.

pub(crate) mod config;
pub(crate) mod depth_anything_v2;
pub(crate) mod dinov2;
pub mod disparity;
pub(crate) mod dpt;
pub(crate) mod interp;
pub(crate) mod layers;
pub mod resnet;
pub mod unet;
pub mod video_depth_anything;

pub use config::{BackboneConfig, DepthAnythingConfig, DepthKind, Variant};
pub use depth_anything_v2::DepthAnythingV2;
pub use video_depth_anything::{VideoDepthAnything, VideoDepthAnythingConfig};
