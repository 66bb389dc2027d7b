//! `C (+)= A · B` in f32: packed panels, register-blocked micro-kernels, threads over tiles.
//!
//! The loop nest is the usual one for packed GEMM (Goto and van de Geijn): for each block of
//! `nc` columns and each slab of `kc` inner indices, B's slab is packed once into panels of
//! `NR` columns (shared by all threads); the rows are cut into blocks of at most `mc`, and each
//! task packs its block of A into panels of `MR` rows and runs the micro-kernel over every
//! `MR × NR` tile of its part of C. A's block stays in L2 and one B panel in L1 while it is
//! reused across the block's row panels. Partial tiles at the edges go through a small buffer;
//! packing pads with zeros, so the micro-kernels only ever see full tiles. `kc`, `mc` and `nc`
//! come from the caches the CPU reports ([`blocking`], [`cpu::caches`]), not from constants
//! tuned on one machine.
//!
//! Sums run over `k` in order within each slab, slab after slab, so results are deterministic
//! for a given shape and machine and do not depend on the thread count.

pub(crate) mod kernels;

use std::cell::RefCell;
use std::fmt;
use std::sync::OnceLock;

use rayon::prelude::*;

use crate::cpu::{self, Isa};
use crate::tile::{SharedOut, Task, TaskGrid};
use kernels::Kernel;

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
    /// The longest slab whose A and B micro-panels still fit in L1 with one way to spare.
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
    /// The blocking for an `mr × nr` micro-kernel on a CPU with these caches (the BLIS
    /// analytical model of Low et al., 2016, for `kc`; half of a level for `mc` and `nc`):
    ///
    /// - `kc`: an `mr × kc` panel of A and a `kc × nr` panel of B stay in L1 together, in
    ///   whole ways of the set-associative cache, one way left for C and the stream of
    ///   loads: A gets `⌊(W − 1)·mr / (mr + nr)⌋` ways (at least one), so
    ///   `kc = ways_A · (L1d / W) / (4·mr)`. `kc_max`: both panels in `W − 1` ways without
    ///   rounding to whole ways, the bound a slab may stretch to.
    /// - `mc`: the task's `mc × kc` block of A, reused by every B panel, fills a quarter of
    ///   L2 (the rest: the B panels and C tiles streaming through; A is mostly read in place
    ///   from row-major activations, rows `lda` apart, so it does not sit in L2 as compactly
    ///   as a packed block, and smaller blocks give the task grid more tasks per thread).
    /// - `nc`: the `kc × nc` slab of packed B fills half of this core's share of the L3.
    pub fn derive(c: &cpu::Caches, mr: usize, nr: usize) -> Blocking {
        let ways = c.l1d_ways.max(2);
        let ways_a = ((ways - 1) * mr / (mr + nr)).max(1);
        let kc = (ways_a * (c.l1d / ways) / (4 * mr)).clamp(32, 1024);
        let kc_max = ((ways - 1) * (c.l1d / ways) / (4 * (mr + nr))).clamp(kc, 1024);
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

/// Below this many multiply-adds a product runs on the calling thread.
const SERIAL_MACS: usize = 1 << 16;

/// A read-only strided f32 matrix: element `(i, j)` is `data[i·row_stride + j·col_stride]`.
#[derive(Clone, Copy)]
pub struct MatRef<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

/// A mutable row-major f32 matrix with a row stride (`ld ≥ cols`).
pub struct MatMut<'a> {
    data: &'a mut [f32],
    rows: usize,
    cols: usize,
    ld: usize,
}

/// A right-hand operand that packs itself: implicit matrices (a convolution's im2col matrix,
/// say) never need to exist in memory.
pub trait PackB: Sync {
    /// Rows (the inner dimension `k`).
    fn rows(&self) -> usize;
    /// Columns (`n`).
    fn cols(&self) -> usize;
    /// Fills one panel: `dst[p·nr + j] = B[p0 + p, j0 + j]` for `p < kc`, `j < live`, and
    /// zero for `live ≤ j < nr`. `dst` holds exactly `kc · nr` values.
    fn pack_panel(&self, p0: usize, kc: usize, j0: usize, live: usize, nr: usize, dst: &mut [f32]);
}

