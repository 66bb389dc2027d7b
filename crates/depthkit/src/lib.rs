//! depthkit: monocular depth estimation in Rust, on candle.
//!
//! # Layout
//! - [`error`]: the typed [`Error`] every fallible function returns.
//! - [`models`]: the networks (Depth Anything V2, ResNet U-Net).
//! - [`npy`]: NumPy `.npy` reading and writing.
//! - [`fsutil`]: atomic writes; no output is ever half-written.

pub mod error;
pub mod models;
pub mod fsutil;
pub mod npy;
pub mod viz;

pub use error::{Error, Result};
