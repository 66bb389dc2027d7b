//! depthkit: monocular depth estimation in Rust, on candle.
//!
//! # Layout
//! - [`error`]: the typed [`Error`] every fallible function returns.
//! - [`models`]: the networks (Depth Anything V2, ResNet U-Net).
//! - [`npy`]: NumPy `.npy` reading and writing.
//! - [`weights`]: checkpoint reading, the rename table, the key audit.
//! - [`fsutil`]: atomic writes; no output is ever half-written.

pub mod error;
pub mod fsutil;
pub mod models;
pub mod npy;
pub mod weights;

pub use error::{Error, Result};