impl PackB for MatRef<'_> {
    fn rows(&self) -> usize {
        self.rows
    }

    fn cols(&self) -> usize {
        self.cols
    }

    fn pack_panel(&self, p0: usize, kc: usize, j0: usize, live: usize, nr: usize, dst: &mut [f32]) {
        if self.rs == 1 && self.cs != 1 {
            // Columns are contiguous (a transposed operand such as a weight or the keys):
            // read each column once and scatter it down the panel, which stays in L1.
            if live < nr {
                dst.fill(0.0);
            }
            for j in 0..live {
                let col = &self.data[(j0 + j) * self.cs + p0..][..kc];
                for (p, v) in col.iter().enumerate() {
                    dst[p * nr + j] = *v;
                }
            }
            return;
        }
        for p in 0..kc {
            let out = &mut dst[p * nr..(p + 1) * nr];
            let row = (p0 + p) * self.rs;
            if self.cs == 1 {
                out[..live].copy_from_slice(&self.data[row + j0..row + j0 + live]);
            } else {
                for (j, o) in out[..live].iter_mut().enumerate() {
                    *o = self.data[row + (j0 + j) * self.cs];
                }
            }
            out[live..].fill(0.0);
        }
    }
}

/// A right-hand operand packed once, for products that reuse it (a layer's weights, one
/// attention head's keys and values). Packed for the kernel family of this process.
pub struct PackedB {
    k: usize,
    n: usize,
    isa: Isa,
    /// The blocking it was packed with (slab length and column block), which `run` follows.
    blocking: Blocking,
    data: Vec<f32>,
    /// Start of each (column block, inner slab) in `data`, column blocks outer.
    offsets: Vec<usize>,
    /// Packed for the bf16 kernels (AMX or AVX512-BF16) instead (when [`precision`] was bf16 at packing time).
    bf16: Option<crate::amx::PackedBf16>,
}

/// What happens to each value of C once its sum is complete, while the tile is still in cache:
/// `C[i, j] = act(C[i, j] + bias) · scale[j] + residual[i, j]`, the bias one value per column
/// (a linear layer) or per row (a convolution's output channels). Saves the passes over C that
/// separate ops would make (a transformer's LayerScale and residual add are the last two).
#[derive(Debug, Clone, Copy, Default)]
pub struct Epilogue<'a> {
    /// Added first.
    pub bias: Bias<'a>,
    /// Applied after the bias.
    pub act: Act,
    /// Then multiplied in, one value per column.
    pub scale: Option<&'a [f32]>,
    /// Then added: a row-major matrix the shape of C with this row stride.
    pub residual: Option<(&'a [f32], usize)>,
}

/// The bias of an [`Epilogue`].
#[derive(Debug, Clone, Copy, Default)]
pub enum Bias<'a> {
    /// None.
    #[default]
    None,
    /// `bias[j]` added to column `j` (length: the columns of C).
    Columns(&'a [f32]),
    /// `bias[i]` added to row `i` (length: the rows of C).
    Rows(&'a [f32]),
}

/// An element-wise activation applied by an [`Epilogue`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Act {
    /// The identity.
    #[default]
    None,
    /// `max(x, 0)`.
    Relu,
    /// The exact (erf) GELU of [`crate::activation::gelu_erf_in_place`].
    GeluErf,
}

