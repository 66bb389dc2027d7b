//! What the parallel drivers (`gemm`, `bf16`, `conv`) share: the output pointer handed to
//! tasks that write disjoint tiles, the copy of a partial tile, the [`Epilogue`] applied to a
//! finished tile, and the task grid.

use rayon::prelude::*;

use crate::mat::{Act, Bias, Epilogue};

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
        {
            use crate::cpu::{self, Isa};
            let isa = cpu::isa();
            if cols.is_multiple_of(8)
                && (isa == Isa::Avx2Fma || (isa == Isa::Avx512 && epi.act != Act::GeluErf))
                && cpu::supported(Isa::Avx2Fma)
            {
                // Every step in one pass over the tile with AVX2, also on AVX-512 CPUs (8
                // columns a vector fit every tile width) except for GELU, which must give the
                // values of `gelu_erf_in_place`'s AVX-512 code there. Zen 4, the fc1 product of
                // ViT-S with bias, LayerScale and residual: 15.95 -> 12.47 ms (the bare
                // product: 11.3–11.7; the scalar code per row before).
                let (col_bias, row_bias) = match epi.bias {
                    Bias::None => (None, None),
                    Bias::Columns(b) => (Some(&b[col0..col0 + cols]), None),
                    Bias::Rows(b) => (None, Some(&b[row0..row0 + rows])),
                };
                let scale = epi.scale.map(|s| &s[col0..col0 + cols]);
                let residual = epi.residual.map(|(r, rld)| (&r[row0 * rld + col0..], rld));
                // SAFETY: the CPU has AVX2 and FMA (checked); the tile is inside the buffer
                // and the caller's (forwarded); the bias and scale slices have `cols` and
                // `rows` values, and the residual (checked to cover the m × n output) reaches
                // the tile's last row and column.
                unsafe {
                    crate::activation::x86::epilogue_tile_avx2(
                        self.0.add(offset),
                        ld,
                        rows,
                        cols,
                        col_bias,
                        row_bias,
                        epi.act,
                        scale,
                        residual,
                    )
                };
                return;
            }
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

impl Epilogue<'_> {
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
}

/// An output with no inner dimension (`k = 0`): `C = 0` (or kept with `accumulate`), then the
/// epilogue on every row.
pub(crate) fn finish_empty(
    data: &mut [f32],
    m: usize,
    n: usize,
    ld: usize,
    accumulate: bool,
    epi: &Epilogue<'_>,
) {
    for i in 0..m {
        let row = &mut data[i * ld..i * ld + n];
        if !accumulate {
            row.fill(0.0);
        }
        epi.apply(row, i, 0);
    }
}

/// Blocks of rows × groups of B panels, sized so that each thread gets the same work.
///
/// Rows are cut into blocks of at most `mc` rows, columns into groups of whole panels, both
/// as evenly as whole panels allow, and rayon halves the task range between the threads. With
/// several threads the work is split along the operand that is cheaper to read twice: when A's
/// rows are fewer than the slab's columns (a weight gradient, 512 × 13 824) each thread takes
/// all the rows of its own group of columns; otherwise (a linear layer, or a 3 072-row input
/// gradient that streams 113 MB of weights) each thread takes its own rows, in a multiple of
/// the thread count of blocks. (Blocks of exactly `mc` rows in order, 4 + 1 blocks of a
/// 1024-row product say, had left one thread a block behind the other at every slab.)
pub(crate) struct TaskGrid {
    m: usize,
    mr: usize,
    row_panels: usize,
    row_blocks: usize,
    panels: usize,
    col_groups: usize,
}

/// One task: rows `i0..i0 + rows`, B panels `q0..q1`.
pub(crate) struct Task {
    pub i0: usize,
    pub rows: usize,
    pub q0: usize,
    pub q1: usize,
}

