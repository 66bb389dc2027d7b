//! Packing for the f32 driver (A in `MR`-row panels per task, B in `KC × NR` panels per `NC`
//! block), operands packed once ([`PackedB`], for f32 or bf16), and the [`Precision`] they
//! are packed for.

use std::fmt;

use rayon::prelude::*;

use super::blocking::{blocking, Blocking};
use crate::bf16::{self, PackedBf16};
use crate::cpu::{self, Isa};
use crate::mat::{MatRef, PackB};

/// The arithmetic of a matrix product (like PyTorch's `set_float32_matmul_precision`), an
/// option of each product ([`super::Gemm::precision`]) and of each packed operand.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// f32 inputs, f32 multiply-adds.
    #[default]
    F32,
    /// Inputs rounded to bf16 (round to nearest even), f32 accumulation, on a bf16 engine
    /// (AMX or AVX512-BF16); f32 where the CPU has neither (see [`Precision::resolved`]).
    Bf16,
}

impl Precision {
    /// The precision products asked for this one actually run at here: bf16 only where this
    /// process has a bf16 engine ([`bf16::available`]), f32 otherwise.
    pub fn resolved(self) -> Precision {
        match self {
            Precision::Bf16 if bf16::available() => Precision::Bf16,
            _ => Precision::F32,
        }
    }

    /// `f32` or `bf16`.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }
}

/// A right-hand operand packed once, for products that reuse it (a layer's weights, one
/// attention head's keys and values): for the f32 kernel family of this process, or rounded
/// to bf16 for the bf16 engines.
pub struct PackedB {
    pub(super) k: usize,
    pub(super) n: usize,
    pub(super) isa: Isa,
    /// The blocking it was packed with (slab length and column block), which the driver follows.
    pub(super) blocking: Blocking,
    pub(super) data: Vec<f32>,
    /// Start of each (column block, inner slab) in `data`, column blocks outer.
    pub(super) offsets: Vec<usize>,
    /// Packed for the bf16 engines instead.
    pub(super) bf16: Option<PackedBf16>,
}

impl fmt::Debug for PackedB {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let kernels = if self.bf16.is_some() { "bf16" } else { self.isa.name() };
        write!(f, "PackedB({}×{}, {kernels})", self.k, self.n)
    }
}

impl PackedB {
    /// Packs `b` for products at `precision` (resolved: f32 where there is no bf16 engine), on
    /// rayon's pool.
    pub fn new(b: MatRef<'_>, precision: Precision) -> Self {
        PackedB::pack(cpu::isa(), &b, precision, true)
    }

    /// [`PackedB::new`] on the calling thread only.
    pub fn new_serial(b: MatRef<'_>, precision: Precision) -> Self {
        PackedB::pack(cpu::isa(), &b, precision, false)
    }

    fn pack<B: PackB>(isa: Isa, b: &B, precision: Precision, parallel: bool) -> Self {
        let (k, n) = (b.rows(), b.cols());
        let blocking = blocking(isa);
        if precision.resolved() == Precision::Bf16 {
            let bf16 = Some(PackedBf16::new(b, parallel));
            return PackedB { k, n, isa, blocking, data: Vec::new(), offsets: Vec::new(), bf16 };
        }
        let (nr, ks) = (blocking.nr, blocking.slab(k));
        let threads = if parallel { rayon::current_num_threads() } else { 1 };
        let mut data = Vec::with_capacity(n.div_ceil(nr) * nr * k);
        let mut offsets = Vec::new();
        for j0 in (0..n).step_by(blocking.nc) {
            let nc = blocking.nc.min(n - j0);
            let panels = nc.div_ceil(nr);
            for p0 in (0..k).step_by(ks) {
                let kc = ks.min(k - p0);
                offsets.push(data.len());
                let start = data.len();
                data.resize(start + panels * kc * nr, 0.0);
                pack_b(b, p0, kc, j0, nc, nr, &mut data[start..], threads);
            }
        }
        PackedB { k, n, isa, blocking, data, offsets, bf16: None }
    }

    /// Rows (`k`).
    pub fn rows(&self) -> usize {
        self.k
    }

    /// Columns (`n`).
    pub fn cols(&self) -> usize {
        self.n
    }

    /// The precision it was packed for (and products with it run at).
    pub fn precision(&self) -> Precision {
        if self.bf16.is_some() {
            Precision::Bf16
        } else {
            Precision::F32
        }
    }
}

/// Where the driver gets each packed slab of B: packed on the fly into a scratch buffer, or
/// borrowed from a [`PackedB`].
pub(super) trait Source {
    fn dims(&self) -> (usize, usize);
    /// The blocking the driver must follow (a packed operand's own).
    fn blocking(&self, isa: Isa) -> Blocking;
    #[allow(clippy::too_many_arguments)]
    fn slab<'s>(
        &'s self,
        block: usize,
        j0: usize,
        nc: usize,
        p0: usize,
        kc: usize,
        nr: usize,
        scratch: &'s mut Vec<f32>,
        threads: usize,
    ) -> &'s [f32];
}