impl Epilogue<'_> {
    /// Nothing to do.
    pub const NONE: Epilogue<'static> =
        Epilogue { bias: Bias::None, act: Act::None, scale: None, residual: None };

    pub(crate) fn is_identity(&self) -> bool {
        matches!(self.bias, Bias::None)
            && self.act == Act::None
            && self.scale.is_none()
            && self.residual.is_none()
    }

    /// Applies the epilogue to `row`, the values of row `i` of C from column `col0` on.
    pub(crate) fn apply(&self, row: &mut [f32], i: usize, col0: usize) {
        self.add_bias(row, i, col0);
        match self.act {
            Act::None => {}
            Act::Relu => row.iter_mut().for_each(|v| *v = v.max(0.0)),
            Act::GeluErf => crate::activation::gelu_erf_in_place(row),
        }
        self.scale_and_add(row, i, col0);
    }

    /// The bias step of [`Epilogue::apply`].
    pub(crate) fn add_bias(&self, row: &mut [f32], i: usize, col0: usize) {
        match self.bias {
            Bias::None => {}
            Bias::Columns(b) => {
                let len = row.len();
                row.iter_mut().zip(&b[col0..col0 + len]).for_each(|(v, b)| *v += b);
            }
            Bias::Rows(b) => {
                let b = b[i];
                row.iter_mut().for_each(|v| *v += b);
            }
        }
    }

    /// The scale and residual steps of [`Epilogue::apply`].
    pub(crate) fn scale_and_add(&self, row: &mut [f32], i: usize, col0: usize) {
        let len = row.len();
        if let Some(s) = self.scale {
            row.iter_mut().zip(&s[col0..col0 + len]).for_each(|(v, s)| *v *= s);
        }
        if let Some((r, ld)) = self.residual {
            let r = &r[i * ld + col0..][..len];
            row.iter_mut().zip(r).for_each(|(v, r)| *v += r);
        }
    }

    /// Checks that the bias, scale and residual fit an `m × n` output.
    pub(crate) fn check(&self, m: usize, n: usize) -> Result<(), GemmError> {
        let bias = match self.bias {
            Bias::None => None,
            Bias::Columns(b) => Some((b.len(), n, "columns")),
            Bias::Rows(b) => Some((b.len(), m, "rows")),
        };
        if let Some((len, want, what)) = bias {
            if len != want {
                return Err(GemmError(format!(
                    "gemm: a bias of {len} values for an output of {want} {what}"
                )));
            }
        }
        if let Some(s) = self.scale {
            if s.len() != n {
                return Err(GemmError(format!(
                    "gemm: a scale of {} values for an output of {n} columns",
                    s.len()
                )));
            }
        }
        if let Some((r, ld)) = self.residual {
            let fits = m == 0 || n == 0 || (ld >= n && (m - 1) * ld + n <= r.len());
            if !fits {
                return Err(GemmError(format!(
                    "gemm: a residual of {} values (row stride {ld}) for a {m}×{n} output",
                    r.len()
                )));
            }
        }
        Ok(())
    }
}

/// The arithmetic of f32 matrix products (like PyTorch's `set_float32_matmul_precision`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    /// f32 inputs, f32 multiply-adds.
    F32,
    /// Inputs rounded to bf16, products accumulated in f32, on AMX tiles where the CPU and
    /// OS offer them, with AVX512-BF16 dot products where only those exist (f32 elsewhere).
    Bf16,
}

static PRECISION: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(0);

/// Sets the precision of every later product of this process (f32 by default).
pub fn set_precision(p: Precision) {
    PRECISION.store(p as u8, std::sync::atomic::Ordering::Relaxed);
}

/// The precision products actually run at: bf16 only if requested and a bf16 engine (AMX or
/// AVX512-BF16) is available.
pub fn precision() -> Precision {
    if PRECISION.load(std::sync::atomic::Ordering::Relaxed) == Precision::Bf16 as u8
        && crate::amx::available()
    {
        Precision::Bf16
    } else {
        Precision::F32
    }
}

impl fmt::Debug for PackedB {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "PackedB({}×{}, {})", self.k, self.n, self.isa.name())
    }
}

impl PackedB {
    /// Packs `b` for [`cpu::isa`]'s kernels.
    pub fn new(b: MatRef<'_>) -> Self {
        PackedB::new_with(cpu::isa(), &b, true)
    }

    /// Packs `b` on the calling thread only.
    pub fn new_serial(b: MatRef<'_>) -> Self {
        PackedB::new_with(cpu::isa(), &b, false)
    }

