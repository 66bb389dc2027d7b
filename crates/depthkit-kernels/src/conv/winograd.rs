//! 3 × 3 stride-1 convolution by Winograd's minimal filtering, F(4 × 4, 3 × 3).
//!
//! Each 4 × 4 block of output pixels ("tile") of one output channel is computed from the 6 × 6
//! input window under it with 36 multiplications per input channel instead of 144:
//! `Y = Aᵀ [Σ_c (G g_c Gᵀ) ⊙ (Bᵀ d_c B)] A` (Lavin and Gray, "Fast Algorithms for
//! Convolutional Neural Networks", 2016; interpolation points 0, ±1, ±2, ∞). The sum over
//! input channels is, for each of the 36 positions ξ of the transformed tile, a matrix product
//! `M_ξ[c_out × tiles] = U_ξ[c_out × c_in] · V_ξ[c_in × tiles]`, run by the direct
//! convolution's micro-kernel (`MR` output channels × one block of tiles).
//!
//! Work goes in blocks of two groups of tiles (a group: up to one vector's lanes of
//! consecutive tiles of one row of tiles; the two groups may lie on different rows, so narrow
//! maps still fill a block): a block's input windows are transformed into `V` (36 × a slab of
//! input channels × the block's tiles), multiplied into `M` (36 × a chunk of output channels
//! × the tiles) and transformed back into the output, bias and activation applied, all while
//! they are in the core's L2 cache. The transforms are vectorised across a group's tiles: the
//! input row is de-interleaved into its four columns modulo 4 (the window of tile t starts at
//! column 4t), and the output interleaved back the same way.
//!
//! Arithmetic: the transforms add and subtract inputs with weights up to 8 (output) and 5
//! (input), so rounding errors are a few times those of the direct sum (tested against f64 at
//! 1e-5 of the output's scale); the weights are transformed in f64. A NaN or infinity in the
//! input reaches every output of the tiles whose 6 × 6 windows hold it (up to 2 × 2 tiles;
//! an infinity comes out as NaN), where the direct sum confines it to the outputs whose 3 × 3
//! window holds it.
//!
//! AVX-512 (groups of 16 tiles) and AVX2 + FMA (groups of 8, also chosen on AVX-512 CPUs for
//! narrow maps, see [`group_tiles_for`]); [`available`] is false elsewhere, where the callers
//! use the direct kernel.

use super::geometry::ConvGeometry;
use crate::cpu::{self, Isa};
use crate::mat::{Act, Bias, Epilogue, KernelError};

/// Transformed positions per tile.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
const XI: usize = 36;

/// `G g` for one kernel column `g` (3 values) of F(4, 3): `G` is
/// `[[1/4, 0, 0], [−1/6, −1/6, −1/6], [−1/6, 1/6, −1/6], [1/24, 1/12, 1/6], [1/24, −1/12, 1/6],
/// [0, 0, 1]]`.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn g_times(g: [f64; 3]) -> [f64; 6] {
    let (even, odd) = (g[0] + g[2], g[1]);
    let (a, b) = (g[0] / 24.0 + g[2] / 6.0, g[1] / 12.0);
    [g[0] / 4.0, -(even + odd) / 6.0, -(even - odd) / 6.0, a + b, a - b, g[2]]
}

/// Whether this process runs the Winograd kernel ([`cpu::isa`] is AVX-512 or AVX2 + FMA).
pub fn available() -> bool {
    group_tiles() > 0
}

/// Tiles per vector group of the widest kernel this process runs: 16 with AVX-512, 8 with
/// AVX2, 0 where there is none.
pub fn group_tiles() -> usize {
    if !cfg!(target_arch = "x86_64") {
        return 0;
    }
    match cpu::available(cpu::isa()) {
        Isa::Avx512 => 16,
        Isa::Avx2Fma => 8,
        Isa::Portable => 0,
    }
}

/// Tiles per group of the kernel [`conv3x3_winograd`] runs for outputs `wo` pixels wide: 16
/// (AVX-512) where rows of tiles fill at least ¾ of their groups of 16, else 8 (AVX2, which
/// every AVX-512 CPU has), so that narrow maps waste less of each group. Zen 4, kernel
/// bench: U-Net 64→64 @32² b32 (8 tiles a row) 7.9–8.7 ms with 16 lanes, 5.2 with 8;
/// 384→128 @16² b32 45–49 against 32. The callers judge how well the rows fill the groups.
pub fn group_tiles_for(wo: usize) -> usize {
    let widest = group_tiles();
    let tiles = wo.div_ceil(4);
    // (Every AVX-512F CPU has AVX2 and FMA, but a virtual machine may hide them: checked.)
    if widest == 16 && 4 * tiles < 3 * 16 * tiles.div_ceil(16) && cpu::supported(Isa::Avx2Fma) {
        8
    } else {
        widest
    }
}

