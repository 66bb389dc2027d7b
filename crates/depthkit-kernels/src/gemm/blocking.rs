//! The cache blocking of the f32 GEMM per kernel family: `kc`, `mc` and `nc` derived from the
//! caches the CPU reports ([`cpu::caches`]), not from constants tuned on one machine.

use std::sync::OnceLock;

use super::kernels::{self, Kernel};
use crate::cpu::{self, Isa};

/// Cache blocking of the f32 GEMM for one micro-kernel family: the tile (`mr × nr`), the
/// largest inner slab `kc`, the rows per block of A `mc` (a multiple of `mr`) and the columns
/// per block of packed B `nc` (a multiple of `nr`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Blocking {
    /// Rows of the micro-tile.
    pub mr: usize,
    /// Columns of the micro-tile.
    pub nr: usize,
    /// The slab of the inner dimension the model asks for (see [`Blocking::slab`] for the
    /// length one product uses).
    pub kc: usize,
    /// The longest slab a product's inner dimension is cut into ([`Blocking::slab`]).
    pub kc_max: usize,
    /// Rows per block of A.
    pub mc: usize,
    /// Columns per block of packed B.
    pub nc: usize,
    /// Whether the slabs of one product are balanced ([`Blocking::slab`]); off only when
    /// `DEPTHKIT_GEMM_BLOCKING` asks for `fixed` slabs (the driver before derived blocking).
    pub balanced: bool,
}

impl Blocking {
    /// The blocking for an `mr × nr` micro-kernel on a CPU with these caches:
    ///
    /// - `kc`: the `kc × nr` micro-panel of packed B fills the L1d (`kc = L1d / (4·nr)`).
    ///   Every slab loads and stores each tile of C once, and V2-Small's outputs (8 MB for
    ///   q/k/v) do not stay in L2 between slabs, so fewer, longer slabs pay less C traffic;
    ///   A is read in place from row-major activations, one stream per row of the tile, and
    ///   its lines come from L2 at a few bytes a cycle, so it need not share L1 with B (the
    ///   BLIS model of Low et al., 2016, which keeps both micro-panels in L1, gave 146–170
    ///   and measured 4–10 % slower on Zen 2 and Zen 4: docs/performance.md).
    /// - `kc_max`: `1.5 · kc`, the bound a slab may stretch to rather than add a slab.
    /// - `mc`: the task's `mc × kc` block of A, reused by every B panel, fills a quarter of
    ///   L2 (the rest: the B panels and C tiles streaming through; read in place, rows `lda`
    ///   apart, A does not sit in L2 as compactly as a packed block, and smaller blocks give
    ///   the task grid more tasks per thread).
    /// - `nc`: the `kc × nc` slab of packed B fills half of this core's share of the L3.
    pub fn derive(c: &cpu::Caches, mr: usize, nr: usize) -> Blocking {
        let kc = (c.l1d / (4 * nr)).clamp(32, 1024);
        let kc_max = (kc + kc / 2).min(1024).max(kc);
        let mc = (c.l2 / 4 / (4 * kc) / mr).max(1) * mr;
        let nc = (c.l3_per_core / 2 / (4 * kc) / nr).clamp(1, 8192 / nr) * nr;
        Blocking { mr, nr, kc, kc_max, mc, nc, balanced: true }
    }

    /// `DEPTHKIT_GEMM_BLOCKING=KC,MC,NC[,fixed]` (for measurements): each value replaces the
    /// derived one, `mc` and `nc` rounded up to whole panels; `fixed`: slabs of exactly `kc`
    /// and a shorter last one.
    fn overridden(self, spec: &str) -> Blocking {
        let v: Vec<Option<usize>> =
            spec.split(',').map(|x| x.trim().parse().ok().filter(|&v| v > 0)).collect();
        let get = |i: usize| v.get(i).copied().flatten();
        let round = |x: usize, to: usize| x.div_ceil(to) * to;
        let kc = get(0).unwrap_or(self.kc);
        Blocking {
            kc,
            kc_max: self.kc_max.max(kc),
            mc: get(1).map_or(self.mc, |m| round(m, self.mr)),
            nc: get(2).map_or(self.nc, |n| round(n, self.nr)),
            balanced: spec.split(',').nth(3).map(str::trim) != Some("fixed"),
            ..self
        }
    }

    /// The slab length used for an inner dimension of `k`: `k` cut into slabs of equal length
    /// (the last one shorter by less than one step), as many as `k / kc` rounded to the
    /// nearest, but at least enough that none is longer than `kc_max`. Every slab loads and
    /// stores each C tile once, so a short tail slab, or a third slab where two of 1.13·kc
    /// still fit in L1 (k = 384 on 32 KiB: 3 × 128 against 2 × 192), costs C traffic that
    /// the model's `kc` does not see; slabs are thus at most 1.5·kc long.
    pub fn slab(&self, k: usize) -> usize {
        if k == 0 || !self.balanced {
            return self.kc;
        }
        let nearest = ((k + self.kc / 2) / self.kc).max(1);
        let slabs = nearest.max(k.div_ceil(self.kc_max));
        k.div_ceil(slabs)
    }
}

