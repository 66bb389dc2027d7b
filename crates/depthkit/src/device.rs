//! Choosing where tensors live: one enum, one function (the candle-examples pattern).

use candle::Device;

use crate::{Error, Result};

/// Which device to run on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    /// CUDA if compiled in and present, else Metal likewise, else the CPU.
    #[default]
    Auto,
    /// The CPU.
    Cpu,
    /// CUDA device `n` (needs the `cuda` feature).
    Cuda(usize),
    /// The Metal GPU (needs the `metal` feature).
    Metal,
}

impl std::str::FromStr for DeviceChoice {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "cpu" => Ok(Self::Cpu),
            "metal" => Ok(Self::Metal),
            "cuda" => Ok(Self::Cuda(0)),
            other => match other.strip_prefix("cuda:").map(str::parse) {
                Some(Ok(n)) => Ok(Self::Cuda(n)),
                _ => Err(format!("unknown device {s:?} (auto, cpu, cuda, cuda:N, metal)")),
            },
        }
    }
}

/// The candle device for `choice`.
pub fn device(choice: DeviceChoice) -> Result<Device> {
    match choice {
        DeviceChoice::Cpu => Ok(Device::Cpu),
        DeviceChoice::Auto => {
            if candle::utils::cuda_is_available() {
                Ok(Device::new_cuda(0)?)
            } else if candle::utils::metal_is_available() {
                Ok(Device::new_metal(0)?)
            } else {
                Ok(Device::Cpu)
            }
        }
        DeviceChoice::Cuda(n) => {
            if !candle::utils::cuda_is_available() {
                return Err(Error::bad_input(
                    "CUDA requested, but depthkit was built without the `cuda` feature or no GPU is present",
                ));
            }
            Ok(Device::new_cuda(n)?)
        }
        DeviceChoice::Metal => {
            if !candle::utils::metal_is_available() {
                return Err(Error::bad_input(
                    "Metal requested, but depthkit was built without the `metal` feature",
                ));
            }
            Ok(Device::new_metal(0)?)
        }
    }
}
