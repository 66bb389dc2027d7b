//! The machine's measured f32 FMA peak, the yardstick for the kernels' GFLOP/s.

use std::time::Instant;

use rayon::prelude::*;

use crate::cpu::Isa;

/// GFLOP/s (a multiply-add counts 2) of independent register-only FMAs of one family, on every
/// thread of rayon's current pool at once, over about `millis` milliseconds. Returns 0 for a
/// family this CPU lacks.
pub fn fma_peak_gflops(isa: Isa, millis: u64) -> f64 {
    if !crate::cpu::supported(isa) {
        return 0.0;
    }
    let threads = rayon::current_num_threads().max(1);
    // Calibrate the iteration count on one thread, then time all of them together.
    let mut iters = 1u64 << 16;
    loop {
        let t = Instant::now();
        std::hint::black_box(fma_loop(isa, iters));
        if t.elapsed().as_millis() as u64 * 4 >= millis || iters >= 1 << 34 {
            break;
        }
        iters *= 2;
    }
    let t = Instant::now();
    let flops: f64 = (0..threads).into_par_iter().map(|_| fma_loop(isa, iters)).sum();
    flops / t.elapsed().as_secs_f64() / 1e9
}

/// Runs `iters` steps of 24 independent vector FMAs; returns the FLOPs done.
fn fma_loop(isa: Isa, iters: u64) -> f64 {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `fma_peak_gflops` checked that the CPU supports the family.
        Isa::Avx512 => unsafe { x86::avx512(iters) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Avx2Fma => unsafe { x86::avx2(iters) },
        _ => {
            // Multiply and add (what the portable GEMM kernel does; `mul_add` without an FMA
            // target feature would be a library call).
            let mut acc = [1.0f32; 64];
            for _ in 0..iters {
                for a in acc.iter_mut() {
                    *a = *a * 0.999_999 + 1e-7;
                }
            }
            std::hint::black_box(acc);
            iters as f64 * 128.0
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn avx512(iters: u64) -> f64 {
        let mut acc = [_mm512_set1_ps(1.0); 24];
        let (x, y) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
        for _ in 0..iters {
            for a in acc.iter_mut() {
                *a = _mm512_fmadd_ps(*a, x, y);
            }
        }
        std::hint::black_box(acc);
        iters as f64 * 24.0 * 32.0
    }

    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn avx2(iters: u64) -> f64 {
        let mut acc = [_mm256_set1_ps(1.0); 12];
        let (x, y) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
        for _ in 0..iters {
            for a in acc.iter_mut() {
                *a = _mm256_fmadd_ps(*a, x, y);
            }
        }
        std::hint::black_box(acc);
        iters as f64 * 12.0 * 16.0
    }
}
