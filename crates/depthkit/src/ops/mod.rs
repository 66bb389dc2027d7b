//! Tensor operations that candle 0.11 lacks, written as custom ops with their own gradients.
//!
//! - [`max_pool2d`]: 2-D max-pooling with padding and any stride, with a backward pass that
//!   matches PyTorch (ResNet's stem pool is 3×3, stride 2, padding 1; candle's own max-pool has
//!   neither padding nor a backward for kernel ≠ stride).

pub mod maxpool;

pub use maxpool::{max_pool2d, MaxPool2d};