impl TaskGrid {
    /// Rows `0..m` in panels of `mr`, blocks of at most `mc` rows (a multiple of `mr`);
    /// `panels` B panels of `nr` columns.
    pub(crate) fn new(
        m: usize,
        mc: usize,
        mr: usize,
        panels: usize,
        nr: usize,
        threads: usize,
    ) -> Self {
        let threads = threads.max(1);
        let row_panels = m.div_ceil(mr).max(1);
        let mut row_blocks = m.div_ceil(mc).max(1);
        let mut col_groups = 1;
        if threads > 1 {
            let by_columns = panels >= threads && (m < panels * nr || row_panels < threads);
            if by_columns {
                col_groups = threads;
            } else {
                row_blocks = row_blocks.div_ceil(threads) * threads;
            }
        }
        let row_blocks = row_blocks.min(row_panels);
        TaskGrid { m, mr, row_panels, row_blocks, panels, col_groups }
    }

    /// Runs `f` on every non-empty task, on rayon's pool when `threads > 1`.
    pub(crate) fn run(&self, threads: usize, f: impl Fn(Task) + Sync) {
        let one = |t: usize| {
            let (cg, rb) = (t / self.row_blocks, t % self.row_blocks);
            let i0 = (rb * self.row_panels / self.row_blocks) * self.mr;
            let i1 = ((rb + 1) * self.row_panels / self.row_blocks * self.mr).min(self.m);
            let q0 = cg * self.panels / self.col_groups;
            let q1 = (cg + 1) * self.panels / self.col_groups;
            if q0 < q1 && i0 < i1 {
                f(Task { i0, rows: i1 - i0, q0, q1 });
            }
        };
        let tasks = self.row_blocks * self.col_groups;
        if threads <= 1 || tasks == 1 {
            (0..tasks).for_each(one);
        } else {
            (0..tasks).into_par_iter().for_each(one);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{Task, TaskGrid};
    use std::sync::Mutex;

    /// Every (row, panel) pair in exactly one task; rows cut at panel boundaries and blocks of
    /// at most `mc` rows plus one panel; with 2 threads, each half of the task range (rayon's
    /// first split) holds half the work to within one row panel per block.
    #[test]
    fn tasks_cover_the_output_once_and_split_evenly() {
        for &(m, mc, mr, panels, nr) in &[
            (1, 224, 14, 1, 32),
            (13, 224, 14, 3, 32),
            (512, 224, 14, 64, 32),
            (1024, 224, 14, 16, 32),
            (1814, 224, 14, 12, 32),
            (3072, 224, 14, 16, 32),
            (256, 224, 14, 2, 32),
            (100, 96, 6, 1, 16),
            (37, 256, 32, 5, 32),
        ] {
            for threads in [1, 2, 3] {
                let grid = TaskGrid::new(m, mc, mr, panels, nr, threads);
                let tasks = Mutex::new(Vec::new());
                grid.run(1, |t: Task| tasks.lock().unwrap().push((t.i0, t.rows, t.q0, t.q1)));
                let tasks = tasks.into_inner().unwrap();
                let mut seen = vec![0u8; m * panels];
                for &(i0, rows, q0, q1) in &tasks {
                    assert!(i0 % mr == 0 && rows <= mc + mr, "{m} {mc}: block {i0}+{rows}");
                    assert!(rows % mr == 0 || i0 + rows == m, "{m}: block {i0}+{rows}");
                    for i in i0..i0 + rows {
                        for q in q0..q1 {
                            seen[i * panels + q] += 1;
                        }
                    }
                }
                assert!(seen.iter().all(|&s| s == 1), "{m}×{panels}, {threads} threads");
                if threads == 2 && tasks.len() >= 2 {
                    let work = |ts: &[(usize, usize, usize, usize)]| -> usize {
                        ts.iter().map(|&(_, rows, q0, q1)| rows * (q1 - q0)).sum()
                    };
                    let (a, b) = tasks.split_at(tasks.len() / 2);
                    let (wa, wb) = (work(a), work(b));
                    let slack = mr * panels * tasks.len();
                    assert!(wa.abs_diff(wb) <= slack, "{m}×{panels}: halves {wa} and {wb}");
                }
            }
        }
    }
}
