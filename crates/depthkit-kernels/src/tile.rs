//! What the parallel drivers (`gemm`, `amx`, `conv`) share: the output pointer handed to
//! tasks that write disjoint tiles, the copy of a partial tile, and the task grid.

use rayon::prelude::*;

use crate::gemm::{Act, Bias, Epilogue};

/// The largest tile any driver finishes at once (AMX: 32 × 32).
const TILE_MAX: usize = 32 * 32;

/// The base pointer of an output buffer shared by parallel tasks.
#[derive(Clone, Copy)]
pub(crate) struct SharedOut(*mut f32);

// SAFETY: every driver gives each task a disjoint set of output tiles (distinct rows ×
// columns) and keeps the `&mut` borrow of the buffer alive until all tasks have finished.
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

impl SharedOut {
    pub(crate) fn new(buf: &mut [f32]) -> Self {
        SharedOut(buf.as_mut_ptr())
    }

    /// The spare capacity of `buf` (which must be empty), to be written in full before the
    /// caller sets its length.
    pub(crate) fn spare(buf: &mut Vec<f32>) -> Self {
        debug_assert!(buf.is_empty());
        SharedOut(buf.spare_capacity_mut().as_mut_ptr().cast())
    }

    /// The pointer `offset` elements in (a method, so that closures capture the whole
    /// `Send` wrapper rather than its raw field).
    pub(crate) fn at(self, offset: usize) -> *mut f32 {
        self.0.wrapping_add(offset)
    }

    /// Writes (or, with `accumulate`, adds) `rows × cols` values of `tile` (row stride
    /// `tile_ld`) to the output at `offset`, rows `ld` apart.
    ///
    /// # Safety
    /// The region must lie inside the buffer and belong to the calling task alone.
    #[allow(clippy::too_many_arguments)]
    pub(crate) unsafe fn write_tile(
        self,
        offset: usize,
        ld: usize,
        tile: &[f32],
        tile_ld: usize,
        rows: usize,
        cols: usize,
        accumulate: bool,
    ) {
        for i in 0..rows {
            // SAFETY: forwarded from the caller.
            let o = unsafe { std::slice::from_raw_parts_mut(self.0.add(offset + i * ld), cols) };
            let t = &tile[i * tile_ld..i * tile_ld + cols];
            if accumulate {
                o.iter_mut().zip(t).for_each(|(o, t)| *o += t);
            } else {
                o.copy_from_slice(t);
            }
        }
    }
}

impl SharedOut {
    /// Applies `epi` to the `rows × cols` values at `offset` (rows `ld` apart), which are
    /// rows `row0..`, columns `col0..` of the output.
    ///
    /// # Safety
    /// As [`SharedOut::write_tile`]; the epilogue's bias must cover those rows and columns.
    #[allow(clippy::too_many_arguments)]
    pub(crate) unsafe fn finish(
        self,
        offset: usize,
        ld: usize,
        row0: usize,
        rows: usize,
        col0: usize,
        cols: usize,
        epi: &Epilogue<'_>,
    ) {
        if epi.is_identity() {
            return;
        }
        // SAFETY: forwarded from the caller.
        let row =
            |i: usize| unsafe { std::slice::from_raw_parts_mut(self.0.add(offset + i * ld), cols) };
        #[cfg(target_arch = "x86_64")]
        if epi.act == Act::GeluErf
            && cols.is_multiple_of(8)
            && crate::cpu::isa() == crate::cpu::Isa::Avx2Fma
        {
            let (col_bias, row_bias) = match epi.bias {
                Bias::None => (None, None),
                Bias::Columns(b) => (Some(&b[col0..col0 + cols]), None),
                Bias::Rows(b) => (None, Some(&b[row0..row0 + rows])),
            };
            // SAFETY: the CPU has AVX2 and FMA (the detected family); the tile is inside the
            // buffer and the caller's (forwarded); the bias slices have `cols` and `rows`
            // values.
            unsafe {
                crate::activation::x86::gelu_tile_avx2(
                    self.0.add(offset),
                    ld,
                    rows,
                    cols,
                    col_bias,
                    row_bias,
                )
            };
            if epi.scale.is_some() || epi.residual.is_some() {
                for i in 0..rows {
                    epi.scale_and_add(row(i), row0 + i, col0);
                }
            }
            return;
        }
        if epi.act == Act::GeluErf && rows * cols <= TILE_MAX {
            // GELU over the whole tile in one call: its constants are set up once per tile
            // rather than once per row (which made the fused GELU slower than a separate pass).
            let mut buf = [0f32; TILE_MAX];
            for i in 0..rows {
                let o = row(i);
                epi.add_bias(o, row0 + i, col0);
                buf[i * cols..(i + 1) * cols].copy_from_slice(o);
            }
            crate::activation::gelu_erf_in_place(&mut buf[..rows * cols]);
            for i in 0..rows {
                let o = row(i);
                o.copy_from_slice(&buf[i * cols..(i + 1) * cols]);
                epi.scale_and_add(o, row0 + i, col0);
            }
            return;
        }
        for i in 0..rows {
            epi.apply(row(i), row0 + i, col0);
        }
    }
}

/// Blocks of `mc` rows × groups of B panels: enough tasks to keep every thread busy.
pub(crate) struct TaskGrid {
    m: usize,
    mc: usize,
    panels: usize,
    col_groups: usize,
    per_group: usize,
    tasks: usize,
}

/// One task: rows `i0..i0 + rows`, B panels `q0..q1`.
pub(crate) struct Task {
    pub i0: usize,
    pub rows: usize,
    pub q0: usize,
    pub q1: usize,
}

impl TaskGrid {
    pub(crate) fn new(m: usize, mc: usize, panels: usize, threads: usize) -> Self {
        let row_blocks = m.div_ceil(mc);
        let col_groups =
            if threads <= 1 { 1 } else { (2 * threads).div_ceil(row_blocks).clamp(1, panels) };
        let per_group = panels.div_ceil(col_groups);
        TaskGrid { m, mc, panels, col_groups, per_group, tasks: row_blocks * col_groups }
    }

    /// Runs `f` on every non-empty task, on rayon's pool when `threads > 1`.
    pub(crate) fn run(&self, threads: usize, f: impl Fn(Task) + Sync) {
        let one = |t: usize| {
            let (rb, cg) = (t / self.col_groups, t % self.col_groups);
            let i0 = rb * self.mc;
            let (q0, q1) = (cg * self.per_group, ((cg + 1) * self.per_group).min(self.panels));
            if q0 < q1 {
                f(Task { i0, rows: self.mc.min(self.m - i0), q0, q1 });
            }
        };
        if threads <= 1 || self.tasks == 1 {
            (0..self.tasks).for_each(one);
        } else {
            (0..self.tasks).into_par_iter().for_each(one);
        }
    }
}
