//! Semi-global matching on census costs: the loops over every pixel and disparity.
//!
//! H. Hirschmüller, "Stereo Processing by Semiglobal Matching and Mutual Information", IEEE
//! TPAMI 30(2), 2008; census costs as in Zabih & Woodfill, ECCV 1994.
//!
//! - [`census`]: the 9 × 7 census transform (62 bits per pixel, replicated borders).
//! - [`census_costs`]: the matching-cost volume, Hamming distances of census signatures.
//! - [`aggregate`]: path-wise aggregation with P1/P2 penalties over 8 directions, as two
//!   passes (top-down and bottom-up) that run at the same time, each making its costs row
//!   by row.
//! - [`single_pass`]: 5 directions in one top-down pass with the winners taken row by row, so
//!   that no volume is stored (OpenCV's default scheme).
//! - [`winners`]: winner-take-all over the aggregated costs with a parabola through the
//!   neighbours for sub-pixel disparities, an optional uniqueness test, and the right view's
//!   integer disparities from the same volume (for the left-right check).
//!
//! Volumes are `[y][x][d]`, disparity fastest, `nd` disparities `0..nd` (a multiple of 16).
//! The vector paths (AVX2, AVX-512BW) compute the same integer arithmetic as the portable
//! path, with saturating adds in both, and take minima and sums in the same order, so every
//! result is the portable path's to the bit (`tests/sgm.rs`). `cpu::isa()` picks the path;
//! `DEPTHKIT_ISA=avx2|portable` caps it.

use rayon::prelude::*;

use crate::cpu::{self, Isa};

/// Bits of a census signature: the 9 × 7 window without its centre.
pub const CENSUS_BITS: u32 = 62;

/// The cost of a disparity whose match would lie left of the right image (`x < d`): the
/// largest census distance, so that such a disparity never beats a seen one.
pub const OUT_OF_VIEW: u8 = CENSUS_BITS as u8;

/// The largest P2 [`aggregate`] accepts: a path's cost stays below `62 + P2`, so eight
/// paths summed stay far below `u16::MAX` and no addition saturates.
pub const MAX_P2: u16 = 2048;

/// Path costs beyond either end of the disparity range: never the minimum.
const SENTINEL: u16 = 0x7FFF;

/// A zero-filled buffer of `n` values for a cost volume. On Linux its pages are first marked
/// for transparent huge pages (`madvise(MADV_HUGEPAGE)`, the mode most distributions ship):
/// a fresh 60 MB volume then costs 30 page faults instead of 15 000, which made filling it
/// about 4× faster in a virtual machine (docs/stereo.md).
pub fn volume<T: Copy + Default>(n: usize) -> Vec<T> {
    let mut v: Vec<T> = Vec::with_capacity(n);
    #[cfg(target_os = "linux")]
    {
        const HUGE: usize = 2 << 20;
        let p = v.as_mut_ptr() as usize;
        let start = p.next_multiple_of(HUGE);
        let end = (p + n * std::mem::size_of::<T>()) & !(HUGE - 1);
        if end > start {
            // SAFETY: [start, end) lies inside the allocation `v` owns; MADV_HUGEPAGE only
            // changes how the kernel backs the pages, never their contents (its failure, e.g.
            // on kernels without THP, is harmless and ignored).
            unsafe { libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE) };
        }
    }
    v.resize(n, T::default());
    v
}

/// Which vector code runs for a requested ISA on this CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Level {
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

fn level(isa: Isa) -> Level {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        let avx2 = cpu::supported(Isa::Avx2Fma) && has!("popcnt") && has!("sse4.1");
        let avx512 = avx2
            && cpu::supported(Isa::Avx512)
            && has!("avx512bw")
            && has!("avx512vl")
            && has!("avx512vpopcntdq");
        match isa {
            Isa::Avx512 if avx512 => Level::Avx512,
            Isa::Avx512 | Isa::Avx2Fma if avx2 => Level::Avx2,
            _ => Level::Portable,
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = isa;
        Level::Portable
    }
}

/// The name of the code [`aggregate`] and [`winners`] run for `isa` on this CPU (for logs).
pub fn path_name(isa: Isa) -> &'static str {
    match level(isa) {
        Level::Portable => "portable",
        #[cfg(target_arch = "x86_64")]
        Level::Avx2 => "avx2",
        #[cfg(target_arch = "x86_64")]
        Level::Avx512 => "avx512bw",
    }
}

/// The 9 × 7 census transform of a `h × w` grey image into `out` (`h · w` signatures).
///
/// Each of the 62 neighbours of the window (the centre left out) gives one bit, set when the
/// neighbour is darker than the centre; the bit order is fixed, so signatures of two images
/// compare bit by bit. Pixels outside the image take the value of the nearest border pixel.
///
/// # Panics
/// If `w` or `h` is 0 or a length is not `w · h`.
pub fn census(img: &[u8], w: usize, h: usize, out: &mut [u64]) {
    census_with(cpu::isa(), img, w, h, out)
}