    fn new_with<B: PackB>(isa: Isa, b: &B, parallel: bool) -> Self {
        let (k, n) = (b.rows(), b.cols());
        if precision() == Precision::Bf16 {
            let bf16 = Some(crate::amx::PackedBf16::new(b, parallel));
            let blocking = blocking(isa);
            return PackedB { k, n, isa, blocking, data: Vec::new(), offsets: Vec::new(), bf16 };
        }
        let blocking = blocking(isa);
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
}

/// Where `run` gets each packed slab of B: packed on the fly into a scratch buffer, or
/// borrowed from a [`PackedB`].
trait Source {
    fn dims(&self) -> (usize, usize);
    /// The blocking `run` must follow (a packed operand's own).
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

struct OnTheFly<'a, B: PackB>(&'a B);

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

/// `C (+)= A · B` with B packed beforehand ([`PackedB`]); `serial` keeps the work on the
/// calling thread.
///
/// # Errors
/// As [`gemm`], and if `b` was packed for another kernel family.
pub fn gemm_prepacked(
    a: MatRef<'_>,
    b: &PackedB,
    c: MatMut<'_>,
    accumulate: bool,
    serial: bool,
) -> Result<(), GemmError> {
    gemm_prepacked_with(a, b, c, accumulate, serial, &Epilogue::NONE)
}

/// [`gemm_prepacked`] followed by `epi` on every value of C: `C = act((C +) A·B + bias)`.
///
/// # Errors
/// As [`gemm_prepacked`], and when the bias does not have one value per column of C.
pub fn gemm_prepacked_with(
    a: MatRef<'_>,
    b: &PackedB,
    c: MatMut<'_>,
    accumulate: bool,
    serial: bool,
    epi: &Epilogue<'_>,
) -> Result<(), GemmError> {
    epi.check(a.rows, b.n)?;
    if let Some(p) = &b.bf16 {
        return crate::amx::gemm_bf16_prepacked_with(a, p, c, accumulate, !serial, epi);
    }
    if b.isa != cpu::isa() {
        return Err(GemmError(format!("gemm: B was packed for {}", b.isa.name())));
    }
    check_and_run(b.isa, a, b, c, accumulate, !serial, epi)
}

/// A matrix whose strides reach outside its data, or operands whose shapes do not fit.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GemmError(String);

impl fmt::Display for GemmError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for GemmError {}

impl GemmError {
    pub(crate) fn new(msg: String) -> Self {
        GemmError(msg)
    }
}

fn last_index(rows: usize, cols: usize, rs: usize, cs: usize) -> Option<usize> {
    if rows == 0 || cols == 0 {
        return Some(0);
    }
    (rows - 1).checked_mul(rs)?.checked_add((cols - 1).checked_mul(cs)?)
}

impl<'a> MatRef<'a> {
    /// A `rows × cols` view with the given strides (in elements).
    ///
    /// # Errors
    /// If the last element lies outside `data`.
    pub fn new(
        data: &'a [f32],
        rows: usize,
        cols: usize,
        row_stride: usize,
        col_stride: usize,
    ) -> Result<Self, GemmError> {
        match last_index(rows, cols, row_stride, col_stride) {
            Some(last) if rows == 0 || cols == 0 || last < data.len() => {
                Ok(MatRef { data, rows, cols, rs: row_stride, cs: col_stride })
            }
            _ => Err(GemmError(format!(
                "a {rows}×{cols} matrix with strides ({row_stride}, {col_stride}) does not fit in {} elements",
                data.len()
            ))),
        }
    }

    /// A contiguous row-major `rows × cols` matrix.
    ///
    /// # Errors
    /// If `data` is shorter than `rows · cols`.
    pub fn row_major(data: &'a [f32], rows: usize, cols: usize) -> Result<Self, GemmError> {
        MatRef::new(data, rows, cols, cols, 1)
    }