pub(super) struct OnTheFly<'a, B: PackB>(pub &'a B);

impl<B: PackB> Source for OnTheFly<'_, B> {
    fn dims(&self) -> (usize, usize) {
        (self.0.rows(), self.0.cols())
    }

    fn blocking(&self, isa: Isa) -> Blocking {
        blocking(isa)
    }

    fn slab<'s>(
        &'s self,
        _block: usize,
        j0: usize,
        nc: usize,
        p0: usize,
        kc: usize,
        nr: usize,
        scratch: &'s mut Vec<f32>,
        threads: usize,
    ) -> &'s [f32] {
        scratch.resize(nc.div_ceil(nr) * kc * nr, 0.0);
        pack_b(self.0, p0, kc, j0, nc, nr, scratch, threads);
        scratch
    }
}

impl Source for PackedB {
    fn dims(&self) -> (usize, usize) {
        (self.k, self.n)
    }

    fn blocking(&self, _isa: Isa) -> Blocking {
        self.blocking
    }

    fn slab<'s>(
        &'s self,
        block: usize,
        _j0: usize,
        nc: usize,
        _p0: usize,
        kc: usize,
        nr: usize,
        _scratch: &'s mut Vec<f32>,
        _threads: usize,
    ) -> &'s [f32] {
        &self.data[self.offsets[block]..][..nc.div_ceil(nr) * kc * nr]
    }
}

/// Packs rows `i0..i0+rows`, inner indices `p0..p0+kc` of A into panels of `mr` rows: panel
/// `r`, step `p` holds `A[i0 + r·mr + i, p0 + p]` for `i < mr` (zero past the last row).
pub(super) fn pack_a(
    a: MatRef<'_>,
    i0: usize,
    rows: usize,
    p0: usize,
    kc: usize,
    mr: usize,
    dst: &mut [f32],
) {
    for (r, panel) in dst.chunks_exact_mut(kc * mr).enumerate() {
        let first = i0 + r * mr;
        let live = mr.min(i0 + rows - first);
        if a.cs == 1 {
            // Rows are contiguous: walk each row once.
            for i in 0..live {
                let src = &a.data[(first + i) * a.rs + p0..][..kc];
                for (p, v) in src.iter().enumerate() {
                    panel[p * mr + i] = *v;
                }
            }
        } else if a.rs == 1 && live == mr {
            // Columns are contiguous (a transposed view): each step's rows are adjacent. Fixed
            // lengths for the micro-kernels' tile heights, so that no copy becomes a call.
            let at = |p: usize| first + (p0 + p) * a.cs;
            match mr {
                6 => steps::<6>(a.data, panel, kc, at),
                14 => steps::<14>(a.data, panel, kc, at),
                _ => (0..kc).for_each(|p| {
                    panel[p * mr..(p + 1) * mr].copy_from_slice(&a.data[at(p)..][..mr])
                }),
            }
        } else {
            for p in 0..kc {
                for i in 0..live {
                    panel[p * mr + i] = a.data[(first + i) * a.rs + (p0 + p) * a.cs];
                }
            }
        }
        if live < mr {
            for p in 0..kc {
                panel[p * mr + live..(p + 1) * mr].fill(0.0);
            }
        }
    }
}

/// Step `p` of a panel of `MR` rows: the `MR` values from `src[at(p)..]`.
fn steps<const MR: usize>(src: &[f32], panel: &mut [f32], kc: usize, at: impl Fn(usize) -> usize) {
    for (p, dst) in panel.chunks_exact_mut(MR).take(kc).enumerate() {
        let v: &[f32; MR] = src[at(p)..][..MR].try_into().expect("MR values");
        dst.copy_from_slice(v);
    }
}

/// Packs inner indices `p0..p0+kc`, columns `j0..j0+nc` of B into panels of `nr` columns:
/// panel `q`, step `p` holds `B[p0 + p, j0 + q·nr + j]` for `j < nr` (zero past the last column).
#[allow(clippy::too_many_arguments)]
fn pack_b<B: PackB>(
    b: &B,
    p0: usize,
    kc: usize,
    j0: usize,
    nc: usize,
    nr: usize,
    dst: &mut [f32],
    threads: usize,
) {
    let pack = |(q, panel): (usize, &mut [f32])| {
        let first = j0 + q * nr;
        b.pack_panel(p0, kc, first, nr.min(j0 + nc - first), nr, panel);
    };
    if threads > 1 && nc > nr {
        dst.par_chunks_exact_mut(kc * nr).enumerate().for_each(pack);
    } else {
        dst.chunks_exact_mut(kc * nr).enumerate().for_each(pack);
    }
}
