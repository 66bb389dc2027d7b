//! The f32 driver: checks, then the loop nest over column blocks, inner slabs and the task
//! grid of row blocks × column groups, each task packing its block of A (or reading it in
//! place) and running the micro-kernel over its tiles.

use std::cell::RefCell;

use super::blocking::kernel_for;
use super::pack::{pack_a, PackedB, Source};
use crate::cpu::{self, Isa};
use crate::mat::{Epilogue, KernelError, MatMut, MatRef};
use crate::tile::{self, SharedOut, Task, TaskGrid};

/// Below this many multiply-adds a product runs on the calling thread.
const SERIAL_MACS: usize = 1 << 16;

/// Checks the shapes, the epilogue and the family, then `C (+)= A·B` followed by `epi`.
pub(super) fn check_and_run<S: Source>(
    isa: Isa,
    a: MatRef<'_>,
    b: &S,
    c: MatMut<'_>,
    accumulate: bool,
    parallel: bool,
    epi: &Epilogue<'_>,
) -> Result<(), KernelError> {
    let (m, k) = (a.rows, a.cols);
    let (kb, n) = b.dims();
    if kb != k || c.rows != m || c.cols != n {
        return Err(KernelError::shape(
            "gemm",
            format!("B with {k} rows and C {m}×{n}"),
            format!("A is {m}×{k}, B is {kb}×{n}, C is {}×{}", c.rows, c.cols),
        ));
    }
    epi.check(m, n)?;
    if !cpu::supported(isa) {
        return Err(KernelError::unsupported(format!("the {} kernels on this CPU", isa.name())));
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        tile::finish_empty(c.data, m, n, c.ld, accumulate, epi);
        return Ok(());
    }
    let ld = c.ld;
    run(isa, a, b, SharedOut::new(c.data), ld, accumulate, parallel, epi);
    Ok(())
}

/// `A · B` with B packed for f32 on `b.isa`, followed by `epi`, into a new row-major `m × n`
/// matrix that is never zero-filled (every value is written once by the product): one pass
/// over the output less than a product into a zeroed buffer.
pub(super) fn run_new(
    a: MatRef<'_>,
    b: &PackedB,
    parallel: bool,
    epi: &Epilogue<'_>,
) -> Result<Vec<f32>, KernelError> {
    let (m, n) = (a.rows, b.n);
    let plain = a.cols != b.k || m * n == 0 || b.k == 0;
    if plain || !cpu::supported(b.isa) {
        // The checked path reports the errors, and handles the degenerate cases.
        let mut c = vec![0f32; m * n];
        check_and_run(b.isa, a, b, MatMut::row_major(&mut c, m, n)?, false, parallel, epi)?;
        return Ok(c);
    }
    epi.check(m, n)?;
    let mut c: Vec<f32> = Vec::with_capacity(m * n);
    run(b.isa, a, b, SharedOut::spare(&mut c), n, false, parallel, epi);
    // SAFETY: without accumulation the driver writes every value of the m × n output: the
    // first inner slab of each column block covers every row block and column panel, full
    // tiles in place and partial ones through `write_tile`, before any value is read back
    // (later slabs add to what the first wrote); k > 0 here.
    unsafe { c.set_len(m * n) };
    Ok(c)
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
                                    // `c` is this task's; the family was checked by the caller.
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
                                    // at `c` is this task's; the family was checked by the caller.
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