/// Whether [`conv3x3_winograd`] takes geometry `g`: stride 1, a 3 × 3 kernel, padding at most 2, and an
/// output at least one tile (4 × 4) in size.
pub fn supports(g: &ConvGeometry) -> bool {
    let (ho, wo) = (g.ho, g.wo);
    g.stride == 1
        && g.kh == 3
        && g.kw == 3
        && g.padding <= 2
        && ho >= 4
        && wo >= 4
        && g.c_in > 0
        && g.c_out > 0
}

/// `epi(conv(x, weight))`, stride 1, NCHW, for a geometry [`supports`] takes, by F(4 × 4, 3 × 3)
/// Winograd; `epi` may hold a per-channel bias (`Bias::Rows`) and a ReLU.
///
/// # Errors
/// If the kernel is not [`available`], the geometry not supported, the slices do not have the
/// sizes the geometry gives, or `epi` holds more than a row bias and a ReLU.
pub fn conv3x3_winograd(
    g: &ConvGeometry,
    x: &[f32],
    weight: &[f32],
    epi: &Epilogue<'_>,
) -> Result<Vec<f32>, KernelError> {
    if !available() || !supports(g) {
        return Err(KernelError::unsupported(format!(
            "winograd for {g:?} on {}",
            cpu::available(cpu::isa()).name()
        )));
    }
    if x.len() != g.b * g.c_in * g.h * g.w || weight.len() != g.c_out * g.c_in * 9 {
        return Err(KernelError::shape(
            "winograd",
            format!(
                "an input of {} and a weight of {} values",
                g.b * g.c_in * g.h * g.w,
                g.c_out * g.c_in * 9
            ),
            format!("{} and {} for {g:?}", x.len(), weight.len()),
        ));
    }
    let only_bias_and_relu =
        matches!(epi.act, Act::None | Act::Relu) && epi.scale.is_none() && epi.residual.is_none();
    let bias = match epi.bias {
        Bias::None if only_bias_and_relu => None,
        Bias::Rows(b) if only_bias_and_relu => Some(b),
        _ => {
            return Err(KernelError::unsupported(
                "winograd: fusing anything but a per-channel bias and a ReLU",
            ))
        }
    };
    epi.check(g.c_out, 0)?;
    #[cfg(target_arch = "x86_64")]
    {
        Ok(x86::run(g, x, weight, bias, epi.act == Act::Relu))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = bias;
        unreachable!("available() is false off x86-64")
    }
}

/// Output channels per weight panel: the fewest panels of at most `max` that hold `c_out`,
/// as even as possible (the direct kernel's rule).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn panel_rows(c_out: usize, max: usize) -> usize {
    c_out.div_ceil(c_out.div_ceil(max)).clamp(1, max)
}

