//! depthkit: monocular depth estimation in Rust, on candle.
//!
//! # Layout
//! - [`error`]: the typed [`Error`] every fallible function returns.
//! - [`eval`]: depth metrics, alignment protocols and the evaluation report.
//! - [`models`]: the networks (Depth Anything V2, ResNet U-Net).
//! - [`npy`]: NumPy `.npy` reading and writing.
//! - [`fsutil`]: atomic writes; no output is ever half-written.

pub mod error;
pub mod eval;
pub mod models;
pub mod fsutil;
pub mod npy;

pub use error::{Error, Result};
