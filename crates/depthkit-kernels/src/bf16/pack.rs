//! Rounding to bf16 and the packed panels both engines read: A per task in panels of 32 rows
//! (`[k/32][32 rows][32]`), B per slab in panels of 32 columns in the VNNI layout
//! (`[k/32][16 pairs][32 columns][2]`), k padded with zeros to a multiple of 32.

use rayon::prelude::*;

use super::blocking::{Bf16Blocking, TILE};
use crate::mat::{MatRef, PackB};

/// f32 → bf16, rounding to nearest even (NaN stays NaN).
#[inline(always)]
pub fn to_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        ((b >> 16) as u16) | 0x40
    } else {
        ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
    }
}

/// bf16 → f32 (exact).
#[inline(always)]
pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// Whether the vector conversions of `avx512.rs` can run.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
#[inline(always)]
fn vector() -> bool {
    super::avx512::available()
}

/// Converts `src` to bf16 into `dst[..src.len()]` and zeroes the rest of `dst`.
#[inline(always)]
fn convert(src: &[f32], dst: &mut [u16]) {
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    if dst.len() == 32 && vector() {
        // SAFETY: the CPU has AVX512-BF16 and BW (checked); 32 outputs, ≤ 32 inputs.
        unsafe { super::avx512::convert32(src, dst) };
        return;
    }
    for (o, &v) in dst.iter_mut().zip(src) {
        *o = to_bf16(v);
    }
    dst[src.len()..].fill(0);
}

/// One A panel: rows `row0..row0+32` (zero at and past `end`), inner indices `p0..p0+kc`
/// padded to `kb·32`, as `[kb][32 rows][32]` bf16.
pub(super) fn pack_a_panel(
    a: MatRef<'_>,
    row0: usize,
    end: usize,
    p0: usize,
    kc: usize,
    kb: usize,
    dst: &mut [u16],
) {
    for i in 0..TILE {
        let row = row0 + i;
        for blk in 0..kb {
            let out = &mut dst[blk * 1024 + i * 32..blk * 1024 + i * 32 + 32];
            let (s0, s1) = (blk * 32, (blk * 32 + 32).min(kc));
            if row >= end {
                out.fill(0);
            } else if let Some(src) = a.row_slice(row, p0 + s0, s1 - s0) {
                convert(src, out);
            } else {
                for (t, o) in out.iter_mut().enumerate() {
                    *o = if s0 + t < kc { to_bf16(a.at(row, p0 + s0 + t)) } else { 0 };
                }
            }
        }
    }
}

/// One B panel of 32 columns from `first` (`live` of them real), inner indices `p0..p0+kc`
/// padded to `kb·32`, in the VNNI layout `[kb][16 pairs][32 columns][2]`.
#[allow(clippy::too_many_arguments)]
fn pack_b_panel<B: PackB>(
    b: &B,
    p0: usize,
    kc: usize,
    kb: usize,
    first: usize,
    live: usize,
    dst: &mut [u16],
    tmp: &mut Vec<f32>,
) {
    tmp.resize(kb * 32 * 32, 0.0);
    b.pack_panel(p0, kc, first, live, 32, &mut tmp[..kc * 32]);
    tmp[kc * 32..].fill(0.0);
    for blk in 0..kb {
        let out = &mut dst[blk * 1024..(blk + 1) * 1024];
        let src = &tmp[blk * 1024..(blk + 1) * 1024];
        for pair in 0..16 {
            let (r0, r1) = (&src[2 * pair * 32..][..32], &src[(2 * pair + 1) * 32..][..32]);
            let o = &mut out[pair * 64..pair * 64 + 64];
            #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
            if vector() {
                // SAFETY: checked CPU features; 32 + 32 values in, 64 out.
                unsafe { super::avx512::interleave32(r0, r1, o) };
                continue;
            }
            for j in 0..32 {
                o[2 * j] = to_bf16(r0[j]);
                o[2 * j + 1] = to_bf16(r1[j]);
            }
        }
    }
}