/// The blocking of a kernel family on this CPU ([`Blocking::derive`] from [`cpu::caches`],
/// unless `DEPTHKIT_GEMM_BLOCKING` overrides it). Read once.
pub fn blocking(isa: Isa) -> Blocking {
    static BLOCKING: OnceLock<[Blocking; 3]> = OnceLock::new();
    let all = BLOCKING.get_or_init(|| {
        let caches = cpu::caches();
        let spec = crate::switches::switches().gemm_blocking.clone();
        [Isa::Avx512, Isa::Avx2Fma, Isa::Portable].map(|isa| {
            let k = kernel_shape(isa);
            let b = Blocking::derive(&caches, k.0, k.1);
            spec.as_deref().map_or(b, |s| b.overridden(s))
        })
    });
    all[match isa {
        Isa::Avx512 => 0,
        Isa::Avx2Fma => 1,
        Isa::Portable => 2,
    }]
}

/// The micro-tile of a family: (MR, NR).
fn kernel_shape(isa: Isa) -> (usize, usize) {
    let k = kernel_for(isa);
    (k.mr, k.nr)
}

/// The micro-kernel of a family (its tile sets the family's blocking).
pub(super) fn kernel_for(isa: Isa) -> Kernel {
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => kernels::x86::AVX512,
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma => kernels::x86::AVX2,
        _ => kernels::PORTABLE,
    }
}

#[cfg(test)]
mod tests {
    use super::Blocking;
    use crate::cpu::Caches;

    /// Whatever the caches, both micro-panels fit in L1 and the A block in L2, with the
    /// tile's multiples kept; a smaller L1 or L2 never gets larger blocks.
    #[test]
    fn derived_blocking_fits_the_caches() {
        for (mr, nr) in [(14, 32), (6, 16), (4, 8)] {
            for c in [
                Caches::of(32, 8, 512, 2),
                Caches::of(32, 8, 1024, 4),
                Caches::of(48, 12, 2048, 2),
                Caches::of(64, 4, 1024, 1),
                Caches::of(128, 8, 4096, 8),
            ] {
                let b = Blocking::derive(&c, mr, nr);
                assert_eq!((b.mr, b.nr), (mr, nr));
                assert!(4 * b.kc * nr <= c.l1d && b.kc <= b.kc_max, "{c:?} {b:?}");
                assert!(2 * b.kc_max <= 3 * b.kc, "{c:?} {b:?}");
                assert!(4 * b.kc * b.mc <= c.l2 / 4 + 4 * b.kc * mr, "{c:?} {b:?}");
                assert!(b.mc.is_multiple_of(mr) && b.nc.is_multiple_of(nr), "{b:?}");
            }
            let small = Blocking::derive(&Caches::of(32, 8, 1024, 2), mr, nr);
            let large = Blocking::derive(&Caches::of(48, 12, 2048, 2), mr, nr);
            assert!(small.kc <= large.kc && small.kc * small.mc <= large.kc * large.mc);
        }
        // The AVX2 tile on 32 KiB L1d, 512 KiB L2 (AMD Zen 2 and Zen 3): B's 16 columns fill
        // L1 at 512 steps; a quarter of L2 holds 64 rows of A, 60 in whole tiles.
        let zen3 = Blocking::derive(&Caches::of(32, 8, 512, 2), 6, 16);
        assert_eq!((zen3.kc, zen3.kc_max, zen3.mc), (512, 768, 60));
        // The AVX-512 tile on 32 KiB / 1 MiB (Skylake-SP, Zen 4) and 48 KiB / 2 MiB.
        let skx = Blocking::derive(&Caches::of(32, 8, 1024, 2), 14, 32);
        assert_eq!((skx.kc, skx.mc), (256, 252));
        let icx = Blocking::derive(&Caches::of(48, 12, 2048, 2), 14, 32);
        assert_eq!((icx.kc, icx.mc), (384, 336));
    }

    #[test]
    fn overrides_and_balanced_slabs() {
        let b = Blocking { mr: 6, nr: 16, kc: 170, kc_max: 325, mc: 384, nc: 1536, balanced: true };
        let o = b.overridden("256,100,2000");
        assert_eq!((o.kc, o.mc, o.nc), (256, 102, 2000));
        assert_eq!(b.overridden("256"), Blocking { kc: 256, ..b });
        assert_eq!(b.overridden("400").kc_max, 400);
        assert_eq!(b.overridden(",x,0"), b);
        // Nearest slab count: 384 = 2 × 192, not 3 × 128; 254 in one slab, 255 in two.
        assert_eq!((b.slab(64), b.slab(170), b.slab(254), b.slab(255)), (64, 170, 254, 128));
        assert_eq!((b.slab(384), b.slab(1536), b.slab(1814)), (192, 171, 165));
        // Never above kc_max: with kc_max 200, 330 goes in two slabs and 250 (one by
        // rounding) in two as well.
        let tight = Blocking { kc_max: 200, ..b };
        assert_eq!((tight.slab(330), tight.slab(250)), (165, 125));
        let old = b.overridden("256,96,2048,fixed");
        assert_eq!((old.slab(384), old.slab(64), old.mc, old.nc), (256, 256, 96, 2048));
    }
}