    /// The transpose (a view; nothing is copied).
    pub fn t(self) -> Self {
        MatRef { data: self.data, rows: self.cols, cols: self.rows, rs: self.cs, cs: self.rs }
    }

    /// Rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Row `i`, columns `j..j+len`, as a slice when columns are contiguous.
    #[inline(always)]
    pub fn row_slice(&self, i: usize, j: usize, len: usize) -> Option<&'a [f32]> {
        (self.cs == 1 || len <= 1).then(|| &self.data[i * self.rs + j..][..len])
    }

    /// Element `(i, j)` (bounds-checked).
    #[inline(always)]
    pub fn at(&self, i: usize, j: usize) -> f32 {
        self.data[i * self.rs + j * self.cs]
    }

    /// Columns.
    pub fn cols(&self) -> usize {
        self.cols
    }
}

impl<'a> MatMut<'a> {
    /// A row-major `rows × cols` matrix whose rows start `ld` elements apart.
    ///
    /// # Errors
    /// If `ld < cols` or the last element lies outside `data`.
    pub fn new(
        data: &'a mut [f32],
        rows: usize,
        cols: usize,
        ld: usize,
    ) -> Result<Self, GemmError> {
        let fits = rows == 0 || cols == 0 || (rows - 1) * ld + cols <= data.len();
        if ld < cols || !fits {
            return Err(GemmError(format!(
                "a {rows}×{cols} output with row stride {ld} does not fit in {} elements",
                data.len()
            )));
        }
        Ok(MatMut { data, rows, cols, ld })
    }

    /// A contiguous row-major `rows × cols` matrix.
    ///
    /// # Errors
    /// If `data` is shorter than `rows · cols`.
    pub fn row_major(data: &'a mut [f32], rows: usize, cols: usize) -> Result<Self, GemmError> {
        MatMut::new(data, rows, cols, cols)
    }

    /// (rows, cols, row stride, data).
    #[cfg_attr(not(all(target_arch = "x86_64", target_os = "linux")), allow(dead_code))]
    pub(crate) fn parts(self) -> (usize, usize, usize, &'a mut [f32]) {
        (self.rows, self.cols, self.ld, self.data)
    }
}

/// `C = A · B` (or `C += A · B` with `accumulate`), using the best micro-kernel of this CPU
/// ([`cpu::isa`]) and rayon's current thread pool, at the process's [`precision`].
///
/// # Errors
/// If `A` is `m × k`, `B` is not `k × n` or `C` is not `m × n`.
pub fn gemm(
    a: MatRef<'_>,
    b: MatRef<'_>,
    c: MatMut<'_>,
    accumulate: bool,
) -> Result<(), GemmError> {
    at_precision(a, &b, c, accumulate, true)
}

/// [`gemm`] on the calling thread only (for callers that already run one product per thread).
///
/// # Errors
/// As [`gemm`].
pub fn gemm_serial(
    a: MatRef<'_>,
    b: MatRef<'_>,
    c: MatMut<'_>,
    accumulate: bool,
) -> Result<(), GemmError> {
    at_precision(a, &b, c, accumulate, false)
}

/// `C (+)= A · B` for a right-hand operand that packs itself ([`PackB`]), on rayon's pool.
///
/// # Errors
/// As [`gemm`].
pub fn gemm_packed_b<B: PackB>(
    a: MatRef<'_>,
    b: &B,
    c: MatMut<'_>,
    accumulate: bool,
) -> Result<(), GemmError> {
    at_precision(a, b, c, accumulate, true)
}

/// [`gemm_packed_b`] in f32 with a chosen kernel family, whatever the [`precision`].
///
/// # Errors
/// As [`gemm_with`].
pub fn gemm_packed_b_with<B: PackB>(
    isa: Isa,
    a: MatRef<'_>,
    b: &B,
    c: MatMut<'_>,
    accumulate: bool,
) -> Result<(), GemmError> {
    gemm_impl(isa, a, b, c, accumulate, true)
}

