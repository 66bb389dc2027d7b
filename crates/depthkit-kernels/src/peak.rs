//! The machine's measured f32 FMA peak, the yardstick for the kernels' GFLOP/s, and the
//! thread CPU clock the benchmarks time single-threaded kernels with.

use std::time::Instant;

use crate::cpu::Isa;

/// Seconds of CPU time the calling thread has run (Linux: `CLOCK_THREAD_CPUTIME_ID`), or of
/// wall-clock time since an arbitrary origin elsewhere. Time the thread spent preempted by
/// other processes is not counted, so a single-threaded kernel timed with it reads the same
/// on a shared machine as on a quiet one (caches aside).
pub fn thread_seconds() -> f64 {
    #[cfg(target_os = "linux")]
    {
        let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
        // SAFETY: `ts` is a valid, writable timespec; the call only writes it.
        if unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) } == 0 {
            return ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9;
        }
    }
    wall_seconds()
}

fn wall_seconds() -> f64 {
    use std::sync::OnceLock;
    static ORIGIN: OnceLock<Instant> = OnceLock::new();
    ORIGIN.get_or_init(Instant::now).elapsed().as_secs_f64()
}

/// GFLOP/s (a multiply-add counts 2) of independent register-only FMAs of one family, summed
/// over the threads of rayon's current pool, each running about `millis` milliseconds at the
/// same time and timed by its own CPU clock ([`thread_seconds`]): the peak of the cores this
/// process may use, not lowered by other processes sharing them. Returns 0 for a family this
/// CPU lacks.
///
/// Both x86 families keep more independent accumulators than latency × throughput needs (4
/// cycles × 2 FMAs a cycle for 256-bit vectors), so the loop is bound by the FMA ports alone;
/// on CPUs that split 512-bit operations in two halves (AMD Zen 4) both read the same.
pub fn fma_peak_gflops(isa: Isa, millis: u64) -> f64 {
    let probe = PeakProbe::new(isa, millis / 3);
    (0..3).map(|_| probe.gflops()).fold(0.0, f64::max)
}

/// A short FMA-peak measurement to repeat next to each timed kernel call, so that a kernel's
/// share of peak compares it with the machine as it ran at that moment (a shared or virtual
/// machine's cores slow down and speed up with their neighbours' load).
#[derive(Debug, Clone, Copy)]
pub struct PeakProbe {
    isa: Isa,
    iters: u64,
}

impl PeakProbe {
    /// A probe of about `millis` milliseconds per thread (calibrated on the calling thread).
    pub fn new(isa: Isa, millis: u64) -> PeakProbe {
        let mut iters = 1u64 << 12;
        while crate::cpu::supported(isa) && iters < 1 << 34 {
            let t = thread_seconds();
            std::hint::black_box(fma_loop(isa, iters));
            if (thread_seconds() - t) * 1000.0 >= millis as f64 {
                break;
            }
            iters *= 2;
        }
        PeakProbe { isa, iters }
    }

    /// GFLOP/s of one run on every thread of rayon's current pool at once (the sum of each
    /// thread's rate on its own CPU clock); 0 for a family this CPU lacks.
    pub fn gflops(&self) -> f64 {
        if !crate::cpu::supported(self.isa) {
            return 0.0;
        }
        let rates = rayon::broadcast(|_| {
            let t = thread_seconds();
            let flops = fma_loop(self.isa, self.iters);
            flops / (thread_seconds() - t).max(1e-9)
        });
        rates.iter().sum::<f64>() / 1e9
    }
}

/// Runs `iters` steps of 24 independent vector FMAs; returns the FLOPs done.
fn fma_loop(isa: Isa, iters: u64) -> f64 {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the callers checked that the CPU supports the family.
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