/// Packs columns `j0..j0+nc`, inner indices `p0..p0+kc` of B into `dst` (panels of 32
/// columns, on rayon's pool when `threads > 1`).
fn pack_slab<B: PackB>(
    b: &B,
    j0: usize,
    nc: usize,
    p0: usize,
    kc: usize,
    dst: &mut [u16],
    threads: usize,
) {
    let kb = kc.div_ceil(32);
    let pack = |(q, dst): (usize, &mut [u16]), tmp: &mut Vec<f32>| {
        let first = j0 + q * 32;
        pack_b_panel(b, p0, kc, kb, first, 32.min(j0 + nc - first), dst, tmp);
    };
    if threads > 1 && nc > 32 {
        dst.par_chunks_mut(kb * 1024).enumerate().for_each_init(Vec::new, |t, x| pack(x, t));
    } else {
        let mut tmp = Vec::new();
        dst.chunks_mut(kb * 1024).enumerate().for_each(|x| pack(x, &mut tmp));
    }
}

/// Where the driver gets each packed bf16 slab of B.
pub(crate) trait Source: Sync {
    fn dims(&self) -> (usize, usize);
    /// The blocking the driver must follow (a packed operand's own).
    fn blocking(&self) -> Bf16Blocking;
    #[allow(clippy::too_many_arguments)]
    fn slab<'s>(
        &'s self,
        block: usize,
        j0: usize,
        nc: usize,
        p0: usize,
        kc: usize,
        scratch: &'s mut Vec<u16>,
        threads: usize,
    ) -> &'s [u16];
}

/// An operand packed slab by slab as the driver reaches it.
pub(crate) struct OnTheFly<'a, B>(pub &'a B);

impl<B: PackB> Source for OnTheFly<'_, B> {
    fn dims(&self) -> (usize, usize) {
        (self.0.rows(), self.0.cols())
    }

    fn blocking(&self) -> Bf16Blocking {
        super::blocking::blocking()
    }

    fn slab<'s>(
        &'s self,
        _block: usize,
        j0: usize,
        nc: usize,
        p0: usize,
        kc: usize,
        scratch: &'s mut Vec<u16>,
        threads: usize,
    ) -> &'s [u16] {
        scratch.resize(nc.div_ceil(32) * kc.div_ceil(32) * 1024, 0);
        pack_slab(self.0, j0, nc, p0, kc, scratch, threads);
        scratch
    }
}

/// A right-hand operand rounded to bf16 and packed once (inside a `gemm::PackedB`).
pub(crate) struct PackedBf16 {
    k: usize,
    n: usize,
    blocking: Bf16Blocking,
    data: Vec<u16>,
    /// Start of each (column block, inner slab) in `data`, column blocks outer.
    offsets: Vec<usize>,
}

impl std::fmt::Debug for PackedBf16 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PackedBf16({}×{})", self.k, self.n)
    }
}

impl PackedBf16 {
    /// Packs `b` (on rayon's pool when `parallel`).
    pub(crate) fn new<B: PackB>(b: &B, parallel: bool) -> Self {
        let (k, n) = (b.rows(), b.cols());
        let bl = super::blocking::blocking();
        let threads = if parallel { rayon::current_num_threads() } else { 1 };
        let (mut data, mut offsets) = (Vec::new(), Vec::new());
        for j0 in (0..n).step_by(bl.nc) {
            let nc = bl.nc.min(n - j0);
            for p0 in (0..k).step_by(bl.kc) {
                let kc = bl.kc.min(k - p0);
                offsets.push(data.len());
                let start = data.len();
                data.resize(start + nc.div_ceil(32) * kc.div_ceil(32) * 1024, 0);
                pack_slab(b, j0, nc, p0, kc, &mut data[start..], threads);
            }
        }
        PackedBf16 { k, n, blocking: bl, data, offsets }
    }
}

impl Source for PackedBf16 {
    fn dims(&self) -> (usize, usize) {
        (self.k, self.n)
    }

    fn blocking(&self) -> Bf16Blocking {
        self.blocking
    }

    fn slab<'s>(
        &'s self,
        block: usize,
        _j0: usize,
        nc: usize,
        _p0: usize,
        kc: usize,
        _scratch: &'s mut Vec<u16>,
        _threads: usize,
    ) -> &'s [u16] {
        &self.data[self.offsets[block]..][..nc.div_ceil(32) * kc.div_ceil(32) * 1024]
    }
}
