//! depthkit: monocular depth estimation in Rust, on candle.
//!
//! # Layout
//! - [`data`]: DIODE index, training targets, the parallel loader and the synthetic generator.
//! - [`error`]: the typed [`Error`] every fallible function returns.
//! - [`models`]: the networks (Depth Anything V2, ResNet U-Net).
//! - [`npy`]: NumPy `.npy` reading and writing.
//! - [`fsutil`]: atomic writes; no output is ever half-written.

pub mod data;
pub mod error;
pub mod models;
pub mod fsutil;
pub mod npy;

pub use error::{Error, Result};