/// [`census`] on the code for `isa` (or the next one down that this CPU runs).
pub fn census_with(isa: Isa, img: &[u8], w: usize, h: usize, out: &mut [u64]) {
    assert!(
        w >= 1 && h >= 1 && img.len() == w * h && out.len() == w * h,
        "census: {} pixels in, {} out, for {w}×{h}",
        img.len(),
        out.len()
    );
    let pw = w + 2 * CENSUS_RX;
    let mut pad = vec![0u8; pw * (h + 2 * CENSUS_RY)];
    for (py, row) in pad.chunks_exact_mut(pw).enumerate() {
        let src = &img[py.saturating_sub(CENSUS_RY).min(h - 1) * w..][..w];
        for (px, v) in row.iter_mut().enumerate() {
            *v = src[px.saturating_sub(CENSUS_RX).min(w - 1)];
        }
    }
    let level = level(isa);
    out.par_chunks_mut(w).enumerate().for_each_init(
        || vec![0u8; w],
        |bytes, (y, row)| match level {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `level` found AVX-512F/BW/VL on this CPU.
            Level::Avx512 => unsafe { x86::census_row_avx512(&pad, pw, y, row, bytes) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `level` found AVX2 on this CPU.
            Level::Avx2 => unsafe { x86::census_row_avx2(&pad, pw, y, row, bytes) },
            Level::Portable => census_row(&pad, pw, y, row, bytes),
        },
    );
}

/// Half the census window's width and height.
const CENSUS_RX: usize = 4;
const CENSUS_RY: usize = 3;

/// One row of signatures from the padded image (`pw` wide): the comparisons are made eight
/// neighbours at a time into one byte per pixel (so that they run on byte lanes), and the
/// bytes are then shifted into the signatures.
#[inline(always)]
fn census_row(pad: &[u8], pw: usize, y: usize, row: &mut [u64], bytes: &mut [u8]) {
    let w = row.len();
    row.fill(0);
    let centre = &pad[(y + CENSUS_RY) * pw + CENSUS_RX..][..w];
    let window = (0..=2 * CENSUS_RY).flat_map(|dy| (0..=2 * CENSUS_RX).map(move |dx| (dy, dx)));
    let neighbours: Vec<(usize, usize)> = window.filter(|&o| o != (CENSUS_RY, CENSUS_RX)).collect();
    for group in neighbours.chunks(8) {
        bytes.fill(0);
        for (bit, &(dy, dx)) in group.iter().enumerate() {
            let nb = &pad[(y + dy) * pw + dx..][..w];
            for ((b, &n), &c) in bytes.iter_mut().zip(nb).zip(centre) {
                *b |= u8::from(n < c) << bit;
            }
        }
        for (o, &b) in row.iter_mut().zip(bytes.iter()) {
            *o = (*o << 8) | u64::from(b);
        }
    }
}

/// The census matching costs of a rectified pair: `out[(y·w + x)·nd + d]` is the Hamming
/// distance between `left[y·w + x]` and `right[y·w + x − d]`, or [`OUT_OF_VIEW`] for `x < d`.
///
/// # Panics
/// If a length does not match `w · h` (`w · h · nd` for `out`) or `nd` is 0.
pub fn census_costs(left: &[u64], right: &[u64], w: usize, h: usize, nd: usize, out: &mut [u8]) {
    census_costs_with(cpu::isa(), left, right, w, h, nd, out)
}

/// [`census_costs`] on the code for `isa` (or the next one down that this CPU runs).
pub fn census_costs_with(
    isa: Isa,
    left: &[u64],
    right: &[u64],
    w: usize,
    h: usize,
    nd: usize,
    out: &mut [u8],
) {
    let n = w.checked_mul(h).and_then(|n| n.checked_mul(nd));
    assert!(
        nd >= 1 && left.len() == w * h && right.len() == w * h && n == Some(out.len()),
        "census_costs: {} and {} signatures, {} costs, for {w}×{h}×{nd}",
        left.len(),
        right.len(),
        out.len()
    );
    if out.is_empty() {
        return;
    }
    let level = level(isa);
    out.par_chunks_mut(w * nd).enumerate().for_each_init(
        || vec![0u64; w + nd],
        |rev, (y, row)| {
            let (l, r) = (&left[y * w..][..w], &right[y * w..][..w]);
            match level {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `level` found AVX-512F/BW/VL and VPOPCNTDQ on this CPU.
                Level::Avx512 => unsafe { x86::cost_row_avx512(l, r, nd, rev, row) },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `level` found AVX2 and POPCNT on this CPU.
                Level::Avx2 => unsafe { x86::cost_row_avx2(l, r, nd, rev, row) },
                Level::Portable => cost_row(l, r, nd, rev, row),
            }
        },
    );
}

/// One row of costs (see [`census_costs`]) from the rows `l` and `r` of signatures; `rev`
/// is `w + nd` of scratch.
#[inline(always)]
fn cost_row(l: &[u64], r: &[u64], nd: usize, rev: &mut [u64], row: &mut [u8]) {
    let w = l.len();
    // rev[w − 1 − x + d] = r[x − d]: contiguous in d for each x. Entries past w stand for
    // x < d and are overwritten below.
    for (j, v) in rev[..w].iter_mut().enumerate() {
        *v = r[w - 1 - j];
    }
    for (x, (c, &lx)) in row.chunks_exact_mut(nd).zip(l).enumerate() {
        for (c, &rv) in c.iter_mut().zip(&rev[w - 1 - x..][..nd]) {
            *c = (lx ^ rv).count_ones() as u8;
        }
    }
    for (x, c) in row.chunks_exact_mut(nd).take(nd.min(w)).enumerate() {
        c[x + 1..].fill(OUT_OF_VIEW);
    }
}

/// Aggregates the census costs of a pair (signatures `left`, `right`) along 8 paths with
/// penalties `p1` (a disparity change of one) and `p2` (a larger change): the top-down pass
/// (→, ↓, ↘, ↙) into `down`, the bottom-up pass (←, ↑, ↖, ↗) into `up`, run at the same
/// time. The aggregated cost of `(x, y, d)` is `down + up` (as [`winners`] adds them). The
/// costs are those of [`census_costs`], made row by row inside each pass (no cost volume).
///
/// Along a path `r`, `L(p, d) = C(p, d) + min(L(p−r, d), L(p−r, d±1) + P1, min L(p−r) + P2)
/// − min L(p−r)`, starting with `L = C` where the path enters the image.
///
/// # Panics
/// If `nd` is not a positive multiple of 16, a length is not `w · h` (`w · h · nd` for the
/// outputs), or not `p1 ≤ p2 ≤ MAX_P2`.
#[allow(clippy::too_many_arguments)]
pub fn aggregate(
    left: &[u64],
    right: &[u64],
    w: usize,
    h: usize,
    nd: usize,
    (p1, p2): (u16, u16),
    down: &mut [u16],
    up: &mut [u16],
) {
    aggregate_with(cpu::isa(), left, right, w, h, nd, (p1, p2), down, up)
}

/// [`aggregate`] on the code for `isa` (or the next one down that this CPU runs).
#[allow(clippy::too_many_arguments)]
pub fn aggregate_with(
    isa: Isa,
    left: &[u64],
    right: &[u64],
    w: usize,
    h: usize,
    nd: usize,
    (p1, p2): (u16, u16),
    down: &mut [u16],
    up: &mut [u16],
) {
    let g = Geometry::checked("aggregate", left, right, w, h, nd, (p1, p2));
    let n = w * h * nd;
    assert!(
        down.len() == n && up.len() == n,
        "aggregate: outputs of {} and {}, for {w}×{h}×{nd}",
        down.len(),
        up.len()
    );
    if n == 0 {
        return;
    }
    let level = level(isa);
    rayon::join(
        || run_pass(level, left, right, g, false, down),
        || run_pass(level, left, right, g, true, up),
    );
}

/// Semi-global matching in one top-down pass over 5 paths (→, ↓, ↘, ↙, and ← within each
/// row once the row's other paths are known), with the winner-take-all of [`winners`] made
/// row by row: no volume is stored (OpenCV's `MODE_SGBM` scheme). `left` and `right` are as
/// [`winners`] writes them.
///
/// # Panics
/// As [`aggregate`] and [`winners`].
#[allow(clippy::too_many_arguments)]
pub fn single_pass(
    left: &[u64],
    right: &[u64],
    w: usize,
    h: usize,
    nd: usize,
    (p1, p2): (u16, u16),
    uniqueness: u8,
    disp: &mut [f32],
    right_disp: &mut [u16],
) {
    single_pass_with(cpu::isa(), left, right, w, h, nd, (p1, p2), uniqueness, disp, right_disp)
}

/// [`single_pass`] on the code for `isa` (or the next one down that this CPU runs).
#[allow(clippy::too_many_arguments)]
pub fn single_pass_with(
    isa: Isa,
    left: &[u64],
    right: &[u64],
    w: usize,
    h: usize,
    nd: usize,
    (p1, p2): (u16, u16),
    uniqueness: u8,
    disp: &mut [f32],
    right_disp: &mut [u16],
) {
    let g = Geometry::checked("single_pass", left, right, w, h, nd, (p1, p2));
    assert!(
        uniqueness < 100 && disp.len() == w * h && right_disp.len() == w * h,
        "single_pass: maps of {} and {} for {w}×{h}, uniqueness {uniqueness}",
        disp.len(),
        right_disp.len()
    );
    if disp.is_empty() {
        return;
    }
    let out = Maps { disp, right: right_disp, uniqueness };
    match level(isa) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `level` found AVX-512F/BW/VL, VPOPCNTDQ, AVX2 and SSE4.1 on this CPU.
        Level::Avx512 => unsafe { x86::single_avx512(left, right, g, out) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `level` found AVX2, POPCNT and SSE4.1 on this CPU.
        Level::Avx2 => unsafe { x86::single_avx2(left, right, g, out) },
        Level::Portable => single::<Portable>(left, right, g, out, Level::Portable),
    }
}

/// The outputs of [`single_pass`].
struct Maps<'a> {
    disp: &'a mut [f32],
    right: &'a mut [u16],
    uniqueness: u8,
}

