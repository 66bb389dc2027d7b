//! The bf16 driver: the loop nest over column blocks, inner slabs, row blocks and 32 × 32
//! micro-tiles, on whichever engine the caller chose.

use std::cell::RefCell;

use super::blocking::TILE;
use super::engine::{self, Engine};
use super::pack::{pack_a_panel, Source};
use crate::mat::{Epilogue, KernelError, MatMut, MatRef};
use crate::tile::{self, SharedOut, Task, TaskGrid};

/// A 32 × 32 micro-tile kernel: `c (+)= Ã · B̃` over `kb` blocks of 32 (see `amx::micro`).
#[cfg_attr(not(all(target_arch = "x86_64", target_os = "linux")), allow(dead_code))]
type Micro = unsafe fn(usize, *const u16, *const u16, *mut f32, usize, bool);

thread_local! {
    static PACK_A: RefCell<Vec<u16>> = const { RefCell::new(Vec::new()) };
}

/// The micro-tile of `engine`, where this CPU and OS can run it.
fn micro_for(engine: Engine) -> Option<Micro> {
    if !engine::supported(engine) {
        return None;
    }
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    {
        Some(match engine {
            Engine::Amx => super::amx::micro,
            Engine::Avx512Bf16 => super::avx512::micro,
        })
    }
    #[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
    None
}

/// `C (+)= A · B` in bf16 × bf16 → f32 on `engine`, then `epi`.
///
/// # Errors
/// On mismatched shapes, an epilogue that does not fit C, or an engine this CPU or OS lacks.
pub(crate) fn run<S: Source>(
    engine: Engine,
    a: MatRef<'_>,
    b: &S,
    c: MatMut<'_>,
    accumulate: bool,
    parallel: bool,
    epi: &Epilogue<'_>,
) -> Result<(), KernelError> {
    let Some(micro) = micro_for(engine) else {
        return Err(KernelError::unsupported(format!(
            "bf16 products on the {} engine (this CPU or OS lacks it)",
            engine.name()
        )));
    };
    let (m, k) = (a.rows, a.cols);
    let (kb_rows, n) = b.dims();
    if kb_rows != k || c.rows != m || c.cols != n {
        return Err(KernelError::shape(
            "gemm (bf16)",
            format!("B with {k} rows and C {m}×{n}"),
            format!("A is {m}×{k}, B is {kb_rows}×{n}, C is {}×{}", c.rows, c.cols),
        ));
    }
    epi.check(m, n)?;
    if m == 0 || n == 0 {
        return Ok(());
    }
    let ld = c.ld;
    if k == 0 {
        tile::finish_empty(c.data, m, n, ld, accumulate, epi);
        return Ok(());
    }
    let bl = b.blocking();
    let threads = if parallel { rayon::current_num_threads().max(1) } else { 1 };
    let out = SharedOut::new(c.data);
    let mut packed_b: Vec<u16> = Vec::new();
    let mut block = 0;
    for j0 in (0..n).step_by(bl.nc) {
        let nc = bl.nc.min(n - j0);
        let panels = nc.div_ceil(TILE);
        for p0 in (0..k).step_by(bl.kc) {
            let kc = bl.kc.min(k - p0);
            let kb = kc.div_ceil(32);
            let acc = accumulate || p0 > 0;
            let last = p0 + kc == k;
            let pb = b.slab(block, j0, nc, p0, kc, &mut packed_b, threads);
            block += 1;
            let grid = TaskGrid::new(m, bl.mc, TILE, panels, TILE, threads);
            grid.run(threads, |Task { i0, rows, q0, q1 }| {
                let row_panels = rows.div_ceil(TILE);
                PACK_A.with(|buf| {
                    let mut buf = buf.borrow_mut();
                    buf.resize(row_panels * kb * 1024, 0);
                    for r in 0..row_panels {
                        let dst = &mut buf[r * kb * 1024..(r + 1) * kb * 1024];
                        pack_a_panel(a, i0 + r * TILE, i0 + rows, p0, kc, kb, dst);
                    }
                    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
                    // SAFETY: the AMX engine was checked supported by `micro_for`.
                    let _tiles =
                        (engine == Engine::Amx).then(|| unsafe { super::amx::Tiles::configure() });
                    let mut tile = [0f32; TILE * TILE];
                    for q in q0..q1 {
                        let col = j0 + q * TILE;
                        let cols = TILE.min(j0 + nc - col);
                        let bp = pb[q * kb * 1024..].as_ptr();
                        for r in 0..row_panels {
                            let row = i0 + r * TILE;
                            let nrows = TILE.min(i0 + rows - row);
                            let ap = buf[r * kb * 1024..].as_ptr();
                            if nrows == TILE && cols == TILE {
                                // SAFETY: the engine runs here (tiles configured for AMX); the
                                // panels hold kb·1024 bf16; the 32 × 32 tile of C at (row, col)
                                // is inside C and this task's alone.
                                unsafe { micro(kb, ap, bp, out.at(row * ld + col), ld, acc) };
                            } else {
                                // SAFETY: as above, into the local 32 × 32 buffer.
                                unsafe { micro(kb, ap, bp, tile.as_mut_ptr(), TILE, false) };
                                // SAFETY: row + nrows ≤ m, col + cols ≤ n: inside C, this
                                // task's tiles.
                                unsafe {
                                    out.write_tile(
                                        row * ld + col,
                                        ld,
                                        &tile,
                                        TILE,
                                        nrows,
                                        cols,
                                        acc,
                                    )
                                };
                            }
                            if last {
                                // SAFETY: the same tile, inside C and this task's; the
                                // epilogue fits C (checked above).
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
    Ok(())
}
