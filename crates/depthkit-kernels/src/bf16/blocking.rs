//! The cache blocking of the bf16 driver.

/// Rows and columns of the bf16 micro-tile.
pub(crate) const TILE: usize = 32;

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

/// The blocking: one B panel of a slab is 32 KiB of bf16, 8 panels of 32 rows per task.
pub(super) fn blocking() -> Bf16Blocking {
    Bf16Blocking { kc: 512, mc: 256, nc: 2048 }
}