/// The transformed weights `U_ξ = G g Gᵀ` (in f64) in the micro-kernel's panels: value
/// `((q·36 + ξ)·c_in + c)·mr + i` is `U_ξ[q·mr + i, c]` (zero past `c_out`). Panels in
/// parallel.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn transform_weights(weight: &[f32], c_out: usize, c_in: usize, mr: usize) -> Vec<f32> {
    use rayon::prelude::*;
    let panels = c_out.div_ceil(mr);
    let mut u = vec![0f32; XI * panels * c_in * mr];
    u.par_chunks_mut(XI * c_in * mr).enumerate().for_each(|(q, panel)| {
        for i in 0..mr.min(c_out - q * mr) {
            let k = q * mr + i;
            for c in 0..c_in {
                let w = &weight[(k * c_in + c) * 9..][..9];
                // Columns: t[·][j] = G g[·][j] (6 × 3); then rows: U[a] = G t[a]ᵀ.
                let cols: [[f64; 6]; 3] =
                    std::array::from_fn(|j| g_times(std::array::from_fn(|r| w[r * 3 + j] as f64)));
                for a in 0..6 {
                    let row = g_times([cols[0][a], cols[1][a], cols[2][a]]);
                    for (b, v) in row.iter().enumerate() {
                        panel[((a * 6 + b) * c_in + c) * mr + i] = *v as f32;
                    }
                }
            }
        }
    });
    u
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::*;
    use crate::conv::direct::Micro;
    use crate::tile::SharedOut;
    use rayon::prelude::*;
    use std::arch::x86_64::*;

    /// Row stride of the packed window rows of a group (at least the 4·16 + 2 values that a
    /// group of 16 tiles reads).
    const ROW_LD: usize = 80;
    /// Input channels per slab: a slab's `V` (36 × 64 × 32 values, 288 KiB) and a chunk's `M`
    /// stay in the core's L2 cache together.
    const SLAB: usize = 64;
    /// Output channels per chunk (rounded to whole weight panels): `M` of 36 × 128 × 32
    /// values (576 KiB).
    const CHUNK: usize = 128;

    thread_local! {
        /// Each thread's buffers, kept between calls: allocating and zeroing them per rayon
        /// job (about 1 MiB) faulted fresh pages in every convolution.
        static SCRATCH: std::cell::RefCell<Scratch> = const {
            std::cell::RefCell::new(Scratch { rows: Vec::new(), v: Vec::new(), m: Vec::new() })
        };
    }

    /// Per-thread buffers of one block.
    struct Scratch {
        /// Six packed window rows of one channel and group, `ROW_LD` apart.
        rows: Vec<f32>,
        /// `V`: position ξ at `ξ·vs`, then the slab's channel `c` at `c·nb`, one value per
        /// tile (group `s` at `lanes·s`).
        v: Vec<f32>,
        /// `M`: position ξ at `ξ·ms`, then the chunk's output channel `k` at `k·nb`.
        m: Vec<f32>,
    }

    /// An input transform: six window rows (`ld` apart) of one group and channel to the 36
    /// positions of `V` (`vs` apart).
    type InputTf = unsafe fn(rows: *const f32, ld: usize, v: *mut f32, vs: usize);
    /// An output transform: the 36 positions of `M` (`ms` apart) of one group and output
    /// channel to `rows × cols` output pixels (rows `ld` apart), with bias and ReLU.
    type OutputTf = unsafe fn(
        m: *const f32,
        ms: usize,
        bias: f32,
        relu: bool,
        out: *mut f32,
        ld: usize,
        rows: usize,
        cols: usize,
    );

    /// The pieces of one vector width: tiles per group (lanes), the largest weight panel
    /// and the micro-kernel for a panel height, and the transforms. A block is two groups:
    /// the micro-kernel's width.
    struct Family {
        lanes: usize,
        mr_max: usize,
        micro: fn(usize) -> Micro,
        input_tf: InputTf,
        output_tf: OutputTf,
    }

    /// AVX-512: groups of 16 tiles, 14 × 32 micro-kernel.
    const AVX512: Family = Family {
        lanes: 16,
        mr_max: 14,
        micro: crate::conv::direct::x86::for_rows,
        input_tf,
        output_tf,
    };

    /// AVX2 + FMA: groups of 8 tiles, 6 × 16 micro-kernel.
    const AVX2: Family = Family {
        lanes: 8,
        mr_max: 6,
        micro: crate::conv::direct::x86::for_rows_avx2,
        input_tf: input_tf_avx2,
        output_tf: output_tf_avx2,
    };

    impl Scratch {
        /// Grows the buffers to hold `v` and `m` values (they never shrink; new values are
        /// zero, stale ones finite or not, only ever read into discarded columns).
        fn fit(&mut self, v: usize, m: usize) {
            self.rows.resize(6 * ROW_LD, 0.0);
            if self.v.len() < v {
                self.v.resize(v, 0.0);
            }
            if self.m.len() < m {
                self.m.resize(m, 0.0);
            }
        }
    }

    /// One group of consecutive tiles (up to the family's lanes) of one row of tiles.
    #[derive(Clone, Copy)]
    struct Group {
        img: usize,
        /// Row of tiles.
        ty: usize,
        /// First tile.
        tx0: usize,
    }

    pub(super) fn run(
        g: &ConvGeometry,
        x: &[f32],
        weight: &[f32],
        bias: Option<&[f32]>,
        relu: bool,
    ) -> Vec<f32> {
        let (ho, wo) = (g.ho, g.wo);
        let fam = if group_tiles_for(wo) == 16 { &AVX512 } else { &AVX2 };
        let (lanes, nb) = (fam.lanes, 2 * fam.lanes);
        let (c_in, c_out) = (g.c_in, g.c_out);
        let mr = panel_rows(c_out, fam.mr_max);
        let panels = c_out.div_ceil(mr);
        let u = transform_weights(weight, c_out, c_in, mr);
        let micro = (fam.micro)(mr);
        // Slabs and chunks as even as possible.
        let slab = c_in.div_ceil(c_in.div_ceil(SLAB));
        let chunk_panels = {
            let max = CHUNK.div_ceil(mr);
            panels.div_ceil(panels.div_ceil(max))
        };
        // Position strides 16 values longer than the matrices, so that the 36 vectors of one
        // group are not a multiple of 4 KiB apart.
        let vs = slab * nb + 16;
        let ms = chunk_panels * mr * nb + 16;
        let (tiles_y, tiles_x) = (ho.div_ceil(4), wo.div_ceil(4));
        // Groups of `lanes` tiles along each row of tiles, in order over images and rows; a
        // block is two consecutive groups (possibly of different rows), so that narrow maps
        // still fill the micro-kernel's 2·lanes columns.
        let groups_x = tiles_x.div_ceil(lanes);
        let n_groups = g.b * tiles_y * groups_x;
        let group = |i: usize| Group {
            img: i / (tiles_y * groups_x),
            ty: (i / groups_x) % tiles_y,
            tx0: lanes * (i % groups_x),
        };
        let strip: Vec<usize> = (0..slab).map(|c| c * nb).collect();
        let len = g.b * c_out * ho * wo;
        let mut out: Vec<f32> = Vec::with_capacity(len);
        let out_ptr = SharedOut::spare(&mut out);
        let (u, strip) = (&u, &strip);
        let (plane_in, plane_out) = (g.h * g.w, ho * wo);
        (0..n_groups.div_ceil(2)).into_par_iter().for_each(|blk| {
            SCRATCH.with_borrow_mut(|s| {
                s.fit(XI * vs, XI * ms);
                // The block's one or two groups (no allocation per block).
                let (first, count) = (2 * blk, 2.min(n_groups - 2 * blk));
                let groups = [group(first), group(first + count - 1)];
                let groups = &groups[..count];
                for q0 in (0..panels).step_by(chunk_panels) {
                    let qn = chunk_panels.min(panels - q0);
                    for c0 in (0..c_in).step_by(slab) {
                        let cs = slab.min(c_in - c0);
                        for (si, gr) in groups.iter().enumerate() {
                            for c in 0..cs {
                                let plane = &x[(gr.img * c_in + c0 + c) * plane_in..][..plane_in];
                                window(g, plane, gr, 4 * lanes + 2, &mut s.rows);
                                // SAFETY: the family's ISA is present (`group_tiles`); the
                                // rows hold six rows of 4·lanes + 2 values, ROW_LD apart; V
                                // holds XI·vs values and position ξ of channel c, group si
                                // ends at ξ·vs + c·nb + lanes·si + lanes ≤ XI·vs.
                                unsafe {
                                    (fam.input_tf)(
                                        s.rows.as_ptr(),
                                        ROW_LD,
                                        s.v.as_mut_ptr().add(c * nb + lanes * si),
                                        vs,
                                    )
                                };
                            }
                        }
                        for xi in 0..XI {
                            for q in 0..qn {
                                let a = (((q0 + q) * XI + xi) * c_in + c0) * mr;
                                // SAFETY: U's panel (q0 + q, ξ) holds c_in·mr values from
                                // channel 0, so cs·mr from c0; V_ξ holds cs rows of nb values
                                // at the strip offsets; M_ξ has qn·mr rows of nb.
                                unsafe {
                                    micro(
                                        cs,
                                        u.as_ptr().add(a),
                                        s.v.as_ptr().add(xi * vs),
                                        strip.as_ptr(),
                                        s.m.as_mut_ptr().add(xi * ms + q * mr * nb),
                                        nb,
                                        c0 > 0,
                                    )
                                };
                            }
                        }
                    }
                    for (si, gr) in groups.iter().enumerate() {
                        let rows_out = 4.min(ho - 4 * gr.ty);
                        let cols = (wo - 4 * gr.tx0).min(4 * lanes);
                        for k in q0 * mr..(q0 + qn) * mr {
                            if k >= c_out {
                                break;
                            }
                            let b = bias.map_or(0.0, |b| b[k]);
                            let base =
                                (gr.img * c_out + k) * plane_out + 4 * gr.ty * wo + 4 * gr.tx0;
                            // SAFETY: M holds XI·ms values; group si of the chunk's channel
                            // k − q0·mr ends at 35·ms + (qn·mr − 1)·nb + lanes·(si + 1) ≤
                            // XI·ms; the output rows 4·ty + a < ho, columns 4·tx0 + j < wo
                            // (j < cols) of plane (img, k) belong to this block's group alone.
                            unsafe {
                                (fam.output_tf)(
                                    s.m.as_ptr().add((k - q0 * mr) * nb + lanes * si),
                                    ms,
                                    b,
                                    relu,
                                    out_ptr.at(base),
                                    wo,
                                    rows_out,
                                    cols,
                                )
                            };
                        }
                    }
                }
            })
        });
        // SAFETY: the blocks cover every group of every row of tiles of every image; each
        // wrote every output channel's rows 4·ty .. min(4·ty + 4, ho) over its columns
        // 4·tx0 .. min(4·tx0 + 4·lanes, wo), so every value of the output is written; `len` is
        // the capacity asked for.
        unsafe { out.set_len(len) };
        out
    }

    /// Packs the six window rows of group `gr` in channel plane `plane` (padded rows 4·ty ..
    /// 4·ty + 5, `row` columns from 4·tx0) into `buf`, `ROW_LD` apart, with zeros for the
    /// padding. (Reading the rows in place when they lie inside the image was slower: on the
    /// DPT head's 64-channel maps, 5.3 against 4.7 ms.)
    fn window(g: &ConvGeometry, plane: &[f32], gr: &Group, row: usize, buf: &mut [f32]) {
        let iy0 = (4 * gr.ty) as isize - g.padding as isize;
        let ix0 = (4 * gr.tx0) as isize - g.padding as isize;
        let (h, w) = (g.h as isize, g.w as isize);
        let j_lo = (-ix0).clamp(0, row as isize) as usize;
        let j_hi = (w - ix0).clamp(0, row as isize) as usize;
        for r in 0..6 {
            let dst = &mut buf[r * ROW_LD..][..row];
            let iy = iy0 + r as isize;
            if iy < 0 || iy >= h || j_lo >= j_hi {
                dst.fill(0.0);
                continue;
            }
            let src = &plane[iy as usize * g.w..][..g.w];
            dst[..j_lo].fill(0.0);
            let from = (ix0 + j_lo as isize) as usize;
            dst[j_lo..j_hi].copy_from_slice(&src[from..from + (j_hi - j_lo)]);
            dst[j_hi..].fill(0.0);
        }
    }

    /// `Bᵀ d` and `Aᵀ m` for one column of 6 values per lane, for one vector type: the same
    /// arithmetic, operation for operation, with AVX-512 and with AVX2.
    macro_rules! transforms {
        ($bt:ident, $at:ident, $v:ty, $feature:literal, $set1:ident, $add:ident, $sub:ident,
         $mul:ident, $fmadd:ident) => {
            /// `Bᵀ d` for one column of 6 values (per lane).
            #[inline]
            #[target_feature(enable = $feature)]
            fn $bt(d: [$v; 6]) -> [$v; 6] {
                let (four, five, two) = ($set1(4.0), $set1(-5.0), $set1(2.0));
                let m4 = $set1(-4.0);
                let a = $fmadd(m4, d[2], d[4]);
                let b = $fmadd(m4, d[1], d[3]);
                let c = $sub(d[4], d[2]);
                let e = $mul(two, $sub(d[3], d[1]));
                [
                    $fmadd(four, d[0], $fmadd(five, d[2], d[4])),
                    $add(a, b),
                    $sub(a, b),
                    $add(c, e),
                    $sub(c, e),
                    $fmadd(four, d[1], $fmadd(five, d[3], d[5])),
                ]
            }

            /// `Aᵀ m` for one column of 6 values (per lane).
            #[inline]
            #[target_feature(enable = $feature)]
            fn $at(m: [$v; 6]) -> [$v; 4] {
                let s12 = $add(m[1], m[2]);
                let d12 = $sub(m[1], m[2]);
                let s34 = $add(m[3], m[4]);
                let d34 = $sub(m[3], m[4]);
                [
                    $add($add(m[0], s12), s34),
                    $fmadd($set1(2.0), d34, d12),
                    $fmadd($set1(4.0), s34, s12),
                    $add($fmadd($set1(8.0), d34, d12), m[5]),
                ]
            }
        };
    }

    transforms!(
        bt,
        at,
        __m512,
        "avx512f",
        _mm512_set1_ps,
        _mm512_add_ps,
        _mm512_sub_ps,
        _mm512_mul_ps,
        _mm512_fmadd_ps
    );
    transforms!(
        bt8,
        at8,
        __m256,
        "avx2,fma",
        _mm256_set1_ps,
        _mm256_add_ps,
        _mm256_sub_ps,
        _mm256_mul_ps,
        _mm256_fmadd_ps
    );

    /// Lane indices of the de-interleave (`evens`, `odds` of two vectors) and the interleave
    /// (`lo`, `hi` halves).
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn index(start: i32, step: i32) -> __m512i {
        let v: [i32; 16] = std::array::from_fn(|i| start + step * i as i32);
        // SAFETY: 16 i32 values, read unaligned.
        unsafe { _mm512_loadu_si512(v.as_ptr().cast()) }
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn interleave_index(hi: bool) -> __m512i {
        let v: [i32; 16] = std::array::from_fn(|i| {
            let base = (i / 2) as i32 + if hi { 8 } else { 0 };
            base + if i % 2 == 1 { 16 } else { 0 }
        });
        // SAFETY: 16 i32 values, read unaligned.
        unsafe { _mm512_loadu_si512(v.as_ptr().cast()) }
    }

    /// The input transform of 16 tiles of one channel: `rows` are the six padded window rows
    /// (`ld` apart; tile t's window at columns 4t .. 4t + 5); writes `Bᵀ d B` position ξ to
    /// `v[ξ·vs ..][..16]`.
    ///
    /// # Safety
    /// AVX-512F; each row readable for 66 values; `v[ξ·vs + j]` writable for ξ < 36, j < 16.
    #[target_feature(enable = "avx512f")]
    unsafe fn input_tf(rows: *const f32, ld: usize, v: *mut f32, vs: usize) {
        let (ev, od) = (index(0, 2), index(1, 2));
        let mut h = [[_mm512_setzero_ps(); 6]; 6];
        for (r, hr) in h.iter_mut().enumerate() {
            // SAFETY: row r holds 66 readable values (caller).
            unsafe {
                let p = rows.add(r * ld);
                let z0 = _mm512_loadu_ps(p);
                let z1 = _mm512_loadu_ps(p.add(16));
                let z2 = _mm512_loadu_ps(p.add(32));
                let z3 = _mm512_loadu_ps(p.add(48));
                let e01 = _mm512_permutex2var_ps(z0, ev, z1);
                let o01 = _mm512_permutex2var_ps(z0, od, z1);
                let e23 = _mm512_permutex2var_ps(z2, ev, z3);
                let o23 = _mm512_permutex2var_ps(z2, od, z3);
                let d0 = _mm512_permutex2var_ps(e01, ev, e23);
                let d2 = _mm512_permutex2var_ps(e01, od, e23);
                let d1 = _mm512_permutex2var_ps(o01, ev, o23);
                let d3 = _mm512_permutex2var_ps(o01, od, o23);
                // Columns 4t + 4 and 4t + 5: d0, d1 one tile on, the last from 64 and 65.
                let shift = |d: __m512, next: f32| {
                    _mm512_castsi512_ps(_mm512_alignr_epi32::<1>(
                        _mm512_castps_si512(_mm512_set1_ps(next)),
                        _mm512_castps_si512(d),
                    ))
                };
                let d4 = shift(d0, *p.add(64));
                let d5 = shift(d1, *p.add(65));
                *hr = bt([d0, d1, d2, d3, d4, d5]);
            }
        }
        // Column j of h: the vertical transform of the horizontal one.
        #[allow(clippy::needless_range_loop)]
        for j in 0..6 {
            let col = bt(std::array::from_fn(|r| h[r][j]));
            for (i, c) in col.iter().enumerate() {
                // SAFETY: ξ = 6i + j < 36 (caller).
                unsafe { _mm512_storeu_ps(v.add((i * 6 + j) * vs), *c) };
            }
        }
    }

    /// The output transform of 16 tiles of one output channel: `m[ξ·ms ..][..16]` holds
    /// position ξ; writes `Aᵀ M A` (+ `bias`, ReLU'd if `relu`) to the `rows × cols` pixels at
    /// `out` (rows `ld` apart; tile t's pixels at columns 4t .. 4t + 3).
    ///
    /// # Safety
    /// AVX-512F; `m` readable as above; the `rows ≤ 4` rows of `cols ≤ 64` values at `out`
    /// writable by this caller alone.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    unsafe fn output_tf(
        m: *const f32,
        ms: usize,
        bias: f32,
        relu: bool,
        out: *mut f32,
        ld: usize,
        rows: usize,
        cols: usize,
    ) {
        // t[a][j] = (Aᵀ M)[a][j].
        let mut t = [[_mm512_setzero_ps(); 6]; 4];
        for j in 0..6 {
            // SAFETY: ξ = 6i + j < 36 (caller).
            let col: [__m512; 6] =
                std::array::from_fn(|i| unsafe { _mm512_loadu_ps(m.add((i * 6 + j) * ms)) });
            for (ta, r) in t.iter_mut().zip(at(col)) {
                ta[j] = r;
            }
        }
        let (lo, hi) = (interleave_index(false), interleave_index(true));
        let b = _mm512_set1_ps(bias);
        let zero = _mm512_setzero_ps();
        for (a, ta) in t.iter().enumerate().take(rows) {
            let mut y = at(*ta);
            for v in &mut y {
                *v = _mm512_add_ps(*v, b);
                if relu {
                    *v = _mm512_max_ps(*v, zero);
                }
            }
            // y[c][t] is pixel 4t + c: interleave back into 64 consecutive pixels.
            let e01 = _mm512_permutex2var_ps(y[0], lo, y[2]);
            let e23 = _mm512_permutex2var_ps(y[0], hi, y[2]);
            let o01 = _mm512_permutex2var_ps(y[1], lo, y[3]);
            let o23 = _mm512_permutex2var_ps(y[1], hi, y[3]);
            let z = [
                _mm512_permutex2var_ps(e01, lo, o01),
                _mm512_permutex2var_ps(e01, hi, o01),
                _mm512_permutex2var_ps(e23, lo, o23),
                _mm512_permutex2var_ps(e23, hi, o23),
            ];
            for (i, zi) in z.iter().enumerate() {
                let n = cols.saturating_sub(16 * i).min(16);
                if n == 0 {
                    break;
                }
                let mask: __mmask16 = if n == 16 { 0xffff } else { (1u16 << n) - 1 };
                // SAFETY: the first n of the 16 values at out + a·ld + 16i are inside the
                // caller's rows × cols region.
                unsafe { _mm512_mask_storeu_ps(out.add(a * ld + 16 * i), mask, *zi) };
            }
        }
    }

    /// The 4 × 4 transpose within each 128-bit half of `(r0, r1, r2, r3)`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn transpose4(r: [__m256; 4]) -> [__m256; 4] {
        let lo01 = _mm256_unpacklo_ps(r[0], r[1]);
        let hi01 = _mm256_unpackhi_ps(r[0], r[1]);
        let lo23 = _mm256_unpacklo_ps(r[2], r[3]);
        let hi23 = _mm256_unpackhi_ps(r[2], r[3]);
        [
            _mm256_shuffle_ps::<0x44>(lo01, lo23),
            _mm256_shuffle_ps::<0xEE>(lo01, lo23),
            _mm256_shuffle_ps::<0x44>(hi01, hi23),
            _mm256_shuffle_ps::<0xEE>(hi01, hi23),
        ]
    }

    /// [`input_tf`] for 8 tiles with AVX2: the 32 values of a row (tile t's 4 at 4t) are
    /// de-interleaved as an 8 × 4 transpose (halves swapped across registers, then 4 × 4
    /// within halves).
    ///
    /// # Safety
    /// AVX2 and FMA; each row readable for 34 values; `v[ξ·vs + j]` writable for ξ < 36,
    /// j < 8.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn input_tf_avx2(rows: *const f32, ld: usize, v: *mut f32, vs: usize) {
        // SAFETY: 8 i32 values, read unaligned.
        let rot = unsafe { _mm256_loadu_si256([1i32, 2, 3, 4, 5, 6, 7, 0].as_ptr().cast()) };
        let mut h = [[_mm256_setzero_ps(); 6]; 6];
        for (r, hr) in h.iter_mut().enumerate() {
            // SAFETY: row r holds 34 readable values (caller).
            unsafe {
                let p = rows.add(r * ld);
                let z = [0, 8, 16, 24].map(|o| _mm256_loadu_ps(p.add(o)));
                // z[k] holds tiles 2k and 2k + 1; halves regrouped: tiles (0, 4), (1, 5),
                // (2, 6), (3, 7).
                let d = transpose4([
                    _mm256_permute2f128_ps::<0x20>(z[0], z[2]),
                    _mm256_permute2f128_ps::<0x31>(z[0], z[2]),
                    _mm256_permute2f128_ps::<0x20>(z[1], z[3]),
                    _mm256_permute2f128_ps::<0x31>(z[1], z[3]),
                ]);
                // Columns 4t + 4 and 4t + 5: d0, d1 one tile on, the last from 32 and 33.
                let shift = |d: __m256, next: f32| {
                    _mm256_blend_ps::<0x80>(_mm256_permutevar8x32_ps(d, rot), _mm256_set1_ps(next))
                };
                let d4 = shift(d[0], *p.add(32));
                let d5 = shift(d[1], *p.add(33));
                *hr = bt8([d[0], d[1], d[2], d[3], d4, d5]);
            }
        }
        // Column j of h: the vertical transform of the horizontal one.
        #[allow(clippy::needless_range_loop)]
        for j in 0..6 {
            let col = bt8(std::array::from_fn(|r| h[r][j]));
            for (i, c) in col.iter().enumerate() {
                // SAFETY: ξ = 6i + j < 36 (caller).
                unsafe { _mm256_storeu_ps(v.add((i * 6 + j) * vs), *c) };
            }
        }
    }

    /// [`output_tf`] for 8 tiles with AVX2 (the inverse of [`input_tf_avx2`]'s transpose).
    ///
    /// # Safety
    /// AVX2 and FMA; `m[ξ·ms ..][..8]` readable for ξ < 36; the `rows ≤ 4` rows of
    /// `cols ≤ 32` values at `out` writable by this caller alone.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn output_tf_avx2(
        m: *const f32,
        ms: usize,
        bias: f32,
        relu: bool,
        out: *mut f32,
        ld: usize,
        rows: usize,
        cols: usize,
    ) {
        let mut t = [[_mm256_setzero_ps(); 6]; 4];
        for j in 0..6 {
            // SAFETY: ξ = 6i + j < 36 (caller).
            let col: [__m256; 6] =
                std::array::from_fn(|i| unsafe { _mm256_loadu_ps(m.add((i * 6 + j) * ms)) });
            for (ta, r) in t.iter_mut().zip(at8(col)) {
                ta[j] = r;
            }
        }
        let b = _mm256_set1_ps(bias);
        let zero = _mm256_setzero_ps();
        // SAFETY: 8 i32 values, read unaligned.
        let lane = unsafe { _mm256_loadu_si256([0i32, 1, 2, 3, 4, 5, 6, 7].as_ptr().cast()) };
        for (a, ta) in t.iter().enumerate().take(rows) {
            let mut y = at8(*ta);
            for v in &mut y {
                *v = _mm256_add_ps(*v, b);
                if relu {
                    *v = _mm256_max_ps(*v, zero);
                }
            }
            // r[k] holds tiles k and k + 4 (their 4 pixels each); z[k] tiles 2k and 2k + 1.
            let r = transpose4(y);
            let z = [
                _mm256_permute2f128_ps::<0x20>(r[0], r[1]),
                _mm256_permute2f128_ps::<0x20>(r[2], r[3]),
                _mm256_permute2f128_ps::<0x31>(r[0], r[1]),
                _mm256_permute2f128_ps::<0x31>(r[2], r[3]),
            ];
            for (i, zi) in z.iter().enumerate() {
                let n = cols.saturating_sub(8 * i).min(8);
                if n == 0 {
                    break;
                }
                // SAFETY: the first n of the 8 values at out + a·ld + 8i are inside the
                // caller's rows × cols region (the masked store writes only those).
                unsafe {
                    let ptr = out.add(a * ld + 8 * i);
                    if n == 8 {
                        _mm256_storeu_ps(ptr, *zi);
                    } else {
                        let mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), lane);
                        _mm256_maskstore_ps(ptr, mask, *zi);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct 3 × 3 convolution in f64.
    fn reference(
        g: &ConvGeometry,
        x: &[f32],
        w: &[f32],
        bias: Option<&[f32]>,
        relu: bool,
    ) -> Vec<f64> {
        let (ho, wo) = (g.ho, g.wo);
        let mut y = vec![0f64; g.b * g.c_out * ho * wo];
        for n in 0..g.b {
            for k in 0..g.c_out {
                for oy in 0..ho {
                    for ox in 0..wo {
                        let mut s = bias.map_or(0.0, |b| b[k] as f64);
                        for c in 0..g.c_in {
                            for ky in 0..3 {
                                for kx in 0..3 {
                                    let iy = (oy + ky) as isize - g.padding as isize;
                                    let ix = (ox + kx) as isize - g.padding as isize;
                                    if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize
                                    {
                                        continue;
                                    }
                                    let xv = x
                                        [((n * g.c_in + c) * g.h + iy as usize) * g.w + ix as usize]
                                        as f64;
                                    s += xv * w[((k * g.c_in + c) * 3 + ky) * 3 + kx] as f64;
                                }
                            }
                        }
                        y[((n * g.c_out + k) * ho + oy) * wo + ox] =
                            if relu { s.max(0.0) } else { s };
                    }
                }
            }
        }
        y
    }

    /// Against the f64 direct sum on odd sizes (partial tiles and groups, blocks across rows
    /// and images, several groups per row), paddings 0–2, partial weight panels, several input
    /// slabs and output chunks, with and without bias and ReLU: every value within 1e-5 of the
    /// output's largest magnitude.
    #[test]
    fn matches_the_direct_sum() {
        if !available() {
            eprintln!("winograd: no AVX2 or AVX-512 here, skipped");
            return;
        }
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut rnd = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
        };
        for (b, c_in, h, w, c_out, pad, relu) in [
            (1, 1, 4, 4, 1, 1, false),
            (1, 3, 7, 9, 5, 1, true),
            (2, 8, 13, 70, 16, 1, false),
            (1, 16, 9, 131, 32, 1, true),
            (1, 5, 6, 300, 15, 0, false),
            (1, 4, 11, 20, 29, 2, true),
            (1, 64, 10, 69, 64, 1, false),
            (1, 2, 5, 258, 3, 1, false),
            (2, 150, 6, 37, 150, 1, true),
        ] {
            let g = ConvGeometry::new((b, c_in, h, w), (c_out, c_in, 3, 3), 1, pad).unwrap();
            let x: Vec<f32> = (0..b * c_in * h * w).map(|_| rnd()).collect();
            let wt: Vec<f32> = (0..c_out * c_in * 9).map(|_| rnd()).collect();
            let bias: Vec<f32> = (0..c_out).map(|_| rnd()).collect();
            let epi = Epilogue {
                bias: Bias::Rows(&bias),
                act: if relu { Act::Relu } else { Act::None },
                ..Epilogue::NONE
            };
            let got = conv3x3_winograd(&g, &x, &wt, &epi).unwrap();
            let want = reference(&g, &x, &wt, Some(&bias), relu);
            assert_eq!(got.len(), want.len());
            let scale = want.iter().fold(0f64, |m, v| m.max(v.abs())).max(1e-30);
            let worst = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (*a as f64 - b).abs() / scale)
                .fold(0f64, f64::max);
            // (`f64::max` would drop a NaN: every value must be finite first.)
            assert!(got.iter().all(|v| v.is_finite()), "{g:?}: a non-finite output");
            assert!(worst < 1e-5, "{g:?}: worst error {worst:e} of the scale");
        }
    }

    #[test]
    fn refuses_what_it_cannot_do() {
        let geometry = |h, k, pad| ConvGeometry::new((1, 1, h, 8), (1, 1, k, k), 1, pad).unwrap();
        let g = geometry(8, 3, 1);
        assert!(supports(&g));
        assert!(!supports(&geometry(8, 5, 1)));
        assert!(!supports(&geometry(3, 3, 0)));
        let strided = ConvGeometry::new((1, 1, 8, 8), (1, 1, 3, 3), 2, 1).unwrap();
        assert!(!supports(&strided));
        let x = vec![0f32; 64];
        assert!(conv3x3_winograd(&g, &x, &[0.0; 8], &Epilogue::NONE).is_err());
        let scale = [1.0f32];
        let epi = Epilogue { scale: Some(&scale), ..Epilogue::NONE };
        assert!(conv3x3_winograd(&g, &x, &[0.0; 9], &epi).is_err());
    }
}
