//! depthkit: monocular depth estimation in Rust, on candle.
//!
//! # Layout
//! - [`error`]: the typed [`Error`] every fallible function returns.
//! - [`models`]: the networks (Depth Anything V2, ResNet U-Net).
//! - [`npy`]: NumPy `.npy` reading and writing.
//! - [`fsutil`]: atomic writes; no output is ever half-written.
//! - [`image_io`]: image decoding (EXIF orientation, RGB8, decompression-bomb limits).
//! - [`transform`]: the pipeline's preprocessing and post-processing, bit-exact.

pub mod error;
pub mod fsutil;
pub mod image_io;
pub mod models;
pub mod npy;
pub mod transform;

pub use error::{Error, Result};