#[derive(Debug, Clone, Copy)]
struct Geometry {
    w: usize,
    h: usize,
    nd: usize,
    p1: u16,
    p2: u16,
}

impl Geometry {
    fn checked(
        op: &str,
        left: &[u64],
        right: &[u64],
        w: usize,
        h: usize,
        nd: usize,
        (p1, p2): (u16, u16),
    ) -> Self {
        assert!(nd >= 16 && nd.is_multiple_of(16), "{op}: {nd} disparities, not a multiple of 16");
        assert!(
            w.checked_mul(h).and_then(|n| n.checked_mul(nd)).is_some()
                && left.len() == w * h
                && right.len() == w * h,
            "{op}: {} and {} signatures for {w}×{h}",
            left.len(),
            right.len()
        );
        assert!(p1 <= p2 && p2 <= MAX_P2, "{op}: penalties P1 = {p1}, P2 = {p2}");
        Geometry { w, h, nd, p1, p2 }
    }
}

fn run_pass(level: Level, l: &[u64], r: &[u64], g: Geometry, reverse: bool, out: &mut [u16]) {
    match level {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `level` found AVX-512F/BW/VL and VPOPCNTDQ on this CPU.
        Level::Avx512 => unsafe { x86::pass_avx512(l, r, g, reverse, out) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `level` found AVX2, POPCNT and SSE4.1 on this CPU.
        Level::Avx2 => unsafe { x86::pass_avx2(l, r, g, reverse, out) },
        Level::Portable => pass::<Portable>(l, r, g, reverse, out),
    }
}

/// The path update of one pixel for `N` directions at once.
trait Step {
    /// For each direction `k`: `cur[k][1 + d] = L(d)` from the previous pixel's path costs
    /// `prev[k][1 + d]` (whose minimum is `pmin[k]`; `prev[k][0]` and `prev[k][nd + 1]` are
    /// sentinels), and `out[d] = Σ_k L_k(d)`. Returns each direction's minimum.
    ///
    /// `c` and `out` hold `nd` values, `prev[k]` and `cur[k]` `nd + 2`, `nd` a multiple of 16.
    fn pixel<const N: usize>(
        c: &[u8],
        prev: [&[u16]; N],
        pmin: [u16; N],
        cur: [&mut [u16]; N],
        out: &mut [u16],
        p1: u16,
        p2: u16,
    ) -> [u16; N];
}

struct Portable;

impl Step for Portable {
    #[inline(always)]
    fn pixel<const N: usize>(
        c: &[u8],
        prev: [&[u16]; N],
        pmin: [u16; N],
        cur: [&mut [u16]; N],
        out: &mut [u16],
        p1: u16,
        p2: u16,
    ) -> [u16; N] {
        let nd = c.len();
        out[..nd].fill(0);
        let mut mins = [u16::MAX; N];
        for (k, q) in cur.into_iter().enumerate() {
            let p = prev[k];
            let jump = pmin[k].saturating_add(p2);
            let mut mn = u16::MAX;
            for d in 0..nd {
                let m = p[d + 1].min(jump).min(p[d].min(p[d + 2]).saturating_add(p1));
                let l = u16::from(c[d]).saturating_add(m.saturating_sub(pmin[k]));
                q[d + 1] = l;
                mn = mn.min(l);
                out[d] = out[d].saturating_add(l);
            }
            mins[k] = mn;
        }
        mins
    }
}

/// A path buffer of `nd` zeros between two sentinels: the state before a path's first pixel.
fn fresh(nd: usize) -> Vec<u16> {
    let mut b = vec![0u16; nd + 2];
    b[0] = SENTINEL;
    b[nd + 1] = SENTINEL;
    b
}

/// The state of a sweep over the rows, top-down and left to right or (`reverse`) bottom-up
/// and right to left, along four directions: the previous pixel of the row (H), and the
/// previous row at `x` (V), at the previous column (D1) and at the next one (D2).
struct Sweep {
    g: Geometry,
    reverse: bool,
    /// Path costs of the previous and the current row for V, D1, D2, direction-major
    /// (`[k][x][1 + d]`), and their minima (`[k][x]`). The virtual row before the first holds
    /// zeros: `L = C` there.
    prev: Vec<u16>,
    cur: Vec<u16>,
    prev_min: Vec<u16>,
    cur_min: Vec<u16>,
    h_prev: Vec<u16>,
    h_cur: Vec<u16>,
    zero: Vec<u16>,
    /// The current row's costs and scratch to make them.
    costs: Vec<u8>,
    rev: Vec<u64>,
}

impl Sweep {
    fn new(g: Geometry, reverse: bool) -> Self {
        let rows = fresh(g.nd).repeat(3 * g.w);
        Sweep {
            g,
            reverse,
            prev: rows.clone(),
            cur: rows,
            prev_min: vec![0; 3 * g.w],
            cur_min: vec![0; 3 * g.w],
            h_prev: fresh(g.nd),
            h_cur: fresh(g.nd),
            zero: fresh(g.nd),
            costs: vec![0; g.w * g.nd],
            rev: vec![0; g.w + g.nd],
        }
    }

    /// Sweeps one row (the next in the sweep's order), whose signatures are `l` and `r`:
    /// its costs into `self.costs`, the sum of its four path costs into `out` (`w · nd`).
    #[inline(always)]
    fn row<S: Step>(&mut self, l: &[u64], r: &[u64], out: &mut [u16]) {
        let Geometry { w, nd, p1, p2, .. } = self.g;
        let dp = nd + 2;
        let plane = w * dp;
        cost_row(l, r, nd, &mut self.rev, &mut self.costs);
        let mut h_min = 0u16;
        for step_x in 0..w {
            let x = if self.reverse { w - 1 - step_x } else { step_x };
            let c = &self.costs[x * nd..][..nd];
            let o = &mut out[x * nd..][..nd];
            let first = step_x == 0;
            let (hp, hm) = if first { (&self.zero[..], 0) } else { (&self.h_prev[..], h_min) };
            // The previous column in scan order (x − 1 top-down, x + 1 bottom-up) and the
            // next one, where they exist.
            let back = (!first).then(|| if self.reverse { x + 1 } else { x - 1 });
            let ahead = (step_x + 1 < w).then(|| if self.reverse { x - 1 } else { x + 1 });
            let (prev, mins) = (&self.prev, &self.prev_min);
            let vp = &prev[x * dp..][..dp];
            let (d1p, d1m) = match back {
                Some(b) => (&prev[plane + b * dp..][..dp], mins[w + b]),
                None => (&self.zero[..], 0),
            };
            let (d2p, d2m) = match ahead {
                Some(a) => (&prev[2 * plane + a * dp..][..dp], mins[2 * w + a]),
                None => (&self.zero[..], 0),
            };
            let (cv, rest) = self.cur.split_at_mut(plane);
            let (c1, c2) = rest.split_at_mut(plane);
            let [m_h, m_v, m_1, m_2] = S::pixel(
                c,
                [hp, vp, d1p, d2p],
                [hm, mins[x], d1m, d2m],
                [
                    &mut self.h_cur[..],
                    &mut cv[x * dp..][..dp],
                    &mut c1[x * dp..][..dp],
                    &mut c2[x * dp..][..dp],
                ],
                o,
                p1,
                p2,
            );
            h_min = m_h;
            self.cur_min[x] = m_v;
            self.cur_min[w + x] = m_1;
            self.cur_min[2 * w + x] = m_2;
            std::mem::swap(&mut self.h_prev, &mut self.h_cur);
        }
        std::mem::swap(&mut self.prev, &mut self.cur);
        std::mem::swap(&mut self.prev_min, &mut self.cur_min);
    }
}

/// One pass of [`aggregate`] into `out`.
#[inline(always)]
fn pass<S: Step>(l: &[u64], r: &[u64], g: Geometry, reverse: bool, out: &mut [u16]) {
    let Geometry { w, h, nd, .. } = g;
    let mut sweep = Sweep::new(g, reverse);
    for step_y in 0..h {
        let y = if reverse { h - 1 - step_y } else { step_y };
        sweep.row::<S>(&l[y * w..][..w], &r[y * w..][..w], &mut out[y * w * nd..][..w * nd]);
    }
}

/// [`single_pass`]: the top-down sweep, then each row's ← path added and its winners taken.
#[inline(always)]
fn single<S: Step>(l: &[u64], r: &[u64], g: Geometry, out: Maps<'_>, level: Level) {
    let Geometry { w, h, nd, p1, p2 } = g;
    let mut sweep = Sweep::new(g, false);
    let mut sum = vec![0u16; w * nd];
    let mut back = vec![0u16; nd];
    let mut best = vec![0u32; w + nd];
    let (mut h_prev, mut h_cur) = (fresh(nd), fresh(nd));
    let zero = fresh(nd);
    let rows = out.disp.chunks_exact_mut(w).zip(out.right.chunks_exact_mut(w));
    for (y, (drow, rrow)) in rows.enumerate().take(h) {
        sweep.row::<S>(&l[y * w..][..w], &r[y * w..][..w], &mut sum);
        let mut h_min = 0;
        for x in (0..w).rev() {
            let prev = if x + 1 == w { &zero[..] } else { &h_prev[..] };
            let hm = if x + 1 == w { 0 } else { h_min };
            let c = &sweep.costs[x * nd..][..nd];
            [h_min] = S::pixel(c, [prev], [hm], [&mut h_cur[..]], &mut back, p1, p2);
            for (s, &b) in sum[x * nd..][..nd].iter_mut().zip(&back) {
                *s = s.saturating_add(b);
            }
            std::mem::swap(&mut h_prev, &mut h_cur);
        }
        select_row(&sum, &mut best, drow, rrow, nd, out.uniqueness, level);
    }
}

/// Winner-take-all over the aggregated costs `down + up` (see [`aggregate`]).
///
/// - `left[y·w + x]`: the disparity of least cost (the smallest on ties), refined by the
///   parabola through its neighbours' costs, `d + (S(d−1) − S(d+1)) / (2·max(S(d−1) − 2S(d)
///   + S(d+1), 1))` (the integer `d` at either end of the range); `f32::INFINITY` when
///   `uniqueness > 0` and some disparity more than one away costs less than
///   `S(d) · 100 / (100 − uniqueness)` (OpenCV's `uniquenessRatio`).
/// - `right[y·w + x]`: the right view's integer disparity, the `d` of least `S(x + d, y, d)`
///   (the smallest on ties).
///
/// # Panics
/// If the lengths do not match `w · h · nd` and `w · h`, `nd` is not a positive multiple of
/// 16, or `uniqueness ≥ 100`.
#[allow(clippy::too_many_arguments)]
pub fn winners(
    down: &[u16],
    up: &[u16],
    w: usize,
    h: usize,
    nd: usize,
    uniqueness: u8,
    left: &mut [f32],
    right: &mut [u16],
) {
    winners_with(cpu::isa(), down, up, w, h, nd, uniqueness, left, right)
}

/// [`winners`] on the code for `isa` (or the next one down that this CPU runs).
#[allow(clippy::too_many_arguments)]
pub fn winners_with(
    isa: Isa,
    down: &[u16],
    up: &[u16],
    w: usize,
    h: usize,
    nd: usize,
    uniqueness: u8,
    left: &mut [f32],
    right: &mut [u16],
) {
    let n = w.checked_mul(h).and_then(|n| n.checked_mul(nd));
    assert!(
        nd >= 16 && nd.is_multiple_of(16) && uniqueness < 100,
        "winners: {nd} disparities (a multiple of 16), uniqueness {uniqueness}"
    );
    assert!(
        n == Some(down.len())
            && up.len() == down.len()
            && left.len() == w * h
            && right.len() == w * h,
        "winners: volumes of {} and {}, maps of {} and {}, for {w}×{h}×{nd}",
        down.len(),
        up.len(),
        left.len(),
        right.len()
    );
    if left.is_empty() {
        return;
    }
    let level = level(isa);
    let rows = down.par_chunks(w * nd).zip(up.par_chunks(w * nd));
    rows.zip(left.par_chunks_mut(w).zip(right.par_chunks_mut(w))).for_each_init(
        || (vec![0u16; w * nd], vec![0u32; w + nd]),
        |(sum, best), ((a, b), (lrow, rrow))| {
            let row = Row { a, b, sum, best, left: lrow, right: rrow, nd, uniqueness };
            match level {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `level` found AVX-512F/BW/VL, AVX2 and SSE4.1 on this CPU.
                Level::Avx512 => unsafe { x86::winners_row_avx512(row) },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `level` found AVX2 and SSE4.1 on this CPU.
                Level::Avx2 => unsafe { x86::winners_row_avx2(row) },
                Level::Portable => winners_row(row, Level::Portable),
            }
        },
    );
}

/// One row of [`winners`]: the two aggregated volumes' rows, scratch, and the outputs.
struct Row<'a> {
    a: &'a [u16],
    b: &'a [u16],
    /// `w · nd` scratch: `a + b`.
    sum: &'a mut [u16],
    /// `w + nd` scratch: the right view's best (cost, disparity), reversed.
    best: &'a mut [u32],
    left: &'a mut [f32],
    right: &'a mut [u16],
    nd: usize,
    uniqueness: u8,
}