/// The bf16 kernels (AMX or AVX512-BF16) at bf16 [`precision`], the best f32 family otherwise.
fn at_precision<B: PackB>(
    a: MatRef<'_>,
    b: &B,
    c: MatMut<'_>,
    accumulate: bool,
    parallel: bool,
) -> Result<(), GemmError> {
    if precision() == Precision::Bf16 {
        return crate::amx::gemm_bf16(a, b, c, accumulate, parallel);
    }
    gemm_impl(cpu::isa(), a, b, c, accumulate, parallel)
}

/// [`gemm`] in f32 with a chosen kernel family, whatever the [`precision`] (tests and
/// benchmarks compare families; convolutions stay f32 at bf16 precision).
///
/// # Errors
/// As [`gemm`], and if `isa` cannot run on this CPU.
pub fn gemm_with(
    isa: Isa,
    a: MatRef<'_>,
    b: MatRef<'_>,
    c: MatMut<'_>,
    accumulate: bool,
) -> Result<(), GemmError> {
    gemm_impl(isa, a, &b, c, accumulate, true)
}

fn gemm_impl<B: PackB>(
    isa: Isa,
    a: MatRef<'_>,
    b: &B,
    c: MatMut<'_>,
    accumulate: bool,
    parallel: bool,
) -> Result<(), GemmError> {
    check_and_run(isa, a, &OnTheFly(b), c, accumulate, parallel, &Epilogue::NONE)
}

fn check_and_run<S: Source>(
    isa: Isa,
    a: MatRef<'_>,
    b: &S,
    c: MatMut<'_>,
    accumulate: bool,
    parallel: bool,
    epi: &Epilogue<'_>,
) -> Result<(), GemmError> {
    let (m, k) = (a.rows, a.cols);
    let (kb, n) = b.dims();
    if kb != k || c.rows != m || c.cols != n {
        return Err(GemmError(format!(
            "gemm: A is {m}×{k}, B is {kb}×{n}, C is {}×{} (expected {m}×{n})",
            c.rows, c.cols
        )));
    }
    if !cpu::supported(isa) {
        return Err(GemmError(format!("gemm: this CPU cannot run the {} kernels", isa.name())));
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        for i in 0..m {
            let row = &mut c.data[i * c.ld..i * c.ld + n];
            if !accumulate {
                row.fill(0.0);
            }
            epi.apply(row, i, 0);
        }
        return Ok(());
    }
    let ld = c.ld;
    run(isa, a, b, SharedOut::new(c.data), ld, accumulate, parallel, epi);
    Ok(())
}

/// `A · B` with B packed beforehand, followed by `epi`, into a new row-major `m × n` matrix
/// that is never zero-filled (every value is written once by the product): as
/// [`gemm_prepacked_with`] on a fresh zeroed buffer, one pass over the output less.
///
/// # Errors
/// As [`gemm_prepacked_with`].
pub fn gemm_prepacked_new(
    a: MatRef<'_>,
    b: &PackedB,
    serial: bool,
    epi: &Epilogue<'_>,
) -> Result<Vec<f32>, GemmError> {
    let (m, n) = (a.rows, b.n);
    let plain = b.bf16.is_some() || a.cols != b.k || m * n == 0 || b.k == 0;
    if plain || b.isa != cpu::isa() || !cpu::supported(b.isa) {
        // The checked path reports the errors, and handles the degenerate and bf16 cases.
        let mut c = vec![0f32; m * n];
        gemm_prepacked_with(a, b, MatMut::row_major(&mut c, m, n)?, false, serial, epi)?;
        return Ok(c);
    }
    epi.check(m, n)?;
    let mut c: Vec<f32> = Vec::with_capacity(m * n);
    run(b.isa, a, b, SharedOut::spare(&mut c), n, false, !serial, epi);
    // SAFETY: without accumulation the driver writes every value of the m × n output: the
    // first inner slab of each column block covers every row block and column panel, full
    // tiles in place and partial ones through `write_tile`, before any value is read back
    // (later slabs add to what the first wrote); k > 0 here.
    unsafe { c.set_len(m * n) };
    Ok(c)
}

