//! The slabs of the direct and Winograd kernels, derived from the caches the CPU reports
//! ([`cpu::caches`]) and the micro-kernel's shape, as [`crate::gemm::Blocking::derive`] does
//! for the GEMM (the reasoning and the measurements: `docs/conv-blocking.md`).

use crate::cpu;

/// Taps per slab of the direct kernel ([`super::direct`]) for panels of `mr` output channels,
/// tiles of `nr` pixels and a kernel `kw` taps wide, on a CPU with these caches.
///
/// The kernel keeps a slab's B strip (the input under the slab's taps for one tile) in L1
/// while every weight panel of the slab (`mr × kc`) streams past it, the GEMM's L1 model
/// (Low et al., 2016) with the strip read in place: one input row of `nr + kw − 1` values
/// serves `kw` taps, so a tap costs `(nr + kw − 1) / kw` values of L1 instead of a packed
/// panel's `nr`. The weight panel gets `⌊(W − 1)·mr / (mr + b)⌋` of the `W` ways (at least
/// one; `b` the strip's values per tap), one way is left for the output tile and the loads,
/// so `kc = ways_A · (L1d / W) / (4·mr)`.
pub fn direct_slab_taps(c: &cpu::Caches, mr: usize, nr: usize, kw: usize) -> usize {
    let ways = c.l1d_ways.max(2);
    let kw = kw.max(1);
    // The strip's values per tap, in hundredths (no rounding of short kernels to zero).
    let b = 100 * (nr + kw - 1) / kw;
    let ways_a = ((ways - 1) * 100 * mr / (100 * mr + b)).max(1);
    (ways_a * (c.l1d / ways) / (4 * mr.max(1))).clamp(32, 4096)
}

/// The Winograd kernel's blocking ([`super::winograd`]): input channels per slab and output
/// channels per chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WinogradBlocking {
    /// Input channels per slab (before the slabs are evened out).
    pub slab: usize,
    /// Output channels per chunk (before rounding to whole weight panels).
    pub chunk: usize,
}

impl WinogradBlocking {
    /// The blocking for blocks of `nb` tiles (two groups of one vector's lanes) on a CPU with
    /// these caches.
    ///
    /// A block's transformed inputs `V` (36 positions × a slab × `nb` tiles) and its products
    /// `M` (36 × a chunk × `nb`) stay in the core's L2 while the slab loop runs: `M` is read
    /// and written once per slab, `V` rewritten once per chunk. Chunks twice as long as slabs
    /// (measured on Zen 4: more reuse of `V` pays more than fewer passes over `M`), and both
    /// in ⅞ of L2 (the rest for the weights streaming through, the window rows and the output
    /// tiles): `3 · 36 · 4 · nb · slab ≤ ⅞ · L2`, rounded down to a multiple of 16 channels.
    /// A slab is also the inner dimension of the 36 products, so it is at most the GEMM's
    /// L1 bound for the `mr × nb` micro-kernel.
    pub fn derive(c: &cpu::Caches, mr: usize, nb: usize) -> WinogradBlocking {
        let l2_bound = 7 * c.l2 / 8 / (3 * 36 * 4 * nb.max(1));
        let l1_bound = crate::gemm::Blocking::derive(c, mr, nb).kc;
        let slab = (l2_bound.min(l1_bound) / 16 * 16).max(16);
        WinogradBlocking { slab, chunk: 2 * slab }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The values the constants had on the machines they were tuned on, where the model
    /// gives them, and sane values on the others.
    #[test]
    fn derived_blocking_on_known_caches() {
        let zen4 = cpu::Caches {
            l1d: 32 << 10,
            l1d_ways: 8,
            l2: 1 << 20,
            l3_per_core: 2 << 20,
            source: "test",
        };
        let zen2 = cpu::Caches { l2: 512 << 10, ..zen4 };
        assert_eq!(
            WinogradBlocking::derive(&zen4, 14, 32),
            WinogradBlocking { slab: 64, chunk: 128 }
        );
        assert_eq!(
            WinogradBlocking::derive(&zen2, 6, 16),
            WinogradBlocking { slab: 64, chunk: 128 }
        );
        // 1×1: the GEMM's kc for the same micro-tile.
        assert_eq!(
            direct_slab_taps(&zen4, 14, 32, 1),
            crate::gemm::Blocking::derive(&zen4, 14, 32).kc
        );
        for (mr, nr) in [(14, 32), (6, 16), (4, 8)] {
            for kw in [1, 3, 7, 14] {
                let kc = direct_slab_taps(&cpu::Caches::DEFAULT, mr, nr, kw);
                assert!((32..=4096).contains(&kc), "{mr}×{nr} kw {kw}: {kc}");
            }
        }
    }
}
