//! depthkit: monocular depth estimation in Rust, on candle.
//!
//! # Layout
//! - [`pipeline`]: the `depth-estimation` pipeline ([`pipeline::DepthAnything`]).
//! - [`hub`]: resolving a hub id, directory or checkpoint file to files.
//! - [`output`]: depth maps to `.npy`, 8-bit and 16-bit PNG.
//! - [`device`]: CPU / CUDA / Metal choice.
//! - [`error`]: the typed [`Error`] every fallible function returns.
//! - [`models`]: the networks (Depth Anything V2, ResNet U-Net).
//! - [`npy`]: NumPy `.npy` reading and writing.
//! - [`weights`]: checkpoint reading, the rename table, the key audit.
//! - [`fsutil`]: atomic writes; no output is ever half-written.

pub mod device;
pub mod error;
pub mod fsutil;
pub mod models;
pub mod npy;
pub mod output;
pub mod pipeline;
pub mod hub;
pub mod weights;

pub use error::{Error, Result};
