//! depthkit: monocular depth estimation in Rust, on candle.
//!
//! # Layout
//! - [`error`]: the typed [`Error`] every fallible function returns.
//! - [`models`]: the networks (Depth Anything V2, ResNet U-Net).
//! - [`npy`]: NumPy `.npy` reading and writing.
//! - [`fsutil`]: atomic writes; no output is ever half-written.
//! - [`ops`]: custom tensor ops with gradients (padded max-pool).
//! - [`train`]: loss, Adam, seeded parameters and checkpoints for the ResNet U-Net.

pub mod error;
pub mod models;
pub mod fsutil;
pub mod npy;
pub mod ops;
pub mod train;

pub use error::{Error, Result};
