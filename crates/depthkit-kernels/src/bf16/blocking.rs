//! The cache blocking of the bf16 driver, derived from the caches like the f32 GEMM's
//! (`gemm::Blocking::derive`), for its 32 × 32 micro-tile and 2-byte packed elements. The
//! reasoning and the measurements are in `docs/gemm-bf16-blocking.md`.

use std::sync::OnceLock;

use crate::cpu::{self, Caches};

/// Rows and columns of the bf16 micro-tile.
pub(crate) const TILE: usize = 32;
/// Bytes per packed element.
const BF16: usize = 2;

/// Cache blocking of the bf16 driver: the inner slab `kc` (a multiple of 32), the rows per
/// task `mc` and the columns per packed block of B `nc` (multiples of 32).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bf16Blocking {
    /// Inner indices per slab.
    pub kc: usize,
    /// Rows per block of A.
    pub mc: usize,
    /// Columns per block of packed B.
    pub nc: usize,
}

impl Bf16Blocking {
    /// The blocking on a CPU with these caches. Unlike the f32 kernels, the 32 × 32 micro-tile
    /// reuses each loaded B value 32 times and each A value 32 times, so its operands can
    /// stream from L2 (the AVX512-BF16 kernel needs about 8 bytes a cycle of B, AMX less)
    /// and L1 does not bound `kc`. What costs is the traffic beyond L2: every block of `mc`
    /// rows reads the packed slab of B again (`2·k·n·m/mc` bytes), every slab of `kc` reads
    /// and writes C again (`8·m·n·k/kc` bytes). With the packed `mc × kc` block of A in half
    /// of L2 (`2·mc·kc = L2/2`), their sum is least for `kc = 4·mc`:
    ///
    /// - `mc = √(L2/4) / 2`, `kc = (L2/4) / mc`, both rounded down to multiples of 32;
    /// - `nc`: the `kc × nc` slab of packed B fills half of this core's share of the L3 (as
    ///   for f32), at least one panel and at most 8192 columns.
    pub fn derive(c: &Caches) -> Bf16Blocking {
        let q = c.l2 / (2 * BF16); // mc · kc
        let mc = ((q as f64).sqrt() as usize / 2 / TILE).clamp(1, 64) * TILE;
        let kc = (q / mc / TILE).clamp(1, 128) * TILE;
        let nc = (c.l3_per_core / 2 / (BF16 * kc) / TILE).clamp(1, 8192 / TILE) * TILE;
        Bf16Blocking { kc, mc, nc }
    }
}

/// The blocking of this CPU ([`Bf16Blocking::derive`] from [`cpu::caches`]). Read once.
pub(super) fn blocking() -> Bf16Blocking {
    static BLOCKING: OnceLock<Bf16Blocking> = OnceLock::new();
    *BLOCKING.get_or_init(|| Bf16Blocking::derive(&cpu::caches()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The A block fits in half of L2 and its slab is about four times its rows, all in
    /// whole blocks of 32; the machines of `docs/gemm-bf16-blocking.md` get the values given
    /// there.
    #[test]
    fn derived_bf16_blocking_fits_the_caches() {
        for c in [
            Caches::of(32, 8, 1024, 16),
            Caches::of(48, 12, 2048, 2),
            Caches::of(32, 8, 512, 2),
            Caches::of(64, 4, 1024, 1),
            Caches::of(128, 8, 4096, 8),
        ] {
            let b = Bf16Blocking::derive(&c);
            assert!(BF16 * b.kc * b.mc <= c.l2 / 2, "{c:?} {b:?}");
            assert!(b.kc >= 3 * b.mc && b.kc <= 5 * b.mc + TILE, "{c:?} {b:?}");
            let whole = |x: usize| x.is_multiple_of(TILE);
            assert!(whole(b.kc) && whole(b.mc) && whole(b.nc), "{b:?}");
        }
        // AMD Zen 4 (1 MiB L2, 16 MiB of L3 per core here).
        let zen4 = Bf16Blocking::derive(&Caches::of(32, 8, 1024, 16));
        assert_eq!((zen4.kc, zen4.mc, zen4.nc), (1024, 256, 4096));
        // Intel Sapphire Rapids (2 MiB L2, about 2 MiB of L3 per core).
        let spr = Bf16Blocking::derive(&Caches::of(48, 12, 2048, 2));
        assert_eq!((spr.kc, spr.mc, spr.nc), (1472, 352, 352));
    }
}