fn kernel_for(isa: Isa) -> Kernel {
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => kernels::x86::AVX512,
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma => kernels::x86::AVX2,
        _ => kernels::PORTABLE,
    }
}

thread_local! {
    static PACK_A: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// The driver: `C (+)= A·B` into `out` (an `m × n` matrix with row stride `ld`).
#[allow(clippy::too_many_arguments)]
fn run<S: Source>(
    isa: Isa,
    a: MatRef<'_>,
    b: &S,
    out: SharedOut,
    ld: usize,
    accumulate: bool,
    parallel: bool,
    epi: &Epilogue<'_>,
) {
    let kernel = kernel_for(isa);
    let (m, k) = (a.rows, a.cols);
    let n = b.dims().1;
    let (mr, nr) = (kernel.mr, kernel.nr);
    let bl = b.blocking(isa);
    debug_assert_eq!((bl.mr, bl.nr), (mr, nr));
    let (mc, ks) = (bl.mc, bl.slab(k));
    let threads =
        if !parallel || m * n * k <= SERIAL_MACS { 1 } else { rayon::current_num_threads().max(1) };
    let mut packed_b: Vec<f32> = Vec::new();

    let mut block = 0;
    for j0 in (0..n).step_by(bl.nc) {
        let nc = bl.nc.min(n - j0);
        let panels = nc.div_ceil(nr);
        for p0 in (0..k).step_by(ks) {
            let kc = ks.min(k - p0);
            let acc = accumulate || p0 > 0;
            let last = p0 + kc == k;
            let pb = b.slab(block, j0, nc, p0, kc, nr, &mut packed_b, threads);
            block += 1;

            let grid = TaskGrid::new(m, mc, mr, panels, nr, threads);
            grid.run(threads, |Task { i0, rows, q0, q1 }| {
                PACK_A.with(|buf| {
                    let mut buf = buf.borrow_mut();
                    let row_panels = rows.div_ceil(mr);
                    // A row-major A is read in place by the `run_rm` kernels, except for a
                    // partial last panel (which must not read past the last row): only that
                    // one is packed, at the start of `buf`.
                    // Rows a multiple of 4 KiB apart (a [c, 2048] gradient, say) all map to
                    // the same L1 sets and alias one another's loads: those are packed.
                    let in_place = a.cs == 1 && !a.rs.is_multiple_of(1024);
                    let full_panels = if in_place { rows / mr } else { 0 };
                    if in_place {
                        if full_panels < row_panels {
                            buf.resize(kc * mr, 0.0);
                            let first = i0 + full_panels * mr;
                            pack_a(a, first, i0 + rows - first, p0, kc, mr, &mut buf[..kc * mr]);
                        }
                    } else {
                        buf.resize(row_panels * kc * mr, 0.0);
                        pack_a(a, i0, rows, p0, kc, mr, &mut buf);
                    }
                    let mut tile = [0f32; 14 * 32];
                    for q in q0..q1 {
                        let col = j0 + q * nr;
                        let cols = nr.min(j0 + nc - col);
                        let bp = &pb[q * kc * nr..(q + 1) * kc * nr];
                        for r in 0..row_panels {
                            let row = i0 + r * mr;
                            let nrows = mr.min(i0 + rows - row);
                            // The micro-kernel for this panel, writing to (c, ldc, accumulate).
                            let micro = |c: *mut f32, ldc: usize, acc: bool| {
                                if r < full_panels {
                                    let ap = &a.data[row * a.rs + p0..];
                                    // SAFETY: rows row..row+mr < m and columns p0..p0+kc ≤ k of
                                    // a row-major A lie inside `a.data` (checked by
                                    // MatRef::new); B's panel holds kc·nr floats; the tile at
                                    // `c` is this task's; the ISA was checked by gemm_with.
                                    unsafe {
                                        (kernel.run_rm)(
                                            kc,
                                            ap.as_ptr(),
                                            a.rs,
                                            bp.as_ptr(),
                                            c,
                                            ldc,
                                            acc,
                                        )
                                    }
                                } else {
                                    let slot = if in_place { 0 } else { r };
                                    let ap = &buf[slot * kc * mr..(slot + 1) * kc * mr];
                                    // SAFETY: the panels hold kc·mr and kc·nr floats; the tile
                                    // at `c` is this task's; the ISA was checked by gemm_with.
                                    unsafe {
                                        (kernel.run)(kc, ap.as_ptr(), bp.as_ptr(), c, ldc, acc)
                                    }
                                }
                            };
                            if nrows == mr && cols == nr {
                                // The tile (row..row+mr, col..col+nr) lies inside C (checked
                                // by MatMut::new) and belongs to this task alone.
                                micro(out.at(row * ld + col), ld, acc);
                            } else {
                                micro(tile.as_mut_ptr(), nr, false);
                                // SAFETY: row + nrows ≤ m and col + cols ≤ n: inside C and
                                // inside this task's tiles.
                                unsafe {
                                    out.write_tile(row * ld + col, ld, &tile, nr, nrows, cols, acc)
                                };
                            }
                            if last {
                                // SAFETY: the same tile, inside C and this task's; the bias
                                // has n values (checked by the caller).
                                unsafe {
                                    out.finish(row * ld + col, ld, row, nrows, col, cols, epi)
                                };
                            }
                        }
                    }
                });
            });
        }
    }
}

/// Packs rows `i0..i0+rows`, inner indices `p0..p0+kc` of A into panels of `mr` rows: panel
/// `r`, step `p` holds `A[i0 + r·mr + i, p0 + p]` for `i < mr` (zero past the last row).
fn pack_a(a: MatRef<'_>, i0: usize, rows: usize, p0: usize, kc: usize, mr: usize, dst: &mut [f32]) {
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

#[cfg(test)]
mod tests {
    use super::Blocking;
    use crate::cpu::Caches;

    fn caches(l1d_kib: usize, ways: usize, l2_kib: usize, l3_mib: usize) -> Caches {
        Caches {
            l1d: l1d_kib << 10,
            l1d_ways: ways,
            l2: l2_kib << 10,
            l3_per_core: l3_mib << 20,
            source: "test",
        }
    }

    /// Whatever the caches, both micro-panels fit in L1 and the A block in L2, with the
    /// tile's multiples kept; a smaller L1 or L2 never gets larger blocks.
    #[test]
    fn derived_blocking_fits_the_caches() {
        for (mr, nr) in [(14, 32), (6, 16), (4, 8)] {
            for c in [
                caches(32, 8, 512, 2),
                caches(32, 8, 1024, 4),
                caches(48, 12, 2048, 2),
                caches(64, 4, 1024, 1),
                caches(128, 8, 4096, 8),
            ] {
                let b = Blocking::derive(&c, mr, nr);
                assert_eq!((b.mr, b.nr), (mr, nr));
                assert!(4 * b.kc_max * (mr + nr) <= c.l1d && b.kc <= b.kc_max, "{c:?} {b:?}");
                assert!(4 * b.kc * b.mc <= c.l2 / 4 + 4 * b.kc * mr, "{c:?} {b:?}");
                assert!(b.mc.is_multiple_of(mr) && b.nc.is_multiple_of(nr), "{b:?}");
            }
            let small = Blocking::derive(&caches(32, 8, 1024, 2), mr, nr);
            let large = Blocking::derive(&caches(48, 12, 2048, 2), mr, nr);
            assert!(small.kc <= large.kc && small.kc * small.mc <= large.kc * large.mc);
        }
        // The AVX2 tile on 32 KiB 8-way L1d, 512 KiB L2 (AMD Zen 2 and Zen 3): one way of
        // L1 for A's 6 rows, 4096 / 24 = 170 steps.
        let zen3 = Blocking::derive(&caches(32, 8, 512, 2), 6, 16);
        assert_eq!((zen3.kc, zen3.kc_max, zen3.mc), (170, 325, 192));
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