#[inline(always)]
fn winners_row(r: Row<'_>, level: Level) {
    for ((s, &a), &b) in r.sum.iter_mut().zip(r.a).zip(r.b) {
        *s = a.saturating_add(b);
    }
    select_row(r.sum, r.best, r.left, r.right, r.nd, r.uniqueness, level);
}

/// The winners of one row of aggregated costs `sum` (`w · nd`) into `left` and `right` (see
/// [`winners`]); `best` is `w + nd` of scratch.
#[inline(always)]
fn select_row(
    sum: &[u16],
    best: &mut [u32],
    left: &mut [f32],
    right: &mut [u16],
    nd: usize,
    uniqueness: u8,
    level: Level,
) {
    let w = left.len();
    for (s, l) in sum.chunks_exact(nd).zip(left.iter_mut()) {
        let (d, m) = argmin(level, s);
        *l = refine(s, d, m, uniqueness);
    }
    // The right view: left pixel x at disparity d is right pixel x − d, which `best` holds at
    // w − 1 − (x − d), so pixel x's candidates are contiguous in d (those past w − 1 have
    // x < d and are never read). A key (cost << 16 | d) keeps the least cost, and of equal
    // costs the least disparity.
    best.fill(u32::MAX);
    for (x, s) in sum.chunks_exact(nd).enumerate() {
        for (d, (k, &v)) in best[w - 1 - x..][..nd].iter_mut().zip(s).enumerate() {
            *k = (*k).min((u32::from(v) << 16) | d as u32);
        }
    }
    for (xr, v) in right.iter_mut().enumerate() {
        *v = (best[w - 1 - xr] & 0xFFFF) as u16;
    }
}

