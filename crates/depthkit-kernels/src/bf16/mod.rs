//! bf16 matrix products with f32 accumulation, on one of two engines:
//!
//! - [`Engine::Amx`] (`amx.rs`): Intel AMX tiles. The tile unit (`tdpbf16ps`) multiplies
//!   16 × 32 by 32 × 16 bf16 tiles into 16 × 16 f32 accumulators; a 32 × 32 micro-tile of C is
//!   four accumulator tiles (tmm0–3), fed per 32-step of k by two A tiles (tmm4–5) and two B
//!   tiles (tmm6–7).
//! - [`Engine::Avx512Bf16`] (`avx512.rs`): AVX512-BF16 dot products (`vdpbf16ps`), for CPUs
//!   without AMX (AMD Zen 4 and later, Intel Cooper Lake). The same 32 × 32 micro-tile as four
//!   groups of 8 rows × 32 columns held in 16 vector accumulators.
//!
//! Both read the same packed panels (`pack.rs`): A and B are rounded to bf16 (round to nearest
//! even) while they are packed, A per task in panels of 32 rows (`[k/32][32 rows][32]`), B per
//! slab in panels of 32 columns (`[k/32][16 pairs][32 columns][2]`, the "VNNI" layout); k is
//! padded with zeros to a multiple of 32, and C stays f32. Products of bf16 values are exact
//! in f32, so both engines round only when they add. This is what PyTorch's bf16 autocast and
//! `torch.set_float32_matmul_precision("medium")` do on such CPUs. The driver (`driver.rs`)
//! follows a blocking derived from the caches (`blocking.rs`, `docs/gemm-bf16-blocking.md`).
//!
//! Callers reach the engines through [`crate::gemm::Gemm`] (`.precision(Precision::Bf16)` or
//! `.engine(..)`). Where neither engine exists, [`available`] is false.

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
mod amx;
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
mod avx512;
mod blocking;
mod driver;
mod engine;
mod pack;

pub use blocking::Bf16Blocking;
pub(crate) use driver::run;
pub use engine::{available, engine, supported, Engine};
pub use pack::{from_bf16, to_bf16};
pub(crate) use pack::{OnTheFly, PackedBf16};

/// The blocking of the bf16 driver on this CPU (derived from [`crate::cpu::caches`]).
pub fn blocking() -> Bf16Blocking {
    blocking::blocking()
}
