//! The ops' tests' inputs: a fixed generator, so that no test depends on candle's RNG.

use candle::{DType, Device, Tensor};

/// A tensor of `shape` in `dtype` whose values are `map(u)`, `u` uniform in [0, 1) from a
/// 64-bit LCG seeded by `seed`; each test maps `u` to its own range.
pub(crate) fn uniform(
    shape: &[usize],
    seed: u64,
    dtype: DType,
    map: impl Fn(f64) -> f64,
) -> Tensor {
    let n: usize = shape.iter().product();
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    let data: Vec<f64> = (0..n)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            map((s >> 11) as f64 / (1u64 << 53) as f64)
        })
        .collect();
    Tensor::from_vec(data, shape, &Device::Cpu).unwrap().to_dtype(dtype).unwrap()
}