/// The sub-pixel disparity at the integer minimum `d` (cost `m`), or infinity when it is not
/// unique enough.
fn refine(s: &[u16], d: usize, m: u16, uniqueness: u8) -> f32 {
    if uniqueness > 0 {
        let limit = u32::from(m) * 100;
        let keep = u32::from(100 - uniqueness);
        let rival =
            s.iter().enumerate().any(|(k, &v)| k.abs_diff(d) > 1 && u32::from(v) * keep < limit);
        if rival {
            return f32::INFINITY;
        }
    }
    if d == 0 || d + 1 == s.len() {
        return d as f32;
    }
    let (a, b, c) = (i32::from(s[d - 1]), i32::from(s[d]), i32::from(s[d + 1]));
    let denom = (a + c - 2 * b).max(1);
    d as f32 + (a - c) as f32 / (2 * denom) as f32
}

/// The first index of the least value of `s` (`nd` values, a multiple of 16) and that value.
fn argmin(level: Level, s: &[u16]) -> (usize, u16) {
    match level {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `level` found AVX2 (and, for AVX-512, AVX-512BW) on this CPU; the length
        // is a multiple of 16 (checked by `winners_with`).
        Level::Avx2 | Level::Avx512 => unsafe { x86::argmin_avx2(s) },
        Level::Portable => {
            let mut best = (0, s[0]);
            for (d, &v) in s.iter().enumerate() {
                if v < best.1 {
                    best = (d, v);
                }
            }
            best
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::{
        census_row, cost_row, pass, single, winners_row, Geometry, Level, Maps, Row, Step,
    };

    #[target_feature(enable = "avx2")]
    pub(super) fn census_row_avx2(pad: &[u8], pw: usize, y: usize, row: &mut [u64], b: &mut [u8]) {
        // The portable loops, compiled for AVX2 (32 byte lanes).
        census_row(pad, pw, y, row, b)
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(super) fn census_row_avx512(
        pad: &[u8],
        pw: usize,
        y: usize,
        row: &mut [u64],
        b: &mut [u8],
    ) {
        census_row(pad, pw, y, row, b)
    }

    #[target_feature(enable = "avx2,popcnt")]
    pub(super) fn cost_row_avx2(l: &[u64], r: &[u64], nd: usize, rev: &mut [u64], row: &mut [u8]) {
        // The portable loop, compiled for AVX2: LLVM vectorises the population counts.
        cost_row(l, r, nd, rev, row)
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vpopcntdq,popcnt")]
    pub(super) fn cost_row_avx512(
        l: &[u64],
        r: &[u64],
        nd: usize,
        rev: &mut [u64],
        row: &mut [u8],
    ) {
        // The portable loop, compiled with VPOPCNTQ.
        cost_row(l, r, nd, rev, row)
    }

    #[target_feature(enable = "avx2,sse4.1,popcnt")]
    pub(super) fn pass_avx2(l: &[u64], r: &[u64], g: Geometry, reverse: bool, out: &mut [u16]) {
        pass::<Avx2>(l, r, g, reverse, out)
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vpopcntdq,avx2,sse4.1,popcnt")]
    pub(super) fn pass_avx512(l: &[u64], r: &[u64], g: Geometry, reverse: bool, out: &mut [u16]) {
        pass::<Avx512>(l, r, g, reverse, out)
    }

    #[target_feature(enable = "avx2,sse4.1,popcnt")]
    pub(super) fn single_avx2(l: &[u64], r: &[u64], g: Geometry, out: Maps<'_>) {
        single::<Avx2>(l, r, g, out, Level::Avx2)
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vpopcntdq,avx2,sse4.1,popcnt")]
    pub(super) fn single_avx512(l: &[u64], r: &[u64], g: Geometry, out: Maps<'_>) {
        single::<Avx512>(l, r, g, out, Level::Avx512)
    }

    #[target_feature(enable = "avx2,sse4.1")]
    pub(super) fn winners_row_avx2(r: Row<'_>) {
        winners_row(r, Level::Avx2)
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,sse4.1")]
    pub(super) fn winners_row_avx512(r: Row<'_>) {
        winners_row(r, Level::Avx512)
    }

    /// The least of 16 u16 lanes.
    #[inline(always)]
    unsafe fn hmin256(v: __m256i) -> u16 {
        // SAFETY: AVX2 and SSE4.1 (the caller's contract).
        unsafe {
            let m = _mm_min_epu16(_mm256_castsi256_si128(v), _mm256_extracti128_si256::<1>(v));
            _mm_extract_epi16::<0>(_mm_minpos_epu16(m)) as u16
        }
    }

    /// One 16-disparity chunk of one direction (see [`Step::pixel`]): the new path costs,
    /// stored at `q`, from the previous ones around `p` (`p` = `prev + i`, so `p + 1` is
    /// disparity `i`).
    ///
    /// # Safety
    /// AVX2; `p ..= p + 17` readable, `q .. q + 16` writable.
    #[inline(always)]
    unsafe fn chunk256(
        cv: __m256i,
        p: *const u16,
        q: *mut u16,
        jump: __m256i,
        pm: __m256i,
        p1v: __m256i,
    ) -> __m256i {
        // SAFETY: the caller's contract.
        unsafe {
            let lft = _mm256_loadu_si256(p.cast());
            let mid = _mm256_loadu_si256(p.add(1).cast());
            let rgt = _mm256_loadu_si256(p.add(2).cast());
            let m = _mm256_min_epu16(
                _mm256_min_epu16(mid, jump),
                _mm256_adds_epu16(_mm256_min_epu16(lft, rgt), p1v),
            );
            let l = _mm256_adds_epu16(cv, _mm256_subs_epu16(m, pm));
            _mm256_storeu_si256(q.cast(), l);
            l
        }
    }

    struct Avx2;

    impl Step for Avx2 {
        #[inline(always)]
        fn pixel<const N: usize>(
            c: &[u8],
            prev: [&[u16]; N],
            pmin: [u16; N],
            cur: [&mut [u16]; N],
            out: &mut [u16],
            p1: u16,
            p2: u16,
        ) -> [u16; N] {
            let nd = c.len();
            assert!(nd.is_multiple_of(16) && out.len() == nd);
            assert!((0..N).all(|k| prev[k].len() == nd + 2 && cur[k].len() == nd + 2));
            // SAFETY: only reached from `pass_avx2` / `pass_avx512` (AVX2 and SSE4.1
            // present); chunk i reads prev[k][i ..= i + 17] < nd + 2 and writes
            // cur[k][i + 1 .. i + 17], out[i .. i + 16], c[i .. i + 16] (lengths above).
            unsafe {
                let p1v = _mm256_set1_epi16(p1 as i16);
                let jump: [__m256i; N] =
                    std::array::from_fn(|k| _mm256_set1_epi16(pmin[k].saturating_add(p2) as i16));
                let pm: [__m256i; N] = std::array::from_fn(|k| _mm256_set1_epi16(pmin[k] as i16));
                let mut mv = [_mm256_set1_epi16(-1); N];
                for i in (0..nd).step_by(16) {
                    let cv = _mm256_cvtepu8_epi16(_mm_loadu_si128(c.as_ptr().add(i).cast()));
                    let mut sum = _mm256_setzero_si256();
                    for k in 0..N {
                        let q = cur[k].as_mut_ptr().add(1 + i);
                        let l = chunk256(cv, prev[k].as_ptr().add(i), q, jump[k], pm[k], p1v);
                        mv[k] = _mm256_min_epu16(mv[k], l);
                        sum = _mm256_adds_epu16(sum, l);
                    }
                    _mm256_storeu_si256(out.as_mut_ptr().add(i).cast(), sum);
                }
                std::array::from_fn(|k| hmin256(mv[k]))
            }
        }
    }

    struct Avx512;

    impl Step for Avx512 {
        #[inline(always)]
        fn pixel<const N: usize>(
            c: &[u8],
            prev: [&[u16]; N],
            pmin: [u16; N],
            cur: [&mut [u16]; N],
            out: &mut [u16],
            p1: u16,
            p2: u16,
        ) -> [u16; N] {
            let nd = c.len();
            assert!(nd.is_multiple_of(16) && out.len() == nd);
            assert!((0..N).all(|k| prev[k].len() == nd + 2 && cur[k].len() == nd + 2));
            // SAFETY: only reached from `pass_avx512` (AVX-512F/BW/VL, AVX2, SSE4.1
            // present); a 32-wide chunk at i (i + 32 ≤ nd) reads prev[k][i ..= i + 33],
            // writes cur[k][i + 1 .. i + 33], out and c at i .. i + 32; the 16-wide tail as
            // in `Avx2` (lengths checked above).
            unsafe {
                let p1w = _mm512_set1_epi16(p1 as i16);
                let jw: [__m512i; N] =
                    std::array::from_fn(|k| _mm512_set1_epi16(pmin[k].saturating_add(p2) as i16));
                let pw: [__m512i; N] = std::array::from_fn(|k| _mm512_set1_epi16(pmin[k] as i16));
                let mut mw = [_mm512_set1_epi16(-1); N];
                let wide = nd - nd % 32;
                for i in (0..wide).step_by(32) {
                    let cv = _mm512_cvtepu8_epi16(_mm256_loadu_si256(c.as_ptr().add(i).cast()));
                    let mut sum = _mm512_setzero_si512();
                    for k in 0..N {
                        let p = prev[k].as_ptr().add(i);
                        let lft = _mm512_loadu_si512(p.cast());
                        let mid = _mm512_loadu_si512(p.add(1).cast());
                        let rgt = _mm512_loadu_si512(p.add(2).cast());
                        let m = _mm512_min_epu16(
                            _mm512_min_epu16(mid, jw[k]),
                            _mm512_adds_epu16(_mm512_min_epu16(lft, rgt), p1w),
                        );
                        let l = _mm512_adds_epu16(cv, _mm512_subs_epu16(m, pw[k]));
                        _mm512_storeu_si512(cur[k].as_mut_ptr().add(1 + i).cast(), l);
                        mw[k] = _mm512_min_epu16(mw[k], l);
                        sum = _mm512_adds_epu16(sum, l);
                    }
                    _mm512_storeu_si512(out.as_mut_ptr().add(i).cast(), sum);
                }
                let mut mv: [__m256i; N] = std::array::from_fn(|k| {
                    _mm256_min_epu16(
                        _mm512_castsi512_si256(mw[k]),
                        _mm512_extracti64x4_epi64::<1>(mw[k]),
                    )
                });
                if wide < nd {
                    let i = wide;
                    let p1v = _mm256_set1_epi16(p1 as i16);
                    let cv = _mm256_cvtepu8_epi16(_mm_loadu_si128(c.as_ptr().add(i).cast()));
                    let mut sum = _mm256_setzero_si256();
                    for k in 0..N {
                        let jump = _mm512_castsi512_si256(jw[k]);
                        let pm = _mm512_castsi512_si256(pw[k]);
                        let q = cur[k].as_mut_ptr().add(1 + i);
                        let l = chunk256(cv, prev[k].as_ptr().add(i), q, jump, pm, p1v);
                        mv[k] = _mm256_min_epu16(mv[k], l);
                        sum = _mm256_adds_epu16(sum, l);
                    }
                    _mm256_storeu_si256(out.as_mut_ptr().add(i).cast(), sum);
                }
                std::array::from_fn(|k| hmin256(mv[k]))
            }
        }
    }

    /// The first index of the least of `s` (a multiple of 16 values) and that value.
    ///
    /// # Safety
    /// AVX2 and SSE4.1; `s.len()` a positive multiple of 16.
    #[target_feature(enable = "avx2,sse4.1")]
    pub(super) unsafe fn argmin_avx2(s: &[u16]) -> (usize, u16) {
        let p = s.as_ptr();
        // SAFETY: every chunk i + 16 ≤ s.len() (the contract).
        unsafe {
            let mut mv = _mm256_loadu_si256(p.cast());
            for i in (16..s.len()).step_by(16) {
                mv = _mm256_min_epu16(mv, _mm256_loadu_si256(p.add(i).cast()));
            }
            let m = hmin256(mv);
            let target = _mm256_set1_epi16(m as i16);
            for i in (0..s.len()).step_by(16) {
                let eq = _mm256_cmpeq_epi16(_mm256_loadu_si256(p.add(i).cast()), target);
                let bits = _mm256_movemask_epi8(eq) as u32;
                if bits != 0 {
                    return (i + bits.trailing_zeros() as usize / 2, m);
                }
            }
            (0, m) // unreachable: m is one of the values
        }
    }
}
