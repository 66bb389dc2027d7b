//! Neural network models.

pub mod resnet;
pub mod unet;
